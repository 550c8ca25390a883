"""Detection metrics on axis-aligned boxes whose IoUs are computed by hand.

Two 4 x 2 m boxes (same z, same height) shifted by dx along x overlap in 2(4 - dx) m^2 of
8 m^2 each, so IoU = (4 - dx) / (4 + dx): dx = 0.5 -> 7/9, 1 -> 3/5, 2 -> 1/3. With equal
z and height, 3D IoU equals BEV IoU.
"""

import json
import math

import numpy as np
import pandas as pd
import pytest

from alwork.errors import ConfigError
from alwork.eval import (
    FrameResult,
    ap_from_ranking,
    average_precision,
    best_iou,
    evaluate,
    match_detections,
    match_from_iou,
    precision_recall_f1,
    save_table,
    table_i,
)


def box(x=0.0, y=0.0, z=0.0, l=4.0, w=2.0, h=2.0):
    return [x, y, z, l, w, h, 0.0]


# 3 GTs far apart; 4 detections: 7/9 on g0, 3/5 on g1, nothing, 1/3 on g2.
GT3 = np.array([box(0), box(10), box(20)])
DET4 = np.array([box(0.5), box(11), box(30), box(22)])
SCORES4 = np.array([0.9, 0.8, 0.7, 0.6])


def frame3() -> FrameResult:
    return FrameResult(DET4, SCORES4, GT3)


def test_hand_ious_are_what_the_tests_assume():
    b = best_iou(DET4, GT3, "3d")
    np.testing.assert_allclose(b.iou, [7 / 9, 3 / 5, 0.0, 1 / 3], atol=1e-9)
    assert b.gt_index.tolist() == [0, 1, -1, 2]
    np.testing.assert_allclose(best_iou(DET4, GT3, "bev").iou, b.iou, atol=1e-9)
    empty = best_iou(DET4, np.zeros((0, 7)))
    assert empty.iou.tolist() == [0.0] * 4 and empty.gt_index.tolist() == [-1] * 4


@pytest.mark.parametrize(
    "threshold, tp, fp, fn, p, r, f1",
    [
        (0.3, 3, 1, 0, 3 / 4, 1.0, 6 / 7),
        (0.5, 2, 2, 1, 1 / 2, 2 / 3, 4 / 7),
        (0.7, 1, 3, 2, 1 / 4, 1 / 3, 2 / 7),
        (0.8, 0, 4, 3, 0.0, 0.0, 0.0),
    ],
)
def test_three_gt_four_detections_exact_prf(threshold, tp, fp, fn, p, r, f1):
    m = match_detections(DET4, SCORES4, GT3, threshold, iou="3d")
    assert (m.tp.sum(), m.fp.sum(), m.fn) == (tp, fp, fn)
    assert not m.ignored.any()
    assert (m.tp ^ m.fp).all()  # every detection is exactly one of them
    assert precision_recall_f1(tp, fp, fn) == pytest.approx((p, r, f1))

    row = evaluate([frame3()], thresholds=[threshold], iou="3d", score_threshold=0.5).iloc[0]
    assert (row.tp, row.fp, row.fn) == (tp, fp, fn)
    assert (row.precision, row.recall, row.f1) == pytest.approx((p, r, f1))


def test_match_indices_and_best_iou_at_half():
    m = match_detections(DET4, SCORES4, GT3, 0.5)
    assert m.tp.tolist() == [True, True, False, False]
    assert m.gt_index.tolist() == [0, 1, -1, -1]
    assert m.best_gt.tolist() == [0, 1, -1, 2]  # best GT reported even when not matched
    assert m.best_iou[3] == pytest.approx(1 / 3)
    assert m.gt_matched.tolist() == [True, True, False]


