"""The pure maths of the aleatoric diagnosis (issue 16) on cases worked out by hand.

Boxes are 4 x 2 x 2 m at the origin unless a test says otherwise; their corners are
(+-2, +-1, +-1) in the order of docs/conventions.md section 1.
"""

import math

import numpy as np
import pandas as pd
import pytest

from alwork.eval.localisation import (
    fit_known_heading,
    DISTANCE_BINS,
    Correlation,
    binned_means,
    corner_error_columns,
    corner_residuals,
    correlation_table,
    loglog_slope,
    pearson_with_reason,
)
from alwork.eval.records import corner_error
from alwork.geometry import box_corners

BOX = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0]])


# --- pearson_with_reason ---------------------------------------------------------------------


def test_pcc_of_a_perfect_line_is_one_and_of_a_falling_line_minus_one():
    x = np.arange(5.0)
    assert pearson_with_reason(x, 3.0 * x - 2.0) == Correlation(1.0, 5, "")
    assert pearson_with_reason(x, -0.5 * x + 7.0).r == pytest.approx(-1.0)


def test_pcc_by_hand():
    # x = (0, 1, 2), y = (0, 2, 1): deviations (-1, 0, 1) and (-1, 1, 0),
    # sum of products 1, sums of squares 2 and 2 -> r = 1 / 2.
    c = pearson_with_reason([0, 1, 2], [0, 2, 1])
    assert c.r == pytest.approx(0.5)
    assert c.n == 3 and c.note == ""


def test_pcc_of_a_constant_is_nan_and_says_which_side():
    c = pearson_with_reason([1.0, 2.0, 3.0], [0.1, 0.1, 0.1])
    assert math.isnan(c.r) and c.n == 3
    assert "y is constant (0.1)" in c.note
    assert "x is constant" in pearson_with_reason([5, 5], [1, 2]).note


def test_pcc_constant_that_floats_cannot_average_exactly():
    # mean([0.1] * 3) != 0.1 in floats; an r of the rounding residue would be noise.
    c = pearson_with_reason([1.0, 2.0, 3.0], [0.1] * 3)
    assert math.isnan(c.r) and "constant" in c.note


def test_pcc_drops_non_finite_pairs_and_counts_the_rest():
    # The pair with NaN and the one with inf go; (0, 0), (1, 1), (5, 2) remain:
    # deviations (-2, -1, 3) and (-1, 0, 1), products 5, sums of squares 14 and 2.
    c = pearson_with_reason([0, 1, np.nan, 2, 5], [0, 1, 4, np.inf, 2])
    assert c.n == 3 and c.note == ""
    assert c.r == pytest.approx(5.0 / math.sqrt(28.0))


def test_pcc_with_too_few_pairs_is_nan_with_a_message():
    c = pearson_with_reason([1.0, np.nan], [2.0, 3.0])
    assert math.isnan(c.r) and c.n == 1 and "1 finite pair" in c.note
    assert pearson_with_reason([], []).n == 0


def test_pcc_refuses_samples_of_different_lengths():
    with pytest.raises(ValueError, match="3 values"):
        pearson_with_reason([1, 2, 3], [1, 2])


def test_correlation_table_rows():
    frame = pd.DataFrame({"d": [0.0, 1.0, 2.0], "e": [0.0, 2.0, 1.0], "c": [4.0, 4.0, 4.0]})
    t = correlation_table(frame, [("d", "e"), ("d", "c")])
    assert list(t.columns) == ["x", "y", "pearson", "spearman", "n", "note"]
    assert t.loc[0, "pearson"] == pytest.approx(0.5)
    # Ranks equal the values here, so Spearman's rho is the same 0.5.
    assert t.loc[0, "spearman"] == pytest.approx(0.5)
    assert math.isnan(t.loc[1, "pearson"]) and "y is constant" in t.loc[1, "note"]


# --- binned_means ----------------------------------------------------------------------------


def test_binned_means_by_hand():
    by = [5.0, 10.0, 20.0, 44.9, 60.0, 75.0, np.nan]
    err = [1.0, 3.0, 2.0, 4.0, 8.0, 100.0, 100.0]
    pts = [10.0, np.nan, 6.0, 2.0, 1.0, 0.0, 0.0]
    t = binned_means(by, {"err": err, "points": pts}, DISTANCE_BINS)
    assert list(t["interval"]) == ["[0, 15)", "[15, 30)", "[30, 45)", "[45, 60]"]
    # 75 m lies beyond the last edge and NaN has no bin: both left out; 60 closes the last bin.
    assert list(t["n"]) == [2, 1, 1, 1]
    assert list(t["err"]) == [2.0, 2.0, 4.0, 8.0]
    # The NaN point count of the 10 m row is skipped, so [0, 15) averages one value.
    assert list(t["points"]) == [10.0, 6.0, 2.0, 1.0]


def test_binned_means_keeps_empty_bins():
    t = binned_means([1.0, 2.0], {"v": [3.0, 5.0]}, (0.0, 15.0, 30.0))
    assert list(t["n"]) == [2, 0]
    assert t.loc[0, "v"] == 4.0 and math.isnan(t.loc[1, "v"])


def test_binned_means_refuses_unequal_lengths():
    with pytest.raises(ValueError, match="v has 1 values"):
        binned_means([1.0, 2.0], {"v": [3.0]})


# --- loglog_slope ----------------------------------------------------------------------------


def test_loglog_slope_of_an_inverse_square_law():
    r = np.array([5.0, 10.0, 20.0, 40.0])
    assert loglog_slope(r, 3000.0 / r**2) == pytest.approx(-2.0)


