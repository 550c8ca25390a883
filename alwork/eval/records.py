"""Per-detection records for the uncertainty-quality analyses (calibration, error detection).

Two sets of detections per frame, each labeled against the ground truth on its own:

- ``deterministic``: one pass without dropout (what :func:`alwork.eval.run.predict`
  returns), with the exact logit ``z_vehicle - z_background`` of the head's 2-way softmax,
  its softmax entropy as ``se`` and, with a log-variance head, the pass's aleatoric variance;
- ``mc``: the MC-dropout fused detections of :func:`alwork.uncertainty.mc.mc_predict` (mean
  probability, mean corners, NMS), with SE, MI, TV and the aleatoric variance averaged over
  the passes. Their logit is that of the mean probability, clipped to
  ``[1e-7, 1 - 1e-7]`` (:func:`alwork.eval.calibration.logit`): MC-dropout has no single
  logit, and temperature scaling of the fused detector scales this one.

Labels follow :func:`alwork.eval.metrics.match_from_iou` at 3D IoU 0.5 (greedy by
probability, each vehicle matched once, ignored vehicles absorb detections without
counting) after the DontCare rule of :func:`alwork.eval.run.frame_results`. Ignored and
DontCare detections are left out, so every record is a true or a false positive.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import pandas as pd
import torch

from alwork.eval.calibration import logit as prob_logit
from alwork.eval.metrics import match_from_iou, pairwise_iou
from alwork.eval.run import dontcare_drops
from alwork.geometry import box_corners
from alwork.uncertainty.mc import mc_predict
from alwork.model import Detector
from alwork.data.samples import Sample
from alwork.uncertainty.scores import aleatoric_total, aleatoric_variance, binary_entropy

__all__ = [
    "SOURCES",
    "RECORD_COLUMNS",
    "FrameLabels",
    "label_detections",
    "corner_error",
    "n_valid_gt",
    "uncertainty_records",
]

SOURCES: tuple[str, ...] = ("deterministic", "mc")
RECORD_COLUMNS: tuple[str, ...] = (
    "frame", "source", "prob", "logit", "tp", "iou_3d", "corner_error", "se", "mi", "tv", "ale",
)


class FrameLabels(NamedTuple):
    """One frame's detections judged against its ground truth, ``[D]`` each.

    ``kept``: counted (not ignored, not inside DontCare); ``tp``: matched a valid vehicle
    at the IoU threshold; ``iou``: 3D IoU with the matched vehicle for a TP, else the best
    3D IoU with any box; ``gt_index``: the matched row of ``sample.boxes`` or -1.
    """

    kept: np.ndarray
    tp: np.ndarray
    iou: np.ndarray
    gt_index: np.ndarray


def label_detections(
    sample: Sample, boxes: np.ndarray, probs: np.ndarray, iou_threshold: float = 0.5
) -> FrameLabels:
    """Match ``boxes [D, 7]`` (LiDAR frame, metres) with vehicle probability ``probs [D]``
    to ``sample``'s vehicles at 3D IoU >= ``iou_threshold`` (module docstring)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    probs = np.asarray(probs, dtype=np.float64).reshape(-1)
    gt = np.asarray(sample.boxes, dtype=np.float64).reshape(-1, 7)
    ignore = np.asarray(sample.ignore, dtype=bool).reshape(-1)
    drop = dontcare_drops(sample, boxes)  # neither TP nor FP, as in frame_results
    ious = pairwise_iou(boxes, gt, "3d")
    # frame_results removes DontCare detections before matching, so they cannot take a
    # vehicle from a lower-scored detection; match the rest only, as it does.
    keep_idx = np.flatnonzero(~drop)
    m = match_from_iou(ious[keep_idx], probs[keep_idx], iou_threshold, ignore)
    kept = np.zeros(len(boxes), dtype=bool)
    tp = np.zeros(len(boxes), dtype=bool)
    gt_index = np.full(len(boxes), -1, dtype=np.int64)
    kept[keep_idx] = m.tp | m.fp
    tp[keep_idx] = m.tp
    gt_index[keep_idx[m.tp]] = m.gt_index[m.tp]
    best = ious.max(axis=1) if ious.shape[1] else np.zeros(len(boxes))
    matched_iou = ious[np.arange(len(boxes)), np.maximum(gt_index, 0)] if ious.shape[1] else best
    iou = np.where(gt_index >= 0, matched_iou, best)
    return FrameLabels(kept, tp, iou, gt_index)


