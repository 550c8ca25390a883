"""Seed-level inference and power, against values computed by hand.

The t distribution with 2 degrees of freedom has a closed form: its CDF is
``1/2 + t / (2 sqrt(t^2 + 2))`` and its p-quantile ``(2p - 1) sqrt(2 / (4p(1 - p)))``,
which the hand values below use.
"""

import math

import numpy as np
import pytest

from alwork.errors import AlworkError
from alwork.study.inference import holm, sign_flip_p_value, t_interval, t_p_value
from alwork.study.power import mde, power, seeds_needed


def t2_quantile(p):
    return (2 * p - 1) * math.sqrt(2 / (4 * p * (1 - p)))


def t2_sf(t):
    return 0.5 - t / (2 * math.sqrt(t * t + 2))


# --- t interval and p-value -----------------------------------------------------------


def test_t_interval_three_values_by_hand():
    # mean 2, sd 1, se 1 / sqrt(3); t(0.975, 2) = 4.3027
    half = t2_quantile(0.975) / math.sqrt(3)
    assert t_interval([1, 2, 3]) == pytest.approx((2 - half, 2 + half))
    assert half == pytest.approx(2.48414, abs=1e-5)
    # The 97.5 % interval (two primaries, Bonferroni) is wider, by t(0.9875, 2).
    lo, hi = t_interval([1, 2, 3], 0.975)
    assert hi - 2 == pytest.approx(t2_quantile(0.9875) / math.sqrt(3))


def test_t_p_value_by_hand_and_degenerate_cases():
    # t = 2 / (1 / sqrt 3) = sqrt 12
    assert t_p_value([1, 2, 3]) == pytest.approx(2 * t2_sf(math.sqrt(12)))
    assert t_p_value([1, 2, 3]) == pytest.approx(0.074180, abs=1e-6)
    assert t_p_value([-1, -2, -3]) == pytest.approx(t_p_value([1, 2, 3]))
    assert math.isnan(t_p_value([0.3]))
    assert t_p_value([0.2, 0.2]) == 0.0 and t_p_value([0.0, 0.0]) == 1.0
    assert all(math.isnan(v) for v in t_interval([0.3]))
    assert t_interval([0.2, 0.2]) == (0.2, 0.2)
    with pytest.raises(AlworkError):
        t_interval([1, float("nan")])


# --- sign flip --------------------------------------------------------------------------


def test_sign_flip_exact_by_enumeration():
    # All four of one sign: only the observed assignment and its mirror are as extreme.
    assert sign_flip_p_value([1, 2, 3, 4]) == 2 / 16
    # |+-1 +-2 +-3 +-0.5| >= 5.5 only for 1 + 2 + 3 (+-0.5) and their mirrors: 4 of 16.
    assert sign_flip_p_value([1, 2, 3, -0.5]) == 4 / 16
    # The smallest p-value with n seeds is 2 / 2^n, whatever the numbers.
    assert sign_flip_p_value([10.0] * 8) == 2 / 256
    assert sign_flip_p_value([0.0, 0.0, 0.0]) == 1.0
    assert sign_flip_p_value([0.01]) == 1.0


def test_sign_flip_monte_carlo_beyond_the_exact_range():
    d = np.full(20, 0.01)
    p = sign_flip_p_value(d, seed=3)
    # Exact: 2 / 2^20; the sampled estimate counts the observed assignment, so it lies
    # at 1 / (draws + 1) or a little above, and is reproducible from its seed.
    assert 0 < p < 1e-4 and p == sign_flip_p_value(d, seed=3)
    mixed = np.r_[np.full(10, 0.01), np.full(10, -0.01)]
    assert sign_flip_p_value(mixed, seed=1) == pytest.approx(1.0)


# --- Holm -------------------------------------------------------------------------------


def test_holm_by_hand():
    # sorted 0.01, 0.03, 0.04 -> x3, x2, x1 = 0.03, 0.06, 0.04 -> running max 0.03, 0.06, 0.06
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03]), [0.03, 0.06, 0.06])
    assert holm([0.3, 0.6]).tolist() == [0.6, 0.6]
    assert holm([0.9, 0.8]).tolist() == [1.0, 1.0]  # capped
    out = holm([0.02, float("nan"), 0.01])
    assert math.isnan(out[1]) and out[[0, 2]].tolist() == pytest.approx([0.02, 0.02])
    assert holm([]).tolist() == []
    with pytest.raises(AlworkError):
        holm([1.5])


# --- power ------------------------------------------------------------------------------


def test_power_is_alpha_at_zero_effect_and_follows_the_correction():
    assert power(0.0, 0.01, 6) == pytest.approx(0.05)
    assert power(0.0, 0.01, 6, m=3) == pytest.approx(0.05 / 3)
    assert power(0.01, 0.008, 8, m=2) == pytest.approx(power(0.01, 0.008, 8, alpha=0.025))
    assert power(-0.01, 0.008, 8) == pytest.approx(power(0.01, 0.008, 8))
    assert math.isnan(power(0.01, 0.008, 1))


def test_mde_large_n_meets_the_normal_formula():
    # n = 10,000: (z(0.975) + z(0.8)) sd / sqrt(n) = (1.959964 + 0.841621) / 100
    assert mde(1.0, 10_000) == pytest.approx(0.0280159, rel=1e-3)
    assert mde(0.0, 5) == 0.0 and math.isinf(mde(0.01, 1))
    # Scale: the MDE is proportional to the seed sd.
    assert mde(0.008, 6) == pytest.approx(8 * mde(0.001, 6))


def test_mde_has_80_percent_power_by_simulation():
    """With 4 seeds the t test detects the MDE in 80 % of simulated studies."""
    rng = np.random.default_rng(0)
    n, sd = 4, 0.008
    effect = mde(sd, n)
    d = rng.normal(effect, sd, size=(40_000, n))
    t = d.mean(axis=1) / (d.std(axis=1, ddof=1) / math.sqrt(n))
    crit = 3.182446  # t(0.975, 3), from the table
    assert (np.abs(t) > crit).mean() == pytest.approx(0.80, abs=0.01)
    assert power(effect, sd, n) == pytest.approx(0.80, abs=1e-9)


def test_seeds_needed_is_the_first_n_with_enough_power():
    n = seeds_needed(0.01, 0.008)
    assert power(0.01, 0.008, n) >= 0.8 > power(0.01, 0.008, n - 1)
    assert seeds_needed(0.01, 0.008, m=3) > n
    with pytest.raises(AlworkError, match="zero effect"):
        seeds_needed(0.0, 0.008)
    with pytest.raises(AlworkError, match="more than 50"):
        seeds_needed(1e-4, 0.01, max_seeds=50)
