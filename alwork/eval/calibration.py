"""Calibration of the detection probability: ECE, reliability-diagram data, temperature scaling.

Pure numpy. A detection's *confidence* is its vehicle probability in [0, 1] (one
deterministic softmax pass, or the MC-dropout mean of :mod:`alwork.uncertainty.mc`); it is *correct*
when greedy matching pairs it with a ground-truth vehicle at 3D IoU >= 0.5
(:mod:`alwork.eval.records` makes these labels). Every input is a flat ``[N]`` array.

Conventions:

- Bins are ``n_bins`` equal-width intervals of [0, 1] (15 by default, as Guo et al.,
  ICML 2017), half-open ``[lo, hi)`` except the last, which also holds confidence 1.
- ``ECE = sum_b |B_b| / N * |acc_b - conf_b|`` over the non-empty bins, ``acc_b`` the
  share of correct detections and ``conf_b`` the mean confidence in bin b; NaN for N = 0.
- Temperature scaling divides the logit ``z = ln(p / (1 - p))`` by one scalar ``T > 0``:
  ``p_T = sigmoid(z / T)``. ``T > 1`` softens an overconfident detector, ``T < 1``
  sharpens it; the ranking of detections never changes, so matching and AUROC do not.
  ``T`` minimises the mean negative log-likelihood (binary cross-entropy, nats) on a
  validation split.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "N_BINS",
    "Reliability",
    "TemperatureFit",
    "reliability",
    "expected_calibration_error",
    "sigmoid",
    "logit",
    "binary_nll",
    "fit_temperature",
    "temperature_fit",
]

N_BINS = 15
# Float32 probabilities saturate at 1 - 6e-8; clipping at 1e-7 keeps logits finite
# (|z| <= 16.1) without moving any probability a float32 can tell from 0 or 1.
PROB_EPS = 1e-7
# The temperature search range: far beyond any detector's (ln 100 either side of 1), so
# only a split with a single class (all correct, or none) ends on a bound.
T_BOUNDS: tuple[float, float] = (0.01, 100.0)


def _flat(x, name: str, dtype=np.float64) -> np.ndarray:
    a = np.asarray(x, dtype=dtype).reshape(-1)
    if dtype is np.float64 and not np.isfinite(a).all():
        raise ValueError(f"{name} holds a non-finite value")
    return a


def _pair(confidence, correct) -> tuple[np.ndarray, np.ndarray]:
    conf = _flat(confidence, "confidence")
    hit = _flat(correct, "correct", dtype=bool)
    if conf.shape != hit.shape:
        raise ValueError(f"confidence has {conf.size} entries, correct {hit.size}")
    if ((conf < 0) | (conf > 1)).any():
        raise ValueError("confidence must lie in [0, 1]")
    return conf, hit


class Reliability(NamedTuple):
    """Reliability-diagram data, one entry per bin (``[B]`` each, B = n_bins).

    ``lo``, ``hi``: the bin's edges; ``count``: detections in it; ``confidence``: their
    mean confidence; ``accuracy``: their share correct (both NaN for an empty bin).
    """

    lo: np.ndarray
    hi: np.ndarray
    count: np.ndarray
    confidence: np.ndarray
    accuracy: np.ndarray


def reliability(confidence, correct, n_bins: int = N_BINS) -> Reliability:
    """Per-bin count, mean confidence and accuracy of ``confidence [N]`` against the 0/1
    labels ``correct [N]`` (module docstring for the bins)."""
    if n_bins < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    conf, hit = _pair(confidence, correct)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    # floor(conf * B) is the [lo, hi) bin; confidence 1.0 would be bin B, so it joins the last.
    idx = np.minimum((conf * n_bins).astype(np.int64), n_bins - 1)
    count = np.bincount(idx, minlength=n_bins)
    conf_sum = np.bincount(idx, weights=conf, minlength=n_bins)
    hit_sum = np.bincount(idx, weights=hit.astype(np.float64), minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = np.where(count > 0, conf_sum / count, np.nan)
        accuracy = np.where(count > 0, hit_sum / count, np.nan)
    return Reliability(edges[:-1], edges[1:], count, mean_conf, accuracy)


def expected_calibration_error(confidence, correct, n_bins: int = N_BINS) -> float:
    """ECE (module docstring) of ``confidence [N]`` against ``correct [N]``, in [0, 1];
    NaN when N = 0."""
    r = reliability(confidence, correct, n_bins)
    n = int(r.count.sum())
    if n == 0:
        return float("nan")
    used = r.count > 0
    gap = np.abs(r.accuracy[used] - r.confidence[used])
    return float((r.count[used] / n * gap).sum())


def sigmoid(z) -> np.ndarray:
    """``1 / (1 + exp(-z))`` elementwise, without overflow for large ``|z|``."""
    z = np.asarray(z, dtype=np.float64)
    # exp(-logaddexp(0, -z)) == 1 / (1 + exp(-z)), finite for any finite z.
    return np.exp(-np.logaddexp(0.0, -z))


def logit(p, eps: float = PROB_EPS) -> np.ndarray:
    """``ln(p / (1 - p))`` elementwise, ``p`` clipped to ``[eps, 1 - eps]`` first."""
    p = np.clip(np.asarray(p, dtype=np.float64), eps, 1.0 - eps)
    return np.log(p) - np.log1p(-p)


def binary_nll(logits, correct, temperature: float = 1.0) -> float:
    """Mean negative log-likelihood (nats) of the 0/1 labels ``correct [N]`` under
    ``p = sigmoid(logits [N] / temperature)``; NaN when N = 0."""
    z = _flat(logits, "logits")
    y = _flat(correct, "correct", dtype=bool)
    if z.shape != y.shape:
        raise ValueError(f"logits has {z.size} entries, correct {y.size}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    if z.size == 0:
        return float("nan")
    s = z / temperature
    # -ln sigmoid(s) = softplus(-s) for a correct one, -ln(1 - sigmoid(s)) = softplus(s) else.
    return float(np.logaddexp(0.0, np.where(y, -s, s)).mean())


def fit_temperature(
    logits,
    correct,
    bounds: tuple[float, float] = T_BOUNDS,
    tol: float = 1e-7,
) -> float:
    """The temperature ``T`` in ``bounds`` minimising :func:`binary_nll`.

    Golden-section search over ``ln T``. The NLL is convex in ``1 / T`` (logistic
    regression through the origin), and ``ln T`` is a monotone reparametrisation, so the
    NLL is unimodal in ``ln T`` and the search finds the global minimum to ``tol`` in
    ``ln T``. With a single class (every detection correct, or none) the minimum is at a
    bound. ``logits [N]``, ``correct [N]``, N >= 1.
    """
    z = _flat(logits, "logits")
    y = _flat(correct, "correct", dtype=bool)
    if z.size == 0:
        raise ValueError("fit_temperature needs at least one detection")
    lo, hi = math.log(bounds[0]), math.log(bounds[1])
    if not lo < hi:
        raise ValueError(f"bounds must be increasing and positive, got {bounds}")

    def f(log_t: float) -> float:
        return binary_nll(z, y, math.exp(log_t))

    inv_phi = (math.sqrt(5.0) - 1.0) / 2.0  # 1 / golden ratio
    a, b = lo, hi
    c, d = b - inv_phi * (b - a), a + inv_phi * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc <= fd:  # the minimum lies in [a, d]
            b, d, fd = d, c, fc
            c = b - inv_phi * (b - a)
            fc = f(c)
        else:  # in [c, b]
            a, c, fc = c, d, fd
            d = a + inv_phi * (b - a)
            fd = f(d)
    best = 0.5 * (a + b)
    # A monotone NLL (single class) converges to the bound; return the bound itself.
    return float(math.exp(min(max(best, lo), hi)))


class TemperatureFit(NamedTuple):
    """Temperature scaling fitted on one split and scored on another.

    ``temperature``: the fitted T; ``n_val``, ``n_test``: detections in each split;
    ``nll_*`` (nats, mean per detection) and ``ece_*`` before (T = 1) and after scaling,
    on the validation (``val``) and the test split. NaN where a split is empty.
    """

    temperature: float
    n_val: int
    n_test: int
    nll_val_before: float
    nll_val_after: float
    nll_test_before: float
    nll_test_after: float
    ece_test_before: float
    ece_test_after: float


def temperature_fit(
    val_logits, val_correct, test_logits, test_correct, n_bins: int = N_BINS
) -> TemperatureFit:
    """Fit T on the validation split (``val_logits [V]``, ``val_correct [V]``) and report
    NLL and ECE before and after on both (``test_logits [N]``, ``test_correct [N]``).
    With no validation detection T stays 1."""
    vz, vy = _flat(val_logits, "val_logits"), _flat(val_correct, "val_correct", dtype=bool)
    tz, ty = _flat(test_logits, "test_logits"), _flat(test_correct, "test_correct", dtype=bool)
    t = fit_temperature(vz, vy) if vz.size else 1.0

    def ece(z: np.ndarray, y: np.ndarray, temp: float) -> float:
        return expected_calibration_error(sigmoid(z / temp), y, n_bins)

    return TemperatureFit(
        temperature=t, n_val=int(vz.size), n_test=int(tz.size),
        nll_val_before=binary_nll(vz, vy), nll_val_after=binary_nll(vz, vy, t),
        nll_test_before=binary_nll(tz, ty), nll_test_after=binary_nll(tz, ty, t),
        ece_test_before=ece(tz, ty, 1.0), ece_test_after=ece(tz, ty, t),
    )