def corner_residuals(pred_corners: np.ndarray, gt_boxes: np.ndarray) -> np.ndarray:
    """Signed corner errors ``pred - gt`` ``[D, 8, 3]`` (metres, LiDAR frame).

    ``pred_corners [D, 8, 3]`` (corner order of docs/conventions.md section 1) and the
    matched ``gt_boxes [D, 7]``, row by row. A box and its half-turn are the same box with
    the corners listed in another order (heading ambiguity; IoU ignores it), so the ground
    truth's heading is ``yaw`` or ``yaw + pi``, whichever gives the smaller mean Euclidean
    corner distance (a tie keeps ``yaw``).
    """
    pred = np.asarray(pred_corners, dtype=np.float64).reshape(-1, 8, 3)
    gt = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7)
    if len(pred) != len(gt):
        raise ValueError(f"corner_residuals: {len(pred)} predictions, {len(gt)} ground-truth boxes")
    if len(pred) == 0:
        return np.zeros((0, 8, 3))
    turned = gt.copy()
    turned[:, 6] += np.pi
    r0 = pred - box_corners(gt)
    r1 = pred - box_corners(turned)
    e0 = np.linalg.norm(r0, axis=-1).mean(axis=-1)
    e1 = np.linalg.norm(r1, axis=-1).mean(axis=-1)
    return np.where((e1 < e0)[:, None, None], r1, r0)


def corner_error(det_boxes: np.ndarray, gt_boxes: np.ndarray) -> np.ndarray:
    """Mean Euclidean distance (metres) over the 8 corners of ``det_boxes [D, 7]`` and
    ``gt_boxes [D, 7]`` paired row by row, ``[D]``, the better of the ground truth's two
    headings (:func:`corner_residuals`)."""
    det = np.asarray(det_boxes, dtype=np.float64).reshape(-1, 7)
    res = corner_residuals(box_corners(det), gt_boxes)
    return np.linalg.norm(res, axis=-1).mean(axis=-1)


def n_valid_gt(samples: Sequence[Sample]) -> int:
    """Ground-truth vehicles that count (not ignored) over ``samples``: F1's recall base."""
    return int(sum(int((~np.asarray(s.ignore, dtype=bool)).sum()) for s in samples))


def _frame_table(
    sample: Sample, source: str, boxes: np.ndarray, probs: np.ndarray, logits: np.ndarray,
    scores: dict[str, np.ndarray], iou_threshold: float,
) -> pd.DataFrame:
    lab = label_detections(sample, boxes, probs, iou_threshold)
    k = lab.kept
    err = np.full(len(boxes), np.nan)
    hit = lab.gt_index >= 0
    if hit.any():
        gt = np.asarray(sample.boxes, dtype=np.float64)[lab.gt_index[hit]]
        err[hit] = corner_error(boxes[hit], gt)
    cols = {
        "frame": [sample.frame_id] * int(k.sum()), "source": [source] * int(k.sum()),
        "prob": probs[k], "logit": logits[k], "tp": lab.tp[k], "iou_3d": lab.iou[k],
        "corner_error": err[k],
    }
    for name in ("se", "mi", "tv", "ale"):
        cols[name] = scores[name][k]
    return pd.DataFrame(cols, columns=list(RECORD_COLUMNS))


def _numpy(t: torch.Tensor) -> np.ndarray:
    """A float64 numpy copy of ``t`` from whatever device holds it."""
    return t.detach().double().cpu().numpy()


