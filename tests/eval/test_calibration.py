"""Calibration of the detection probability (alwork.eval.calibration): ECE and its bins,
the logit / NLL helpers, and temperature scaling, against values worked out by hand or
sets whose true calibration is known by construction."""

import math

import numpy as np
import pytest

from alwork.eval.calibration import (
    N_BINS,
    T_BOUNDS,
    binary_nll,
    expected_calibration_error,
    fit_temperature,
    logit,
    reliability,
    sigmoid,
    temperature_fit,
)


def test_a_perfectly_calibrated_set_has_an_ece_of_about_zero():
    """Correct with probability equal to the confidence: within each bin accuracy and mean
    confidence agree in expectation, so ECE is sampling noise only. With 200 000
    detections, ~13 000 a bin, that noise is about 0.8 * sqrt(0.25 / 13 000) ~ 0.004
    at most per bin; the tolerance 0.01 is over twice that."""
    rng = np.random.default_rng(0)
    conf = rng.uniform(0.0, 1.0, 200_000)
    correct = rng.uniform(0.0, 1.0, conf.size) < conf
    assert expected_calibration_error(conf, correct) < 0.01


def test_all_at_0_9_with_accuracy_0_6_gives_0_3():
    conf = np.full(10, 0.9)
    correct = np.array([1, 1, 1, 1, 1, 1, 0, 0, 0, 0], dtype=bool)
    assert expected_calibration_error(conf, correct) == pytest.approx(0.3, abs=1e-12)


def test_ece_weights_each_bin_by_its_share():
    """Two bins by hand. 0.1 is in bin 1 ([1/15, 2/15)): accuracy 1/2, gap 0.4; 0.95 is in
    bin 14: accuracy 1, gap 0.05. Half the detections each: 0.5 * 0.4 + 0.5 * 0.05."""
    conf = [0.1, 0.1, 0.95, 0.95]
    correct = [False, True, True, True]
    assert expected_calibration_error(conf, correct) == pytest.approx(0.225, abs=1e-12)
    r = reliability(conf, correct)
    assert len(r.count) == N_BINS == 15
    assert r.count.tolist() == [0, 2] + [0] * 12 + [2]
    assert r.accuracy[1] == 0.5 and r.accuracy[14] == 1.0
    assert r.confidence[1] == pytest.approx(0.1) and r.confidence[14] == pytest.approx(0.95)
    assert np.isnan(r.accuracy[0]) and np.isnan(r.confidence[5])
    np.testing.assert_allclose(r.lo, np.arange(15) / 15)
    np.testing.assert_allclose(r.hi, np.arange(1, 16) / 15)


def test_bin_edges_zero_and_one_and_bad_input():
    r = reliability([0.0, 1.0, 1 / 3], [True, True, False], n_bins=3)
    # 0 opens the first bin, 1 closes the last, 1/3 starts the second ([lo, hi)).
    assert r.count.tolist() == [1, 1, 1]
    assert math.isnan(expected_calibration_error([], []))
    with pytest.raises(ValueError):
        expected_calibration_error([1.2], [True])
    with pytest.raises(ValueError):
        expected_calibration_error([0.5, 0.5], [True])


def test_logit_sigmoid_and_nll_by_hand():
    assert sigmoid(0.0) == 0.5
    np.testing.assert_allclose(sigmoid([-1000.0, 1000.0]), [0.0, 1.0])  # no overflow
    np.testing.assert_allclose(sigmoid(logit([0.2, 0.5, 0.9])), [0.2, 0.5, 0.9])
    assert np.isfinite(logit([0.0, 1.0])).all()  # clipped, not infinite
    # Logit 0 is p = 1/2: ln 2 nats whatever the label.
    assert binary_nll([0.0, 0.0], [True, False]) == pytest.approx(math.log(2))
    # p = sigmoid(ln 3) = 3/4: -ln(3/4) if correct, -ln(1/4) if not; T = 2 halves the logit.
    assert binary_nll([math.log(3)], [True]) == pytest.approx(-math.log(0.75))
    assert binary_nll([math.log(3)], [False]) == pytest.approx(-math.log(0.25))
    assert binary_nll([2 * math.log(3)], [True], temperature=2.0) == pytest.approx(-math.log(0.75))


def _overconfident(n: int, temperature: float, seed: int):
    """Labels drawn from sigmoid(z), reported logits temperature * z: a detector whose
    calibrated temperature is exactly ``temperature``."""
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, 2.0, n)
    correct = rng.uniform(0.0, 1.0, n) < sigmoid(z)
    return temperature * z, correct


@pytest.mark.parametrize("true_t", [2.5, 0.5])
def test_temperature_scaling_recovers_the_generating_temperature(true_t):
    logits, correct = _overconfident(40_000, true_t, seed=1)
    t = fit_temperature(logits, correct)
    # The MLE of 1/T from 40 000 labels is off by about 1.5 % (seeds 0-4: 0.8 to 1.9 %);
    # 5 % is over three times that.
    assert t == pytest.approx(true_t, rel=0.05)
    before, after = binary_nll(logits, correct), binary_nll(logits, correct, t)
    assert after < before
    # It is the minimum: a step either way in ln T costs likelihood.
    for step in (0.98, 1.02):
        assert binary_nll(logits, correct, t * step) > after
    ece_before = expected_calibration_error(sigmoid(logits), correct)
    ece_after = expected_calibration_error(sigmoid(logits / t), correct)
    assert ece_after < ece_before and ece_after < 0.02


def test_temperature_fit_fits_on_val_and_reports_on_test():
    val_z, val_y = _overconfident(20_000, 3.0, seed=2)
    test_z, test_y = _overconfident(10_000, 3.0, seed=3)
    fit = temperature_fit(val_z, val_y, test_z, test_y)
    assert fit.temperature == pytest.approx(fit_temperature(val_z, val_y))
    assert fit.temperature == pytest.approx(3.0, rel=0.06)
    assert (fit.n_val, fit.n_test) == (20_000, 10_000)
    assert fit.nll_val_after < fit.nll_val_before
    assert fit.nll_test_after < fit.nll_test_before
    assert fit.ece_test_after < fit.ece_test_before
    assert fit.nll_test_before == pytest.approx(binary_nll(test_z, test_y))
    # No validation detection: nothing to fit, T stays 1 and "after" equals "before".
    empty = temperature_fit([], [], test_z, test_y)
    assert empty.temperature == 1.0 and empty.ece_test_after == empty.ece_test_before
    assert math.isnan(empty.nll_val_before)


def test_a_single_class_drives_the_temperature_to_a_bound():
    """All correct: the sharper the better, so T ends on the lower bound; none correct
    with positive logits: flatter is better, the upper bound."""
    z = np.array([0.5, 1.0, 2.0])
    assert fit_temperature(z, [True, True, True]) == pytest.approx(T_BOUNDS[0], rel=1e-4)
    assert fit_temperature(z, [False, False, False]) == pytest.approx(T_BOUNDS[1], rel=1e-4)
    with pytest.raises(ValueError):
        fit_temperature([], [])