def test_score_threshold_drops_low_scores():
    # at IoU 0.3 with score >= 0.65: d3 (0.6) goes, g2 becomes a miss
    row = evaluate([frame3()], thresholds=[0.3], iou="3d", score_threshold=0.65).iloc[0]
    assert (row.tp, row.fp, row.fn) == (2, 1, 1)
    assert (row.precision, row.recall) == pytest.approx((2 / 3, 2 / 3))


# Two GTs side by side across y: g0 at y = 0, g1 at y = 2.5 (gap of 0.5 m). A 4 x 4
# detection at y = 1.4 spans y in [-0.6, 3.4]: 1.6 m over g0 -> 6.4 / 17.6 = 0.3636,
# 1.9 m over g1 -> 7.6 / 16.4 = 0.4634.
GT_PAIR = np.array([box(y=0.0), box(y=2.5)])
WIDE = box(y=1.4, w=4.0)


def test_detection_over_two_gts_takes_the_higher_iou():
    m = match_detections(np.array([WIDE]), [0.9], GT_PAIR, 0.3)
    assert m.tp.tolist() == [True] and m.gt_index.tolist() == [1]
    assert m.best_iou[0] == pytest.approx(7.6 / 16.4)
    assert m.fn == 1


def test_second_detection_takes_the_gt_left_free():
    # the higher-scored detection claims g1; the next falls back to g0 (still >= 0.3)
    m = match_detections(np.array([WIDE, WIDE]), [0.4, 0.9], GT_PAIR, 0.3)
    assert m.tp.tolist() == [True, True]
    assert m.gt_index.tolist() == [0, 1]
    assert m.fn == 0
    # at 0.4 g0 (0.3636) is out of reach: the lower-scored one is a FP
    m = match_detections(np.array([WIDE, WIDE]), [0.4, 0.9], GT_PAIR, 0.4)
    assert m.tp.tolist() == [False, True] and m.fp.tolist() == [True, False]


def test_lower_score_duplicate_is_fp_even_with_higher_iou():
    dets = np.array([box(0.0), box(0.5)])  # IoU 1 and 7/9 with the one GT
    m = match_detections(dets, [0.6, 0.9], np.array([box(0.0)]), 0.5)
    assert m.tp.tolist() == [False, True]
    assert m.fp.tolist() == [True, False]
    assert m.gt_index.tolist() == [-1, 0]


def test_ignored_gt_removes_detection_from_both_counts():
    gts = np.array([box(0), box(10), box(20)])
    dets = np.array([box(0), box(10), box(10.5)])  # two on the ignored g1
    ignore = np.array([False, True, False])
    m = match_detections(dets, [0.9, 0.8, 0.7], gts, 0.5, ignore_gt=ignore)
    assert m.tp.tolist() == [True, False, False]
    assert m.ignored.tolist() == [False, True, True]  # an ignored GT absorbs any number
    assert not m.fp.any()
    assert m.gt_index.tolist() == [0, 1, 1]
    assert (m.n_gt, m.fn) == (2, 1)  # g2 missed; g1 is not a miss
    row = evaluate([FrameResult(dets, [0.9, 0.8, 0.7], gts, ignore)], [0.5], "bev").iloc[0]
    assert (row.tp, row.fp, row.fn) == (1, 0, 1)
    assert (row.precision, row.recall) == pytest.approx((1.0, 0.5))
    # without the mask the same detections give a TP and a duplicate FP on g1
    m = match_detections(dets, [0.9, 0.8, 0.7], gts, 0.5)
    assert (m.tp.sum(), m.fp.sum(), m.fn) == (2, 1, 1)


def test_valid_gt_claims_a_detection_before_an_ignored_one():
    ignore = np.array([False, True])  # g1, the better overlap, is ignored
    m = match_detections(np.array([WIDE, WIDE]), [0.9, 0.4], GT_PAIR, 0.3, ignore_gt=ignore)
    assert m.tp.tolist() == [True, False] and m.gt_index.tolist() == [0, 1]
    assert m.ignored.tolist() == [False, True]  # the duplicate falls to the ignored GT


