"""Loss terms of paper Sec. III-C / IV-B, as pure functions of predictions and targets.

Normalisation (the paper does not say; chosen so the terms keep their size whatever the
sampling yields): classification losses are means over the sampled candidates;
regression losses are sums over the coordinates averaged over the positives, and exactly
0 (still attached to the graph) when a batch has no positives, as a frame without
vehicles does.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def smooth_l1(pred: Tensor, target: Tensor, beta: float) -> Tensor:
    """Element-wise smooth L1: quadratic below ``beta``, linear above (Huber / beta)."""
    return F.smooth_l1_loss(pred, target, reduction="none", beta=beta)


def aleatoric_l1(pred: Tensor, target: Tensor, log_var: Tensor, clamp: tuple[float, float]) -> Tensor:
    """Element-wise ``0.5 * exp(-lambda) * |target - pred| + 0.5 * lambda`` (docs/conventions.md section 3).

    ``lambda = log sigma^2`` is clamped so ``exp(-lambda)`` can neither overflow nor let
    the loss run to minus infinity on a perfectly fitted element.
    """
    lam = log_var.clamp(*clamp)
    return 0.5 * torch.exp(-lam) * (target - pred).abs() + 0.5 * lam


def mean_over_positives(per_element: Tensor) -> Tensor:
    """``[P, D]`` -> sum over D averaged over P; a graph-attached 0 when P == 0."""
    if per_element.shape[0] == 0:
        return per_element.sum()
    return per_element.sum(dim=1).mean()


def objectness_loss(logits: Tensor, labels: Tensor) -> Tensor:
    """Binary cross-entropy ``[K]`` logits vs ``[K]`` 0/1 labels, averaged (0 if K == 0)."""
    if logits.numel() == 0:
        return logits.sum()
    return F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype))


def class_loss(logits: Tensor, labels: Tensor) -> Tensor:
    """Softmax cross-entropy ``[K, 2]`` logits vs ``[K]`` int labels, averaged (0 if K == 0)."""
    if logits.shape[0] == 0:
        return logits.sum()
    return F.cross_entropy(logits, labels)


def box_loss(pred: Tensor, target: Tensor, beta: float) -> Tensor:
    """Smooth L1 regression over positives ``[P, D]``."""
    return mean_over_positives(smooth_l1(pred, target, beta))


def corner_loss(
    pred: Tensor,
    target: Tensor,
    log_var: Tensor | None,
    beta: float,
    clamp: tuple[float, float],
) -> Tensor:
    """Head regression over positives ``[P, 24]``: smooth L1, or the aleatoric loss when
    the head predicts log variances."""
    if log_var is None:
        return box_loss(pred, target, beta)
    return mean_over_positives(aleatoric_l1(pred, target, log_var, clamp))
