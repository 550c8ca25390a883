"""Detection evaluation: greedy matching, precision / recall / F1 and KITTI-style AP (R40).

Boxes are ``[x, y, z, l, w, h, yaw]`` in the LiDAR frame (docs/conventions.md section 1); overlaps come
from :mod:`alwork.geometry` (rotated BEV IoU or 3D IoU). Everything is numpy.

Conventions, chosen once here and used everywhere:

- A detection matches a GT when ``IoU >= iou_threshold`` (and IoU > 0, so a threshold of 0
  never pairs disjoint boxes). KITTI's devkit uses ``>``; the two differ only on exact ties.
- Matching is greedy by descending detection score (ties keep input order). Each
  detection takes the unmatched, non-ignored GT it overlaps most; each GT is matched at
  most once, so a lower-scored duplicate of a matched GT is a false positive.
- A valid GT claims a detection before an ignored one does (KITTI's rule): only a detection
  that matches no unmatched valid GT is checked against the ignored GTs, and if it
  overlaps one at the threshold it is *ignored*, neither TP nor FP. Ignored GTs (DontCare
  regions, classes not evaluated such as Van when evaluating Car, boxes outside the camera
  field of view) may absorb any number of detections, as a DontCare region does.
- Because a detection's fate depends only on the higher-scored detections, matching once
  with all detections and then keeping those with ``score >= score_threshold`` gives the
  same result as matching only those; P/R/F1 and AP share one matching.
- ``precision = tp / (tp + fp)``, 0 when there is no (non-ignored) detection;
  ``recall = tp / n_gt``, 0 when there is no valid GT; ``f1 = 2PR / (P + R)``, 0 when
  ``P + R = 0``. AP is 0 when there is no valid GT.
- AP (KITTI R40): detections from all frames ranked by score; at recall positions
  ``r = 1/40, 2/40, ..., 1`` the interpolated precision is the largest precision reached
  at any recall ``>= r`` (0 if that recall is never reached); AP is their mean. Tied
  scores form one operating point, so AP does not depend on the order within a tie.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import pandas as pd

from alwork.errors import ConfigError
from alwork.geometry import iou_3d, iou_bev

__all__ = [
    "IOU_KINDS",
    "TABLE_I_THRESHOLDS",
    "AP_THRESHOLDS",
    "FrameResult",
    "Match",
    "BestIou",
    "pairwise_iou",
    "best_iou",
    "match_from_iou",
    "match_detections",
    "precision_recall_f1",
    "ap_from_ranking",
    "evaluate",
    "average_precision",
    "table_i",
    "save_table",
]

IouKind = Literal["3d", "bev"]
IOU_KINDS: tuple[str, ...] = ("3d", "bev")
# The paper's Table I: F1 at 3D IoU 0.1 .. 0.8 (written out: 0.1 * 3 != 0.3 in floats).
TABLE_I_THRESHOLDS: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
# KITTI's Car thresholds (0.7) and the common loose one (0.5).
AP_THRESHOLDS: tuple[float, ...] = (0.7, 0.5)

_IOU_FUNCS = {"3d": iou_3d, "bev": iou_bev}


def _boxes(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return a.reshape(0, 7)
    if a.ndim != 2 or a.shape[1] != 7:
        raise ValueError(f"{name} must be [N, 7], got shape {a.shape}")
    return a


def _vector(x, n: int, name: str, dtype=np.float64) -> np.ndarray:
    a = np.asarray(x, dtype=dtype).reshape(-1)
    if a.shape[0] != n:
        raise ValueError(f"{name} has {a.shape[0]} entries, expected {n}")
    return a


def _check_kind(iou: str) -> str:
    if iou not in _IOU_FUNCS:
        raise ConfigError(f"iou kind {iou!r} is not one of {IOU_KINDS}")
    return iou


def _kinds(iou: str | Sequence[str]) -> tuple[str, ...]:
    kinds = (iou,) if isinstance(iou, str) else tuple(iou)
    return tuple(_check_kind(k) for k in kinds)


def _thresholds(thresholds: float | Sequence[float]) -> tuple[float, ...]:
    ths = (thresholds,) if np.isscalar(thresholds) else tuple(thresholds)
    for t in ths:
        if not 0.0 <= float(t) <= 1.0:
            raise ConfigError(f"IoU threshold {t} is outside [0, 1]")
    return tuple(float(t) for t in ths)


@dataclass(frozen=True)
class FrameResult:
    """One frame's detections and ground truth, as :func:`evaluate` consumes them.

    ``det_boxes[D, 7]``, ``det_scores[D]``, ``gt_boxes[G, 7]``, ``gt_ignore[G]`` bool or
    None (no GT ignored). Inputs are converted to numpy float64 / bool and shape-checked.
    """

    det_boxes: np.ndarray
    det_scores: np.ndarray
    gt_boxes: np.ndarray
    gt_ignore: np.ndarray | None = None
    frame_id: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        det = _boxes(self.det_boxes, "det_boxes")
        gt = _boxes(self.gt_boxes, "gt_boxes")
        object.__setattr__(self, "det_boxes", det)
        object.__setattr__(self, "gt_boxes", gt)
        object.__setattr__(self, "det_scores", _vector(self.det_scores, len(det), "det_scores"))
        ignore = (
            np.zeros(len(gt), dtype=bool)
            if self.gt_ignore is None
            else _vector(self.gt_ignore, len(gt), "gt_ignore", dtype=bool)
        )
        object.__setattr__(self, "gt_ignore", ignore)


@dataclass(frozen=True)
class Match:
    """Outcome of matching one frame's detections, in the detections' input order.

    Attributes:
        tp, fp, ignored: ``[D]`` bool, exactly one of them true per detection.
        gt_index: ``[D]`` int64, the matched GT for a TP, the ignored GT that absorbed an
            ignored detection, -1 for a FP.
        best_iou: ``[D]`` the detection's largest IoU with any GT (ignored ones included),
            0 when the frame has no GT; for uncertainty-vs-IoU analyses.
        best_gt: ``[D]`` int64 index of that GT, -1 when there is none or IoU is 0.
        gt_matched: ``[G]`` bool, valid GTs that some detection matched.
        gt_ignore: ``[G]`` bool, the ignore mask used.
    """

    tp: np.ndarray
    fp: np.ndarray
    ignored: np.ndarray
    gt_index: np.ndarray
    best_iou: np.ndarray
    best_gt: np.ndarray
    gt_matched: np.ndarray
    gt_ignore: np.ndarray

    @property
    def n_gt(self) -> int:
        """Number of valid (non-ignored) GTs."""
        return int((~self.gt_ignore).sum())

    @property
    def fn(self) -> int:
        """Valid GTs left unmatched."""
        return self.n_gt - int(self.gt_matched.sum())


class BestIou(NamedTuple):
    """``iou[D]`` each detection's largest IoU with a GT, ``gt_index[D]`` its GT or -1."""

    iou: np.ndarray
    gt_index: np.ndarray


