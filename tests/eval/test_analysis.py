"""The paper's analyses (Sec. V) on hand-computed cases.

IoUs come from axis-aligned 4 x 2 x 2 m boxes shifted along x by dx, which overlap in
2(4 - dx) m^2 of 8 m^2 each at equal z and height: IoU = (4 - dx) / (4 + dx), so
dx = 0 -> 1, 0.5 -> 7/9, 2 -> 1/3, and 3D IoU equals BEV IoU.
"""

import math

import numpy as np
import pandas as pd
import pytest
import torch

from alwork.eval.analysis import (
    IOU_BINS,
    RECORD_COLUMNS,
    by_iou_interval,
    corner_variance_means,
    detection_records,
    detection_sigma2,
    distance_correlation_table,
    facing_side,
    markdown_table,
    occluded_corner_share,
    pearson,
    sensor_facing_corners,
    spearman,
    split_by_iou,
    trend,
)
from alwork.data.bev import BevGrid
from alwork.uncertainty.mc import McFrame, mc_predict
from alwork.model import ModelConfig
from alwork.data.samples import Sample
from alwork.model.train import build_detector


def box(x=0.0, y=0.0, z=0.0, l=4.0, w=2.0, h=2.0, yaw=0.0):
    return [x, y, z, l, w, h, yaw]


def fake_frame(boxes, mi, tv_axis, sigma2=None, index=None) -> McFrame:
    """An McFrame with values set by hand: ``mi``, ``tv_axis`` and ``sigma2`` per proposal,
    ``boxes`` per detection; detection d is proposal ``index[d]`` (default: proposal d)."""
    d, r = len(boxes), len(mi)
    t = lambda v: torch.tensor(np.asarray(v), dtype=torch.float64)  # noqa: E731
    zeros = torch.zeros(r, dtype=torch.float64)
    tv_axis_t = t(tv_axis)
    return McFrame(
        proposals=torch.zeros(r, 4), probs=torch.full((r, 1), 0.9, dtype=torch.float64),
        corners=torch.zeros(r, 1, 8, 3), p=torch.full((r,), 0.9, dtype=torch.float64),
        se=t(mi) + 0.05, mi=t(mi), tv=tv_axis_t.sum(-1), tv_axis=tv_axis_t,
        ale=zeros if sigma2 is None else t(sigma2).sum(dim=(-2, -1)),
        sigma2=None if sigma2 is None else t(sigma2), det_p=zeros + 0.8, det_se=zeros + 0.5,
        boxes=t(boxes), scores=torch.linspace(0.9, 0.6, d, dtype=torch.float64),
        det_corners=torch.zeros(d, 8, 3), index=torch.arange(d) if index is None else torch.tensor(index),
        pooled=torch.zeros(4),
    )


def sample(boxes, ignore, frame_id="000000") -> Sample:
    b = np.asarray(boxes, np.float32).reshape(-1, 7)
    return Sample(frame_id=frame_id, bev=np.zeros((6, 8, 8), np.float32), boxes=b,
                  ignore=np.asarray(ignore, bool), num_points=np.arange(10, 10 + len(b)))


# --- Pearson / Spearman ------------------------------------------------------------------


def test_pearson_of_lines_and_a_hand_example():
    x = np.array([1.0, 2.0, 3.0, 4.0])
    assert pearson(x, 2 * x + 1) == pytest.approx(1.0)
    assert pearson(x, -3 * x) == pytest.approx(-1.0)
    # dx = (-1, 0, 1), dy = (-1, 1, 0): sum dx dy = 1, sum dx^2 = sum dy^2 = 2 -> r = 1/2.
    assert pearson([1, 2, 3], [1, 3, 2]) == pytest.approx(0.5)
    # A pair with a NaN drops out, the rest is the same example.
    assert pearson([1, 2, 3, np.nan], [1, 3, 2, 5]) == pytest.approx(0.5)
    assert math.isnan(pearson([1, 2, 3], [4, 4, 4]))  # constant side: undefined
    assert math.isnan(pearson([1.0], [2.0]))
    with pytest.raises(ValueError):
        pearson([1, 2], [1, 2, 3])


