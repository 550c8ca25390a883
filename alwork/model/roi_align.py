"""Bilinear ROI align on a BEV feature map, with ``torch.nn.functional.grid_sample``.

The feature map ``[B, C, Hf, Wf]`` covers the grid's x range along its rows and the y range
along its columns, pixel ``(i, j)`` centred at ``x_min + (i + 0.5) * step_x``. Each ROI
``[x1, y1, x2, y2]`` (metres) is cut into ``S x S`` bins; each bin averages ``k x k``
bilinear samples at its sub-bin centres (ROIAlign's ``aligned=True`` convention: no
half-pixel shift). ``grid_sample(align_corners=False)`` maps the normalised coordinate
-1 / +1 to the outer edges of the first / last pixel, i.e. exactly to the grid bounds, so
metres map to it with one affine step. Samples in the outer half pixel take the edge
value (``padding_mode="border"``) rather than fading to zero.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def roi_align(
    features: Tensor,
    rois: list[Tensor],
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    output_size: int,
    sampling_ratio: int,
) -> Tensor:
    """Pool ``[R, C, S, S]`` features for ROIs given per frame.

    Args:
        features: ``[B, C, Hf, Wf]`` map over ``x_range`` x ``y_range`` (metres).
        rois: B tensors ``[R_b, 4]`` (xyxy, metres); R = sum of R_b, frames in order.
        output_size: S bins per side.
        sampling_ratio: k samples per bin side.
    """
    b, c = features.shape[:2]
    if len(rois) != b:
        raise ValueError(f"roi_align: {len(rois)} ROI sets for a batch of {b}")
    s, k = output_size, sampling_ratio
    # Sub-bin centres as fractions of the ROI extent, [S * k] in (0, 1).
    frac = (torch.arange(s * k, device=features.device, dtype=features.dtype) + 0.5) / (s * k)
    pooled = []
    for frame, boxes in enumerate(rois):
        r = boxes.shape[0]
        if r == 0:
            pooled.append(features.new_zeros((0, c, s, s)))
            continue
        boxes = boxes.to(features.dtype)
        # Sample coordinates ordered (roi, bin_x, bin_y, sub_x, sub_y), so each bin's k*k
        # samples are contiguous in grid_sample's output and the bin mean is a plain mean
        # over the last axis.
        xs = boxes[:, 0:1] + frac * (boxes[:, 2:3] - boxes[:, 0:1])  # [R, S*k] metres
        ys = boxes[:, 1:2] + frac * (boxes[:, 3:4] - boxes[:, 1:2])
        gx = 2.0 * (xs - x_range[0]) / (x_range[1] - x_range[0]) - 1.0  # rows: grid's 2nd coord
        gy = 2.0 * (ys - y_range[0]) / (y_range[1] - y_range[0]) - 1.0  # columns: grid's 1st
        gx = gx.reshape(r, s, 1, k, 1).expand(r, s, s, k, k)
        gy = gy.reshape(r, 1, s, 1, k).expand(r, s, s, k, k)
        grid = torch.stack((gy, gx), dim=-1).reshape(1, r * s, s * k * k, 2)
        out = F.grid_sample(
            features[frame : frame + 1], grid, mode="bilinear", padding_mode="border",
            align_corners=False,
        )  # [1, C, R*S, S*k*k]
        out = out.reshape(c, r, s, s, k * k).mean(dim=-1)  # [C, R, S, S]
        pooled.append(out.permute(1, 0, 2, 3))
    return torch.cat(pooled, dim=0)