def test_3d_and_bev_differ_with_vertical_offset():
    # same footprint, z shifted by half the height: BEV IoU 1, 3D IoU 8 / 24 = 1/3
    det, gt = np.array([box(z=1.0)]), np.array([box()])
    assert best_iou(det, gt, "3d").iou[0] == pytest.approx(1 / 3)
    assert match_detections(det, [0.9], gt, 0.5, iou="bev").tp.tolist() == [True]
    assert match_detections(det, [0.9], gt, 0.5, iou="3d").fp.tolist() == [True]
    table = evaluate([FrameResult(det, [0.9], gt)], thresholds=[0.3, 0.5])
    assert table.iou_kind.tolist() == ["3d", "3d", "bev", "bev"]
    assert table.tp.tolist() == [1, 0, 1, 1]


def test_zero_conventions_for_empty_frames():
    none = np.zeros((0, 7))
    m = match_detections(none, [], GT3, 0.5)
    assert m.tp.shape == (0,) and m.fn == 3
    row = evaluate([FrameResult(none, [], GT3)], [0.5], "3d").iloc[0]
    assert (row.precision, row.recall, row.f1, row.fn) == (0.0, 0.0, 0.0, 3)
    row = evaluate([FrameResult(DET4, SCORES4, none)], [0.5], "3d").iloc[0]
    assert (row.precision, row.recall, row.f1, row.fp) == (0.0, 0.0, 0.0, 4)
    assert average_precision([FrameResult(DET4, SCORES4, none)]) == 0.0
    assert precision_recall_f1(0, 0, 0) == (0.0, 0.0, 0.0)


def test_zero_threshold_never_pairs_disjoint_boxes():
    m = match_from_iou(np.array([[0.0, 0.2]]), [0.5], 0.0)
    assert m.tp.tolist() == [True] and m.gt_index.tolist() == [1]
    m = match_from_iou(np.array([[0.0]]), [0.5], 0.0)
    assert m.fp.tolist() == [True]


def test_counts_are_summed_over_frames_from_a_generator():
    frames = (frame3() for _ in range(3))  # iterated once
    row = evaluate(frames, [0.5], "3d").iloc[0]
    assert (row.tp, row.fp, row.fn) == (6, 6, 3)
    assert row.f1 == pytest.approx(4 / 7)


def test_bad_inputs_raise():
    with pytest.raises(ConfigError):
        evaluate([frame3()], iou="2d")
    with pytest.raises(ConfigError):
        evaluate([frame3()], thresholds=[1.5])
    with pytest.raises(ValueError):
        FrameResult(DET4, SCORES4[:3], GT3)
    with pytest.raises(ValueError):
        FrameResult(DET4[:, :6], SCORES4, GT3)


# --- average precision, R40 --------------------------------------------------------


def test_ap_perfect_ranking_is_one():
    assert ap_from_ranking([0.9, 0.8, 0.7], [True, True, True], n_gt=3) == 1.0
    # a FP ranked below every TP costs nothing
    assert ap_from_ranking([0.9, 0.8, 0.7, 0.1], [True, True, True, False], n_gt=3) == 1.0


def test_ap_half_recall_is_exactly_half():
    # recall 1/2 at precision 1: positions 1/40 .. 20/40 score 1, the rest 0
    assert ap_from_ranking([0.9], [True], n_gt=2) == 0.5


