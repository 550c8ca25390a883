"""Power of the seed-level paired t test: detectable effect, seeds needed, power.

A study compares a strategy with its baseline by the per-seed paired AUBC differences
``d [n]`` (:mod:`alwork.study.inference`); under the alternative their mean is
``effect`` and their standard deviation ``sd`` (in AUBC units, as the effect). The
two-sided paired t test at level ``alpha / m`` rejects when
``|mean(d)| / (s / sqrt(n)) > t(1 - alpha / (2 m), n - 1)``; its power is that of a
noncentral t with ``n - 1`` degrees of freedom and noncentrality ``effect sqrt(n) / sd``.

``m`` is the number of primary comparisons Holm corrects for: Holm's first step tests
the smallest p-value at ``alpha / m``, so a design powered at ``alpha / m`` keeps its
power for the best primary whatever the others do (for the others it is conservative).
"""

from __future__ import annotations

import math

from scipy import optimize, stats

from alwork.errors import AlworkError

__all__ = ["POWER", "ALPHA", "power", "mde", "seeds_needed"]

POWER = 0.8
ALPHA = 0.05


def _check(sd: float, alpha: float, m: int) -> None:
    if not (math.isfinite(sd) and sd >= 0):
        raise AlworkError(f"the seed standard deviation must be finite and >= 0, got {sd}")
    if not 0 < alpha < 1:
        raise AlworkError(f"need 0 < alpha < 1, got {alpha}")
    if m < 1:
        raise AlworkError(f"the number of corrected comparisons must be >= 1, got {m}")


def power(effect: float, sd: float, n: int, alpha: float = ALPHA, m: int = 1) -> float:
    """Power of the two-sided paired t test at level ``alpha / m`` with ``n`` seeds to
    detect a mean difference ``effect`` (AUBC) when the per-seed differences have standard
    deviation ``sd``. nan below 2 seeds (no test); with ``sd = 0``, 1 for a non-zero effect."""
    _check(sd, alpha, m)
    if n < 2:
        return float("nan")
    if sd == 0:
        return 1.0 if effect != 0 else alpha / m
    df = n - 1
    crit = float(stats.t.ppf(1 - alpha / (2 * m), df))
    # The test is symmetric, so take the effect positive: the far tail is then the lower
    # one, which scipy can return as nan where it underflows (it is ~0 there).
    nc = abs(effect) * math.sqrt(n) / sd
    near, far = float(stats.nct.sf(crit, df, nc)), float(stats.nct.cdf(-crit, df, nc))
    return near + (far if math.isfinite(far) else 0.0)


def mde(sd: float, n: int, alpha: float = ALPHA, target: float = POWER, m: int = 1) -> float:
    """Minimum detectable effect: the smallest mean difference (AUBC, > 0) the paired t
    test at level ``alpha / m`` detects with power ``target`` from ``n`` seeds whose
    differences have standard deviation ``sd``. inf below 2 seeds, 0 when ``sd = 0``."""
    _check(sd, alpha, m)
    if not 0 < target < 1:
        raise AlworkError(f"need 0 < power < 1, got {target}")
    if n < 2:
        return float("inf")
    if sd == 0:
        return 0.0
    if target <= alpha / m:
        return 0.0
    hi = sd
    while power(hi, sd, n, alpha, m) < target:
        hi *= 2.0
    return float(optimize.brentq(lambda e: power(e, sd, n, alpha, m) - target, 0.0, hi, xtol=1e-12 * hi))


def seeds_needed(
    effect: float, sd: float, alpha: float = ALPHA, target: float = POWER, m: int = 1, max_seeds: int = 10_000
) -> int:
    """Fewest seeds (>= 2) with which the paired t test at level ``alpha / m`` detects a mean
    difference ``effect`` with power ``target``, for per-seed differences of standard
    deviation ``sd``.

    Raises:
        AlworkError: a zero effect, or one that needs more than ``max_seeds`` seeds.
    """
    _check(sd, alpha, m)
    if effect == 0:
        raise AlworkError("a zero effect cannot be detected with any number of seeds")
    n = 2
    while power(effect, sd, n, alpha, m) < target:
        n += 1
        if n > max_seeds:
            raise AlworkError(f"an effect of {effect:g} with sd {sd:g} needs more than {max_seeds} seeds")
    return n
