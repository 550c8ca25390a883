"""Box geometry on torch tensors: corners, box fits, rotated and axis-aligned IoU, NMS.

This is where the maths lives; :mod:`alwork.geometry` is the numpy face of the same
functions (it converts to float64 tensors and calls these), so the two cannot drift.

Conventions (``docs/conventions.md`` section 1): a box is ``[x, y, z, l, w, h, yaw]`` in
metres and radians, ``yaw`` about +z from +x; corners ``[..., 8, 3]`` are the bottom face
then the top face, each front-left, rear-left, rear-right, front-right (counter-clockwise
seen from above). Everything runs on the inputs' device and dtype; corners, fits and IoUs
are differentiable, NMS is not (it returns indices).

Suppression rule of both NMS functions (torchvision's): a box is dropped when its IoU with
a kept, higher-scored box is strictly greater than ``iou_threshold``; equal scores keep
their input order.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

PairIoU = Callable[[Tensor, Tensor], Tensor]

# Signs of (u, v) for the four corners of a face (u along heading, v to its left), docs/conventions.md order.
_FACE_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))

# Candidate pairs are intersected in chunks so memory stays bounded (~2 KB per pair).
_PAIR_CHUNK = 16384
# Score-ordered block size of the greedy NMS.
_NMS_BLOCK = 1024


def _check_last(x: Tensor, size: int, name: str) -> None:
    if x.shape[-1] != size:
        raise ValueError(f"{name}: expected last dimension {size}, got shape {tuple(x.shape)}")


def _check_rows(x: Tensor, size: int, name: str) -> None:
    if x.dim() != 2 or x.shape[1] != size:
        raise ValueError(f"{name}: expected shape [N, {size}], got {tuple(x.shape)}")


def wrap_angle(a: Tensor) -> Tensor:
    """Angles (radians, any shape) wrapped to [-pi, pi)."""
    wrapped = torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi
    # remainder can round up to exactly 2*pi for tiny negative inputs; fold that back.
    return torch.where(wrapped >= math.pi, wrapped - 2.0 * math.pi, wrapped)


def _footprint(boxes: Tensor) -> Tensor:
    """BEV corners ``[..., 4, 2]`` (metres) of boxes ``[..., 7]``, face order of docs/conventions.md."""
    signs = torch.tensor(_FACE_SIGNS, dtype=boxes.dtype, device=boxes.device)
    local = 0.5 * boxes[..., None, 3:5] * signs  # [..., 4, 2] in (u, v)
    cos = torch.cos(boxes[..., 6:7])
    sin = torch.sin(boxes[..., 6:7])
    x = boxes[..., 0:1] + cos * local[..., 0] - sin * local[..., 1]
    y = boxes[..., 1:2] + sin * local[..., 0] + cos * local[..., 1]
    return torch.stack((x, y), dim=-1)


def box_corners(boxes: Tensor) -> Tensor:
    """Corners ``[..., 8, 3]`` (metres) of boxes ``[..., 7]``: bottom face, then top face."""
    _check_last(boxes, 7, "box_corners")
    xy = _footprint(boxes)  # [..., 4, 2]
    half_h = 0.5 * boxes[..., 5:6]
    face = xy.shape[:-1]
    bottom = (boxes[..., 2:3] - half_h).expand(face)
    top = (boxes[..., 2:3] + half_h).expand(face)
    z = torch.cat((bottom, top), dim=-1)  # [..., 8]
    return torch.cat((torch.cat((xy, xy), dim=-2), z[..., None]), dim=-1)


def boxes_from_corners(corners: Tensor) -> Tensor:
    """Least-squares box ``[..., 7]`` for corners ``[..., 8, 3]`` in the order of docs/conventions.md.

    The model is an upright box: corner ``i`` = centre + R(yaw) diag(l, w, h) s_i with the
    fixed signs s_i = (+-1/2, +-1/2, +-1/2). Minimising the squared corner residuals gives
    centre = mean corner; yaw = principal direction of A A^T + B B^T, where A is the sum of
    the four length edges (front minus rear) and B the sum of the four width edges (left
    minus right) turned -90 degrees, signed so that A + B points forward; l and w = the
    mean length and width edges projected on the fitted axes; h = mean top z minus mean
    bottom z. Clean corners are inverted exactly (yaw wrapped to [-pi, pi)).
    """
    if corners.shape[-2:] != (8, 3):
        shape = tuple(corners.shape)
        raise ValueError(f"boxes_from_corners: expected shape [..., 8, 3], got {shape}")
    centre = corners.mean(dim=-2)
    xy = corners[..., :2]
    along = (xy[..., [0, 3, 4, 7], :] - xy[..., [1, 2, 5, 6], :]).sum(dim=-2)  # A, [..., 2]
    across = (xy[..., [0, 1, 4, 5], :] - xy[..., [3, 2, 7, 6], :]).sum(dim=-2)
    across = torch.stack((across[..., 1], -across[..., 0]), dim=-1)  # B, turned to +u
    p = along[..., 0] ** 2 + across[..., 0] ** 2
    r = along[..., 1] ** 2 + across[..., 1] ** 2
    q = along[..., 0] * along[..., 1] + across[..., 0] * across[..., 1]
    theta = 0.5 * torch.atan2(2.0 * q, p - r)
    heading = torch.stack((torch.cos(theta), torch.sin(theta)), dim=-1)
    # The principal axis has no sign; the corner order says which end is the front.
    forward = ((along + across) * heading).sum(dim=-1) >= 0
    heading = torch.where(forward[..., None], heading, -heading)
    theta = torch.where(forward, theta, theta + math.pi)
    length = (along * heading).sum(dim=-1) / 4.0
    width = (across * heading).sum(dim=-1) / 4.0
    height = corners[..., 4:, 2].mean(dim=-1) - corners[..., :4, 2].mean(dim=-1)
    return torch.cat(
        (centre, torch.stack((length, width, height, wrap_angle(theta)), dim=-1)), dim=-1
    )


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside_footprint(points: Tensor, boxes: Tensor, tol: Tensor) -> Tensor:
    """Whether BEV points ``[P, K, 2]`` lie in boxes ``[P, 7]`` (closed, widened by ``tol``)."""
    d = points - boxes[:, None, 0:2]
    cos = torch.cos(boxes[:, None, 6])
    sin = torch.sin(boxes[:, None, 6])
    u = d[..., 0] * cos + d[..., 1] * sin
    v = d[..., 1] * cos - d[..., 0] * sin
    return (u.abs() <= 0.5 * boxes[:, None, 3] + tol) & (v.abs() <= 0.5 * boxes[:, None, 4] + tol)


def _paired_intersection(a: Tensor, b: Tensor) -> Tensor:
    """BEV intersection areas ``[P]`` (m^2) of box pairs ``a[P, 7]``, ``b[P, 7]``.

    The intersection of two convex polygons is the convex hull of the corners of each that
    lie in the other plus the crossings of their edges; those (at most 24, masked) points
    are sorted by angle about their mean and summed with the shoelace formula.
    """
    # Work relative to a's centre: float32 keeps its digits for the box-sized differences.
    shift = torch.zeros_like(a)
    shift[:, :2] = a[:, :2].detach()
    a = a - shift
    b = b - shift
    eps = torch.finfo(a.dtype).eps
    scale = torch.maximum(a[:, 3:5].amax(dim=1), b[:, 3:5].amax(dim=1)) + b[:, :2].abs().amax(dim=1)
    tol = (64.0 * eps) * (1.0 + scale)[:, None]  # [P, 1] metres, rounding slack

    ca = _footprint(a)  # [P, 4, 2]
    cb = _footprint(b)
    a_in_b = _inside_footprint(ca, b, tol)  # [P, 4]
    b_in_a = _inside_footprint(cb, a, tol)

    # Edge i of a: ca[i] + t * ra[i]; edge j of b: cb[j] + s * rb[j], t and s in [0, 1].
    ra = torch.roll(ca, -1, dims=1) - ca
    rb = torch.roll(cb, -1, dims=1) - cb
    ra_, rb_ = ra[:, :, None, :], rb[:, None, :, :]  # [P, 4, 4, 2] by broadcasting
    gap = cb[:, None, :, :] - ca[:, :, None, :]
    denom = _cross(ra_, rb_)
    # Parallel edges never cross in a point that the corner tests miss; skip them safely
    # (a where() on a 0/0 branch would still poison gradients).
    parallel = denom.abs() <= eps * (ra_.norm(dim=-1) * rb_.norm(dim=-1))
    safe = torch.where(parallel, torch.ones_like(denom), denom)
    t = _cross(gap, rb_) / safe
    s = _cross(gap, ra_) / safe
    slack = 64.0 * eps
    crosses = ~parallel & (t >= -slack) & (t <= 1 + slack) & (s >= -slack) & (s <= 1 + slack)
    hits = ca[:, :, None, :] + t[..., None] * ra_  # [P, 4, 4, 2]

    pts = torch.cat((ca, cb, hits.reshape(-1, 16, 2)), dim=1)  # [P, 24, 2]
    valid = torch.cat((a_in_b, b_in_a, crosses.reshape(-1, 16)), dim=1)
    count = valid.sum(dim=1)
    with torch.no_grad():
        weights = valid.to(pts.dtype)
        centre = (pts * weights[..., None]).sum(dim=1) / count.clamp(min=1)[:, None].to(pts.dtype)
        rel = pts - centre[:, None, :]
        angle = torch.atan2(rel[..., 1], rel[..., 0])
        angle = torch.where(valid, angle, torch.full_like(angle, 4.0))  # invalid ones sort last
        order = torch.argsort(angle, dim=1)
        # Invalid slots repeat the first vertex: zero-length edges add no area.
        first = order[:, :1].expand_as(order)
        order = torch.where(torch.gather(valid, 1, order), order, first)
    ring = torch.gather(pts - centre[:, None, :], 1, order[..., None].expand(-1, -1, 2))
    area = 0.5 * _cross(ring, torch.roll(ring, -1, dims=1)).sum(dim=1)
    return torch.where(count >= 3, area.clamp(min=0.0), torch.zeros_like(area))


def _bev_extent(boxes: Tensor) -> Tensor:
    """Axis-aligned BEV bounds ``[N, 4]`` ``[x1, y1, x2, y2]`` of rotated boxes ``[N, 7]``."""
    cos, sin = torch.cos(boxes[:, 6]).abs(), torch.sin(boxes[:, 6]).abs()
    half_x = 0.5 * (boxes[:, 3] * cos + boxes[:, 4] * sin)
    half_y = 0.5 * (boxes[:, 3] * sin + boxes[:, 4] * cos)
    half = torch.stack((half_x, half_y), dim=1)
    return torch.cat((boxes[:, :2] - half, boxes[:, :2] + half), dim=1)


def _touching_pairs(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """All index pairs ``(i, j)`` whose axis-aligned boxes ``a[N, 4]``, ``b[M, 4]`` touch.

    A uniform grid with cells no smaller than any box side: each ``b`` is filed under the
    cell of its lower-left corner, so any ``b`` touching ``a`` sits in one of the 3 x 3
    cells around ``a``'s lower-left cell. Cost ~ N * (boxes per 9 cells), not N * M.
    """
    device = a.device
    empty = torch.zeros(0, dtype=torch.long, device=device)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return empty, empty
    both = torch.cat((a, b))
    origin = both[:, :2].amin(dim=0)
    # Cells at least as big as any box side, and few enough (2^20 a side) that the cell
    # keys below cannot overflow however far apart the boxes lie.
    span = (both[:, 2:].amax(dim=0) - origin).amax()
    cell = torch.maximum((both[:, 2:] - both[:, :2]).amax(), span / 2**20)
    cell = cell.clamp(min=torch.finfo(both.dtype).tiny)
    cell_a = torch.floor((a[:, :2] - origin) / cell).long() + 1  # >= 1: room for the -1 offset
    cell_b = torch.floor((b[:, :2] - origin) / cell).long() + 1
    rows = int(torch.maximum(cell_a[:, 1].max(), cell_b[:, 1].max())) + 2
    key_b = cell_b[:, 0] * rows + cell_b[:, 1]
    key_b, file_order = torch.sort(key_b)
    around = [dx * rows + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
    offsets = torch.tensor(around, device=device)
    query = (cell_a[:, 0] * rows + cell_a[:, 1])[:, None] + offsets  # [N, 9]
    lo = torch.searchsorted(key_b, query, side="left").reshape(-1)
    count = torch.searchsorted(key_b, query, side="right").reshape(-1) - lo
    total = int(count.sum())
    if total == 0:
        return empty, empty
    i = torch.repeat_interleave(torch.arange(a.shape[0], device=device).repeat_interleave(9), count)
    # Position of each expanded entry inside its own (query, cell) run.
    run_start = torch.repeat_interleave(torch.cumsum(count, 0) - count, count)
    step = torch.arange(total, device=device) - run_start
    j = file_order[torch.repeat_interleave(lo, count) + step]
    # index_select rows once: CPU advanced indexing (a[i, 0]) is several times slower.
    ai, bj = a.index_select(0, i), b.index_select(0, j)
    touch = (
        (ai[:, 0] <= bj[:, 2]) & (bj[:, 0] <= ai[:, 2]) & (ai[:, 1] <= bj[:, 3]) & (bj[:, 1] <= ai[:, 3])
    )
    return i[touch], j[touch]


def bev_intersection_area(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise BEV intersection areas ``[N, M]`` (m^2) of rotated boxes ``a[N, 7]``, ``b[M, 7]``.
    """
    _check_rows(a, 7, "bev_intersection_area: a")
    _check_rows(b, 7, "bev_intersection_area: b")
    dtype = torch.promote_types(a.dtype, b.dtype)
    a, b = a.to(dtype), b.to(dtype)
    i, j = _touching_pairs(_bev_extent(a.detach()), _bev_extent(b.detach()))
    areas = [
        _paired_intersection(a[i[k : k + _PAIR_CHUNK]], b[j[k : k + _PAIR_CHUNK]])
        for k in range(0, i.shape[0], _PAIR_CHUNK)
    ]
    out = torch.zeros((a.shape[0], b.shape[0]), dtype=dtype, device=a.device)
    if areas:
        out = out.index_put((i, j), torch.cat(areas))
    return out


