"""Evaluation of detections against ground truth: matching, P/R/F1 (Table I) and AP."""

from alwork.eval.metrics import (
    AP_THRESHOLDS,
    IOU_KINDS,
    TABLE_I_THRESHOLDS,
    BestIou,
    FrameResult,
    Match,
    ap_from_ranking,
    average_precision,
    best_iou,
    evaluate,
    match_detections,
    match_from_iou,
    pairwise_iou,
    precision_recall_f1,
    save_table,
    table_i,
)

__all__ = [
    "AP_THRESHOLDS",
    "IOU_KINDS",
    "TABLE_I_THRESHOLDS",
    "BestIou",
    "FrameResult",
    "Match",
    "ap_from_ranking",
    "average_precision",
    "best_iou",
    "evaluate",
    "match_detections",
    "match_from_iou",
    "pairwise_iou",
    "precision_recall_f1",
    "save_table",
    "table_i",
]
