"""Loss terms (alwork.model.losses) on hand-made inputs, reductions included, and the
detector's regression loss for the aleatoric variants (docs/conventions.md section 3:
``0.5 * exp(-lambda) * |v_gt - v| + 0.5 * lambda`` per element)."""

from __future__ import annotations

import math

import pytest
import torch

from alwork.data.bev import BevGrid
from alwork.model import ModelConfig, losses
from alwork.model.train import build_detector

CLAMP = (-10.0, 10.0)


def test_smooth_l1_is_quadratic_below_beta_and_linear_above():
    x = torch.tensor([0.2, -1.0, 0.5, 0.0])
    out = losses.smooth_l1(x, torch.zeros(4), beta=0.5)
    # 0.5 x^2 / beta below beta, |x| - beta / 2 above; the two meet at |x| = beta.
    torch.testing.assert_close(out, torch.tensor([0.04, 0.75, 0.25, 0.0]))
    torch.testing.assert_close(losses.smooth_l1(torch.zeros(1), torch.tensor([3.0]), 1.0), torch.tensor([2.5]))


def test_aleatoric_l1_values_and_clamp():
    pred = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    target = torch.tensor([0.5, 0.5, 0.0, 2.0, -0.5, 0.75])
    lam = torch.tensor([0.0, math.log(0.5), -1e4, 20.0, 1.0, 0.0])
    out = losses.aleatoric_l1(pred, target, lam, CLAMP)
    expected = torch.tensor([
        0.25,  # 0.5 * 1 * 0.5 + 0
        0.5 + 0.5 * math.log(0.5),  # 0.5 * 2 * 0.5 + 0.5 ln 0.5
        -5.0,  # clamped at -10, residual 0
        0.5 * math.exp(-10.0) * 2.0 + 5.0,  # clamped at +10
        0.5 * math.exp(-1.0) * 0.5 + 0.5,  # |target - pred|: the sign of the residual does not matter
        0.5 * 0.25,  # the residual is target - pred = -0.25
    ])
    torch.testing.assert_close(out, expected)
    # A huge residual at the lowest variance stays finite (exp(-lambda) is capped at e^10).
    big = losses.aleatoric_l1(torch.zeros(1), torch.ones(1) * 1e6, torch.tensor([-1e4], requires_grad=True), CLAMP)
    assert torch.isfinite(big).all()


def test_aleatoric_l1_is_minimised_where_the_variance_matches_the_residual():
    """d/d lambda = 0.5 - 0.5 exp(-lambda) |r| vanishes at lambda = ln |r|: the head
    learns larger variances where its residuals are larger."""
    residual = torch.tensor([0.05, 0.3, 2.0])
    lam = residual.log().clone().requires_grad_(True)
    losses.aleatoric_l1(torch.zeros(3), residual, lam, CLAMP).sum().backward()
    torch.testing.assert_close(lam.grad, torch.zeros(3), atol=1e-6, rtol=0)
    lam0 = torch.zeros(3, requires_grad=True)
    losses.aleatoric_l1(torch.zeros(3), residual, lam0, CLAMP).sum().backward()
    torch.testing.assert_close(lam0.grad, 0.5 - 0.5 * residual)


def test_mean_over_positives_sums_coordinates_and_averages_positives():
    per_element = torch.tensor([[1.0, 2.0, 3.0], [0.5, 0.5, -1.0]])
    assert losses.mean_over_positives(per_element).item() == pytest.approx((6.0 + 0.0) / 2)


def test_corner_loss_of_a_hand_made_batch():
    """Two positives, 24 coordinates each: row 0 residual 0.1 at lambda 0, row 1 residual
    0.2 at lambda ln 0.2. Sum over the 24, mean over the 2 positives."""
    pred = torch.zeros(2, 24)
    target = torch.cat((torch.full((1, 24), 0.1), torch.full((1, 24), -0.2)))
    log_var = torch.cat((torch.zeros(1, 24), torch.full((1, 24), math.log(0.2))))
    row0 = 24 * (0.5 * 0.1)
    row1 = 24 * (0.5 * 0.2 / 0.2 + 0.5 * math.log(0.2))
    value = losses.corner_loss(pred, target, log_var, beta=0.1, clamp=CLAMP)
    assert value.item() == pytest.approx((row0 + row1) / 2, rel=1e-6)
    # Without log variances: smooth L1 with beta 0.1 (0.1 sits on the boundary: 0.05).
    plain = losses.corner_loss(pred, target, None, beta=0.1, clamp=CLAMP)
    assert plain.item() == pytest.approx((24 * 0.05 + 24 * (0.2 - 0.05)) / 2, rel=1e-6)
    assert losses.box_loss(pred, target, 0.1).item() == pytest.approx(plain.item())