def test_ap_hand_example_interpolates_precision():
    # TP FP TP FP TP over 4 GT: (P, R) = (1, 1/4) (1/2, 1/4) (2/3, 1/2) (1/2, 1/2) (3/5, 3/4)
    # interpolated: r <= 1/4 -> 1 (10 positions), r <= 1/2 -> 2/3 (10),
    # r <= 3/4 -> 3/5 (10), r > 3/4 -> 0 (10): AP = (10 + 20/3 + 6) / 40 = 17/30
    tp = [True, False, True, False, True]
    scores = [0.9, 0.8, 0.7, 0.6, 0.5]
    assert ap_from_ranking(scores, tp, n_gt=4) == pytest.approx(17 / 30, abs=1e-12)
    # input order does not matter, only the scores do
    assert ap_from_ranking(scores[::-1], tp[::-1], n_gt=4) == pytest.approx(17 / 30, abs=1e-12)
    # 4 recall positions (1/4, 1/2, 3/4, 1): (1 + 2/3 + 3/5 + 0) / 4
    assert ap_from_ranking(scores, tp, n_gt=4, n_points=4) == pytest.approx((1 + 2 / 3 + 0.6) / 4)


def test_ap_tied_scores_are_one_operating_point():
    # a tie between a TP and a FP is precision 1/2 at recall 1, in either order
    assert ap_from_ranking([0.5, 0.5], [True, False], n_gt=1) == 0.5
    assert ap_from_ranking([0.5, 0.5], [False, True], n_gt=1) == 0.5


def test_ap_over_frames_ranks_across_frames():
    # The 17/30 ranking spread over two frames: A holds TPs 0.9 and 0.5 and FP 0.6,
    # B holds FP 0.8 and TP 0.7; b1 is never found.
    a = FrameResult(
        np.array([box(0), box(50), box(10)]), [0.9, 0.6, 0.5], np.array([box(0), box(10)])
    )
    b = FrameResult(
        np.array([box(40), box(0)]), [0.8, 0.7], np.array([box(0), box(10)])
    )
    assert average_precision([a, b], 0.7, "3d") == pytest.approx(17 / 30, abs=1e-12)
    assert average_precision([a, b], 0.5, "bev") == pytest.approx(17 / 30, abs=1e-12)


def test_ap_leaves_ignored_detections_out():
    gts = np.array([box(0), box(10)])
    dets = np.array([box(10), box(0)])  # the higher score sits on the ignored GT
    f = FrameResult(dets, [0.9, 0.8], gts, [False, True])  # g1 ignored
    assert average_precision([f], 0.7) == 1.0  # as if the 0.9 detection were not there
    f_counted = FrameResult(dets, [0.9, 0.8], gts[:1], None)  # now it is a FP
    assert average_precision([f_counted], 0.7) == 0.5


# --- Table I -----------------------------------------------------------------------


def test_table_i_layout_and_values(tmp_path):
    t = table_i([frame3()])
    assert list(t.columns) == [
        "iou_kind", "threshold", "precision", "recall", "f1", "tp", "fp", "fn", "ap_r40",
    ]
    assert len(t) == 16
    assert t.threshold.tolist()[:8] == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]
    r5 = t[(t.iou_kind == "3d") & (t.threshold == 0.5)].iloc[0]
    assert r5.f1 == pytest.approx(4 / 7)
    # AP at 0.5: TP TP FP FP over 3 GT -> recall 2/3 at precision 1: 26 of 40 positions
    assert r5.ap_r40 == pytest.approx(26 / 40)
    r7 = t[(t.iou_kind == "bev") & (t.threshold == 0.7)].iloc[0]
    assert r7.ap_r40 == pytest.approx(13 / 40)  # recall 1/3: 13 positions
    assert t.ap_r40.notna().sum() == 4  # 0.5 and 0.7, twice
    assert math.isnan(t[t.threshold == 0.1].ap_r40.iloc[0])

    csv = save_table(t, tmp_path / "table.csv")
    back = pd.read_csv(csv)
    assert back.shape == t.shape
    assert back.f1.tolist() == pytest.approx(t.f1.tolist())
    records = json.loads(save_table(t, tmp_path / "table.json").read_text())
    assert records[4]["threshold"] == 0.5 and records[0]["ap_r40"] is None
    with pytest.raises(ConfigError):
        save_table(t, tmp_path / "table.xlsx")
