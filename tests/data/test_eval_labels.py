"""Which labeled boxes count, and how evaluation treats the rest (``alwork.data.samples`` and
``alwork.eval.run``): vehicle classes, the minimum LiDAR point count, the BEV grid, and
KITTI's DontCare regions, on hand-made frames and on real KITTI frame 000001."""

import numpy as np
import pytest
from test_kitti import ideal_calib

from alwork.data.bev import BevGrid
from alwork.data.dataset import KittiDataset
from alwork.eval.metrics import table_i
from alwork.eval.run import evaluate_detections, frame_results, headline, in_dontcare
from alwork.model.detector import ScoredBoxes
from alwork.data.kitti import project_to_image
from alwork.data.samples import LabelRules, load_sample, make_sample

GRID = BevGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0), resolution=0.25)
RULES = LabelRules()  # vehicles Car / Van / Truck, >= 5 points within 0.2 m


def car(x, y=0.0, l=4.0, w=1.8, h=1.5):
    return [x, y, -0.98, l, w, h, 0.0]


def points_inside(box, n):
    """``n`` points strictly inside a yaw-0 box, spread along its length."""
    x, y, z, l = box[:4]
    xs = x + np.linspace(-0.4, 0.4, n) * l
    return np.column_stack([xs, np.full(n, y), np.full(n, z), np.full(n, 0.5)])


def frame(boxes, names, points_per_box, frame_id="000042", **kw):
    pts = [points_inside(b, n) for b, n in zip(boxes, points_per_box)]
    pts = np.vstack(pts) if pts else np.zeros((0, 4))
    return make_sample(pts.astype(np.float32), np.asarray(boxes, float), names, GRID, kw.pop("rules", RULES),
                       frame_id, **kw)


def counts(samples, dets, iou_kind="3d", threshold=0.5):
    """(tp, fp, fn) over the frames; ``dets`` per frame a list of boxes, each scored 0.9."""
    detections = [ScoredBoxes(np.asarray(d, float).reshape(-1, 7), np.full(len(d), 0.9)) for d in dets]
    table = evaluate_detections(samples, detections)
    row = table[(table.iou_kind == iou_kind) & np.isclose(table.threshold, threshold)].iloc[0]
    return int(row.tp), int(row.fp), int(row.fn)


# ---- vehicle classes -----------------------------------------------------------------


def test_only_cars_vans_and_trucks_are_vehicles_the_rest_is_background():
    names = ["Car", "Pedestrian", "Van", "Cyclist", "Truck", "Tram", "Misc", "Person_sitting"]
    boxes = [car(4.0 + 3.5 * i, l=3.0) for i in range(len(names))]
    s = frame(boxes, names, [20] * len(names))
    np.testing.assert_allclose(s.boxes, np.asarray(boxes, np.float32)[[0, 2, 4]])
    assert s.ignore.tolist() == [False, False, False]
    assert s.num_points.tolist() == [20, 20, 20]
    # Detecting everything: the three vehicles are TPs, the five others FPs (not ignored).
    assert counts([s], [boxes]) == (3, 5, 0)


# ---- minimum LiDAR points ---------------------------------------------------------------


@pytest.mark.parametrize("n, ignored", [(4, True), (5, False), (6, False)])
def test_vehicles_with_fewer_than_min_points_are_ignored(n, ignored):
    s = frame([car(10.0)], ["Car"], [n])
    assert s.num_points.tolist() == [n]
    assert s.ignore.tolist() == [ignored]
    assert len(s.targets) == (0 if ignored else 1)


