"""Hand-computed checks of the paper's uncertainty scores (Feng et al. 2018, Eq. 1-5)."""

import math

import numpy as np
import pytest
import torch

from alwork.errors import ConfigError
from alwork.uncertainty.scores import (
    LN2,
    FrameScore,
    aleatoric_total,
    aleatoric_variance,
    axis_total_variance,
    binary_entropy,
    classification_uncertainty,
    frame_score,
    total_variance,
)


def h(p: float) -> float:
    """Binary entropy by hand, natural log."""
    return -p * math.log(p) - (1 - p) * math.log(1 - p)


# --- classification: SE and MI ------------------------------------------------------


def test_identical_passes_have_zero_mutual_information():
    p, se, mi = classification_uncertainty(torch.full((5,), 0.7, dtype=torch.float64))
    assert float(p) == pytest.approx(0.7)
    assert float(se) == pytest.approx(h(0.7))  # 0.6109
    assert float(mi) == 0.0
    # in float32, rounding makes H(mean) - mean H a few ulps off zero either way for
    # some values; the clamp must keep every one of them non-negative
    same = torch.linspace(0.01, 0.99, 99)[:, None].repeat(1, 40)
    _, _, mi = classification_uncertainty(same)
    assert torch.all(mi >= 0.0)
    assert torch.all(mi < 1e-6)


def test_confident_disagreeing_passes_give_ln2_for_both():
    p, se, mi = classification_uncertainty(torch.tensor([1.0, 0.0], dtype=torch.float64))
    assert float(p) == 0.5
    assert float(se) == pytest.approx(math.log(2))
    assert float(mi) == pytest.approx(math.log(2))


def test_se_is_ln2_at_half_and_mi_subtracts_per_pass_entropy():
    p, se, mi = classification_uncertainty(torch.tensor([0.2, 0.8], dtype=torch.float64))
    assert float(p) == pytest.approx(0.5)
    assert float(se) == pytest.approx(LN2, abs=1e-15)
    # H(0.2) = H(0.8) = 0.50040..., so MI = ln 2 - 0.50040 = 0.19274
    assert float(mi) == pytest.approx(math.log(2) - h(0.2))
    assert float(mi) == pytest.approx(0.192745, abs=1e-6)


def test_exact_zero_and_one_scores_are_finite():
    scores = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    p, se, mi = classification_uncertainty(scores)
    assert torch.isfinite(se).all() and torch.isfinite(mi).all()
    assert se[:2].tolist() == [0.0, 0.0] and mi[:2].tolist() == [0.0, 0.0]
    # p = 2/3, all passes certain: MI equals SE = H(2/3) = 0.6365
    assert float(se[2]) == pytest.approx(h(2 / 3), rel=1e-6)
    assert float(mi[2]) == pytest.approx(h(2 / 3), rel=1e-6)


def test_scores_rounded_outside_unit_interval_do_not_give_nan():
    _, se, mi = classification_uncertainty(torch.tensor([1.0 + 1e-7, -1e-7]))
    assert float(se) == pytest.approx(LN2, rel=1e-5)
    assert float(mi) == pytest.approx(LN2, rel=1e-5)


def test_mi_between_zero_and_se_on_random_inputs():
    g = torch.Generator().manual_seed(0)
    scores = torch.rand(200, 40, generator=g) ** 3  # skewed, some passes near 0
    p, se, mi = classification_uncertainty(scores)
    assert p.shape == se.shape == mi.shape == (200,)
    assert (mi >= 0).all()
    assert (mi <= se).all()
    assert (se <= LN2 + 1e-6).all()
    assert torch.allclose(p, scores.mean(-1))


def test_leading_dims_are_kept():
    scores = torch.rand(2, 3, 7, generator=torch.Generator().manual_seed(1))
    p, se, mi = classification_uncertainty(scores)
    assert p.shape == se.shape == mi.shape == (2, 3)
    assert torch.allclose(se[1, 2], binary_entropy(scores[1, 2].mean()))


def test_numpy_in_numpy_out_keeps_dtype():
    p, se, mi = classification_uncertainty(np.array([[0.2, 0.8]], dtype=np.float32))
    for out in (p, se, mi):
        assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == (1,)
    assert se[0] == pytest.approx(LN2, rel=1e-6)
    # integer lists become float64 numpy
    _, se_i, mi_i = classification_uncertainty([1, 0])
    assert isinstance(se_i, np.ndarray) and se_i.dtype == np.float64
    assert float(mi_i) == pytest.approx(LN2)


