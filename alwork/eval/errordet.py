"""Error detection by uncertainty: AUROC of telling false from true positives, and
sparsification curves.

Pure numpy. Inputs are flat ``[N]`` arrays over detections: an uncertainty score (SE, MI
in nats; TV, aleatoric variance in m^2; larger meaning less sure), a 0/1 label (``fp``:
the detection matches no ground-truth vehicle at 3D IoU 0.5) or an error (a true
positive's mean corner distance to its vehicle, metres).

- **AUROC** (:func:`auroc`): the probability that a random false positive scores higher
  than a random true positive, ties counting one half (the Mann-Whitney U statistic over
  ``n_pos * n_neg``), computed from average ranks. 1: every FP above every TP; 0.5: no
  better than chance; NaN when either class is empty.
- **Sparsification** (:func:`sparsify_fp`, :func:`sparsify_error`): remove the
  ``floor(i * N / steps)`` most uncertain detections for ``i = 0 .. steps - 1`` (fractions
  0, 0.1, .., 0.9 with the default 10 steps; integer arithmetic, so a fraction is never a
  hair off) and measure what remains: the false-positive share ``fp / (tp + fp)``
  (1 - precision) and F1, or the mean error. Ties in the score are removed in input order.
  The *oracle* removes by the truth itself (false positives first, largest errors first),
  so its error curve never rises; a score's curve can only lie on or above it.
- **AUSE** (:func:`ause`): the area between a score's error curve and the oracle's
  (trapezoid over the fractions), 0 for a perfect ordering. Random removal keeps the
  error at its fraction-0 value on average, a flat curve.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from alwork.ranks import average_ranks as strategy_ranks

__all__ = [
    "STEPS",
    "average_ranks",
    "auroc",
    "fractions",
    "removal_order",
    "FpCurve",
    "sparsify_fp",
    "sparsify_error",
    "curve_area",
    "ause",
]

STEPS = 10


def _scores(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds a non-finite value; drop those detections first")
    return a


def _labels(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=bool).reshape(-1)
    if a.size != n:
        raise ValueError(f"{name} has {a.size} entries, expected {n}")
    return a


def average_ranks(x) -> np.ndarray:
    """1-based ranks ``[N]`` of ``x [N]`` ascending, tied values sharing their mean rank
    (``[1, 5, 5, 9]`` -> ``[1, 2.5, 2.5, 4]``): the strategies' descending ranks of ``-x``."""
    return strategy_ranks(-_scores(x, "x"))


def auroc(score, positive) -> float:
    """AUROC of ``score [N]`` for ``positive [N]`` (true: should score high, e.g. a false
    positive): ``(sum of the positives' ranks - P (P + 1) / 2) / (P * Q)`` for P positives
    and Q negatives, average ranks for ties; NaN when P or Q is 0."""
    s = _scores(score, "score")
    pos = _labels(positive, s.size, "positive")
    p = int(pos.sum())
    q = s.size - p
    if p == 0 or q == 0:
        return float("nan")
    u = average_ranks(s)[pos].sum() - p * (p + 1) / 2.0
    return float(u / (p * q))


def fractions(steps: int = STEPS) -> np.ndarray:
    """The removed fractions ``i / steps`` for ``i = 0 .. steps - 1``, ``[steps]``."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return np.arange(steps) / steps


def _removed(n: int, steps: int) -> np.ndarray:
    # floor(i * n / steps) < n for i < steps: at least one detection always remains.
    return (np.arange(steps) * n) // steps


def removal_order(score) -> np.ndarray:
    """Indices ``[N]`` of ``score [N]`` from the most to the least uncertain (descending,
    ties in input order)."""
    s = _scores(score, "score")
    return np.argsort(-s, kind="stable")


class FpCurve(NamedTuple):
    """A false-positive sparsification curve, ``[S]`` each for S steps.

    ``fraction``: share of detections removed; ``kept``: detections left; ``fp_share``:
    false positives among them (1 - precision); ``f1``: F1 of what is left against
    ``n_gt`` ground-truth vehicles (NaN without ``n_gt``). Empty input: all NaN, kept 0.
    """

    fraction: np.ndarray
    kept: np.ndarray
    fp_share: np.ndarray
    f1: np.ndarray


def sparsify_fp(score, fp, n_gt: int | None = None, steps: int = STEPS) -> FpCurve:
    """Remove the most uncertain detections by ``score [N]`` in steps and report the
    false-positive share (and F1 with ``n_gt``) of the rest; ``fp [N]`` true for a false
    positive. The oracle curve is ``sparsify_fp(fp, fp, ...)``: false positives first.

    F1 is not monotone even for the oracle: once the false positives are gone, every
    further removal is a true positive and costs recall.
    """
    s = _scores(score, "score")
    bad = _labels(fp, s.size, "fp")
    frac = fractions(steps)
    n = s.size
    if n == 0:
        nan = np.full(steps, np.nan)
        return FpCurve(frac, np.zeros(steps, dtype=np.int64), nan, nan.copy())
    ranked_fp = bad[removal_order(s)]
    # fp_left[k]: false positives left after removing the k most uncertain.
    fp_left = ranked_fp.sum() - np.r_[0, np.cumsum(ranked_fp)]
    k = _removed(n, steps)
    kept = n - k
    n_fp = fp_left[k]
    n_tp = kept - n_fp
    share = n_fp / kept
    if n_gt is None:
        f1 = np.full(steps, np.nan)
    else:
        if n_gt < int(n_tp[0]):
            raise ValueError(f"n_gt = {n_gt} is below the {int(n_tp[0])} true positives")
        # F1 = 2 TP / (2 TP + FP + FN), FN = n_gt - TP; 0 when nothing is found or expected.
        denom = 2 * n_tp + n_fp + (n_gt - n_tp)
        f1 = np.where(denom > 0, 2 * n_tp / np.maximum(denom, 1), 0.0)
    return FpCurve(frac, kept, share.astype(np.float64), f1.astype(np.float64))


def sparsify_error(score, error, steps: int = STEPS) -> tuple[np.ndarray, np.ndarray]:
    """``(fraction [S], mean_error [S])``: the mean of ``error [N]`` (e.g. corner error of
    true positives, metres) over what is left after removing the most uncertain by
    ``score [N]``. The oracle is ``sparsify_error(error, error)``. Empty input: NaN."""
    s = _scores(score, "score")
    e = _scores(error, "error")
    if e.size != s.size:
        raise ValueError(f"error has {e.size} entries, score {s.size}")
    frac = fractions(steps)
    if s.size == 0:
        return frac, np.full(steps, np.nan)
    ranked = e[removal_order(s)]
    # Suffix sums: the error total of what is left after the first k are removed.
    left_sum = np.r_[np.cumsum(ranked[::-1])[::-1], 0.0]
    k = _removed(s.size, steps)
    return frac, left_sum[k] / (s.size - k)


def curve_area(fraction, value) -> float:
    """Trapezoid area under ``value [S]`` over ``fraction [S]``; NaN if any value is."""
    x = np.asarray(fraction, dtype=np.float64)
    y = np.asarray(value, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"fraction {x.shape} and value {y.shape} must be equal [S]")
    if len(x) < 2:
        return 0.0
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))


def ause(fraction, curve, oracle) -> float:
    """Area between a sparsification error curve and the oracle's, ``curve [S]`` and
    ``oracle [S]`` over ``fraction [S]``; >= 0 for curves made by this module."""
    diff = np.asarray(curve, dtype=np.float64) - np.asarray(oracle, dtype=np.float64)
    return curve_area(fraction, diff)
