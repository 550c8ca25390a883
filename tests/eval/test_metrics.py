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


# --- input handling ------------------------------------------------------------------


def test_frame_result_converts_lists_to_typed_arrays():
    """Frames built from plain lists (JSON, a DataFrame column) get the documented types:
    [N, 7] float64 boxes (also when empty), float64 scores, a bool ignore mask."""
    f = FrameResult([[0, 0, 0, 4, 2, 2, 0]], [[1]], [box(0), box(10)], [0, 1])
    assert f.det_boxes.dtype == np.float64 and f.det_boxes.shape == (1, 7)
    assert f.gt_boxes.dtype == np.float64 and f.gt_boxes.shape == (2, 7)
    assert f.det_scores.dtype == np.float64 and f.det_scores.shape == (1,)
    assert f.gt_ignore.dtype == bool and f.gt_ignore.tolist() == [False, True]
    empty = FrameResult([], [], [box()])
    assert empty.det_boxes.shape == (0, 7) and empty.det_scores.shape == (0,)
    assert empty.gt_ignore.dtype == bool and empty.gt_ignore.tolist() == [False]


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: FrameResult(DET4[:, :6], SCORES4, GT3), r"^det_boxes must be \[N, 7\], got shape \(4, 6\)$"),
        (lambda: FrameResult(DET4, SCORES4, GT3[:, :6]), r"^gt_boxes must be \[N, 7\], got shape \(3, 6\)$"),
        (lambda: FrameResult(DET4, SCORES4[:3], GT3), r"^det_scores has 3 entries, expected 4$"),
        (lambda: FrameResult(DET4, SCORES4, GT3, [True]), r"^gt_ignore has 1 entries, expected 3$"),
        (lambda: best_iou(DET4[:, :6], GT3), r"^a must be \[N, 7\]"),
        (lambda: best_iou(DET4, GT3[:, :6]), r"^b must be \[N, 7\]"),
        (lambda: match_from_iou(np.zeros(3), [0.5], 0.5), r"^iou_matrix must be \[D, G\], got shape \(3,\)$"),
        (lambda: match_from_iou(np.zeros((1, 2)), [0.5, 0.4], 0.5), r"^det_scores has 2 entries, expected 1$"),
        (lambda: match_from_iou(np.zeros((1, 2)), [0.5], 0.5, [True]), r"^ignore_gt has 1 entries, expected 2$"),
        (lambda: ap_from_ranking([0.9, 0.8], [True], 1), r"^tp has 1 entries, expected 2$"),
    ],
)
def test_shape_errors_name_the_argument(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_config_errors_name_the_bad_value(tmp_path):
    with pytest.raises(ConfigError, match=r"iou kind '2d' is not one of \('3d', 'bev'\)"):
        evaluate([frame3()], iou="2d")
    with pytest.raises(ConfigError, match=r"IoU threshold 1.5 is outside \[0, 1\]"):
        evaluate([frame3()], thresholds=[1.5])
    with pytest.raises(ConfigError, match="n_points must be >= 1, got 0"):
        ap_from_ranking([0.9], [True], 1, n_points=0)
    with pytest.raises(ConfigError, match=r"written as .csv or .json, not '.xlsx'"):
        save_table(pd.DataFrame(), tmp_path / "t.xlsx")


def test_threshold_bounds_zero_and_one_are_allowed():
    table = evaluate([frame3()], thresholds=[0.0, 1.0], iou="3d")
    assert table.threshold.tolist() == [0.0, 1.0]
    assert table.tp.tolist() == [3, 0]  # at 0 every overlapping detection matches


def test_default_iou_is_3d_and_bev_is_honoured():
    det, gt = np.array([box(z=1.0)]), np.array([box()])  # BEV IoU 1, 3D IoU 1/3
    from alwork.eval.metrics import pairwise_iou

    assert pairwise_iou(det, gt)[0, 0] == pytest.approx(1 / 3)
    assert best_iou(det, gt, "bev").iou[0] == pytest.approx(1.0)
    no_gt = best_iou(det, np.zeros((0, 7)))
    assert no_gt.gt_index.dtype == np.int64


def test_match_masks_and_indices_can_index_arrays():
    """tp / fp / ignored are bool masks and gt_index an int index, as callers use them."""
    m = match_detections(DET4, SCORES4, GT3, 0.3, ignore_gt=[False, False, True])
    assert m.tp.dtype == m.fp.dtype == m.ignored.dtype == bool
    assert m.gt_index.dtype == np.int64
    assert DET4[m.ignored].tolist() == DET4[3:].tolist()  # IoU 1/3 with the ignored g2
    assert GT3[m.gt_index[m.tp]].tolist() == GT3[:2].tolist()


def test_integer_ignore_mask_is_read_as_bool():
    m = match_from_iou(np.array([[0.9, 0.0], [0.0, 0.8]]), [0.9, 0.8], 0.5, [0, 1])
    assert m.tp.tolist() == [True, False] and m.ignored.tolist() == [False, True]
    assert (m.n_gt, m.fn) == (1, 0)


def test_iou_exactly_at_the_threshold_matches():
    m = match_from_iou(np.array([[0.5]]), [0.9], 0.5)
    assert m.tp.tolist() == [True]


def test_tied_scores_match_in_input_order_even_for_long_lists():
    # 20 detections tie at 0.5, all overlapping both GTs equally, behind one FP at 0.9:
    # the first two tied ones in input order take the GTs (numpy's default sort would not).
    iou = np.full((21, 2), 0.8)
    iou[20] = 0.0
    m = match_from_iou(iou, [0.5] * 20 + [0.9], 0.5)
    assert np.flatnonzero(m.tp).tolist() == [0, 1]
    assert m.fp.sum() == 19


def test_one_of_one_is_perfect():
    assert precision_recall_f1(1, 0, 0) == (1.0, 1.0, 1.0)
    assert precision_recall_f1(0, 1, 1) == (0.0, 0.0, 0.0)


def test_ap_single_recall_position_and_integer_tp_flags():
    # one position (recall 1): the best precision reaching recall 1
    assert ap_from_ranking([0.9, 0.8, 0.7], [True, False, True], n_gt=2, n_points=1) == pytest.approx(2 / 3)
    # 0/1 flags from a CSV mean the same as booleans
    assert ap_from_ranking([0.9, 0.8, 0.7], [1, 0, 1], n_gt=2) == pytest.approx((20 + 20 * 2 / 3) / 40)
    # scores as a column vector, ranked all the same
    assert ap_from_ranking([[0.8], [0.9]], [False, True], n_gt=1) == 1.0
    # unsigned counts as scores: negating them must not wrap (0 would rank first)
    assert ap_from_ranking(np.array([0, 2, 1], dtype=np.uint8), [False, True, True], n_gt=2) == 1.0


def test_ap_is_zero_without_valid_gt_even_with_detections():
    assert ap_from_ranking([0.9, 0.8], [False, False], n_gt=0) == 0.0


def test_ap_tie_after_a_distinct_score_is_one_point():
    # TP at 0.9, then a TP and a FP tied at 0.5, 2 GT: points (P 1, R 1/2), (P 2/3, R 1).
    # AP = (20 * 1 + 20 * 2/3) / 40 = 5/6; splitting the tie (TP first) would give 1.
    assert ap_from_ranking([0.9, 0.5, 0.5], [True, True, False], n_gt=2) == pytest.approx(5 / 6)


def test_empty_frame_list_gives_zero_rows():
    row = evaluate([], [0.5], "3d").iloc[0]
    assert (row.tp, row.fp, row.fn, row.f1) == (0, 0, 0, 0.0)
    assert average_precision([]) == 0.0
    t = table_i([], thresholds=[0.5], iou="bev", ap_thresholds=[0.5])
    assert t.ap_r40.tolist() == [0.0]


def test_frames_may_be_given_as_dicts():
    frames = [dict(det_boxes=DET4, det_scores=SCORES4, gt_boxes=GT3)]
    assert evaluate(frames, [0.5], "3d").iloc[0].tp == 2


def test_score_threshold_is_inclusive():
    row = evaluate([frame3()], [0.3], "3d", score_threshold=0.6).iloc[0]
    assert (row.tp, row.fp) == (3, 1)  # the 0.6 detection stays


def test_evaluate_rows_carry_their_threshold_and_columns_even_when_empty():
    t = evaluate([frame3()], thresholds=[0.5, 0.7], iou="bev")
    assert t.threshold.tolist() == [0.5, 0.7]
    assert list(evaluate([frame3()], thresholds=[]).columns) == [
        "iou_kind", "threshold", "precision", "recall", "f1", "tp", "fp", "fn",
    ]
    assert list(table_i([frame3()], thresholds=[], ap_thresholds=[]).columns)[-1] == "ap_r40"
    # without AP thresholds the column is still numeric NaN (mean / plots work), not None
    no_ap = table_i([frame3()], thresholds=[0.5], ap_thresholds=[])
    assert no_ap.ap_r40.dtype == np.float64 and no_ap.ap_r40.isna().all()


def test_average_precision_passes_n_points():
    # recall 2/3 at precision 1: 26 of 40 positions, but 2 of 4 (1/4, 1/2)
    assert average_precision([frame3()], 0.5, n_points=4) == pytest.approx(2 / 4)


def test_table_i_ap_leaves_ignored_detections_out():
    gts = np.array([box(0), box(10)])
    f = FrameResult(np.array([box(10), box(0)]), [0.9, 0.8], gts, [False, True])
    t = table_i([f], thresholds=[0.7], iou="3d", ap_thresholds=[0.7])
    assert t.ap_r40.tolist() == [1.0]