def pairwise_iou(a, b, iou: IouKind = "3d") -> np.ndarray:
    """IoU matrix ``[N, M]`` between boxes ``a[N, 7]`` and ``b[M, 7]``, 3D or rotated BEV.

    Empty inputs give an empty ``[N, M]`` matrix without calling the geometry.
    """
    fn = _IOU_FUNCS[_check_kind(iou)]
    a, b = _boxes(a, "a"), _boxes(b, "b")
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    return np.asarray(fn(a, b), dtype=np.float64)


def _best(iou_matrix: np.ndarray) -> BestIou:
    d, g = iou_matrix.shape
    if g == 0:
        return BestIou(np.zeros(d), np.full(d, -1, dtype=np.int64))
    idx = iou_matrix.argmax(axis=1).astype(np.int64)
    val = iou_matrix[np.arange(d), idx]
    return BestIou(val, np.where(val > 0, idx, -1))


def best_iou(det_boxes, gt_boxes, iou: IouKind = "3d") -> BestIou:
    """Each detection's largest IoU with any of ``gt_boxes``.

    ``det_boxes[D, 7]``, ``gt_boxes[G, 7]`` -> ``BestIou(iou[D], gt_index[D])``; with no
    GT (or no overlap) the IoU is 0 and the index -1. Pass only the GTs that should count
    (e.g. drop ignored ones) if that is the question.
    """
    return _best(pairwise_iou(det_boxes, gt_boxes, iou))


