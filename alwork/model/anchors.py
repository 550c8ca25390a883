"""Anchors in metres and the 3D lift of axis-aligned BEV boxes (paper Sec. III-B).

An axis-aligned BEV box is ``[x1, y1, x2, y2]`` in the LiDAR frame (x1 < x2 along x, the
BEV rows; y1 < y2 along y, the columns). Lifting it with the fixed z range gives the
paper's 3D proposal: a yaw-0 box ``[x, y, z, l, w, h, 0]`` with ``l`` along x.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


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
