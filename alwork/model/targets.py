"""Training targets, as pure functions: matching, balanced sampling, box and corner codes.

Two encodings:

- RPN deltas (Faster R-CNN) of an axis-aligned BEV box against an anchor, both xyxy in
  metres: ``(dx, dy, log(sx), log(sy))`` with centre offsets in anchor sizes.
- Head corner offsets (paper Sec. III-B): ``v = (corners_gt - corners_proposal) / d``,
  24 numbers laid out axis-major ``[x0..x7, y0..y7, z0..z7]``, where the proposal is the
  axis-aligned box lifted to 3D with the fixed z range (a yaw-0 box) and ``d`` is its BEV
  diagonal ``sqrt(l^2 + w^2)``.

Heading ambiguity: a vehicle's corners are nearly symmetric under a half turn, so the raw
yaw would make the corner target bimodal (the same footprint, corners listed in two
orders). :func:`encode_corners` therefore encodes whichever of ``yaw`` and ``yaw + pi``
puts the corners nearer the proposal's. The decoded box can thus face backwards; IoU-based
evaluation (BEV and 3D) does not see the difference.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from alwork.geometry_torch import box_corners, boxes_from_corners, wrap_angle
from alwork.model.anchors import lift_to_3d

IGNORE, BACKGROUND, FOREGROUND = -1, 0, 1


def match(
    iou: Tensor, fg_iou: float, bg_iou: float, allow_low_quality: bool = False
) -> tuple[Tensor, Tensor]:
    """Label candidates by their best IoU with the ground truth.

    Args:
        iou: ``[N, G]`` IoU of N candidates (anchors or proposals) with G ground-truth boxes.
        fg_iou: best IoU >= this -> foreground.
        bg_iou: best IoU < this -> background; in between -> ignored.
        allow_low_quality: also make each GT's best candidates (ties included) foreground,
            so a GT that no candidate overlaps by ``fg_iou`` still trains the RPN.

    Returns:
        labels ``[N]`` int64 in {-1 ignore, 0 background, 1 foreground} and
        matched ``[N]`` int64, the index of the best GT (0 where G == 0; use with labels).
    """
    n = iou.shape[0]
    if iou.shape[1] == 0:
        labels = torch.full((n,), BACKGROUND, dtype=torch.long, device=iou.device)
        return labels, torch.zeros(n, dtype=torch.long, device=iou.device)
    best, matched = iou.max(dim=1)
    labels = torch.full((n,), IGNORE, dtype=torch.long, device=iou.device)
    labels[best < bg_iou] = BACKGROUND
    labels[best >= fg_iou] = FOREGROUND
    if allow_low_quality:
        per_gt = iou.max(dim=0).values  # [G]
        cand, gt = torch.nonzero((iou == per_gt[None, :]) & (per_gt[None, :] > 0), as_tuple=True)
        labels[cand] = FOREGROUND
        matched[cand] = gt
    return labels, matched


def sample_balanced(
    labels: Tensor, batch_size: int, positive_fraction: float, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """Pick up to ``batch_size`` candidates, at most ``positive_fraction`` of them foreground.

    Negatives fill what positives leave. Returns index tensors ``(positives, negatives)``.
    """
    pos = torch.nonzero(labels == FOREGROUND).flatten()
    neg = torch.nonzero(labels == BACKGROUND).flatten()
    num_pos = min(int(batch_size * positive_fraction), pos.numel())
    num_neg = min(batch_size - num_pos, neg.numel())
    return _choose(pos, num_pos, generator), _choose(neg, num_neg, generator)


def _choose(indices: Tensor, k: int, generator: torch.Generator) -> Tensor:
    """``k`` of ``indices`` without replacement; drawn on the generator's device."""
    perm = torch.randperm(indices.numel(), generator=generator, device=generator.device)
    return indices[perm[:k].to(indices.device)]


def encode_deltas(anchors: Tensor, boxes: Tensor) -> Tensor:
    """RPN deltas ``[N, 4]`` taking anchors ``[N, 4]`` to boxes ``[N, 4]`` (xyxy, metres)."""
    a_size = anchors[:, 2:] - anchors[:, :2]
    a_ctr = anchors[:, :2] + 0.5 * a_size
    b_size = boxes[:, 2:] - boxes[:, :2]
    b_ctr = boxes[:, :2] + 0.5 * b_size
    return torch.cat(((b_ctr - a_ctr) / a_size, torch.log(b_size / a_size)), dim=1)