def test_points_count_within_the_margin_around_the_box():
    """Returns lie on the surface and range noise puts half of them just outside: the
    count uses the box grown by 0.2 m per side (0.15 m counts, 0.25 m does not)."""
    box = car(10.0)  # x in [8, 12], z in [-1.73, -0.23]
    near = [[7.85, 0.0, -0.98, 0.5], [10.0, 0.0, -0.08, 0.5]]  # 0.15 m behind, 0.15 m above
    far = [[7.75, 0.0, -0.98, 0.5], [10.0, 0.0, 0.02, 0.5]]  # 0.25 m off
    inside = points_inside(box, 3)
    s = make_sample(np.vstack([inside, near]).astype(np.float32), np.array([box]), ["Car"], GRID, RULES)
    assert s.num_points.tolist() == [5] and s.ignore.tolist() == [False]
    s = make_sample(np.vstack([inside, far]).astype(np.float32), np.array([box]), ["Car"], GRID, RULES)
    assert s.num_points.tolist() == [3] and s.ignore.tolist() == [True]
    assert make_sample(np.vstack([inside, far]).astype(np.float32), np.array([box]), ["Car"], GRID,
                       LabelRules(count_margin=0.3)).num_points.tolist() == [5]


def test_min_points_is_configurable():
    s = frame([car(10.0)], ["Car"], [5], rules=LabelRules(min_points=6))
    assert s.ignore.tolist() == [True]
    s = frame([car(10.0)], ["Car"], [0], rules=LabelRules(min_points=0))
    assert s.ignore.tolist() == [False]


def test_ignored_vehicle_is_neither_a_miss_nor_a_false_positive():
    """A sparse vehicle detected does not add a FP, and one not detected is no miss."""
    valid, sparse_found, sparse_missed = car(6.0), car(14.0), car(22.0)
    s = frame([valid, sparse_found, sparse_missed], ["Car", "Van", "Truck"], [30, 2, 1])
    assert s.ignore.tolist() == [False, True, True]
    assert counts([s], [[valid, sparse_found]]) == (1, 0, 0)
    assert counts([s], [[valid, sparse_found]], "bev", 0.7) == (1, 0, 0)
    # The sparse ones are kept as ignored boxes, not dropped: a detection there is no FP,
    # while the same detection in empty space is one.
    assert counts([s], [[valid, car(28.0, y=10.0)]]) == (1, 1, 0)


# ---- the BEV grid -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "x, y, ignored",
    [
        (31.9, 0.0, False),
        (32.0, 0.0, True),  # the grid is half-open: x < 32
        (-0.1, 0.0, True),
        (10.0, -16.0, False),  # lower edges belong to the grid
        (10.0, 16.0, True),
        (10.0, 20.0, True),
    ],
)
def test_vehicle_whose_centre_lies_outside_the_grid_is_ignored(x, y, ignored):
    s = frame([car(x, y)], ["Car"], [50])
    assert s.num_points.tolist() == [50]  # points outside the grid still count
    assert s.ignore.tolist() == [ignored]


def test_vehicle_outside_the_grid_detected_or_not_does_not_count():
    inside, outside = car(10.0), car(34.0)
    s = frame([inside, outside], ["Car", "Car"], [40, 40])
    assert counts([s], [[inside]]) == (1, 0, 0)
    assert counts([s], [[inside, outside]]) == (1, 0, 0)


def test_camera_fov_rule_ignores_vehicles_outside_the_image():
    rules = LabelRules(camera_fov_only=True)
    s = frame([car(10.0), car(20.0)], ["Car", "Car"], [40, 40], rules=rules, in_fov=np.array([True, False]))
    assert s.ignore.tolist() == [False, True]
    s = frame([car(10.0), car(20.0)], ["Car", "Car"], [40, 40], in_fov=np.array([True, False]))
    assert s.ignore.tolist() == [False, False]  # off by default


# ---- DontCare regions ------------------------------------------------------------------

# With the ideal calibration (f = 900, centre (600, 180)) this 2 m cube 10 m ahead has the
# image box [500, 80, 700, 280] (tests/data/test_kitti.py::test_project_to_image_by_hand).
CUBE = [10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]


def dontcare_frame(rects, boxes=(), names=(), points=()):
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
    return frame(list(boxes), list(names), list(points), dontcare_bbox=rects, calib=ideal_calib())