def test_pearson_and_spearman_of_two_points_and_exact_lines():
    # Two pairs are enough; here sum dx^2 = 0.5, sum dy^2 = 2, so the denominator is 1.
    assert pearson([0.0, 1.0], [0.0, 2.0]) == 1.0
    assert pearson([0.0, 1.0], [2.0, 0.0]) == -1.0
    assert spearman([3.0, 7.0], [1.0, 0.5]) == -1.0
    # Collinear data whose raw quotient rounds to 1 + 2e-16 (or -1 - 2e-16) is exactly +-1.
    assert pearson([6.4, 2.7, 0.4], [0.2 * v for v in (6.4, 2.7, 0.4)]) == 1.0
    assert pearson([0.3, 1.2, 6.7], [-3.3 * v for v in (0.3, 1.2, 6.7)]) == -1.0
    with pytest.raises(ValueError, match="pearson: x has 2 values, y has 3"):
        pearson([1, 2], [1, 2, 3])
    with pytest.raises(ValueError, match="spearman: x has 3 values, y has 2"):
        spearman([1, 2, 3], [1, 2])


def test_spearman_drops_pairs_with_a_nan_on_either_side():
    # The NaN pair drops out and the hand example (ranks (1, 3, 2) -> 0.5) remains.
    # The ranks are taken after dropping: ranking the full columns would give (1, 2, 4)
    # and (1, 4, 3) here.
    assert spearman([1, 2, 3, np.nan], [10, 300, 20, 15]) == pytest.approx(0.5)
    assert spearman([1, 2, 3, 2.5], [10, 300, 20, np.nan]) == pytest.approx(0.5)
    assert math.isnan(spearman([1.0, np.nan], [np.nan, 2.0]))


def test_correlations_read_database_columns_with_nulls():
    """Score columns read from SQL come back as objects holding None where the value is
    NULL (a model without an aleatoric head): those pairs drop out like NaN ones."""
    x = pd.Series([1.0, 2.0, 3.0, None], dtype=object)
    y = pd.Series([1.0, 3.0, 2.0, 4.0], dtype=object)
    assert pearson(x, y) == pytest.approx(0.5)
    assert pearson(y, x) == pytest.approx(0.5)
    assert spearman(x, y) == pytest.approx(0.5)
    assert spearman(y, x) == pytest.approx(0.5)
    assert math.isnan(spearman(pd.Series([None, None], dtype=object), [1.0, 2.0]))
    # A column vector (a one-column frame's values) is a sample like any other.
    column = np.array([[1.0], [2.0], [3.0]])
    assert pearson(column, [1, 3, 2]) == pytest.approx(0.5) and pearson([1, 3, 2], column) == pytest.approx(0.5)
    assert spearman(column, [10, 300, 20]) == pytest.approx(0.5)
    assert spearman([10, 300, 20], column) == pytest.approx(0.5)


def test_spearman_uses_ranks():
    assert spearman([1, 2, 3, 4], [1, 4, 9, 16]) == pytest.approx(1.0)  # monotone, not linear
    assert spearman([1, 2, 3], [10, 300, 20]) == pytest.approx(0.5)  # ranks (1, 3, 2)
    # Tied ys share rank 1.5: ranks (1.5, 1.5, 3) against (1, 2, 3) -> r = 1.5 / sqrt(1.5 * 2).
    assert spearman([1, 2, 3], [5, 5, 7]) == pytest.approx(1.5 / math.sqrt(3.0))


# --- detection records and IoU intervals ----------------------------------------------------


