"""Seed-level inference on paired differences: t interval, exact sign-flip test, Holm.

The unit of replication of a study is the seed: a seed fixes the data, the round-0 model
and the test frames, and the seeds are independent draws of all three. The paired AUBC
difference of a strategy to its baseline is one number per seed, ``d [n]``; everything
here is a pure function of such vectors.

- :func:`t_interval` and :func:`t_p_value`: the one-sample (paired) t interval and its
  two-sided p-value, with ``n - 1`` degrees of freedom. Exact for normal differences, and
  the test the power calculation (:mod:`alwork.study.power`) is made for.
- :func:`sign_flip_p_value`: the exact permutation test of "the differences are
  symmetric about zero": the share of the ``2^n`` sign assignments whose mean is at least
  as far from zero as the observed one. Distribution-free; its smallest p-value is
  ``2 / 2^n`` (0.125 with 4 seeds), so few seeds cannot reject whatever the numbers.
- :func:`seed_inference`: all of the above for one comparison, the numbers a paired
  table's row carries.
- :func:`holm`: Holm's step-down adjustment, which controls the family-wise error rate
  of the pre-registered (primary) comparisons; exploratory comparisons are not in the
  family and stay uncorrected.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import stats

from alwork.errors import AlworkError
from alwork.study.power import mde

__all__ = ["EXACT_SIGN_FLIP_MAX", "t_interval", "t_p_value", "sign_flip_p_value", "seed_inference", "holm"]

# Up to this many seeds the sign-flip test enumerates all 2^n assignments (2^16 x 16
# numbers); beyond it, a seeded Monte Carlo sample of assignments.
EXACT_SIGN_FLIP_MAX = 16
SIGN_FLIP_DRAWS = 200_000


def _vector(d) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    if not np.isfinite(d).all():
        raise AlworkError("paired differences must be finite")
    return d


def t_interval(d, level: float = 0.95) -> tuple[float, float]:
    """Two-sided ``level`` t interval of the mean of ``d [n]``: ``mean +- t(n-1) sd / sqrt(n)``.

    ``(nan, nan)`` from fewer than two values (no spread to read); a zero spread gives
    the point ``(mean, mean)``.
    """
    d = _vector(d)
    if not 0 < level < 1:
        raise AlworkError(f"need 0 < level < 1, got {level}")
    if len(d) < 2:
        return float("nan"), float("nan")
    half = float(stats.t.ppf(0.5 + level / 2, len(d) - 1)) * float(d.std(ddof=1)) / np.sqrt(len(d))
    mean = float(d.mean())
    return mean - half, mean + half


def t_p_value(d) -> float:
    """Two-sided p-value of the paired t test of mean 0 on ``d [n]``; nan below two values.
    A zero spread reads 1 at mean 0 and 0 otherwise (the t statistic is infinite)."""
    d = _vector(d)
    if len(d) < 2:
        return float("nan")
    sd = float(d.std(ddof=1))
    mean = float(d.mean())
    if sd == 0:
        return 1.0 if mean == 0 else 0.0
    t = mean / (sd / np.sqrt(len(d)))
    return float(2 * stats.t.sf(abs(t), len(d) - 1))


def sign_flip_p_value(d, seed: int = 0) -> float:
    """Two-sided exact sign-flip p-value of mean 0 on ``d [n]``.

    The share of sign assignments ``e in {-1, +1}^n`` (the observed one included) with
    ``|mean(e * d)| >= |mean(d)|``; enumerated up to :data:`EXACT_SIGN_FLIP_MAX` values,
    else estimated from :data:`SIGN_FLIP_DRAWS` assignments drawn with ``default_rng(seed)``
    (the observed one counted in, so p > 0). nan for no values.
    """
    d = _vector(d)
    n = len(d)
    if not n:
        return float("nan")
    observed = abs(float(d.mean()))
    # Ties of |mean| up to rounding count as "at least as far": the test stays exact.
    tol = 1e-12 * max(1.0, float(np.abs(d).max()))
    if n <= EXACT_SIGN_FLIP_MAX:
        bits = (np.arange(2**n)[:, None] >> np.arange(n)) & 1
        means = np.abs(((1 - 2 * bits) * d).mean(axis=1))
        return float((means >= observed - tol).mean())
    rng = np.random.default_rng(seed)
    signs = rng.choice(np.array([-1.0, 1.0]), size=(SIGN_FLIP_DRAWS, n))
    hits = int((np.abs((signs * d).mean(axis=1)) >= observed - tol).sum())
    return (hits + 1) / (SIGN_FLIP_DRAWS + 1)


def seed_inference(d, level: float = 0.95, m: int = 1, seed: int = 0) -> dict[str, float]:
    """The seed-level numbers of one paired comparison from its per-seed differences ``d [n]``.

    Returns ``aubc_diff`` (the mean), ``t_low, t_high`` (the t interval at
    ``1 - (1 - level) / m``: Bonferroni over ``m`` primaries, Holm's first step), ``p_t``,
    ``p_signflip`` (drawn with ``seed`` beyond the exact range), ``sd_diff`` (nan below two
    values) and ``mde``, the difference the t test at that level detects with 80 % power
    from this spread (:func:`alwork.study.power.mde`; nan without a spread).
    """
    d = _vector(d)
    if not len(d):
        raise AlworkError("no paired differences")
    alpha = 1.0 - level
    t_lo, t_hi = t_interval(d, 1.0 - alpha / m)
    sd = float(d.std(ddof=1)) if len(d) > 1 else float("nan")
    return dict(aubc_diff=float(d.mean()), t_low=t_lo, t_high=t_hi, p_t=t_p_value(d),
                p_signflip=sign_flip_p_value(d, seed), sd_diff=sd,
                mde=mde(sd, len(d), alpha, m=m) if np.isfinite(sd) else float("nan"))


def holm(p: Sequence[float]) -> np.ndarray:
    """Holm-adjusted p-values ``[m]`` of the family ``p [m]`` (nan entries are left out of
    the family and stay nan).

    The k-th smallest of the m p-values is multiplied by ``m - k + 1`` (k from 1), the
    running maximum taken so the order is kept, and capped at 1: rejecting where the
    adjusted p is below alpha holds the family-wise error rate at alpha.
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    if not len(ok):
        return out
    if ((p[ok] < 0) | (p[ok] > 1)).any():
        raise AlworkError("p-values must lie in [0, 1]")
    order = ok[np.argsort(p[ok], kind="stable")]
    m = len(order)
    scaled = p[order] * (m - np.arange(m))
    out[order] = np.minimum(np.maximum.accumulate(scaled), 1.0)
    return out