@pytest.mark.parametrize(
    "rects, dropped",
    [
        ([[500, 80, 600, 280]], True),  # exactly half of the image box: at least half counts
        ([[500, 80, 599, 280]], False),  # 99 / 200 of it
        ([[0, 0, 1241, 374]], True),
        ([[500, 80, 580, 280], [580, 80, 660, 280]], False),  # 40 % in each: per region
        ([[0, 0, 10, 10], [600, 0, 1241, 374]], True),  # any one region suffices
        ([[0, 0, 10, 10]], False),  # off to the upper left: no overlap on either axis
        ([[0, 80, 590, 280]], False),  # from the image's left edge: 90 of the 200 px
    ],
)
def test_unmatched_detection_mostly_inside_a_dontcare_region_is_dropped(rects, dropped):
    s = dontcare_frame(rects)
    mask = in_dontcare(s, np.array([CUBE]))
    assert mask.dtype == bool and mask.tolist() == [dropped]
    (result,) = frame_results([s], [ScoredBoxes(np.array([CUBE]), np.array([0.9]))])
    assert len(result.det_boxes) == (0 if dropped else 1)
    assert result.frame_id == s.frame_id
    assert counts([s], [[CUBE]]) == (0, 0 if dropped else 1, 0)


def test_detection_of_a_real_vehicle_inside_a_dontcare_region_is_kept():
    """Only detections that overlap no scored vehicle are dropped: a vehicle labeled
    inside a DontCare region is still found (TP), and a poor second detection of it
    (BEV IoU 1/7 > 0) is still a FP, not an unlabeled object."""
    v = car(10.0)
    shifted = car(13.0)  # 1 m of 4 m overlaps: IoU 1 / 7
    above = [*v[:2], v[2] + 3.0, *v[3:]]  # the same footprint 3 m higher: BEV overlap only
    s = dontcare_frame([[0, 0, 1241, 374]], [v], ["Car"], [30])
    assert in_dontcare(s, np.array([v, shifted, above])).tolist() == [True, True, True]
    assert counts([s], [[v]]) == (1, 0, 0)
    assert counts([s], [[v, shifted]]) == (1, 1, 0)
    assert counts([s], [[v, above]]) == (1, 1, 0)


def test_only_the_detections_inside_a_region_are_dropped():
    """A region over the middle of the image (u 450..750) drops the cube in front and
    nothing else: a car found 4 m to the left is a TP, a cube 4 m to the right a FP."""
    v = car(10.0, y=4.0)  # image u about 49..368
    right = [10.0, -4.0, 0.0, 2.0, 2.0, 2.0, 0.0]  # image u about 845..1100
    s = dontcare_frame([[450, 0, 750, 374]], [v], ["Car"], [30])
    assert in_dontcare(s, np.array([v, CUBE, right])).tolist() == [False, True, False]
    assert counts([s], [[v, CUBE, right]]) == (1, 1, 0)
    assert counts([s], [[CUBE, right]]) == (0, 1, 1)


def test_dontcare_share_is_exact_for_detections_a_pixel_wide():
    """A far, tiny detection (about 1.5 px) beside a region shares none of it, and one
    wholly inside a region (under a pixel) is dropped, however small."""
    tiny = [60.0, 0.0, 0.0, 0.1, 0.1, 0.1, 0.0]
    left, top, right, bottom = project_to_image(np.array([tiny]), ideal_calib())[0]
    assert right - left < 2 and bottom - top < 2
    beside = dontcare_frame([[right + 0.25, 0, 1241, 374]])
    below = dontcare_frame([[0, bottom + 0.25, 1241, 374]])
    assert in_dontcare(beside, np.array([tiny])).tolist() == [False]
    assert in_dontcare(below, np.array([tiny])).tolist() == [False]
    speck = [60.0, 0.0, 0.0, 0.03, 0.03, 0.03, 0.0]
    assert in_dontcare(dontcare_frame([[590, 170, 610, 190]]), np.array([speck])).tolist() == [True]