def test_classification_losses_hand_values():
    # BCE: logit 0 with label 1 costs ln 2; logit ln 3 (p = 3/4) with label 0 costs ln 4.
    obj = losses.objectness_loss(torch.tensor([0.0, math.log(3.0)]), torch.tensor([1, 0]))
    assert obj.item() == pytest.approx(1.5 * math.log(2.0))
    # Softmax CE: equal logits cost ln 2; [0, ln 3] (p = [1/4, 3/4]) with label 0 costs ln 4.
    cls = losses.class_loss(torch.tensor([[0.0, 0.0], [0.0, math.log(3.0)]]), torch.tensor([1, 0]))
    assert cls.item() == pytest.approx(1.5 * math.log(2.0))


def test_losses_of_empty_batches_are_attached_zero():
    pred = torch.zeros(0, 24, requires_grad=True)
    for value in (
        losses.box_loss(pred, torch.zeros(0, 24), 0.1),
        losses.corner_loss(pred, torch.zeros(0, 24), torch.zeros(0, 24), 0.1, CLAMP),
        losses.objectness_loss(torch.zeros(0, requires_grad=True), torch.zeros(0)),
        losses.class_loss(torch.zeros(0, 2, requires_grad=True), torch.zeros(0, dtype=torch.long)),
    ):
        assert value.item() == 0.0 and value.requires_grad


# ---- the detector's loss dict ---------------------------------------------------------------

GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), resolution=0.25)
GT = [torch.tensor([[6.0, 2.0, -0.95, 3.9, 1.6, 1.56, 0.3]]),
      torch.tensor([[10.0, -3.0, -0.95, 3.9, 1.6, 1.56, -1.2], [4.0, 4.0, -0.95, 4.2, 1.7, 1.5, 2.0]])]


def _bev() -> torch.Tensor:
    u = torch.rand((2, *GRID.shape), generator=torch.Generator().manual_seed(0))
    return u * (u > 0.9)


def _detector(variant: str):
    # Fewer RPN / head candidates than the defaults: the same losses, a fifth of the time.
    cfg = ModelConfig(variant=variant, rpn_pre_nms_top_n_train=300, rpn_post_nms_top_n_train=50,
                      head_batch_size=32)
    return build_detector(cfg, GRID, seed=0).train()


def _train_losses(det, log_var_bias: float | None = None) -> dict:
    """One training loss dict, the same ROIs and masks on every call; with
    ``log_var_bias`` the head predicts that constant lambda everywhere."""
    if log_var_bias is not None:
        with torch.no_grad():
            det.head.log_var.weight.zero_()
            det.head.log_var.bias.fill_(log_var_bias)
    return det(_bev(), GT, generator=torch.Generator().manual_seed(1))


@pytest.mark.parametrize("variant", ["aleatoric", "epistemic_aleatoric"])
def test_aleatoric_variants_train_their_log_variance_head(variant):
    det = _detector(variant)
    _train_losses(det)["total"].backward()
    grad = det.head.log_var.weight.grad
    assert grad is not None and grad.abs().sum() > 0
    assert det.head.log_var.bias.grad.abs().min() > 0  # each of the 24 coordinates


@pytest.mark.parametrize("variant", ["aleatoric", "epistemic_aleatoric"])
def test_head_regression_loss_is_the_aleatoric_loss_summed_over_corners(variant):
    """With a constant lambda = c, per positive: sum_24 (0.5 e^-c |r| + 0.5 c), so
    head_reg(c) = e^-c * head_reg(0) + 12 c; lambda is clamped to [-10, 10]."""
    det = _detector(variant)
    with torch.no_grad():
        at0 = _train_losses(det, 0.0)["head_reg"].item()
        assert at0 > 0
        for c, used in ((1.0, 1.0), (-2.0, -2.0), (20.0, 10.0)):
            value = _train_losses(det, c)["head_reg"].item()
            assert value == pytest.approx(math.exp(-used) * at0 + 12 * used, rel=1e-5)