def _ratio(inter: Tensor, union: Tensor) -> Tensor:
    """inter / union, 0 where the union is empty (degenerate boxes)."""
    positive = union > 0
    return torch.where(positive, inter / torch.where(positive, union, torch.ones_like(union)), 0.0)


def iou_bev(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise BEV IoU ``[N, M]`` of rotated boxes ``a[N, 7]``, ``b[M, 7]``."""
    inter = bev_intersection_area(a, b)
    area_a = (a[:, 3] * a[:, 4]).to(inter.dtype)
    area_b = (b[:, 3] * b[:, 4]).to(inter.dtype)
    return _ratio(inter, area_a[:, None] + area_b[None, :] - inter)


def iou_3d(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise 3D IoU ``[N, M]`` of upright boxes: BEV intersection x height overlap / union."""
    inter_bev = bev_intersection_area(a, b)
    a, b = a.to(inter_bev.dtype), b.to(inter_bev.dtype)
    top = torch.minimum(a[:, None, 2] + 0.5 * a[:, None, 5], b[None, :, 2] + 0.5 * b[None, :, 5])
    floor = torch.maximum(a[:, None, 2] - 0.5 * a[:, None, 5], b[None, :, 2] - 0.5 * b[None, :, 5])
    inter = inter_bev * (top - floor).clamp(min=0.0)
    vol_a = a[:, 3] * a[:, 4] * a[:, 5]
    vol_b = b[:, 3] * b[:, 4] * b[:, 5]
    return _ratio(inter, vol_a[:, None] + vol_b[None, :] - inter)


def _aligned_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU of axis-aligned boxes ``[..., 4]`` that broadcast against each other."""
    span = torch.minimum(a[..., 2:], b[..., 2:]) - torch.maximum(a[..., :2], b[..., :2])
    inter = span.clamp(min=0.0).prod(dim=-1)
    area_a = (a[..., 2:] - a[..., :2]).clamp(min=0.0).prod(dim=-1)
    area_b = (b[..., 2:] - b[..., :2]).clamp(min=0.0).prod(dim=-1)
    return _ratio(inter, area_a + area_b - inter)


def iou_aligned(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise IoU ``[N, M]`` of axis-aligned boxes ``a[N, 4]``, ``b[M, 4]`` (x1, y1, x2, y2)."""
    _check_rows(a, 4, "iou_aligned: a")
    _check_rows(b, 4, "iou_aligned: b")
    # Per axis on [N, M] rather than on [N, M, 2] slices: the same values, ~40% cheaper for
    # the RPN's 26k anchors.
    ix = (torch.minimum(a[:, 2, None], b[None, :, 2]) - torch.maximum(a[:, 0, None], b[None, :, 0])).clamp_(min=0.0)
    iy = (torch.minimum(a[:, 3, None], b[None, :, 3]) - torch.maximum(a[:, 1, None], b[None, :, 1])).clamp_(min=0.0)
    inter = ix * iy
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0.0) * (a[:, 3] - a[:, 1]).clamp(min=0.0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0.0) * (b[:, 3] - b[:, 1]).clamp(min=0.0)
    return _ratio(inter, area_a[:, None] + area_b[None, :] - inter)