def decode_deltas(anchors: Tensor, deltas: Tensor, clip: float) -> Tensor:
    """Boxes ``[..., 4]`` (xyxy, metres) from anchors ``[..., 4]`` and deltas ``[..., 4]``.

    ``clip`` caps the log-size deltas so an untrained RPN cannot overflow ``exp``.
    """
    a_size = anchors[..., 2:] - anchors[..., :2]
    a_ctr = anchors[..., :2] + 0.5 * a_size
    ctr = a_ctr + deltas[..., :2] * a_size
    size = a_size * torch.exp(deltas[..., 2:].clamp(max=clip))
    return torch.cat((ctr - 0.5 * size, ctr + 0.5 * size), dim=-1)


def proposal_diagonal(proposals: Tensor) -> Tensor:
    """BEV diagonals ``d = sqrt(l^2 + w^2)`` ``[...]`` (metres) of proposals ``[..., 4]``.

    Offsets and their spreads scale by ``d``: a variance in ``v`` units times ``d^2`` is m^2.
    """
    size = proposals[..., 2:] - proposals[..., :2]
    return torch.sqrt((size * size).sum(dim=-1))


def proposal_corners(proposals: Tensor, z_range: tuple[float, float]) -> tuple[Tensor, Tensor]:
    """Corners ``[..., 8, 3]`` of the lifted proposals ``[..., 4]`` and their BEV diagonals ``[...]``."""
    return box_corners(lift_to_3d(proposals, z_range)), proposal_diagonal(proposals)


def corners_to_vector(corners: Tensor) -> Tensor:
    """``[..., 8, 3]`` -> axis-major ``[..., 24]`` = ``[x0..x7, y0..y7, z0..z7]``."""
    return corners.transpose(-1, -2).reshape(*corners.shape[:-2], 24)


def vector_to_corners(vector: Tensor) -> Tensor:
    """Axis-major ``[..., 24]`` -> corners ``[..., 8, 3]``."""
    return vector.reshape(*vector.shape[:-1], 3, 8).transpose(-1, -2)


def nearer_heading(boxes: Tensor, reference_corners: Tensor) -> Tensor:
    """``boxes [N, 7]`` with yaw replaced by ``yaw`` or ``yaw + pi``, whichever puts the
    corners nearer (sum of squared distances) to ``reference_corners [N, 8, 3]``."""
    turned = boxes.clone()
    turned[:, 6] = wrap_angle(boxes[:, 6] + math.pi)
    dist = ((box_corners(boxes) - reference_corners) ** 2).sum(dim=(-1, -2))
    dist_turned = ((box_corners(turned) - reference_corners) ** 2).sum(dim=(-1, -2))
    return torch.where((dist_turned < dist)[:, None], turned, boxes)


def encode_corners(gt_boxes: Tensor, proposals: Tensor, z_range: tuple[float, float]) -> Tensor:
    """Corner offsets ``[N, 24]`` of boxes ``gt_boxes [N, 7]`` against ``proposals [N, 4]``.

    ``v = (corners_gt - corners_proposal) / d``, axis-major, with the GT's heading chosen
    per :func:`nearer_heading` (see the module docstring).
    """
    ref, diag = proposal_corners(proposals, z_range)
    gt = box_corners(nearer_heading(gt_boxes, ref))
    return corners_to_vector((gt - ref) / diag[:, None, None])


def decode_corners(offsets: Tensor, proposals: Tensor, z_range: tuple[float, float]) -> Tensor:
    """Corners ``[..., R, 8, 3]`` (metres) from offsets ``[..., R, 24]`` and proposals ``[R, 4]``.

    Leading dims of ``offsets`` (MC-dropout passes) broadcast over the proposals.
    """
    ref, diag = proposal_corners(proposals, z_range)
    return ref + vector_to_corners(offsets) * diag[:, None, None]


def decode_boxes(offsets: Tensor, proposals: Tensor, z_range: tuple[float, float]) -> Tensor:
    """Boxes ``[..., R, 7]``: the least-squares fit to :func:`decode_corners`."""
    return boxes_from_corners(decode_corners(offsets, proposals, z_range))
