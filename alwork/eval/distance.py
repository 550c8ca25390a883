"""KITTI AP (R40) per range bin: how detection quality falls with distance from the sensor.

A box's range is the bird's-eye-view distance of its centre from the sensor,
``sqrt(x^2 + y^2)`` in metres (LiDAR frame, docs/conventions.md section 1); a bin
``[low, high)`` holds the boxes whose range is at least ``low`` and below ``high``.

The rule for a bin is KITTI's own rule for its difficulty levels, applied to range:

- its ground truth is the valid GTs whose centre lies in the bin; every GT outside the
  bin is *ignored* for that bin (as KITTI ignores a GT of another difficulty), so a
  detection of it is neither a true nor a false positive;
- a detection that matches one of the bin's GTs is a true positive of the bin, wherever
  its own centre is; an unmatched detection is a false positive of the bin its own
  centre lies in, and of no other.

Why not filter detections and GTs each by its own centre and match within the bin: a
correct detection of a vehicle on a bin's edge (GT at 19.8 m, detection at 20.3 m) would
then be a miss in 0-20 m and a false positive in 20-40 m, penalised twice for a
localisation error the IoU already accepts. Under the rule above it is one true
positive of 0-20 m. A bin that covers every range gives exactly
:func:`alwork.eval.metrics.average_precision`.

The matching is :func:`alwork.eval.metrics.match_from_iou` (greedy by score, a valid GT
claims a detection before an ignored one does) and the AP is
:func:`alwork.eval.metrics.ap_from_ranking`, once per (bin, threshold).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd

from alwork.errors import ConfigError
from alwork.eval.metrics import (
    FrameResult,
    IouKind,
    ap_from_ranking,
    match_from_iou,
    pairwise_iou,
)

__all__ = ["DISTANCE_BINS", "DISTANCE_AP_THRESHOLDS", "DISTANCE_AP_COLUMNS", "bev_range", "bin_name",
           "ap_by_distance"]

# Range bins in metres: the default grid reaches 60 m ahead (docs/conventions.md section 2).
DISTANCE_BINS: tuple[tuple[float, float], ...] = ((0.0, 20.0), (20.0, 40.0), (40.0, 60.0))
# 3D IoU thresholds: the loose one and KITTI's Car threshold.
DISTANCE_AP_THRESHOLDS: tuple[float, ...] = (0.5, 0.7)
DISTANCE_AP_COLUMNS = ["bin", "iou", "ap_r40", "n_gt"]


def bev_range(boxes: np.ndarray) -> np.ndarray:
    """``[N]`` metres: the BEV distance ``sqrt(x^2 + y^2)`` of each box centre of ``boxes[N, 7]``."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    return np.hypot(boxes[:, 0], boxes[:, 1])


def bin_name(low: float, high: float) -> str:
    """A bin's label, ``"0-20"`` for ``[0, 20)`` m."""
    return f"{low:g}-{high:g}"


def _check_bins(bins: Sequence[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    out = tuple((float(lo), float(hi)) for lo, hi in bins)
    for lo, hi in out:
        if not 0.0 <= lo < hi:
            raise ConfigError(f"distance bin [{lo:g}, {hi:g}): needs 0 <= low < high")
    return out


def ap_by_distance(
    frames: Iterable[FrameResult],
    bins: Sequence[tuple[float, float]] = DISTANCE_BINS,
    thresholds: Sequence[float] = DISTANCE_AP_THRESHOLDS,
    iou: IouKind = "3d",
    n_points: int = 40,
) -> pd.DataFrame:
    """AP (R40 by default) per range bin and IoU threshold, by the rule of the module doc.

    Args:
        frames: :class:`~alwork.eval.metrics.FrameResult` objects (every detection counts,
            no score threshold, as in KITTI's AP); iterated once.
        bins: ``[low, high)`` ranges in metres; a box beyond every bin is in none of them.
        thresholds: IoU thresholds of a match.
        iou: ``"3d"`` or ``"bev"``.
        n_points: recall positions (40: R40).

    Returns:
        One row per (bin, threshold), bins in the given order, columns
        :data:`DISTANCE_AP_COLUMNS`: ``bin`` (:func:`bin_name`), ``iou`` the threshold,
        ``ap_r40``, and ``n_gt`` the bin's valid GTs. ``ap_r40`` is NaN where ``n_gt`` is
        0: a bin without vehicles has no recall to measure.
    """
    bins = _check_bins(bins)
    ths = tuple(float(t) for t in thresholds)
    scores: dict[tuple[int, float], list[np.ndarray]] = {(b, t): [] for b in range(len(bins)) for t in ths}
    hits = {k: [] for k in scores}
    n_gt = dict.fromkeys(scores, 0)
    for frame in frames:
        ious = pairwise_iou(frame.det_boxes, frame.gt_boxes, iou)  # one matrix for every bin
        det_range, gt_range = bev_range(frame.det_boxes), bev_range(frame.gt_boxes)
        for b, (lo, hi) in enumerate(bins):
            det_in = (det_range >= lo) & (det_range < hi)
            ignore = frame.gt_ignore | ~((gt_range >= lo) & (gt_range < hi))
            for t in ths:
                m = match_from_iou(ious, frame.det_scores, t, ignore)
                counted = m.tp | (m.fp & det_in)
                scores[(b, t)].append(frame.det_scores[counted])
                hits[(b, t)].append(m.tp[counted])
                n_gt[(b, t)] += m.n_gt
    rows = []
    for b, (lo, hi) in enumerate(bins):
        for t in ths:
            k = (b, t)
            s = np.concatenate(scores[k]) if scores[k] else np.zeros(0)
            tp = np.concatenate(hits[k]) if hits[k] else np.zeros(0, dtype=bool)
            ap = ap_from_ranking(s, tp, n_gt[k], n_points) if n_gt[k] else float("nan")
            rows.append((bin_name(lo, hi), t, ap, n_gt[k]))
    return pd.DataFrame(rows, columns=DISTANCE_AP_COLUMNS)