def _suppression_edges(
    ranked: Tensor,
    extent: Tensor,
    src: Tensor,
    dst: Tensor,
    pair_iou: PairIoU,
    iou_threshold: float,
) -> tuple[Tensor, Tensor]:
    """Pairs ``(s, t)``, s from ``src`` ranked above t from ``dst``, with IoU above the threshold.

    ``src``, ``dst`` are positions in the score-ranked ``ranked`` boxes; only pairs whose
    ``extent`` bounds touch are scored.
    """
    qi, pj = _touching_pairs(extent.index_select(0, dst), extent.index_select(0, src))
    s, t = src.index_select(0, pj), dst.index_select(0, qi)
    above = s < t
    s, t = s[above], t[above]
    hit = pair_iou(ranked.index_select(0, s), ranked.index_select(0, t)) > iou_threshold
    return s[hit], t[hit]


def _greedy_nms(
    boxes: Tensor,
    scores: Tensor,
    extent: Tensor,
    pair_iou: PairIoU,
    iou_threshold: float,
    max_keep: int | None = None,
) -> Tensor:
    """Greedy NMS: keep the best box, drop what it overlaps (IoU > threshold), repeat.

    ``extent[N, 4]`` bounds each box axis-aligned: only boxes whose bounds touch are
    scored, with ``pair_iou(p[P, d], q[P, d]) -> [P]``. Boxes go in score-ranked blocks;
    a block first loses what the boxes kept so far drop, then the survivors are resolved
    among themselves as the fixed point of ``keep[t] = alive[t] and no kept s ranked above
    t drops t``, iterated from ``alive``: after k steps the block's first k boxes are
    final and the fixed point is unique, so stopping when nothing changes is exact (as in
    Cluster-NMS, Zheng et al. 2020). The steps needed are the longest chain of
    suppressions, a few in practice. Dropped boxes are never compared again, and far
    apart ones never at all, so both crowded and sparse proposals stay cheap.

    ``max_keep`` stops once that many are kept: a box's fate depends only on the boxes
    ranked above it, so the first ``max_keep`` kept are exactly those of the full run.
    Blocks then hold ``2 * max_keep`` boxes (at least 64), so that a sparse list is
    resolved in one block and the lower-ranked boxes are never paired.
    """
    n = boxes.shape[0]
    device = boxes.device
    order = torch.sort(scores, descending=True, stable=True).indices
    ranked, extent = boxes[order], extent[order]
    kept = torch.zeros(0, dtype=torch.long, device=device)
    size = _NMS_BLOCK if max_keep is None else min(_NMS_BLOCK, max(2 * max_keep, 64))
    for start in range(0, n, size):
        if max_keep is not None and kept.numel() >= max_keep:
            break
        block = torch.arange(start, min(start + size, n), device=device)
        if kept.numel():
            _, dropped = _suppression_edges(ranked, extent, kept, block, pair_iou, iou_threshold)
            alive = torch.ones(n, dtype=torch.bool, device=device)
            alive[dropped] = False
            block = block[alive[block]]
        src, dst = _suppression_edges(ranked, extent, block, block, pair_iou, iou_threshold)
        alive = torch.zeros(n, dtype=torch.bool, device=device)
        alive[block] = True
        keep = alive
        while True:
            new = alive.clone()
            new[dst[keep[src]]] = False
            if torch.equal(new, keep):
                break
            keep = new
        kept = torch.cat((kept, block[keep[block]]))
    return order[kept[:max_keep]]