def test_no_passes_is_an_error():
    with pytest.raises(ValueError):
        classification_uncertainty(torch.zeros(3, 0))


# --- total variance --------------------------------------------------------------


def test_total_variance_uses_population_variance():
    assert float(total_variance(torch.tensor([[0.0, 0.0], [2.0, 0.0]]))) == 1.0
    # x: mean 1, var (1+1+0)/3 = 2/3; y: mean 1, var (1+1+4)/3 = 2; trace = 8/3
    tv = total_variance(np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 3.0]]))
    assert isinstance(tv, np.ndarray)
    assert float(tv) == pytest.approx(8 / 3)


def test_identical_samples_have_zero_total_variance():
    samples = torch.arange(24.0).repeat(6, 1)  # [6 passes, 24]
    assert float(total_variance(samples)) == 0.0
    assert float(total_variance(samples[:1])) == 0.0  # one pass


def test_axis_total_variance_splits_and_sums():
    base = torch.randn(8, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    corners = base.repeat(2, 1, 1)  # [N=2, 8, 3]
    corners[0, :, 0] -= 0.5  # every corner's x moves by +-0.5: 8 * 0.25 = 2
    corners[1, :, 0] += 0.5
    corners[0, 0, 2] -= 1.0  # one corner's z moves by +-1: 1
    corners[1, 0, 2] += 1.0
    axis = axis_total_variance(corners)
    assert axis.shape == (3,)
    assert axis.tolist() == pytest.approx([2.0, 0.0, 1.0])
    assert float(total_variance(corners.reshape(2, 24))) == pytest.approx(3.0)


def test_axis_total_variance_batched_numpy():
    corners = np.zeros((4, 5, 8, 3))  # 4 detections, 5 passes
    corners[2, :, :, 1] = np.array([0.0, 0.0, 0.0, 0.0, 5.0])[:, None]  # y var 4 per corner
    axis = axis_total_variance(corners)
    assert isinstance(axis, np.ndarray) and axis.shape == (4, 3)
    expected = np.zeros((4, 3))
    expected[2, 1] = 8 * 4.0
    np.testing.assert_allclose(axis, expected)


# --- aleatoric ------------------------------------------------------------------


def test_aleatoric_lambda_zero_diagonal_two_is_four():
    sigma2 = aleatoric_variance(torch.zeros(24), torch.tensor(2.0))
    assert sigma2.shape == (8, 3)
    assert torch.all(sigma2 == 4.0)
    assert float(aleatoric_total(sigma2)) == 96.0


def test_aleatoric_layout_is_axis_major():
    # lambda[a * 8 + c] = ln(a * 8 + c + 1): corner c, axis a must land at [c, a].
    lam = np.log(np.arange(1.0, 25.0))
    sigma2 = aleatoric_variance(lam, 1.0)
    assert isinstance(sigma2, np.ndarray)
    assert sigma2[0, 0] == pytest.approx(1.0)  # x0
    assert sigma2[7, 0] == pytest.approx(8.0)  # x7
    assert sigma2[3, 1] == pytest.approx(12.0)  # y3
    assert sigma2[0, 2] == pytest.approx(17.0)  # z0
    assert sigma2[7, 2] == pytest.approx(24.0)  # z7


def test_aleatoric_batched_diagonals_broadcast():
    sigma2 = aleatoric_variance(torch.zeros(3, 24), torch.tensor([1.0, 2.0, 3.0]))
    assert sigma2.shape == (3, 8, 3)
    assert aleatoric_total(sigma2).tolist() == pytest.approx([24.0, 96.0, 216.0])


def test_aleatoric_mean_over_samples_averages_variances_not_log_variances():
    lam = torch.zeros(2, 2, 24)  # 2 detections, 2 passes
    lam[:, 1] = math.log(3.0)
    sigma2 = aleatoric_variance(lam, torch.tensor([2.0, 1.0]), mean_over_samples=True)
    assert sigma2.shape == (2, 8, 3)
    # mean(1, 3) = 2, times d^2: 8 and 2 (exp(mean lambda) would give sqrt(3) * d^2)
    assert torch.allclose(sigma2[0], torch.full((8, 3), 8.0))
    assert torch.allclose(sigma2[1], torch.full((8, 3), 2.0))


def test_aleatoric_rejects_wrong_width():
    with pytest.raises(ValueError):
        aleatoric_variance(torch.zeros(23), 1.0)


# --- frame aggregation -----------------------------------------------------------

SCORES = np.array([0.1, 0.4, 0.3, 0.9])
PROB = np.array([0.9, 0.6, 0.5, 0.3])  # the 0.9-uncertain detection is below the floor


@pytest.mark.parametrize(
    "method, expected",
    [("mean", 0.8 / 3), ("max", 0.4), ("sum", 0.8), ("topk_mean", 0.35)],
)
def test_frame_score_methods(method, expected):
    fs = frame_score(SCORES, PROB, method=method, k=2, prob_floor=0.5)
    assert isinstance(fs, FrameScore)
    assert fs.score == pytest.approx(expected)
    assert fs.n_detections == 3  # prob 0.5 counts: the floor is inclusive
    assert fs.used_fallback is False


def test_topk_mean_with_fewer_than_k_is_mean_of_all():
    fs = frame_score(torch.tensor([0.2, 0.6]), torch.tensor([0.9, 0.8]), method="topk_mean", k=5)
    assert fs.score == pytest.approx(0.4)


def test_fallback_used_when_nothing_reaches_the_floor():
    det_s, det_p = np.array([0.9]), np.array([0.2])
    fb_s = np.array([0.2, 0.6, 0.4, 0.8])
    fb_p = np.array([0.4, 0.1, 0.3, 0.2])
    # the 2 most probable proposals are 0 and 2, with scores 0.2 and 0.4
    fs = frame_score(det_s, det_p, "max", k=2, fallback_scores=fb_s, fallback_prob=fb_p)
    assert fs == FrameScore(pytest.approx(0.4), 0, True)
    # without probabilities every proposal counts
    fs = frame_score(det_s, det_p, "max", k=2, fallback_scores=fb_s)
    assert fs.score == pytest.approx(0.8) and fs.used_fallback
    fs = frame_score(det_s, det_p, "mean", fallback_scores=fb_s)
    assert fs.score == pytest.approx(0.5)


def test_fallback_ignored_when_detections_exist_and_zero_without_any():
    fs = frame_score([0.3], [0.7], "max", fallback_scores=[5.0])
    assert fs == FrameScore(pytest.approx(0.3), 1, False)
    assert frame_score([], [], "mean") == FrameScore(0.0, 0, False)
    empty_fallback = frame_score([], [], "mean", fallback_scores=[], fallback_prob=[])
    assert empty_fallback == FrameScore(0.0, 0, False)


def test_frame_score_rejects_bad_config():
    with pytest.raises(ConfigError):
        frame_score(SCORES, PROB, method="median")
    with pytest.raises(ConfigError):
        frame_score(SCORES, PROB, method="topk_mean", k=0)
    with pytest.raises(ValueError):
        frame_score(SCORES, PROB[:2])


# --- kinds, dtypes and shapes the callers rely on ----------------------------------


def test_binary_entropy_hand_values_numpy_in_numpy_out():
    """H at the endpoints is 0 (not NaN), at 0.5 ln 2, and a numpy caller gets numpy back."""
    out = binary_entropy(np.array([0.0, 0.5, 1.0, 0.2]))
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    np.testing.assert_allclose(out, [0.0, LN2, 0.0, h(0.2)], rtol=1e-12)


def test_integer_torch_scores_become_the_default_float_dtype():
    """An int tensor is promoted to torch's default float (float32), not to numpy's float64."""
    p, se, _ = classification_uncertainty(torch.tensor([[1, 0]]))
    assert p.dtype == se.dtype == torch.get_default_dtype() == torch.float32
    assert float(se[0]) == pytest.approx(LN2, rel=1e-6)


def test_total_variance_batched_keeps_leading_dims():
    """[B, N, D] -> [B]: each detection's trace is computed over its own N passes."""
    samples = torch.zeros(2, 3, 2, dtype=torch.float64)  # 2 detections, 3 passes, D = 2
    samples[1, :, 0] = torch.tensor([0.0, 0.0, 3.0])  # x: mean 1, var (1 + 1 + 4) / 3 = 2
    samples[1, :, 1] = torch.tensor([1.0, 2.0, 3.0])  # y: mean 2, var 2 / 3
    tv = total_variance(samples)
    assert tv.shape == (2,)
    assert tv.tolist() == pytest.approx([0.0, 8 / 3])


def test_axis_total_variance_of_one_pass_is_zero():
    """A single MC pass is a valid input (the deterministic model) and has no spread."""
    axis = axis_total_variance(torch.ones(1, 8, 3))
    assert axis.tolist() == [0.0, 0.0, 0.0]


def test_aleatoric_mean_over_samples_for_one_detection_and_one_pass():
    """[N, 24] with a scalar diagonal is one detection's passes; N = 1 is the pass itself."""
    lam = torch.zeros(2, 24, dtype=torch.float64)
    lam[1] = math.log(5.0)  # variances 1 and 5 -> mean 3, times d^2 = 4 -> 12
    sigma2 = aleatoric_variance(lam, 2.0, mean_over_samples=True)
    assert sigma2.shape == (8, 3)
    assert torch.allclose(sigma2, torch.full((8, 3), 12.0, dtype=torch.float64))
    one = aleatoric_variance(lam[1:], 2.0, mean_over_samples=True)
    assert torch.allclose(one, torch.full((8, 3), 20.0, dtype=torch.float64))


def test_aleatoric_variance_takes_the_dtype_of_log_var():
    """A float64 numpy diagonal must not turn float32 head outputs into float64."""
    sigma2 = aleatoric_variance(torch.zeros(3, 24), np.array([1.0, 2.0, 3.0]))
    assert sigma2.dtype == torch.float32
    assert aleatoric_total(sigma2).tolist() == [24.0, 96.0, 216.0]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_aleatoric_variance_moves_a_cpu_diagonal_to_the_device_of_log_var():
    sigma2 = aleatoric_variance(torch.zeros(3, 24, device="cuda"), np.array([1.0, 2.0, 3.0]))
    assert sigma2.device.type == "cuda"
    assert aleatoric_total(sigma2).tolist() == [24.0, 96.0, 216.0]


def test_aleatoric_total_numpy_in_numpy_out():
    total = aleatoric_total(np.full((2, 8, 3), 0.5))
    assert isinstance(total, np.ndarray)
    assert total.tolist() == [12.0, 12.0]


@pytest.mark.parametrize(
    "call, shape",
    [
        (lambda: classification_uncertainty(torch.zeros(3, 0)), "(3, 0)"),
        (lambda: classification_uncertainty(torch.tensor(0.5)), "()"),
        (lambda: total_variance(torch.zeros(5)), "(5,)"),
        (lambda: total_variance(torch.zeros(0, 4)), "(0, 4)"),
        (lambda: axis_total_variance(torch.zeros(8, 3)), "(8, 3)"),
        (lambda: axis_total_variance(torch.zeros(2, 8, 2)), "(2, 8, 2)"),
        (lambda: axis_total_variance(torch.zeros(0, 8, 3)), "(0, 8, 3)"),
        (lambda: aleatoric_variance(torch.zeros(23), 1.0), "(23,)"),
        (lambda: aleatoric_variance(torch.zeros(24), 1.0, mean_over_samples=True), "(24,)"),
        (lambda: aleatoric_variance(torch.zeros(0, 24), 1.0, mean_over_samples=True), "(0, 24)"),
        (lambda: aleatoric_total(torch.zeros(8, 4)), "(8, 4)"),
        (lambda: aleatoric_total(torch.zeros(24)), "(24,)"),
    ],
)
def test_bad_shapes_are_value_errors_naming_the_shape(call, shape):
    """A malformed input fails loudly, with its shape in the message, instead of a NaN or
    an IndexError from deep inside."""
    with pytest.raises(ValueError) as err:
        call()
    assert shape in str(err.value)


# --- frame aggregation: defaults, k and fallback ------------------------------------


def test_topk_mean_default_k_is_three_and_k_one_is_the_max():
    scores, prob = [0.1, 0.2, 0.3, 0.4, 0.5], [0.9] * 5
    assert frame_score(scores, prob, "topk_mean").score == pytest.approx(0.4)  # mean of 0.3-0.5
    assert frame_score(scores, prob, "topk_mean", k=1).score == pytest.approx(0.5)


def test_fallback_topk_mean_uses_the_k_most_probable_proposals():
    fs = frame_score(
        [], [], "topk_mean", k=2,
        fallback_scores=[0.2, 0.6, 0.4, 0.8], fallback_prob=[0.4, 0.1, 0.3, 0.2],
    )
    assert fs == FrameScore(pytest.approx(0.3), 0, True)  # proposals 0 and 2


def test_frame_score_errors_say_what_is_wrong():
    with pytest.raises(ConfigError, match="'median'"):
        frame_score(SCORES, PROB, method="median")
    with pytest.raises(ConfigError, match="got 0"):
        frame_score(SCORES, PROB, method="topk_mean", k=0)
    with pytest.raises(ValueError, match=r"\(4,\) and det_prob \(2,\)"):
        frame_score(SCORES, PROB[:2])
    with pytest.raises(ValueError, match=r"\(3,\) and fallback_prob \(2,\)"):
        frame_score([], [], fallback_scores=[0.1, 0.2, 0.3], fallback_prob=[0.5, 0.5])