@torch.no_grad()
def _deterministic(model: Detector, bev: torch.Tensor, floor: float) -> list[tuple]:
    """Per frame ``(boxes [D, 7], probs [D], logits [D], ale [D])`` of one eval pass: the
    steps of :meth:`Detector.forward`, keeping the head's logits, which forward drops."""
    f = model.features(bev)
    cls, offsets, log_var = model.head(f.h1)
    probs = torch.softmax(cls, dim=-1)[:, 1]
    # For a 2-way softmax, p_vehicle = sigmoid(z_1 - z_0) exactly.
    logits = (cls[:, 1] - cls[:, 0]).double()
    counts = f.counts
    lv_split = log_var.split(counts) if log_var is not None else [None] * len(counts)
    out = []
    for props, p, o, lv, z in zip(f.proposals, probs.split(counts), offsets.split(counts),
                                  lv_split, logits.split(counts)):
        det = model.postprocess(props, p, o, lv, score_threshold=floor)
        d = len(det.scores)
        if det.log_var is None:
            ale = np.full(d, np.nan)
        else:
            ale = _numpy(aleatoric_total(aleatoric_variance(det.log_var, det.diag)))
        out.append((_numpy(det.boxes), _numpy(det.scores), _numpy(z[det.proposal_index]), ale))
    return out


def uncertainty_records(
    model: Detector,
    samples: Sequence[Sample],
    n_samples: int,
    seed: int,
    batch_size: int = 4,
    score_floor: float | None = None,
    iou_threshold: float = 0.5,
    progress: Callable[[int], None] | None = None,
) -> pd.DataFrame:
    """Every counted detection of both sources (module docstring), one row each.

    Args:
        model: the detector (its mode is restored afterwards).
        samples: the frames; MC masks derive from ``(seed, "mc", frame_id)`` as in a round.
        n_samples: MC-dropout passes (the paper: 40).
        score_floor: lowest vehicle probability a detection may have (None: the model's
            ``score_threshold``, the paper's 0.5).
        iou_threshold: 3D IoU a true positive needs.

    Returns:
        :data:`RECORD_COLUMNS`: ``frame`` id, ``source`` (``deterministic`` / ``mc``),
        ``prob`` (vehicle probability), ``logit`` (nats), ``tp`` (bool; false: a false
        positive), ``iou_3d``, ``corner_error`` (mean corner distance to the matched
        vehicle, m; NaN for a FP), ``se``, ``mi`` (nats), ``tv``, ``ale`` (m^2; ``mi`` and
        ``tv`` NaN for ``deterministic``, ``ale`` NaN without a log-variance head).
        Frames in order, deterministic rows of a frame before its MC rows.
    """
    floor = model.config.score_threshold if score_floor is None else float(score_floor)
    was_training = model.training
    model.eval()
    parts: list[pd.DataFrame] = []
    try:
        for start in range(0, len(samples), batch_size):
            chunk = samples[start : start + batch_size]
            bev = torch.from_numpy(np.stack([s.bev for s in chunk])).to(model.device)
            det = _deterministic(model, bev, floor)
            mc = mc_predict(model, bev, n_samples, seed, [s.frame_id for s in chunk], floor)
            for s, (boxes, probs, logits, ale), f in zip(chunk, det, mc):
                nan = np.full(len(probs), np.nan)
                se = np.asarray(binary_entropy(probs), dtype=np.float64)
                parts.append(_frame_table(s, "deterministic", boxes, probs, logits,
                                          {"se": se, "mi": nan, "tv": nan, "ale": ale}, iou_threshold))
                p = _numpy(f.scores)
                scores = {name: _numpy(f.detection(name)) for name in ("se", "mi", "tv", "ale")}
                parts.append(_frame_table(s, "mc", _numpy(f.boxes), p, prob_logit(p),
                                          scores, iou_threshold))
            if progress is not None:
                progress(len(chunk))
    finally:
        model.train(was_training)
    # Frames without a counted detection add no row (and pandas warns on empty parts).
    parts = [t for t in parts if len(t)]
    if not parts:
        empty = {c: np.zeros(0) for c in RECORD_COLUMNS}
        empty.update(frame=np.zeros(0, dtype=object), source=np.zeros(0, dtype=object), tp=np.zeros(0, dtype=bool))
        return pd.DataFrame(empty, columns=list(RECORD_COLUMNS))
    return pd.concat(parts, ignore_index=True)