def _check_nms(
    boxes: Tensor, scores: Tensor, iou_threshold: float, size: int, name: str, max_keep: int | None
) -> None:
    _check_rows(boxes, size, f"{name}: boxes")
    if max_keep is not None and max_keep < 0:
        raise ValueError(f"{name}: max_keep must be >= 0 (or None: keep all), got {max_keep}")
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"{name}: iou_threshold must lie in [0, 1], got {iou_threshold}")
    if scores.shape != (boxes.shape[0],):
        shape = tuple(scores.shape)
        raise ValueError(f"{name}: scores must have shape [{boxes.shape[0]}], got {shape}")


@torch.no_grad()
def nms_aligned(boxes: Tensor, scores: Tensor, iou_threshold: float, max_keep: int | None = None) -> Tensor:
    """Greedy NMS of axis-aligned boxes ``[N, 4]``: kept indices ``[K]`` long, best score first;
    only the first ``max_keep`` when given (the same as cutting the full result, cheaper)."""
    _check_nms(boxes, scores, iou_threshold, 4, "nms_aligned", max_keep)
    # IoU > t needs an overlap wider than t * the wider box on each axis, so the boxes
    # shrunk to (1 - t) of their size about their centres still touch: a far smaller
    # candidate set at RPN thresholds (0.7). The 0.99 keeps the test safely loose.
    centre = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    half = (0.5 - 0.495 * iou_threshold) * (boxes[:, 2:] - boxes[:, :2])
    extent = torch.cat((centre - half, centre + half), dim=1)
    return _greedy_nms(boxes, scores, extent, _aligned_iou, iou_threshold, max_keep)


def _paired_iou_bev(a: Tensor, b: Tensor) -> Tensor:
    """BEV IoU ``[P]`` of box pairs ``a[P, 7]``, ``b[P, 7]``."""
    inter = _paired_intersection(a, b)
    return _ratio(inter, a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter)


@torch.no_grad()
def nms_bev(boxes: Tensor, scores: Tensor, iou_threshold: float, max_keep: int | None = None) -> Tensor:
    """Greedy NMS of rotated boxes ``[N, 7]`` by BEV IoU: kept indices ``[K]`` long, best first;
    only the first ``max_keep`` when given."""
    _check_nms(boxes, scores, iou_threshold, 7, "nms_bev", max_keep)
    return _greedy_nms(boxes, scores, _bev_extent(boxes), _paired_iou_bev, iou_threshold, max_keep)