def match_from_iou(
    iou_matrix: np.ndarray,
    det_scores,
    iou_threshold: float,
    ignore_gt=None,
) -> Match:
    """Greedy matching (module docstring rules) from a precomputed ``iou_matrix[D, G]``.

    ``det_scores[D]``, ``ignore_gt[G]`` bool or None. Lets callers compute the IoU once
    per frame and match at many thresholds.
    """
    iou_matrix = np.asarray(iou_matrix, dtype=np.float64)
    if iou_matrix.ndim != 2:
        raise ValueError(f"iou_matrix must be [D, G], got shape {iou_matrix.shape}")
    d, g = iou_matrix.shape
    scores = _vector(det_scores, d, "det_scores")
    ignore = (
        np.zeros(g, dtype=bool) if ignore_gt is None else _vector(ignore_gt, g, "ignore_gt", bool)
    )

    tp = np.zeros(d, dtype=bool)
    fp = np.zeros(d, dtype=bool)
    ignored = np.zeros(d, dtype=bool)
    gt_index = np.full(d, -1, dtype=np.int64)
    gt_matched = np.zeros(g, dtype=bool)
    # IoU 0 never matches, even at threshold 0: disjoint boxes are not a detection.
    overlaps = (iou_matrix >= iou_threshold) & (iou_matrix > 0)

    for i in np.argsort(-scores, kind="stable"):
        row = iou_matrix[i]
        free = overlaps[i] & ~ignore & ~gt_matched
        if free.any():
            j = int(np.argmax(np.where(free, row, -1.0)))
            tp[i], gt_index[i], gt_matched[j] = True, j, True
            continue
        dont_care = overlaps[i] & ignore
        if dont_care.any():
            ignored[i], gt_index[i] = True, int(np.argmax(np.where(dont_care, row, -1.0)))
        else:
            fp[i] = True

    best = _best(iou_matrix)
    return Match(tp, fp, ignored, gt_index, best.iou, best.gt_index, gt_matched, ignore)


def match_detections(
    det_boxes,
    det_scores,
    gt_boxes,
    iou_threshold: float,
    iou: IouKind = "3d",
    ignore_gt=None,
) -> Match:
    """Match one frame's detections to its GTs greedily by score.

    Args:
        det_boxes: ``[D, 7]``; det_scores: ``[D]``; gt_boxes: ``[G, 7]``.
        iou_threshold: a match needs ``IoU >= iou_threshold``.
        iou: ``"3d"`` or ``"bev"`` (rotated, bird's-eye view).
        ignore_gt: ``[G]`` bool, GTs that neither count as missed nor make a detection a
            false positive. None: all GTs count.

    Returns:
        :class:`Match`, per detection in input order.
    """
    ious = pairwise_iou(det_boxes, gt_boxes, iou)
    return match_from_iou(ious, det_scores, iou_threshold, ignore_gt)


