"""Bilinear ROI align on a BEV feature map: a gather-based sampler and the original
``torch.nn.functional.grid_sample`` one, which give the same values.

The feature map ``[B, C, Hf, Wf]`` covers the grid's x range along its rows and the y range
along its columns, pixel ``(i, j)`` centred at ``x_min + (i + 0.5) * step_x``. Each ROI
``[x1, y1, x2, y2]`` (metres) is cut into ``S x S`` bins; each bin averages ``k x k``
bilinear samples at its sub-bin centres (ROIAlign's ``aligned=True`` convention: no
half-pixel shift). ``grid_sample(align_corners=False)`` maps the normalised coordinate
-1 / +1 to the outer edges of the first / last pixel, i.e. exactly to the grid bounds, so
metres map to it with one affine step. Samples in the outer half pixel take the edge
value (``padding_mode="border"``) rather than fading to zero.

Two implementations (``ModelConfig.roi_align``):

- ``"gather"`` (default): each bin is a weighted sum of ``(2k)^2`` feature-map pixels
  (k samples x 2 bilinear neighbours per axis), one ``F.embedding_bag`` over the
  channels-last map for all frames at once. Its backward is the transposed gather (each
  pixel sums its bins' weighted gradients); together ~5x cheaper on CPU than
  ``grid_sample`` and its ``grid_sampler_2d_backward``.
- ``"grid_sample"``: the original per-frame ``grid_sample``. Kept as the reference (tests
  compare the two) and to reproduce models trained before the gather path existed: the
  two agree to float rounding (~1e-6), so training with one or the other drifts apart
  only by rounding.

Neither passes gradients to the ROI coordinates in practice: proposals are detached and
ground-truth envelopes carry none; the gather path builds its weights without a graph.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

RoiAlignMethod = Literal["gather", "grid_sample"]
METHODS: tuple[str, ...] = ("gather", "grid_sample")


def roi_align(
    features: Tensor,
    rois: list[Tensor],
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    output_size: int,
    sampling_ratio: int,
    method: RoiAlignMethod = "gather",
) -> Tensor:
    """Pool ``[R, C, S, S]`` features for ROIs given per frame.

    Args:
        features: ``[B, C, Hf, Wf]`` map over ``x_range`` x ``y_range`` (metres).
        rois: B tensors ``[R_b, 4]`` (xyxy, metres); R = sum of R_b, frames in order.
        output_size: S bins per side.
        sampling_ratio: k samples per bin side.
        method: ``"gather"`` or ``"grid_sample"`` (see the module docstring).
    """
    if len(rois) != features.shape[0]:
        raise ValueError(f"roi_align: {len(rois)} ROI sets for a batch of {features.shape[0]}")
    if method == "gather":
        return _roi_align_gather(features, rois, x_range, y_range, output_size, sampling_ratio)
    if method == "grid_sample":
        return _roi_align_grid_sample(features, rois, x_range, y_range, output_size, sampling_ratio)
    raise ValueError(f"roi_align: unknown method {method!r} (known: {', '.join(METHODS)})")


def _sub_bin_fractions(s: int, k: int, like: Tensor) -> Tensor:
    """Sub-bin centres as fractions of the ROI extent, ``[S * k]`` in (0, 1)."""
    return (torch.arange(s * k, device=like.device, dtype=like.dtype) + 0.5) / (s * k)


def _normalised(lo: Tensor, hi: Tensor, frac: Tensor, axis_range: tuple[float, float]) -> Tensor:
    """Sample positions ``[R, S*k]`` between ``lo [R]`` and ``hi [R]`` (metres) in
    grid_sample's normalised coordinates (-1 / +1 at the range's ends)."""
    metres = lo[:, None] + frac * (hi - lo)[:, None]
    return 2.0 * (metres - axis_range[0]) / (axis_range[1] - axis_range[0]) - 1.0


@torch.no_grad()
def _axis_taps(
    lo: Tensor, hi: Tensor, frac: Tensor, axis_range: tuple[float, float], size: int, s: int, k: int
) -> tuple[Tensor, Tensor]:
    """Pixel indices and bilinear weights along one axis, both ``[R, S, 2k]``.

    Bin ``p`` of ROI ``r`` reads pixels ``index[r, p]`` with weights ``weight[r, p]``
    (its k samples x their 2 neighbours). The pixel coordinate is computed as grid_sample
    does (``((g + 1) * size - 1) / 2``, clamped to ``[0, size - 1]`` for border padding);
    a sample clamped to the last pixel has weight 0 on its (clamped) upper neighbour.
    """
    r = lo.shape[0]
    g = _normalised(lo, hi, frac, axis_range)
    pix = (((g + 1.0) * size - 1.0) / 2.0).clamp(0.0, size - 1.0)  # [R, S*k]
    below = pix.floor()
    upper = pix - below
    below = below.long()
    index = torch.stack((below, (below + 1).clamp(max=size - 1)), dim=-1)  # [R, S*k, 2]
    weight = torch.stack((1.0 - upper, upper), dim=-1)
    return index.reshape(r, s, 2 * k), weight.reshape(r, s, 2 * k)


def _roi_align_gather(
    features: Tensor,
    rois: list[Tensor],
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    s: int,
    k: int,
) -> Tensor:
    """Bins as weighted sums of ``(2k)^2`` pixels, gathered by ``F.embedding_bag``."""
    b, c, hf, wf = features.shape
    boxes = torch.cat([r.to(features.dtype) for r in rois]) if rois else features.new_zeros((0, 4))
    n = boxes.shape[0]
    if n == 0:
        return features.new_zeros((0, c, s, s))
    counts = torch.tensor([r.shape[0] for r in rois], device=features.device)
    frame = torch.repeat_interleave(torch.arange(b, device=features.device), counts)  # [R]
    frac = _sub_bin_fractions(s, k, features)
    row, w_row = _axis_taps(boxes[:, 0], boxes[:, 2], frac, x_range, hf, s, k)  # [R, S, 2k]
    col, w_col = _axis_taps(boxes[:, 1], boxes[:, 3], frac, y_range, wf, s, k)
    # Flat pixel index into the channels-last table [B * Hf * Wf, C], per (roi, p, q, tap).
    base = (frame[:, None, None] * hf + row) * wf  # [R, S, 2k]
    index = base[:, :, None, :, None] + col[:, None, :, None, :]  # [R, S, S, 2k, 2k]
    weight = (w_row[:, :, None, :, None] * w_col[:, None, :, None, :]) / float(k * k)
    table = features.permute(0, 2, 3, 1).reshape(b * hf * wf, c)
    pooled = _WeightedGather.apply(table, index.reshape(n * s * s, -1), weight.reshape(n * s * s, -1))
    return pooled.reshape(n, s, s, c).permute(0, 3, 1, 2)  # [R, C, S, S]


class _WeightedGather(torch.autograd.Function):
    """``out[m] = sum_t weight[m, t] * table[index[m, t]]``: ``[M, C]`` from ``table [P, C]``,
    ``index``, ``weight`` ``[M, T]``; differentiable in ``table`` only.

    The backward is the same gather transposed: each table row collects its ``weight *
    grad_out`` terms, listed by a stable sort of ``index``, in one more ``embedding_bag``
    (its default backward sorts too but then loops per index, ~2x slower on CPU).
    """

    @staticmethod
    def forward(ctx, table: Tensor, index: Tensor, weight: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(index, weight)
        ctx.rows = table.shape[0]
        return F.embedding_bag(index, table, per_sample_weights=weight, mode="sum")

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor, None, None]:  # type: ignore[override]
        index, weight = ctx.saved_tensors
        flat = index.reshape(-1)
        order = torch.sort(flat, stable=True).indices
        counts = torch.bincount(flat, minlength=ctx.rows)
        offsets = torch.cumsum(counts, 0) - counts  # rows without taps get an empty bag: 0
        grad_table = F.embedding_bag(
            order // index.shape[1], grad_out.contiguous(), offsets,
            per_sample_weights=weight.reshape(-1)[order], mode="sum",
        )
        return grad_table, None, None


def _roi_align_grid_sample(
    features: Tensor,
    rois: list[Tensor],
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    s: int,
    k: int,
) -> Tensor:
    """The original implementation: one ``grid_sample`` per frame."""
    c = features.shape[1]
    frac = _sub_bin_fractions(s, k, features)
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
        gx = _normalised(boxes[:, 0], boxes[:, 2], frac, x_range)  # rows: grid's 2nd coord
        gy = _normalised(boxes[:, 1], boxes[:, 3], frac, y_range)  # columns: grid's 1st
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