def test_detection_inside_dontcare_overlapping_only_an_ignored_vehicle_is_dropped():
    sparse = car(10.0)
    s = dontcare_frame([[0, 0, 1241, 374]], [sparse], ["Car"], [1])
    assert s.ignore.tolist() == [True]
    (result,) = frame_results([s], [ScoredBoxes(np.array([sparse]), np.array([0.9]))])
    assert len(result.det_boxes) == 0


def test_frame_without_dontcare_or_calibration_drops_nothing():
    s = frame([], [], [])
    mask = in_dontcare(s, np.array([CUBE]))
    assert mask.dtype == bool and mask.tolist() == [False]  # a mask: boxes[~mask] works
    assert counts([s], [[CUBE]]) == (0, 1, 0)
    assert in_dontcare(dontcare_frame([[0, 0, 1241, 374]]), np.zeros((0, 7))).shape == (0,)


# ---- real KITTI frame 000001: a Truck, a Car, a Cyclist and four DontCare regions ------


def test_real_frame_labels_and_dontcare_regions(kitti_dir):
    ds = KittiDataset(kitti_dir)
    s = load_sample(ds, "000001", BevGrid(), RULES)
    # The label file's vehicles, in order: the Truck 69.4 m ahead (beyond the default
    # 60 m grid: ignored) and the Car at 58.5 m; the Cyclist is background.
    assert len(s.boxes) == 2
    assert s.boxes[:, 0] == pytest.approx([69.71, 58.77], abs=0.01)
    assert s.ignore.tolist() == [True, False]
    assert s.num_points[1] >= 5
    wider = load_sample(ds, "000001", BevGrid(x_range=(0.0, 80.0)), RULES)
    assert wider.ignore.tolist() == [False, False]
    sparse = load_sample(ds, "000001", BevGrid(x_range=(0.0, 80.0)), LabelRules(min_points=int(s.num_points[1]) + 1))
    assert sparse.ignore.tolist() == [False, True]
    np.testing.assert_allclose(s.dontcare_bbox, [
        [503.89, 169.71, 590.61, 190.13],
        [511.35, 174.96, 527.81, 187.45],
        [532.37, 176.35, 542.68, 185.27],
        [559.62, 175.83, 575.40, 183.15],
    ])


def test_real_frame_detection_in_a_dontcare_region_is_not_a_false_positive(kitti_dir):
    """A car-sized detection 60 m ahead projects to about [535, 171, 560, 189], inside
    the first DontCare region (the distant traffic KITTI left unlabeled): dropped. The same
    box 15 m to the left is a FP; the detected Car is a TP; the ignored Truck no miss."""
    s = load_sample(KittiDataset(kitti_dir), "000001", BevGrid(), RULES)
    in_region = [60.27, 5.21, 0.0, 4.0, 1.7, 1.5, 0.0]
    open_space = [60.27, 20.21, 0.0, 4.0, 1.7, 1.5, 0.0]
    the_car = s.boxes[1]
    dets = np.array([in_region, open_space, the_car])
    assert in_dontcare(s, dets).tolist() == [True, False, False]
    assert counts([s], [dets]) == (1, 1, 0)
    s.dontcare_bbox = None  # the same frame without its DontCare regions
    assert counts([s], [dets]) == (1, 2, 0)


def test_headline_of_a_table_without_bev_rows_gives_nan_for_them():
    s = frame([car(10.0)], ["Car"], [30])
    (result,) = frame_results([s], [ScoredBoxes(np.array([car(10.0)]), np.array([0.9]))])
    h = headline(table_i([result], iou="3d"))
    assert h["f1@0.5"] == 1.0 and h["ap@0.7"] == 1.0
    assert np.isnan(h["f1_bev@0.5"]) and np.isnan(h["ap_bev@0.7"])
