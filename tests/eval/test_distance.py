"""AP (R40) per range bin, on hand-made boxes whose AP per bin is worked out in the comments."""

from __future__ import annotations

import math

import numpy as np
import pytest

from alwork.errors import ConfigError
from alwork.eval.distance import ap_by_distance, bev_range, bin_name
from alwork.eval.metrics import FrameResult, average_precision, pairwise_iou


def box(x=0.0, y=0.0, l=4.0, w=2.0, h=2.0):
    return [x, y, 0.0, l, w, h, 0.0]


def _ap(table, bin_label: str, iou: float) -> tuple[float, int]:
    row = table[(table["bin"] == bin_label) & (table["iou"] == iou)]
    assert len(row) == 1
    return float(row["ap_r40"].iloc[0]), int(row["n_gt"].iloc[0])


def test_range_is_the_bev_distance_of_the_centre():
    # 3-4-5: (30, 40) is 50 m away; z does not count.
    b = np.array([box(30.0, 40.0), box(0.0, -7.0)])
    b[0, 2] = 100.0
    assert bev_range(b).tolist() == [50.0, 7.0]
    assert bin_name(0.0, 20.0) == "0-20" and bin_name(20.5, 40.0) == "20.5-40"


def test_tp_near_fp_middle_missed_far_by_hand():
    """0-20 m: GTs at 5 and 15 m, both detected (0.9 and 0.7), a false positive at 10 m
    (0.8) between them. 20-40 m: only a false positive at 30 m. 40-60 m: a GT at 50 m
    nobody detects."""
    gt = [box(5.0), box(15.0, 3.0), box(50.0)]
    det = [box(5.0), box(10.0, -5.0), box(15.0, 3.0), box(30.0)]
    scores = [0.9, 0.8, 0.7, 0.6]
    table = ap_by_distance([FrameResult(det, scores, gt)])
    assert table["bin"].tolist() == ["0-20", "0-20", "20-40", "20-40", "40-60", "40-60"]
    for iou in (0.5, 0.7):  # exact boxes match at any threshold
        # Ranked TP, FP, TP: precision 1 up to recall 1/2, then 2/3 at recall 1, so
        # 20 recall positions at 1 and 20 at 2/3: (20 + 40/3) / 40 = 5/6.
        assert _ap(table, "0-20", iou) == (pytest.approx(5 / 6), 2)
        # No vehicle between 20 and 40 m: the false positive has no recall to spoil.
        ap, n = _ap(table, "20-40", iou)
        assert math.isnan(ap) and n == 0
        # One GT, no detection: recall 0 at every position.
        assert _ap(table, "40-60", iou) == (0.0, 1)


def test_a_detection_across_a_bin_edge_counts_once_in_its_gts_bin():
    """GT at 19.5 m detected by a box at 20.3 m (0.9): 3D IoU (4 - 0.8) / (4 + 0.8) = 2/3.
    A second GT at 30 m is detected exactly (0.8)."""
    gt = [box(19.5), box(30.0)]
    det = [box(20.3), box(30.0)]
    assert pairwise_iou([det[0]], [gt[0]])[0, 0] == pytest.approx(2 / 3)
    table = ap_by_distance([FrameResult(det, [0.9, 0.8], gt)])
    # At 0.5 the edge detection is the 0-20 GT's true positive, and in 20-40 m it matches
    # a GT of another bin, so it is ignored there rather than a false positive: AP 1 in
    # both. (Filtering both by their own centre would give 0 in 0-20 and 1/2 in 20-40.)
    assert _ap(table, "0-20", 0.5) == (1.0, 1)
    assert _ap(table, "20-40", 0.5) == (1.0, 1)
    # At 0.7 it matches nothing: a miss in 0-20, and a false positive of its own bin,
    # 20-40, ranked above the true positive there: precision 1/2 at recall 1.
    assert _ap(table, "0-20", 0.7) == (0.0, 1)
    assert _ap(table, "20-40", 0.7) == (0.5, 1)


def test_an_unmatched_detection_beyond_every_bin_is_in_none():
    # A false positive at 62 m is outside 40-60 m: the 50 m GT's AP stays 1.
    table = ap_by_distance([FrameResult([box(50.0), box(62.0)], [0.5, 0.9], [box(50.0)])])
    assert _ap(table, "40-60", 0.5) == (1.0, 1)


def test_ignored_gts_stay_ignored_in_their_bin():
    # An ignored GT at 10 m absorbs its detection (neither TP nor FP); the valid one counts.
    frame = FrameResult([box(10.0), box(12.0, 6.0)], [0.9, 0.8], [box(10.0), box(12.0, 6.0)],
                        gt_ignore=[True, False])
    assert _ap(ap_by_distance([frame]), "0-20", 0.7) == (1.0, 1)


def test_one_bin_over_every_range_is_the_overall_ap():
    rng = np.random.default_rng(3)
    frames = []
    for _ in range(6):
        gt = [box(x, y) for x, y in rng.uniform([0, -20], [60, 20], size=(5, 2))]
        det = [box(x + dx, y) for (x, y, *_), dx in zip(gt, rng.normal(0, 0.6, size=5))]
        det += [box(x, y) for x, y in rng.uniform([0, -20], [60, 20], size=(2, 2))]
        frames.append(FrameResult(det, rng.uniform(size=len(det)), gt, gt_ignore=rng.uniform(size=5) < 0.2))
    table = ap_by_distance(frames, bins=[(0.0, 1e9)], thresholds=[0.5, 0.7])
    for t in (0.5, 0.7):
        assert _ap(table, "0-1e+09", t)[0] == average_precision(frames, t)
    # Every GT lies within hypot(60, 20) = 63.2 m, so bins up to 70 m hold every valid GT once.
    total = sum(int((~f.gt_ignore).sum()) for f in frames)
    wide = ap_by_distance(frames, bins=[(0.0, 20.0), (20.0, 40.0), (40.0, 70.0)], thresholds=[0.5])
    assert wide["n_gt"].sum() == total


def test_a_bin_that_is_empty_or_reversed_is_refused():
    with pytest.raises(ConfigError, match="0 <= low < high"):
        ap_by_distance([], bins=[(20.0, 20.0)])
    with pytest.raises(ConfigError, match="0 <= low < high"):
        ap_by_distance([], bins=[(-1.0, 20.0)])
