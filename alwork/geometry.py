"""Box geometry on numpy arrays: corners, box fits, rotated IoU, NMS, points in boxes.

Conventions (``docs/conventions.md`` section 1): a box is ``[x, y, z, l, w, h, yaw]`` in
metres and radians, ``yaw`` about +z from +x and wrapped to [-pi, pi); corners
``[..., 8, 3]`` are the bottom face then the top face, each front-left, rear-left,
rear-right, front-right (counter-clockwise seen from above).

The maths is written once, in :mod:`alwork.geometry_torch`; the functions here hand
numpy arrays to it (zero-copy where the dtype allows) and return numpy arrays, so the
two faces always agree. IoUs are computed in float64; corners and fits keep a float32
input's dtype, other inputs become float64. NMS drops a box whose IoU with a kept,
higher-scored box is strictly greater than the threshold; equal scores keep input order.
"""

from __future__ import annotations

import numpy as np
import torch

from alwork import geometry_torch as _gt


def _tensor(x: np.ndarray, *, float64: bool = False) -> torch.Tensor:
    """A CPU tensor viewing ``x`` (float32 kept unless ``float64``; anything else float64)."""
    arr = np.asarray(x)
    if float64 or arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64, copy=False)
    arr = np.ascontiguousarray(arr)
    if not arr.flags.writeable:  # torch refuses to view read-only memory
        arr = arr.copy()
    return torch.from_numpy(arr)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles (radians, any shape) wrapped to [-pi, pi)."""
    wrapped = np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi
    # mod can round up to exactly 2*pi for tiny negative inputs; fold that back.
    return np.where(wrapped >= np.pi, wrapped - 2.0 * np.pi, wrapped)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``[..., 8, 3]`` (metres) of boxes ``[..., 7]``: bottom face, then top face."""
    return _gt.box_corners(_tensor(boxes)).numpy()


def boxes_from_corners(corners: np.ndarray) -> np.ndarray:
    """Least-squares upright box ``[..., 7]`` for (noisy) corners ``[..., 8, 3]``.

    Exact inverse of :func:`box_corners` up to the yaw wrap; see
    :func:`alwork.geometry_torch.boxes_from_corners` for the fit.
    """
    return _gt.boxes_from_corners(_tensor(corners)).numpy()


def bev_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise BEV intersection areas ``[N, M]`` (m^2, float64) of boxes ``a[N, 7]``, ``b[M, 7]``.
    """
    return _gt.bev_intersection_area(_tensor(a, float64=True), _tensor(b, float64=True)).numpy()


def iou_bev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise BEV IoU ``[N, M]`` (float64) of rotated boxes ``a[N, 7]``, ``b[M, 7]``."""
    return _gt.iou_bev(_tensor(a, float64=True), _tensor(b, float64=True)).numpy()


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise 3D IoU ``[N, M]`` (float64): BEV intersection x height overlap / union volume."""
    return _gt.iou_3d(_tensor(a, float64=True), _tensor(b, float64=True)).numpy()


def nms_bev(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS by rotated BEV IoU; kept indices ``[K]`` int64, by descending score."""
    kept = _gt.nms_bev(_tensor(boxes, float64=True), _tensor(scores, float64=True), iou_threshold)
    return kept.numpy().astype(np.int64)


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Which points ``[P, >=3]`` (x, y, z first) lie in which boxes ``[K, 7]``: ``[P, K]`` bool.

    Boxes are closed: a point on a face (within float rounding) counts as inside, so a
    point on a face shared by two touching boxes belongs to both.
    """
    points = np.asarray(points, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points_in_boxes: points must have shape [P, >=3], got {points.shape}")
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"points_in_boxes: boxes must have shape [K, 7], got {boxes.shape}")
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    half = 0.5 * boxes[:, 3:6]
    # A point in a box lies within the box's half-diagonal of its centre along x, so on
    # the points sorted by x each box tests only that window (the margin covers float
    # rounding; the test itself is unchanged, so is every answer). A scan of 60k points
    # and 40 boxes then costs a few ms instead of 20 ms.
    reach = np.hypot(half[:, 0], half[:, 1]) * (1.0 + 1e-9) + 1e-9
    order = np.argsort(points[:, 0], kind="stable")
    xs = points[order, 0]
    lo = np.searchsorted(xs, boxes[:, 0] - reach, side="left")
    hi = np.searchsorted(xs, boxes[:, 0] + reach, side="right")
    inside = np.zeros((points.shape[0], boxes.shape[0]), dtype=bool)
    for k in range(boxes.shape[0]):
        idx = order[lo[k] : hi[k]]
        d = points[idx, :3] - boxes[k, :3]
        u = d[:, 0] * cos[k] + d[:, 1] * sin[k]
        v = d[:, 1] * cos[k] - d[:, 0] * sin[k]
        inside[idx, k] = (np.abs(u) <= half[k, 0]) & (np.abs(v) <= half[k, 1]) & (np.abs(d[:, 2]) <= half[k, 2])
    return inside
