"""Anchors in metres and the 3D lift of axis-aligned BEV boxes (paper Sec. III-B).

An axis-aligned BEV box is ``[x1, y1, x2, y2]`` in the LiDAR frame (x1 < x2 along x, the
BEV rows; y1 < y2 along y, the columns). Lifting it with the fixed z range gives the
paper's 3D proposal: a yaw-0 box ``[x, y, z, l, w, h, 0]`` with ``l`` along x.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from alwork.geometry_torch import _aligned_iou


def anchor_shapes(sides: tuple[float, ...], ratios: tuple[float, ...]) -> Tensor:
    """Anchor extents ``[A, 2]`` (metres, along x then y), A = len(sides) * len(ratios).

    A side ``s`` and a ratio ``r`` = x-extent / y-extent keep the area ``s^2``:
    ``(s * sqrt(r), s / sqrt(r))``. Order: sides outer, ratios inner.
    """
    return torch.tensor(
        [[s * math.sqrt(r), s / math.sqrt(r)] for s in sides for r in ratios], dtype=torch.float32
    )


def grid_anchors(
    feature_size: tuple[int, int],
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    shapes: Tensor,
) -> Tensor:
    """All anchors ``[Hf * Wf * A, 4]`` (metres, xyxy), centred on the feature pixels.

    Pixel ``(i, j)`` of an ``Hf x Wf`` map over the ranges is centred at
    ``x_min + (i + 0.5) * step_x``, ``y_min + (j + 0.5) * step_y``. The flat order is
    ``(i, j, a)`` row-major, the order the RPN's outputs are flattened in.
    """
    hf, wf = feature_size
    step_x = (x_range[1] - x_range[0]) / hf
    step_y = (y_range[1] - y_range[0]) / wf
    cx = x_range[0] + (torch.arange(hf, dtype=torch.float32) + 0.5) * step_x
    cy = y_range[0] + (torch.arange(wf, dtype=torch.float32) + 0.5) * step_y
    centres = torch.stack(torch.meshgrid(cx, cy, indexing="ij"), dim=-1)  # [Hf, Wf, 2]
    half = 0.5 * shapes  # [A, 2]
    lo = centres[:, :, None, :] - half
    hi = centres[:, :, None, :] + half
    return torch.cat((lo, hi), dim=-1).reshape(-1, 4)


def lift_to_3d(boxes: Tensor, z_range: tuple[float, float]) -> Tensor:
    """Axis-aligned BEV boxes ``[..., 4]`` -> yaw-0 3D boxes ``[..., 7]`` spanning ``z_range``."""
    x1, y1, x2, y2 = boxes.unbind(-1)
    z_lo, z_hi = z_range
    z = torch.full_like(x1, 0.5 * (z_lo + z_hi))
    h = torch.full_like(x1, z_hi - z_lo)
    return torch.stack(
        (0.5 * (x1 + x2), 0.5 * (y1 + y2), z, x2 - x1, y2 - y1, h, torch.zeros_like(x1)), dim=-1
    )


def bev_envelope(boxes: Tensor) -> Tensor:
    """Axis-aligned BEV envelope ``[..., 4]`` (xyxy, metres) of rotated boxes ``[..., 7]``."""
    cos = torch.cos(boxes[..., 6]).abs()
    sin = torch.sin(boxes[..., 6]).abs()
    half_x = 0.5 * (boxes[..., 3] * cos + boxes[..., 4] * sin)
    half_y = 0.5 * (boxes[..., 3] * sin + boxes[..., 4] * cos)
    x, y = boxes[..., 0], boxes[..., 1]
    return torch.stack((x - half_x, y - half_y, x + half_x, y + half_y), dim=-1)


def grid_anchor_iou(
    boxes: Tensor,
    feature_size: tuple[int, int],
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    shapes: Tensor,
    anchors: Tensor,
) -> Tensor:
    """``iou_aligned(anchors, boxes)`` ``[N, G]`` for the :func:`grid_anchors` ``anchors``
    ``[N, 4]`` of ``feature_size``, ranges and ``shapes`` ``[A, 2]``, computed only where
    an anchor can overlap a box ``[G, 4]`` (xyxy, metres).

    An anchor of shape ``a`` overlaps box ``g`` only if its centre pixel lies in a
    rectangle of pixels around the box (one pixel of margin against rounding); those
    pairs get the same float operations as :func:`alwork.geometry_torch.iou_aligned`
    (its pairwise form, ``_aligned_iou``),
    every other pair is 0, as it is there. ~10x cheaper for 26k anchors and a dozen boxes.
    """
    n, g = anchors.shape[0], boxes.shape[0]
    out = anchors.new_zeros((n, g))
    if g == 0:
        return out
    hf, wf = feature_size
    a = shapes.shape[0]
    step = boxes.new_tensor([(x_range[1] - x_range[0]) / hf, (y_range[1] - y_range[0]) / wf])
    origin = boxes.new_tensor([x_range[0], y_range[0]])
    half = 0.5 * shapes.to(boxes)  # [A, 2]
    size = torch.tensor([hf, wf], device=boxes.device)
    # Pixel centre c overlaps when c - half < box_hi and c + half > box_lo.
    lo = torch.floor((boxes[:, None, :2] - half - origin) / step - 0.5).long() - 1  # [G, A, 2]
    hi = torch.ceil((boxes[:, None, 2:] + half - origin) / step - 0.5).long() + 1
    lo = torch.maximum(lo, torch.zeros_like(lo))
    hi = torch.minimum(hi, size - 1)
    span = (hi - lo + 1).clamp(min=0)  # [G, A, 2]
    count = (span[..., 0] * span[..., 1]).reshape(-1)  # pixels per (box, shape)
    total = int(count.sum())
    if total == 0:
        return out
    rect = torch.repeat_interleave(torch.arange(g * a, device=boxes.device), count)
    offset = torch.arange(total, device=boxes.device) - torch.repeat_interleave(torch.cumsum(count, 0) - count, count)
    span_y = span[..., 1].reshape(-1)[rect]
    i = lo[..., 0].reshape(-1)[rect] + torch.div(offset, span_y, rounding_mode="floor")
    j = lo[..., 1].reshape(-1)[rect] + offset % span_y
    box = torch.div(rect, a, rounding_mode="floor")
    index = (i * wf + j) * a + rect % a
    iou = _aligned_iou(anchors.index_select(0, index), boxes.index_select(0, box))
    return out.index_put_((index, box), iou)
