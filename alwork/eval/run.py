"""Run a detector over samples and score it (Table I layout plus AP).

Detections down to ``ap_floor`` are kept so that AP sees the whole precision-recall curve;
P/R/F1 use only detections with probability >= the model's score threshold (0.5, the
paper's rule for a detection).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pandas as pd
import torch

from alwork.eval.metrics import FrameResult, match_from_iou, pairwise_iou, table_i
from alwork.model import Detector
from alwork.model.detector import ScoredBoxes
from alwork.data.samples import Sample


@torch.no_grad()
def predict(
    model: Detector,
    samples: Sequence[Sample],
    batch_size: int = 4,
    score_floor: float | None = None,
    progress: Callable[..., None] | None = None,
) -> list[ScoredBoxes]:
    """One deterministic pass per frame, down to ``score_floor`` (None: the model's), on
    the model's device; the boxes come back as numpy (from the CPU)."""
    was_training = model.training
    model.eval()
    out: list[ScoredBoxes] = []
    try:
        for start in range(0, len(samples), batch_size):
            chunk = samples[start : start + batch_size]
            bev = torch.from_numpy(np.stack([s.bev for s in chunk])).to(model.device)
            for det in model(bev, score_threshold=score_floor):
                out.append(ScoredBoxes(det.boxes.cpu().numpy(), det.scores.cpu().numpy()))
            if progress is not None:
                progress(len(chunk))
    finally:
        model.train(was_training)
    return out


def in_dontcare(sample: Sample, boxes: np.ndarray, min_share: float = 0.5) -> np.ndarray:
    """``[D] bool``: the detection's image box lies at least ``min_share`` inside a
    DontCare rectangle of the frame (KITTI's rule for unlabeled regions)."""
    if sample.dontcare_bbox is None or len(sample.dontcare_bbox) == 0 or len(boxes) == 0:
        return np.zeros(len(boxes), dtype=bool)
    from alwork.data.kitti import project_to_image

    det = project_to_image(boxes, sample.calib)  # [D, 4] left, top, right, bottom
    dc = sample.dontcare_bbox  # [Q, 4]
    w = np.clip(np.minimum(det[:, None, 2], dc[None, :, 2]) - np.maximum(det[:, None, 0], dc[None, :, 0]), 0, None)
    h = np.clip(np.minimum(det[:, None, 3], dc[None, :, 3]) - np.maximum(det[:, None, 1], dc[None, :, 1]), 0, None)
    area = np.clip((det[:, 2] - det[:, 0]) * (det[:, 3] - det[:, 1]), 1e-9, None)
    return ((w * h) / area[:, None] >= min_share).any(axis=1)


def dontcare_drops(sample: Sample, boxes: np.ndarray) -> np.ndarray:
    """``[D] bool``: detections inside a DontCare region that overlap no scored vehicle in
    BEV; evaluation drops them, so they count neither as true nor as false positives."""
    drop = in_dontcare(sample, boxes)
    if drop.any():
        valid = sample.boxes[~sample.ignore]
        if len(valid):
            drop &= pairwise_iou(boxes, valid, "bev").max(axis=1) <= 0.0
    return drop


def frame_results(samples: Sequence[Sample], detections: Sequence[ScoredBoxes]) -> list[FrameResult]:
    """Pair each frame's detections with its ground truth (ignored boxes flagged), the
    DontCare detections of :func:`dontcare_drops` left out."""
    out = []
    for s, d in zip(samples, detections):
        keep = ~dontcare_drops(s, d.boxes)
        out.append(FrameResult(d.boxes[keep], d.scores[keep], s.boxes, s.ignore, s.frame_id))
    return out


# The 3D IoU thresholds whose per-frame counts a round stores (the F1s its curves show).
FRAME_COUNT_THRESHOLDS: tuple[float, ...] = (0.5, 0.7)


def frame_counts(
    results: Sequence[FrameResult],
    thresholds: Sequence[float] = FRAME_COUNT_THRESHOLDS,
    score_threshold: float = 0.5,
) -> pd.DataFrame:
    """Per frame and 3D IoU threshold: ``frame, iou, tp, fp, fn`` (``frame`` = its index in
    ``results``), matched as :func:`alwork.eval.metrics.table_i` matches (all detections,
    then those scoring >= ``score_threshold`` counted), so the sums over frames are
    exactly that table's counts."""
    rows = []
    for i, r in enumerate(results):
        ious = pairwise_iou(r.det_boxes, r.gt_boxes, "3d")
        kept = r.det_scores >= score_threshold
        for t in thresholds:
            m = match_from_iou(ious, r.det_scores, t, r.gt_ignore)
            tp = int(m.tp[kept].sum())
            rows.append((i, float(t), tp, int(m.fp[kept].sum()), m.n_gt - tp))
    return pd.DataFrame(rows, columns=["frame", "iou", "tp", "fp", "fn"])


def evaluate_detections(
    samples: Sequence[Sample], detections: Sequence[ScoredBoxes], score_threshold: float = 0.5
) -> pd.DataFrame:
    """The paper's Table I (P/R/F1 at 3D and BEV IoU 0.1..0.8) with AP_R40 at 0.5 and 0.7."""
    return table_i(frame_results(samples, detections), score_threshold=score_threshold)


# The metrics a round logs, by the one name each keeps from here to the database, the
# status table and the study report (renderers add their display labels):
# name -> (IoU kind, threshold, column of the evaluation table).
HEADLINE_METRICS: dict[str, tuple[str, float, str]] = {
    "f1@0.5": ("3d", 0.5, "f1"),
    "f1@0.7": ("3d", 0.7, "f1"),
    "ap": ("3d", 0.5, "ap_r40"),
    "ap@0.7": ("3d", 0.7, "ap_r40"),
    "f1_bev@0.5": ("bev", 0.5, "f1"),
    "ap_bev@0.7": ("bev", 0.7, "ap_r40"),
}


def headline(table: pd.DataFrame) -> dict[str, float]:
    """The numbers a round logs (:data:`HEADLINE_METRICS`): F1 at 3D IoU 0.5 / 0.7,
    AP_R40 (3D) at 0.5 / 0.7, BEV F1 at 0.5 and BEV AP at 0.7; NaN where ``table`` has
    no such row."""
    def pick(kind: str, t: float, col: str) -> float:
        row = table[(table.iou_kind == kind) & np.isclose(table.threshold, t)]
        return float(row[col].iloc[0]) if len(row) else float("nan")

    return {name: pick(*spec) for name, spec in HEADLINE_METRICS.items()}