def test_loglog_slope_skips_non_positive_and_needs_two_distinct_x():
    # 0 points has no logarithm; (1, 1), (2, 4) give slope log 4 / log 2 = 2.
    assert loglog_slope([1.0, 2.0, 3.0], [1.0, 4.0, 0.0]) == pytest.approx(2.0)
    assert math.isnan(loglog_slope([2.0, 2.0], [1.0, 3.0]))
    assert math.isnan(loglog_slope([1.0], [1.0]))


# --- corner residuals ------------------------------------------------------------------------


def test_corner_residuals_of_the_same_box_are_zero():
    assert np.allclose(corner_residuals(box_corners(BOX), BOX), 0.0)


def test_corner_residuals_of_a_shifted_box():
    # Every predicted corner 0.1 m further along x, 0.05 m lower.
    pred = box_corners(BOX) + np.array([0.1, 0.0, -0.05])
    r = corner_residuals(pred, BOX)
    assert r.shape == (1, 8, 3)
    assert np.allclose(r[..., 0], 0.1) and np.allclose(r[..., 1], 0.0) and np.allclose(r[..., 2], -0.05)


def test_corner_residuals_resolve_the_heading_ambiguity():
    # The half-turned box is the same box with its corners listed in another order: the
    # ground truth's other heading matches it exactly, so no error remains.
    turned = BOX.copy()
    turned[0, 6] = np.pi
    pred = box_corners(turned)
    assert np.abs(pred - box_corners(BOX)).max() == pytest.approx(4.0)  # naive order: 4 m off
    assert np.allclose(corner_residuals(pred, BOX), 0.0, atol=1e-9)


def test_corner_residuals_match_the_projects_corner_error():
    # Rows: a shifted box, a turned and shifted box, a longer box.
    gt = np.array([[10.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.3]] * 3)
    det = gt.copy()
    det[0, 0] += 0.3
    det[1, 6] += np.pi
    det[1, 1] -= 0.2
    det[2, 3] += 0.6
    res = corner_residuals(box_corners(det), gt)
    assert np.allclose(corner_error_columns(res)["err"], corner_error(det, gt))


def test_corner_residuals_refuse_unpaired_rows():
    with pytest.raises(ValueError, match="2 predictions, 1 ground-truth"):
        corner_residuals(np.zeros((2, 8, 3)), BOX)
    assert corner_residuals(np.zeros((0, 8, 3)), np.zeros((0, 7))).shape == (0, 8, 3)


def test_corner_error_columns_by_hand():
    # Corner k off by (0.3, -0.4, 0) for k < 4 and (0, 0, 0.2) for the top four.
    r = np.zeros((1, 8, 3))
    r[0, :4] = [0.3, -0.4, 0.0]
    r[0, 4:] = [0.0, 0.0, 0.2]
    c = corner_error_columns(r)
    assert c["err_x"][0] == pytest.approx(0.15)  # (4 * 0.3) / 8
    assert c["err_y"][0] == pytest.approx(0.2)
    assert c["err_z"][0] == pytest.approx(0.1)
    assert c["err"][0] == pytest.approx((4 * 0.5 + 4 * 0.2) / 8)  # |(0.3, -0.4, 0)| = 0.5
    assert c["sq_x"][0] == pytest.approx(4 * 0.09)
    assert c["sq_y"][0] == pytest.approx(4 * 0.16)
    assert c["sq_z"][0] == pytest.approx(4 * 0.04)
    assert c["sq"][0] == pytest.approx(4 * 0.25 + 4 * 0.04)


def test_fit_of_a_near_face_alone_collapses_the_box_onto_it_without_a_prior():
    # A 4 x 2 x 1.5 m car at x = 10 m, heading along x: the sensor at the origin sees only
    # its rear face, x = 8 m, between z -0.5 and +0.7.
    box = np.array([10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0])
    pts = np.array([[8.0, -1.0, -0.5], [8.0, 1.0, 0.7], [8.0, 0.0, 0.0]])
    np.testing.assert_allclose(fit_known_heading(pts, box), [8.0, 0.0, 0.1, 0.0, 2.0, 1.2, 0.0], atol=1e-12)


def test_fit_with_a_size_prior_extends_away_from_the_sensor_on_each_axis():
    box = np.array([10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0])
    pts = np.array([[8.0, -1.0, -0.5], [8.0, 1.0, 0.7]])
    np.testing.assert_allclose(fit_known_heading(pts, box, (4.0, 2.0)), [10.0, 0.0, 0.1, 4.0, 2.0, 1.2, 0.0],
                               atol=1e-12)
    # Turned a quarter (length along world y) on the far side of y: the seen face is y = 8.
    turned = np.array([0.0, 10.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2])
    seen = np.array([[-1.0, 8.0, -0.5], [1.0, 8.0, 0.7]])
    np.testing.assert_allclose(fit_known_heading(seen, turned, (4.0, 2.0)),
                               [0.0, 10.0, 0.1, 4.0, 2.0, 1.2, math.pi / 2], atol=1e-12)
    # A car behind the sensor (x < 0): its front face, x = -8, is the one seen.
    behind = np.array([-10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0])
    front = np.array([[-8.0, -1.0, -0.5], [-8.0, 1.0, 0.7]])
    np.testing.assert_allclose(fit_known_heading(front, behind, (4.0, 2.0))[:2], [-10.0, 0.0], atol=1e-12)


def test_fit_of_every_corner_recovers_the_box_and_refuses_no_points():
    box = np.array([20.0, -5.0, 0.3, 4.2, 1.8, 1.5, 0.7])
    np.testing.assert_allclose(fit_known_heading(box_corners(box), box), box, atol=1e-12)
    with pytest.raises(ValueError, match="no points"):
        fit_known_heading(np.zeros((0, 3)), box)