def precision_recall_f1(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    """``(precision, recall, f1)`` from counts, each 0 where its denominator is 0."""
    precision = tp / (tp + fp) if tp + fp > 0 else 0.0
    recall = tp / (tp + fn) if tp + fn > 0 else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, recall, f1


def ap_from_ranking(scores, tp, n_gt: int, n_points: int = 40) -> float:
    """Interpolated average precision of a ranked list of detections.

    Args:
        scores: ``[K]`` detection scores (any order; ranked here, descending).
        tp: ``[K]`` bool, true positive or not. Ignored detections must be left out.
        n_gt: number of valid GTs (recall denominator).
        n_points: recall positions ``i / n_points`` for ``i = 1 .. n_points``
            (40: KITTI's R40).

    Returns:
        Mean over the positions of the largest precision at recall ``>= r``; 0 when
        ``n_gt == 0``. Detections sharing a score are taken together (one operating
        point), so their order does not matter.
    """
    if n_points < 1:
        raise ConfigError(f"n_points must be >= 1, got {n_points}")
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    tp = _vector(tp, len(scores), "tp", bool)
    if n_gt <= 0 or len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    s, hit = scores[order], tp[order]
    ctp = np.cumsum(hit)
    cfp = np.cumsum(~hit)
    # Last rank of each tie group: a score threshold cannot split tied detections.
    ends = np.flatnonzero(np.append(s[1:] != s[:-1], True))
    # Integer divisions are correctly rounded, so recall k/n_gt and position i/n_points
    # compare exactly when they are the same rational.
    recall = ctp[ends] / n_gt
    precision = ctp[ends] / (ctp[ends] + cfp[ends])
    # Best precision from each operating point onward (recall only grows with rank).
    best_after = np.maximum.accumulate(precision[::-1])[::-1]
    positions = np.arange(1, n_points + 1) / n_points
    first = np.searchsorted(recall, positions, side="left")
    interp = np.where(first < len(recall), best_after[np.minimum(first, len(recall) - 1)], 0.0)
    return float(interp.mean())


@dataclass
class _Pooled:
    """All frames' matched detections at one (iou kind, threshold)."""

    scores: list[np.ndarray] = field(default_factory=list)
    tp: list[np.ndarray] = field(default_factory=list)
    fp: list[np.ndarray] = field(default_factory=list)
    n_gt: int = 0

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.scores:
            return np.zeros(0), np.zeros(0, dtype=bool), np.zeros(0, dtype=bool)
        return np.concatenate(self.scores), np.concatenate(self.tp), np.concatenate(self.fp)


def _as_frame(f) -> FrameResult:
    return f if isinstance(f, FrameResult) else FrameResult(**f)


def _pool(
    frames: Iterable[FrameResult], kinds: tuple[str, ...], thresholds: tuple[float, ...]
) -> dict[tuple[str, float], _Pooled]:
    pooled = {(k, t): _Pooled() for k in kinds for t in thresholds}
    for frame in map(_as_frame, frames):
        for kind in kinds:
            # One IoU matrix per frame and kind serves every threshold.
            ious = pairwise_iou(frame.det_boxes, frame.gt_boxes, kind)
            for t in thresholds:
                m = match_from_iou(ious, frame.det_scores, t, frame.gt_ignore)
                p = pooled[(kind, t)]
                p.scores.append(frame.det_scores)
                p.tp.append(m.tp)
                p.fp.append(m.fp)
                p.n_gt += m.n_gt
    return pooled


_COLUMNS = ["iou_kind", "threshold", "precision", "recall", "f1", "tp", "fp", "fn"]


def _prf_row(kind: str, t: float, p: _Pooled, score_threshold: float) -> dict:
    scores, tp, fp = p.arrays()
    keep = scores >= score_threshold
    n_tp, n_fp = int(tp[keep].sum()), int(fp[keep].sum())
    n_fn = p.n_gt - n_tp
    precision, recall, f1 = precision_recall_f1(n_tp, n_fp, n_fn)
    return dict(
        iou_kind=kind, threshold=t, precision=precision, recall=recall, f1=f1,
        tp=n_tp, fp=n_fp, fn=n_fn,
    )


def evaluate(
    frames: Iterable[FrameResult],
    thresholds: Sequence[float] = TABLE_I_THRESHOLDS,
    iou: IouKind | Sequence[IouKind] = ("3d", "bev"),
    score_threshold: float = 0.5,
) -> pd.DataFrame:
    """Precision, recall and F1 over all frames at each (IoU kind, IoU threshold).

    Args:
        frames: :class:`FrameResult` objects (or dicts of its fields); iterated once.
        thresholds: IoU thresholds, default the paper's Table I 0.1 .. 0.8.
        iou: ``"3d"``, ``"bev"`` or both.
        score_threshold: detections scoring below it are dropped (they still cannot
            change the matching of higher-scored ones).

    Returns:
        One row per (iou_kind, threshold), in the given orders, columns
        ``iou_kind, threshold, precision, recall, f1, tp, fp, fn``; counts are summed over
        frames before dividing (micro average), zero conventions as in the module doc.
    """
    kinds, ths = _kinds(iou), _thresholds(thresholds)
    pooled = _pool(frames, kinds, ths)
    rows = [_prf_row(k, t, pooled[(k, t)], score_threshold) for k in kinds for t in ths]
    return pd.DataFrame(rows, columns=_COLUMNS)


def average_precision(
    frames: Iterable[FrameResult],
    iou_threshold: float = 0.7,
    iou: IouKind = "3d",
    n_points: int = 40,
) -> float:
    """KITTI-style AP (R40 by default) over all frames, ranked by score across frames.

    Every detection given counts (no score threshold), as in KITTI; ignored detections
    are left out of the ranking. 0 when there is no valid GT.
    """
    kind, (t,) = _check_kind(iou), _thresholds(iou_threshold)
    p = _pool(frames, (kind,), (t,))[(kind, t)]
    scores, tp, fp = p.arrays()
    counted = tp | fp
    return ap_from_ranking(scores[counted], tp[counted], p.n_gt, n_points)


def table_i(
    frames: Iterable[FrameResult],
    thresholds: Sequence[float] = TABLE_I_THRESHOLDS,
    iou: IouKind | Sequence[IouKind] = ("3d", "bev"),
    score_threshold: float = 0.5,
    ap_thresholds: Sequence[float] = AP_THRESHOLDS,
) -> pd.DataFrame:
    """The paper's Table I plus KITTI AP, as one tidy table.

    One row per (iou_kind, threshold) over the union of ``thresholds`` and
    ``ap_thresholds`` (ascending), columns
    ``iou_kind, threshold, precision, recall, f1, tp, fp, fn, ap_r40``. P/R/F1 and counts
    use ``score_threshold``; ``ap_r40`` (all detections, R40) is filled at
    ``ap_thresholds`` and NaN elsewhere. All rows share one matching per frame.
    """
    kinds = _kinds(iou)
    ap_ths = set(_thresholds(ap_thresholds))
    ths = tuple(sorted(set(_thresholds(thresholds)) | ap_ths))
    pooled = _pool(frames, kinds, ths)
    rows = []
    for k in kinds:
        for t in ths:
            p = pooled[(k, t)]
            row = _prf_row(k, t, p, score_threshold)
            row["ap_r40"] = np.nan
            if t in ap_ths:
                scores, tp, fp = p.arrays()
                counted = tp | fp
                row["ap_r40"] = ap_from_ranking(scores[counted], tp[counted], p.n_gt, 40)
            rows.append(row)
    return pd.DataFrame(rows, columns=[*_COLUMNS, "ap_r40"])


def save_table(table: pd.DataFrame, path: str | Path) -> Path:
    """Write a metrics table as ``.csv`` (no index) or ``.json`` (list of records).

    NaN becomes an empty CSV field / JSON null. Returns the path written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        table.to_csv(path, index=False)
    elif suffix == ".json":
        table.to_json(path, orient="records", indent=2)
    else:
        raise ConfigError(f"{path}: metrics tables are written as .csv or .json, not {suffix!r}")
    return path