def hand_frame():
    """GT at x = 10; detections shifted by 0, 0.5, 2 m (IoU 1, 7/9, 1/3) and one far away."""
    gt = [box(10.0), box(40.0, 5.0)]
    dets = [box(10.0), box(10.5), box(12.0), box(25.0, -3.0)]
    mi = [0.1, 0.2, 0.3, 0.4]
    tv_axis = [[0.1, 0.2, 0.3], [0.2, 0.2, 0.2], [0.0, 0.5, 0.5], [1.0, 1.0, 1.0]]
    sigma2 = np.zeros((4, 8, 3))
    sigma2[:, :, 0] = 0.01  # x: 0.08 summed over the corners
    sigma2[:, :, 2] = np.arange(1, 5)[:, None] * 0.001  # z: 0.008, 0.016, ...
    frame = fake_frame(dets, mi, tv_axis, sigma2)
    objects = [
        {"name": "Pedestrian", "box": box(10.0, 8.0), "occlusion": 0.9},
        {"name": "Car", "box": [10.004, -0.003, 0.002, 4, 2, 2, 0], "occlusion": 0.25},
        {"name": "Car", "box": box(40.0, 5.0), "occlusion": 0.0},
    ]
    return frame, sample(gt, ignore=[True, False]), objects


def test_detection_records_by_hand():
    frame, s, objects = hand_frame()
    rec = detection_records([frame], [s], [objects])
    assert list(rec.columns) == list(RECORD_COLUMNS) and len(rec) == 4
    np.testing.assert_allclose(rec.iou_3d, [1.0, 7 / 9, 1 / 3, 0.0], atol=1e-6)
    np.testing.assert_allclose(rec.iou_bev, [1.0, 7 / 9, 1 / 3, 0.0], atol=1e-6)
    # The ignored GT still counts for the IoU; the far detection matches nothing.
    assert rec.gt_index.tolist() == [0, 0, 0, -1]
    assert rec.gt_ignored.tolist()[:3] == [True, True, True] and rec.gt_ignored.isna().iloc[3]
    assert rec.gt_num_points.tolist()[:3] == [10, 10, 10]
    # Occlusion from the sim_gt object nearest the GT centre (3 mm off), not the pedestrian.
    np.testing.assert_allclose(rec.occlusion[:3], 0.25)
    assert math.isnan(rec.occlusion.iloc[3])
    np.testing.assert_allclose(rec.distance, [10.0, 10.5, 12.0, math.hypot(25.0, 3.0)])
    np.testing.assert_allclose(rec.mi, [0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(rec.tv, [0.6, 0.6, 1.0, 3.0])
    np.testing.assert_allclose(rec.tv_y, [0.2, 0.2, 0.5, 1.0])
    np.testing.assert_allclose(rec.ale_x, 0.08)
    np.testing.assert_allclose(rec.ale_y, 0.0)
    np.testing.assert_allclose(rec.ale_z, [0.008, 0.016, 0.024, 0.032])
    np.testing.assert_allclose(rec.ale, rec.ale_x + rec.ale_z)
    assert rec.frame.tolist() == ["000000"] * 4 and rec.det.tolist() == [0, 1, 2, 3]
    assert detection_sigma2([frame]).shape == (4, 8, 3)

    # Without sim_gt the occlusion is unknown; without a variance head ale is NaN.
    plain = fake_frame([box(10.0)], [0.1], [[0.1, 0.1, 0.1]])
    rec2 = detection_records([plain], [s])
    assert rec2.occlusion.isna().all() and rec2.ale.isna().all()
    assert rec2.occlusion.dtype == np.float64  # a number column, not one of None objects
    assert np.isnan(detection_sigma2([plain])).all()


def test_detection_records_take_each_detections_own_proposal():
    """Fused detection d comes from proposal ``index[d]``: its record carries that
    proposal's uncertainties, not those of the d-th proposal."""
    sigma2 = np.zeros((3, 8, 3))
    sigma2[:, :, 1] = np.array([1.0, 2.0, 3.0])[:, None] / 8  # y: 1, 2, 3 summed over corners
    frame = fake_frame([box(10.0), box(20.0)], mi=[0.1, 0.2, 0.3],
                       tv_axis=[[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.3]],
                       sigma2=sigma2, index=[2, 0])
    frame.mi.requires_grad_()  # values still attached to autograd are read all the same
    rec = detection_records([frame], [sample([box(10.0)], ignore=[False])])
    np.testing.assert_allclose(rec[["x", "y", "z", "l", "w", "h", "yaw"]], [box(10.0), box(20.0)])
    np.testing.assert_allclose(rec.distance, [10.0, 20.0])
    np.testing.assert_allclose(rec.mi, [0.3, 0.1])
    np.testing.assert_allclose(rec.se, [0.35, 0.15])
    np.testing.assert_allclose(rec.tv, [0.3, 0.1])
    np.testing.assert_allclose(rec.tv_z, [0.3, 0.0])
    np.testing.assert_allclose(rec.tv_x, [0.0, 0.1])
    np.testing.assert_allclose(rec.det_se, [0.5, 0.5])
    np.testing.assert_allclose(rec.ale, [3.0, 1.0])
    np.testing.assert_allclose(rec.ale_y, [3.0, 1.0])
    np.testing.assert_allclose(detection_sigma2([frame]), sigma2[[2, 0]])
    np.testing.assert_allclose(rec.iou_3d, [1.0, 0.0], atol=1e-6)


def test_detection_records_match_each_ground_truth_box_and_its_sim_gt_object():
    """Each detection takes its best 3D-IoU ground truth's flags and the occlusion of the
    sim_gt object within the tolerance of that box's centre."""
    gt = [box(10.0), box(30.0)]  # GT 0 ignored, GT 1 scored
    s = sample(gt, ignore=[True, False])
    # Detection 0 sits on GT 1 raised by 1 m (BEV IoU 1, 3D IoU 8 / 24), detection 1 on GT 0.
    frame = fake_frame([box(30.0, z=1.0), box(10.0)], [0.1, 0.2], [[0.0] * 3] * 2)
    objects = [{"box": [10.2, 0.0, 0.0], "occlusion": 0.1}, {"box": [30.5, 0.0, 0.0], "occlusion": 0.7}]
    rec = detection_records([frame], [s], [objects])
    np.testing.assert_allclose(rec.iou_bev, [1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(rec.iou_3d, [1 / 3, 1.0], atol=1e-6)
    assert rec.gt_index.tolist() == [1, 0]
    assert rec.gt_ignored.tolist() == [False, True]
    assert rec.gt_num_points.tolist() == [11, 10]
    # 0.2 m off: paired under the default 0.3 m; 0.5 m off: only with a 0.5 m tolerance.
    assert math.isnan(rec.occlusion[0]) and rec.occlusion[1] == pytest.approx(0.1)
    wide = detection_records([frame], [s], [objects], sim_gt_tolerance=0.5)
    np.testing.assert_allclose(wide.occlusion, [0.7, 0.1])
    # An empty object list, or no point counts, leave those columns unknown.
    s.num_points = None
    bare = detection_records([frame], [s], [[]])
    assert bare.occlusion.isna().all() and bare.gt_num_points.isna().all()
    # A frame with a single ground truth pairs it too (detection 1 now overlaps nothing).
    one = detection_records([frame], [sample([box(30.0)], ignore=[False])], [objects], sim_gt_tolerance=0.5)
    assert one.occlusion[0] == pytest.approx(0.7) and math.isnan(one.occlusion[1])


def test_detection_records_and_sigma2_across_frames_and_with_none():
    frame, s, objects = hand_frame()
    plain = fake_frame([box(10.0)], [0.1], [[0.1, 0.1, 0.1]])
    rec = detection_records([frame, plain], [s, s], [objects, None])
    assert rec.index.equals(pd.RangeIndex(5))  # one table, not two stacked indexes
    assert rec.det.tolist() == [0, 1, 2, 3, 0]
    s2 = detection_sigma2([frame, plain])
    assert s2.shape == (5, 8, 3)
    np.testing.assert_allclose(s2[:4], frame.sigma2.numpy())
    assert np.isnan(s2[4]).all()
    assert detection_sigma2([plain]).shape == (1, 8, 3)
    empty = detection_records([], [])
    assert list(empty.columns) == list(RECORD_COLUMNS) and len(empty) == 0
    assert detection_sigma2([]).shape == (0, 8, 3)
    with pytest.raises(ValueError, match="1 MC frames but 2 samples"):
        detection_records([frame], [s, s])
    with pytest.raises(ValueError, match="2 sim_gt lists but 1 samples"):
        detection_records([frame], [s], [objects, objects])


def test_by_iou_interval_means_on_a_small_frame():
    frame, s, objects = hand_frame()
    rec = detection_records([frame], [s], [objects])
    table = by_iou_interval(rec, ["mi", "tv"])
    assert len(table) == 10 and table.n.sum() == 4
    row = {r.interval: r for r in table.itertuples()}
    assert row["[0, 0.1)"].n == 1 and row["[0, 0.1)"].mi == pytest.approx(0.4)
    assert row["[0.3, 0.4)"].mi == pytest.approx(0.3)  # IoU 1/3
    assert row["[0.7, 0.8)"].mi == pytest.approx(0.2)  # IoU 7/9
    assert row["[0.9, 1]"].mi == pytest.approx(0.1) and row["[0.9, 1]"].tv == pytest.approx(0.6)
    assert table.loc[table.n == 0, "mi"].isna().all()
    assert table.centre.iloc[0] == pytest.approx(0.05)
    # MI falls in every populated interval: rho = -1; with n >= 2 no interval is left.
    assert trend(table, "mi") == pytest.approx(-1.0)
    assert math.isnan(trend(table, "mi", min_count=2))


def test_by_iou_interval_edges():
    rec = pd.DataFrame({"iou_3d": [0.0, 0.05, 0.3, 1.0, np.nan, 0.3], "v": [1.0, 3.0, 5.0, 7.0, 100.0, np.nan]})
    t = by_iou_interval(rec, "v", bins=IOU_BINS)
    # 0.3 belongs to [0.3, 0.4) (edges are left-closed), 1.0 to the closed last interval,
    # the NaN IoU to none, and the NaN value is skipped in its interval's mean.
    assert t.n.tolist() == [2, 0, 0, 2, 0, 0, 0, 0, 0, 1]
    assert t.v.iloc[0] == pytest.approx(2.0) and t.v.iloc[3] == pytest.approx(5.0)
    assert t.v.iloc[9] == pytest.approx(7.0)
    assert t.lo.iloc[3] == pytest.approx(0.3) and t.hi.iloc[3] == pytest.approx(0.4) and t.hi.iloc[9] == 1.0
    # A NULL (None) IoU or value read from a database counts like NaN.
    nulls = pd.DataFrame({"iou_3d": pd.Series([0.05, None, 0.5], dtype=object),
                          "v": pd.Series([1.0, 2.0, None], dtype=object)})
    t_null = by_iou_interval(nulls, "v")
    assert t_null.n.tolist() == [1, 0, 0, 0, 0, 1, 0, 0, 0, 0]
    assert t_null.v.iloc[0] == 1.0 and math.isnan(t_null.v.iloc[5])
    high, low = split_by_iou(pd.DataFrame({"iou_3d": pd.Series([0.05, None, 0.9], dtype=object)}))
    assert high.iou_3d.tolist() == [0.9] and low.iou_3d.tolist() == [0.05]
    # A single column may be named by a plain string, of any length.
    rec["value"] = rec["v"]
    assert by_iou_interval(rec, "value").value.iloc[0] == pytest.approx(2.0)
    # Two edges make one closed interval; fewer, repeated or 2-D edges are refused.
    whole = by_iou_interval(rec, "v", bins=(0.0, 1.0))
    assert whole.interval.tolist() == ["[0, 1]"] and whole.n.tolist() == [5]
    for bad in ((0.0, 0.5, 0.5, 1.0), (0.5,), ((0.0, 1.0), (1.0, 2.0))):
        with pytest.raises(ValueError, match="bins must be at least two increasing edges"):
            by_iou_interval(rec, "v", bins=bad)


def test_split_by_iou_is_strict():
    rec = pd.DataFrame({"iou_3d": [0.05, 0.1, 0.5, 0.8, 0.85]})
    high, low = split_by_iou(rec)
    assert high.iou_3d.tolist() == [0.85] and low.iou_3d.tolist() == [0.05]


# --- Table II -----------------------------------------------------------------------------


def test_distance_correlation_table_by_hand():
    rec = pd.DataFrame({
        "distance": [1.0, 2.0, 3.0, 4.0],
        "iou_3d": [0.9, 0.6, 0.7, 0.05],
        "tv_x": [1.0, 3.0, 2.0, 0.0], "tv_y": [3.0, 2.0, 1.0, 9.0], "tv_z": [2.0, 4.0, 6.0, 0.0],
        "ale_x": [1.0, 2.0, 3.0, 0.0], "ale_y": [1.0, 2.0, 3.0, 0.0], "ale_z": [1.0, 1.0, 1.0, 1.0],
    })
    rec["tv"] = rec.tv_x + rec.tv_y + rec.tv_z
    rec["ale"] = rec.ale_x + rec.ale_y + rec.ale_z
    t = distance_correlation_table(rec, rec, min_iou=0.5)
    assert list(t.columns) == ["x", "y", "z", "all", "n"] and t.n.tolist() == [3, 3]
    e, a = t.loc["epistemic"], t.loc["aleatoric"]
    assert e.x == pytest.approx(0.5) and e.y == pytest.approx(-1.0) and e.z == pytest.approx(1.0)
    # tv = (6, 9, 9): dx = (-1, 0, 1), dy = (-2, 1, 1) -> 3 / sqrt(2 * 6).
    assert e["all"] == pytest.approx(3.0 / math.sqrt(12.0))
    assert a.x == pytest.approx(1.0) and math.isnan(a.z)  # constant z: undefined
    assert t.index.name == "uncertainty"
    assert distance_correlation_table(rec, None, min_iou=0.6).n.tolist() == [3]  # IoU 0.6 counts
    unknown = pd.concat([rec, rec.iloc[:1].assign(iou_3d=None)], ignore_index=True).astype({"iou_3d": object})
    assert distance_correlation_table(unknown, None, min_iou=0.5).n.tolist() == [3]  # a NULL IoU does not
    # All four detections: the false positive at 4 m breaks the x line.
    full = distance_correlation_table(None, rec)
    assert list(full.index) == ["aleatoric"] and full.n.iloc[0] == 4
    assert full.loc["aleatoric", "x"] == pytest.approx(pearson([1, 2, 3, 4], [1, 2, 3, 0]))


# --- Fig. 9: facing and occluded corners ----------------------------------------------------


def test_sensor_facing_corners():
    ahead = sensor_facing_corners([box(10.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0)])
    # Rear-left 1, rear-right 2 and their top twins 5, 6 (docs/conventions.md corner order).
    assert np.flatnonzero(ahead[0]).tolist() == [1, 2, 5, 6]
    behind = sensor_facing_corners([box(-10.0)])
    assert np.flatnonzero(behind[0]).tolist() == [0, 3, 4, 7]  # the front faces the sensor
    # Behind and to the right: the front-left corner (0) is nearest, then front-right (3).
    assert np.flatnonzero(sensor_facing_corners([box(-10.0, -5.0)])[0]).tolist() == [0, 3, 4, 7]
    # Heading +y, straight ahead: the box's left side (corners 0, 1; v = -x) faces the sensor.
    turned = sensor_facing_corners([box(10.0, yaw=math.pi / 2)])
    assert np.flatnonzero(turned[0]).tolist() == [0, 1, 4, 5]
    # Off to the left at yaw 0: the rear-right corner is nearest, then rear-left.
    left = sensor_facing_corners([box(10.0, 10.0)])
    assert np.flatnonzero(left[0]).tolist() == [1, 2, 5, 6]
    assert sensor_facing_corners(np.zeros((0, 7))).shape == (0, 8)
    # Heading -y: the box's left (v) points to +x, away; its right side (2, 3) faces.
    right = box(10.0, yaw=-math.pi / 2)
    assert np.flatnonzero(sensor_facing_corners([right])[0]).tolist() == [2, 3, 6, 7]
    sides = facing_side([box(10.0), box(-10.0), box(10.0, yaw=math.pi / 2), right])
    assert sides.tolist() == ["rear", "front", "left", "right"]


def test_occluded_corner_share_on_constructed_variances():
    boxes = np.array([box(10.0), box(20.0), box(30.0)])
    facing = [1, 2, 5, 6]
    occluded = [0, 3, 4, 7]
    s = np.zeros((3, 8, 3))
    # Detection 0: facing corners 0.1 each (split over axes), occluded 0.2, 0.4, 0.3, 0.3.
    s[0, facing] = [0.05, 0.03, 0.02]
    s[0, occluded, 0] = [0.2, 0.4, 0.3, 0.3]
    # Detection 1: the reverse, facing 0.4, occluded 0.2.
    s[1, facing, 1] = 0.4
    s[1, occluded, 2] = 0.2
    s[2] = np.nan  # no variance: left out
    f, o = corner_variance_means(s[:2], boxes[:2])
    np.testing.assert_allclose(f, [0.1, 0.4])
    np.testing.assert_allclose(o, [0.3, 0.2])
    share = occluded_corner_share(s, boxes)
    assert share.n == 2
    assert share.facing == pytest.approx(0.25) and share.occluded == pytest.approx(0.25)
    assert share.share == pytest.approx(0.5)
    none = occluded_corner_share(s[2:], boxes[2:])
    assert none.n == 0 and math.isnan(none.share) and math.isnan(none.facing) and math.isnan(none.occluded)
    # One detection alone; equal means are not "occluded higher"; a single NaN corner
    # leaves its detection out.
    assert occluded_corner_share(s[:1], boxes[:1]) == (pytest.approx(0.1), pytest.approx(0.3), 1.0, 1)
    tie = np.full((1, 8, 3), 0.1)
    assert occluded_corner_share(tie, boxes[:1]).share == 0.0
    partly = s[:2].copy()
    partly[1, occluded[0], 0] = np.nan
    assert occluded_corner_share(partly, boxes[:2]) == (pytest.approx(0.1), pytest.approx(0.3), 1.0, 1)
    with pytest.raises(ValueError, match="sigma2 has 2 detections, boxes 3"):
        corner_variance_means(s[:2], boxes)


def test_markdown_table():
    df = pd.DataFrame({"a": [1], "b": [0.5], "c": [np.nan], "d": [0.00012345]})
    assert markdown_table(df) == "| a | b | c | d |\n| --- | --- | --- | --- |\n| 1 | 0.500 | n/a | 0.000123 |"


@pytest.mark.parametrize("value, text", [
    (0.0, "0.000"), (0.01, "0.010"), (0.0095, "0.0095"), (0.05, "0.050"), (12.5, "12.500"),
    (99999.0, "99999.000"), (1e5, "1e+05"), (-2e-5, "-2e-05"), (True, "True"), (np.bool_(False), "False"),
    (np.int64(7), "7"), (None, "n/a"), (pd.NA, "n/a"), (np.inf, "n/a"), ("a|b", "a\\|b"),
])
def test_markdown_cells(value, text):
    """Floats to 3 places, tiny and huge ones to 3 significant digits (variances span
    decades), missing as n/a, pipes escaped so a cell cannot split the row."""
    df = pd.DataFrame({"v": pd.Series([value], dtype=object)})
    assert markdown_table(df).splitlines()[2] == f"| {text} |"


def test_markdown_table_with_the_index():
    t = pd.DataFrame({"x": [0.5]}, index=pd.Index(["epistemic"], name="uncertainty"))
    assert markdown_table(t, index=True).splitlines() == [
        "| uncertainty | x |", "| --- | --- |", "| epistemic | 0.500 |"]
    assert markdown_table(t).splitlines()[0] == "| x |"


# --- end to end on a tiny untrained model ---------------------------------------------------


def test_detection_records_end_to_end():
    grid = BevGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0), resolution=0.25)
    cfg = ModelConfig(variant="epistemic_aleatoric", score_threshold=0.0)
    model = build_detector(cfg, grid, seed=0)
    g = torch.Generator().manual_seed(5)
    bev = torch.rand((2, *grid.shape), generator=g)
    bev = bev * (bev > 0.9)
    frames = mc_predict(model, bev, 4, seed=0, frame_keys=["a", "b"], score_threshold=0.0)
    assert frames[0].boxes.shape[0] > 0
    # Frame a's GT is its own first detection (IoU 1), plus a box no detection reaches.
    first = frames[0].boxes[0].double().numpy()
    samples = [
        sample([first, box(200.0)], ignore=[False, False], frame_id="a"),
        sample(np.zeros((0, 7)), ignore=[], frame_id="b"),
    ]
    sim = [[{"name": "Car", "box": first.tolist(), "occlusion": 0.5}], []]
    rec = detection_records(frames, samples, sim)
    n = [f.boxes.shape[0] for f in frames]
    assert list(rec.columns) == list(RECORD_COLUMNS) and len(rec) == sum(n)
    assert rec.frame.tolist() == ["a"] * n[0] + ["b"] * n[1]
    assert rec.iou_3d.iloc[0] == pytest.approx(1.0, abs=1e-4) and rec.gt_index.iloc[0] == 0
    assert rec.occlusion.iloc[0] == pytest.approx(0.5)
    assert ((rec.iou_3d >= 0) & (rec.iou_3d <= 1 + 1e-6)).all()
    assert (rec.iou_3d[n[0]:] == 0).all() and (rec.gt_index[n[0]:] == -1).all()
    # Each record carries its own proposal's uncertainty (the detections are a reordered
    # subset of the proposals), recomputed here from that proposal's raw MC passes:
    # Eq. 1-3 on the per-pass probabilities, and the population variance of the corners.
    a = frames[0]
    assert not torch.equal(a.index, torch.arange(n[0]))
    passes = a.probs[a.index].double().numpy()  # [D, N]
    h = lambda q: -q * np.log(q) - (1 - q) * np.log(1 - q)  # noqa: E731
    np.testing.assert_allclose(rec.score[: n[0]], passes.mean(1), rtol=1e-6)
    np.testing.assert_allclose(rec.se[: n[0]], h(passes.mean(1)), rtol=1e-5)
    # MI is a float32 difference of two entropies near ln 2: a few 1e-8 nats of rounding.
    np.testing.assert_allclose(rec.mi[: n[0]], h(passes.mean(1)) - h(passes).mean(1), rtol=0, atol=3e-7)
    corners = a.corners[a.index].double().numpy()  # [D, N, 8, 3]
    tv_axis = corners.var(axis=1).sum(axis=1)  # [D, 3]
    np.testing.assert_allclose(rec[["tv_x", "tv_y", "tv_z"]][: n[0]], tv_axis, rtol=1e-4, atol=1e-12)
    sig_b = frames[1].sigma2[frames[1].index].double().numpy()  # frame b's rows follow a's
    np.testing.assert_allclose(rec.ale[n[0]:], sig_b.sum(axis=(1, 2)), rtol=1e-5)
    s2 = detection_sigma2(frames)
    assert s2.shape == (sum(n), 8, 3)
    np.testing.assert_allclose(s2[n[0]:], sig_b, rtol=1e-6)
    # Fig. 9's share, counted detection by detection from the facing-corner rule.
    boxes = rec[["x", "y", "z", "l", "w", "h", "yaw"]].to_numpy()
    higher = 0
    for sigma2, facing in zip(s2, sensor_facing_corners(boxes)):
        per_corner = sigma2.sum(axis=1)
        higher += per_corner[~facing].mean() > per_corner[facing].mean()
    share = occluded_corner_share(s2, boxes)
    assert share.n == sum(n) and share.share == pytest.approx(higher / sum(n))
