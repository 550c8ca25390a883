"""Box geometry: corner order, box fits, rotated IoU against shapely, NMS, points in boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

from alwork import geometry as g
from alwork import geometry_torch as gt
from alwork.seeding import numpy_rng


def random_boxes(rng: np.random.Generator, n: int, spread: float = 2.0) -> np.ndarray:
    """Boxes [n, 7]: centres in +-spread (z in +-1), sides 0.5..5 m, any yaw."""
    return np.column_stack(
        [
            rng.uniform(-spread, spread, (n, 2)),
            rng.uniform(-1.0, 1.0, n),
            rng.uniform(0.5, 5.0, (n, 3)),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )


def shapely_iou(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference (BEV IoU, 3D IoU) of box pairs a[P, 7], b[P, 7] from shapely polygons."""
    pa = shapely.polygons(g.box_corners(a)[:, :4, :2])
    pb = shapely.polygons(g.box_corners(b)[:, :4, :2])
    inter = shapely.area(shapely.intersection(pa, pb))
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    bev = inter / (area_a + area_b - inter)
    top = np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    floor = np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    inter3 = inter * np.clip(top - floor, 0.0, None)
    vol = area_a * a[:, 5] + area_b * b[:, 5]
    return bev, inter3 / (vol - inter3)


def shift_in_frame(box: np.ndarray, du: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Boxes [P, 7] moved by (du, dv) metres in their own frame (u along heading)."""
    out = box.copy()
    c, s = np.cos(box[:, 6]), np.sin(box[:, 6])
    out[:, 0] += c * du - s * dv
    out[:, 1] += s * du + c * dv
    return out


# --- angles and corners -------------------------------------------------------------------


def test_wrap_angle_half_open_interval():
    a = np.array([math.pi, -math.pi, 3 * math.pi / 2, -3 * math.pi / 2, 7.0, -1e-20, 0.0])
    expected = [-math.pi, -math.pi, -math.pi / 2, math.pi / 2, 7.0 - 2 * math.pi, -1e-20, 0.0]
    np.testing.assert_allclose(g.wrap_angle(a), expected, atol=1e-12)
    wrapped = g.wrap_angle(numpy_rng(0, "wrap").uniform(-50, 50, 1000))
    assert np.all(wrapped >= -math.pi) and np.all(wrapped < math.pi)
    np.testing.assert_allclose(gt.wrap_angle(torch.from_numpy(a)).numpy(), expected, atol=1e-12)


def test_corner_order_axis_aligned_box():
    corners = g.box_corners(np.array([1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.0]))
    # front-left, rear-left, rear-right, front-right; bottom (z 2.5) then top (z 3.5)
    face = [[3.0, 3.0], [-1.0, 3.0], [-1.0, 1.0], [3.0, 1.0]]
    expected = [[x, y, 2.5] for x, y in face] + [[x, y, 3.5] for x, y in face]
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_corner_order_yaw_quarter_turn():
    # Heading +y: the front is at y = +2 and the box's left is -x.
    corners = g.box_corners(np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, math.pi / 2]]))
    face = [[-1.0, 2.0], [-1.0, -2.0], [1.0, -2.0], [1.0, 2.0]]
    expected = [[x, y, -0.5] for x, y in face] + [[x, y, 0.5] for x, y in face]
    assert corners.shape == (1, 8, 3)
    np.testing.assert_allclose(corners[0], expected, atol=1e-12)


def test_corners_keep_leading_dims_and_float32():
    boxes = random_boxes(numpy_rng(0, "dims"), 6).reshape(2, 3, 7).astype(np.float32)
    corners = g.box_corners(boxes)
    assert corners.shape == (2, 3, 8, 3) and corners.dtype == np.float32
    assert g.boxes_from_corners(corners).shape == (2, 3, 7)


def test_round_trip_boxes_from_corners():
    boxes = random_boxes(numpy_rng(0, "round trip"), 500, spread=50.0)
    fit = g.boxes_from_corners(g.box_corners(boxes))
    np.testing.assert_allclose(fit[:, :6], boxes[:, :6], atol=1e-9)
    np.testing.assert_allclose(g.wrap_angle(fit[:, 6] - boxes[:, 6]), 0.0, atol=1e-9)
    assert np.all(fit[:, 6] >= -math.pi) and np.all(fit[:, 6] < math.pi)


def test_noisy_corners_fit_is_close_and_least_squares():
    rng = numpy_rng(0, "noisy fit")
    boxes = random_boxes(rng, 300, spread=30.0)
    clean = g.box_corners(boxes)
    noisy = clean + rng.normal(0.0, 0.02, clean.shape)
    fit = g.boxes_from_corners(noisy)
    np.testing.assert_allclose(fit[:, :6], boxes[:, :6], atol=0.05)
    assert np.abs(g.wrap_angle(fit[:, 6] - boxes[:, 6])).max() < 0.05
    # The true box is one candidate of the model, so the fit's residual cannot exceed it.
    fit_sse = ((g.box_corners(fit) - noisy) ** 2).sum(axis=(1, 2))
    true_sse = ((clean - noisy) ** 2).sum(axis=(1, 2))
    assert np.all(fit_sse <= true_sse + 1e-12)


def test_fit_keeps_the_front_for_a_square_footprint():
    box = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 1.5, 2.5]])
    fit = g.boxes_from_corners(g.box_corners(box))
    assert abs(g.wrap_angle(fit[0, 6] - 2.5)) < 1e-9


# --- IoU ---------------------------------------------------------------------------------


def iou_cases() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Box pairs ``(a[P, 7], b[P, 7])`` of each kind, 1150 in all."""
    rng = numpy_rng(0, "iou cases")
    cases = {"general": (random_boxes(rng, 400), random_boxes(rng, 400))}
    same = random_boxes(rng, 150)
    cases["identical"] = (same, same.copy())
    # Half far apart, half just beyond the front face.
    a = random_boxes(rng, 150)
    far = a.copy()
    far[:, 0] += 20.0
    near = shift_in_frame(a, a[:, 3] + rng.uniform(0.01, 1.0, 150), np.zeros(150))
    cases["disjoint"] = (a, np.where(np.arange(150)[:, None] < 75, far, near))
    # Shared edge (shift by l along the heading) or shared corner (by l and w).
    a = random_boxes(rng, 150)
    corner = rng.random(150) < 0.5
    cases["touching"] = (a, shift_in_frame(a, a[:, 3], np.where(corner, a[:, 4], 0.0)))
    # A small box anywhere strictly inside a large one, any yaw.
    big = random_boxes(rng, 150)
    big[:, 3:5] = rng.uniform([4.0, 2.0], [6.0, 3.0], (150, 2))
    room = big[:, 3:5] / 2 - 0.6  # a small box reaches at most 0.57 m from its centre
    small = shift_in_frame(big, *(rng.uniform(-1, 1, (150, 2)) * room).T)
    small[:, 3:5] = rng.uniform(0.2, 0.8, (150, 2))
    small[:, 6] = rng.uniform(-math.pi, math.pi, 150)
    cases["nested"] = (big, small)
    a = random_boxes(rng, 150)
    turned = a.copy()
    turned[:, 6] = rng.uniform(-math.pi, math.pi, 150)
    cases["rotated"] = (a, turned)
    return cases


def test_iou_matches_shapely_on_all_kinds_of_pairs():
    cases = iou_cases()
    a = np.vstack([pair[0] for pair in cases.values()])
    b = np.vstack([pair[1] for pair in cases.values()])
    assert len(a) >= 1000
    ends = np.cumsum([len(pair[0]) for pair in cases.values()])
    kind = dict(zip(cases, (slice(e - len(p[0]), e) for e, p in zip(ends, cases.values()))))
    # Spread the pairs over a 50 m lattice: the [N, N] matrices are then diagonal.
    k = np.arange(len(a))
    offset = np.column_stack([50.0 * (k % 34), 50.0 * (k // 34) - 500.0])
    a[:, :2] += offset
    b[:, :2] += offset

    ref_bev, ref_3d = shapely_iou(a, b)
    bev, iou3 = g.iou_bev(a, b), g.iou_3d(a, b)
    assert bev.shape == (len(a), len(b)) and bev.dtype == np.float64
    np.testing.assert_allclose(np.diag(bev), ref_bev, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.diag(iou3), ref_3d, rtol=0, atol=1e-6)
    off = ~np.eye(len(a), dtype=bool)
    assert np.all(bev[off] == 0.0) and np.all(iou3[off] == 0.0)

    diag = np.diag(bev)
    assert 0.1 < np.mean(diag[kind["general"]] > 0) < 0.95  # the mix is really mixed
    np.testing.assert_allclose(diag[kind["identical"]], 1.0, atol=1e-9)
    assert np.all(diag[kind["disjoint"]] == 0.0)
    assert np.all(diag[kind["touching"]] < 1e-9)
    big, small = a[kind["nested"]], b[kind["nested"]]
    small_area = small[:, 3] * small[:, 4]
    expected = small_area / (big[:, 3] * big[:, 4])
    np.testing.assert_allclose(diag[kind["nested"]], expected, atol=1e-9)
    inter = np.diag(g.bev_intersection_area(a, b))
    np.testing.assert_allclose(inter[kind["nested"]], small_area, atol=1e-9)


def test_iou_matrix_of_a_crowd_matches_shapely():
    rng = numpy_rng(0, "crowd")
    a, b = random_boxes(rng, 60, spread=3.0), random_boxes(rng, 45, spread=3.0)
    ia, ib = np.meshgrid(np.arange(60), np.arange(45), indexing="ij")
    ref_bev, ref_3d = shapely_iou(a[ia.ravel()], b[ib.ravel()])
    np.testing.assert_allclose(g.iou_bev(a, b), ref_bev.reshape(60, 45), atol=1e-6)
    np.testing.assert_allclose(g.iou_3d(a, b), ref_3d.reshape(60, 45), atol=1e-6)


def test_iou_hand_computed():
    unit = np.array([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    moved = unit + [0.5, 0, 0, 0, 0, 0, 0]
    assert g.iou_bev(unit, moved)[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    assert g.iou_3d(unit, moved)[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    lifted = moved + [0, 0, 0.5, 0, 0, 0, 0]
    # BEV overlap 0.5 m^2, height overlap 0.5 m: 0.25 / (2 - 0.25)
    assert g.iou_3d(unit, lifted)[0, 0] == pytest.approx(1 / 7, abs=1e-12)
    # A unit square and itself turned 45 degrees: octagon 2 (sqrt 2 - 1), IoU 1 / sqrt 2.
    turned = unit + [0, 0, 0, 0, 0, 0, math.pi / 4]
    octagon = 2 * (math.sqrt(2) - 1)
    assert g.bev_intersection_area(unit, turned)[0, 0] == pytest.approx(octagon, abs=1e-12)
    assert g.iou_bev(unit, turned)[0, 0] == pytest.approx(1 / math.sqrt(2), abs=1e-12)
    # 4 x 2 box against the same box turned 90 degrees: 2 x 2 overlap, 4 / 12.
    car = np.array([[10.0, -3.0, 0.0, 4.0, 2.0, 1.5, 0.3]])
    across = car + [0, 0, 0, 0, 0, 0, math.pi / 2]
    assert g.iou_bev(car, across)[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    stacked = car + [0, 0, 1.5, 0, 0, 0, 0]  # resting on top: touching, not overlapping
    assert g.iou_bev(car, stacked)[0, 0] == pytest.approx(1.0)
    assert g.iou_3d(car, stacked)[0, 0] == 0.0


def test_iou_degenerate_and_empty_inputs():
    flat = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    assert g.iou_bev(flat, flat)[0, 0] == 0.0 and g.iou_3d(flat, flat)[0, 0] == 0.0
    assert g.iou_bev(np.zeros((0, 7)), random_boxes(numpy_rng(0, "e"), 3)).shape == (0, 3)
    assert g.iou_3d(random_boxes(numpy_rng(0, "e"), 2), np.zeros((0, 7))).shape == (2, 0)
    with pytest.raises(ValueError, match="shape"):
        g.iou_bev(np.zeros((3, 6)), np.zeros((3, 7)))


# --- NMS ---------------------------------------------------------------------------------


def test_nms_bev_hand_case():
    boxes = np.array(
        [
            [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],  # A
            [0.5, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],  # B: IoU(A, B) = 7 / 9, dropped
            [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2],  # C: IoU(A, C) = 1 / 3, kept
            [30.0, 5.0, 0.0, 4.0, 2.0, 1.5, 1.0],  # D: far away, kept
        ]
    )
    kept = g.nms_bev(boxes, np.array([0.9, 0.8, 0.7, 0.95]), 0.5)
    assert kept.dtype == np.int64
    assert kept.tolist() == [3, 0, 2]
    assert g.nms_bev(boxes, np.array([0.9, 0.8, 0.7, 0.95]), 0.8).tolist() == [3, 0, 1, 2]


def test_nms_chain_keeps_what_a_dropped_box_would_have_dropped():
    # 0 drops 1 (IoU 3/5); 1 would drop 2 (3/5) but is gone; IoU(0, 2) is only 1/3.
    boxes = torch.tensor([[0.0, 0.0, 4.0, 1.0], [1.0, 0.0, 5.0, 1.0], [2.0, 0.0, 6.0, 1.0]])
    scores = torch.tensor([0.9, 0.8, 0.7])
    assert gt.nms_aligned(boxes, scores, 0.5).tolist() == [0, 2]
    assert gt.nms_aligned(boxes, scores, 0.6).tolist() == [0, 1, 2]  # strictly greater drops
    rotated = np.array([[x, 0.5, 0.0, 4.0, 1.0, 1.0, 0.0] for x in (2.0, 3.0, 4.0)])
    assert g.nms_bev(rotated, scores.numpy(), 0.5).tolist() == [0, 2]


def reference_nms(boxes: np.ndarray, scores: np.ndarray, threshold: float) -> list[int]:
    """The textbook greedy loop, IoU in numpy float64; Python's sort is stable on ties."""
    area = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
    keep: list[int] = []
    for i in sorted(range(len(scores)), key=lambda k: -scores[k]):
        if keep:
            k = np.array(keep)
            span = np.minimum(boxes[k, 2:], boxes[i, 2:]) - np.maximum(boxes[k, :2], boxes[i, :2])
            inter = np.prod(np.clip(span, 0, None), axis=1)
            if np.any(inter / (area[k] + area[i] - inter) > threshold):
                continue
        keep.append(i)
    return keep


def aligned_boxes(rng: np.random.Generator, n: int, clustered: bool) -> np.ndarray:
    """Axis-aligned [n, 4] boxes: spread over 200 x 150, or piled on 12 objects."""
    if clustered:
        centre = rng.uniform(0, 150, (12, 2))[rng.integers(0, 12, n)] + rng.normal(0, 2.0, (n, 2))
    else:
        centre = rng.uniform(0, [200, 150], (n, 2))
    half = rng.uniform(2.0, 10.0, (n, 2))
    return np.hstack([centre - half, centre + half])


@pytest.mark.parametrize("block", [16, 1024])  # 16: many blocks, 1024: one
@pytest.mark.parametrize("clustered", [False, True])
def test_nms_aligned_matches_reference_loop(monkeypatch, block, clustered):
    monkeypatch.setattr(gt, "_NMS_BLOCK", block)
    rng = numpy_rng(0, "nms", block, clustered)
    boxes = aligned_boxes(rng, 250, clustered)
    scores = np.round(rng.random(250), 2)  # ties, to pin the order rule
    for threshold in (0.0, 0.3, 0.5, 0.7, 1.0):
        kept = gt.nms_aligned(torch.tensor(boxes), torch.tensor(scores), threshold)
        assert kept.dtype == torch.long
        assert kept.tolist() == reference_nms(boxes, scores, threshold)


def test_nms_aligned_many_proposals_matches_reference():
    rng = numpy_rng(0, "nms many")
    boxes = aligned_boxes(rng, 3000, clustered=True).astype(np.float32)
    scores = rng.random(3000).astype(np.float32)
    kept = gt.nms_aligned(torch.from_numpy(boxes), torch.from_numpy(scores), 0.7)
    assert kept.tolist() == reference_nms(boxes.astype(np.float64), scores, 0.7)


@pytest.mark.parametrize("clustered", [False, True])
@pytest.mark.parametrize("max_keep", [0, 1, 7, 40, 300, 5000])
def test_nms_max_keep_is_the_full_result_cut(clustered, max_keep):
    # The early stop must not change which boxes come first, whatever the block size it picks.
    rng = numpy_rng(0, "nms max_keep", clustered)
    boxes = torch.tensor(aligned_boxes(rng, 2000, clustered))
    scores = torch.tensor(rng.random(2000))
    full = gt.nms_aligned(boxes, scores, 0.7)
    assert gt.nms_aligned(boxes, scores, 0.7, max_keep=max_keep).tolist() == full[:max_keep].tolist()
    rotated = torch.cat((0.5 * (boxes[:, :2] + boxes[:, 2:]), torch.full((2000, 1), -1.0),
                         boxes[:, 2:] - boxes[:, :2], torch.ones((2000, 1)), scores[:, None]), dim=1)
    full_bev = gt.nms_bev(rotated, scores, 0.3)
    assert gt.nms_bev(rotated, scores, 0.3, max_keep=max_keep).tolist() == full_bev[:max_keep].tolist()


def test_nms_bev_matches_reference_loop_on_shapely_ious():
    rng = numpy_rng(0, "nms bev")
    boxes = random_boxes(rng, 150, spread=8.0)
    scores = rng.random(150)
    ia, ib = np.meshgrid(np.arange(150), np.arange(150), indexing="ij")
    iou = shapely_iou(boxes[ia.ravel()], boxes[ib.ravel()])[0].reshape(150, 150)
    for threshold in (0.1, 0.3, 0.6):
        expected: list[int] = []
        for i in np.argsort(-scores, kind="stable"):
            if not any(iou[k, i] > threshold for k in expected):
                expected.append(int(i))
        assert g.nms_bev(boxes, scores, threshold).tolist() == expected


def test_nms_edge_cases():
    empty = gt.nms_aligned(torch.zeros((0, 4)), torch.zeros(0), 0.5)
    assert empty.shape == (0,) and empty.dtype == torch.long
    assert g.nms_bev(np.zeros((0, 7)), np.zeros(0), 0.5).shape == (0,)
    with pytest.raises(ValueError, match="iou_threshold"):
        gt.nms_aligned(torch.zeros((2, 4)), torch.zeros(2), 1.5)
    with pytest.raises(ValueError, match="scores"):
        g.nms_bev(np.zeros((2, 7)), np.zeros(3), 0.5)
    with pytest.raises(ValueError, match="max_keep"):
        gt.nms_aligned(torch.zeros((2, 4)), torch.zeros(2), 0.5, max_keep=-1)


def test_iou_aligned_hand_case():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 0.0, 5.0]])
    b = torch.tensor([[1.0, 1.0, 3.0, 3.0], [2.0, 0.0, 4.0, 2.0], [0.5, 0.5, 1.5, 1.5]])
    expected = [[1 / 7, 0.0, 0.25], [0.0, 0.0, 0.0]]  # row 2: zero-area box
    torch.testing.assert_close(gt.iou_aligned(a, b), torch.tensor(expected))


# --- torch twins -------------------------------------------------------------------------


def test_torch_twins_agree_with_numpy_in_float32():
    rng = numpy_rng(0, "twins")
    a, b = random_boxes(rng, 80, spread=4.0), random_boxes(rng, 70, spread=4.0)
    ta, tb = torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32)
    corners = gt.box_corners(ta)
    assert corners.dtype == torch.float32
    np.testing.assert_allclose(corners.numpy(), g.box_corners(a), atol=1e-5)
    fit = gt.boxes_from_corners(corners).double().numpy()
    np.testing.assert_allclose(fit[:, :6], a[:, :6], atol=1e-5)
    np.testing.assert_allclose(g.wrap_angle(fit[:, 6] - a[:, 6]), 0.0, atol=1e-5)
    np.testing.assert_allclose(gt.iou_bev(ta, tb).numpy(), g.iou_bev(a, b), atol=1e-4)
    np.testing.assert_allclose(gt.iou_3d(ta, tb).numpy(), g.iou_3d(a, b), atol=1e-4)
    scores = rng.random(80)
    kept = gt.nms_bev(ta, torch.tensor(scores, dtype=torch.float32), 0.3)
    assert kept.tolist() == g.nms_bev(a, scores, 0.3).tolist()


def test_iou_bev_and_fit_are_differentiable():
    a = torch.tensor([[0.1, 0.2, 0.0, 4.0, 2.0, 1.5, 0.3]], dtype=torch.float64, requires_grad=True)
    b = torch.tensor(
        [[1.0, 0.5, 0.2, 3.5, 1.8, 1.4, -0.4], [-0.6, 0.1, 0.0, 2.0, 2.5, 1.0, 1.1]],
        dtype=torch.float64,
        requires_grad=True,
    )
    assert torch.autograd.gradcheck(gt.iou_bev, (a, b))
    assert torch.autograd.gradcheck(gt.iou_3d, (a, b))
    noise = 0.01 * torch.arange(48, dtype=torch.float64).reshape(2, 8, 3).sin()
    corners = gt.box_corners(b.detach()) + noise
    assert torch.autograd.gradcheck(gt.boxes_from_corners, (corners.requires_grad_(),))


# --- points in boxes ---------------------------------------------------------------------


def test_points_in_rotated_box():
    # Length 4 along +y (yaw 90 degrees), width 2 along x, height 2.
    box = np.array([[10.0, 5.0, 0.0, 4.0, 2.0, 2.0, math.pi / 2]])
    points = np.array(
        [
            [10.0, 6.9, 0.0],  # 1.9 m ahead: in
            [10.9, 5.0, 0.0],  # 0.9 m to the side: in
            [11.5, 5.0, 0.0],  # 1.5 m to the side: out (it would be in if yaw were 0)
            [10.0, 7.5, 0.0],  # 2.5 m ahead: out
            [10.0, 7.0, 1.0],  # on the front face and the top face: in (closed box)
            [10.0, 5.0, 1.01],  # above: out
            [9.2, 3.2, -0.9],  # near the rear-left corner (9, 3, -1): in
        ]
    )
    inside = g.points_in_boxes(points, box)
    assert inside.shape == (7, 1) and inside.dtype == bool
    assert inside[:, 0].tolist() == [True, True, False, False, True, False, True]


def test_points_in_boxes_answers_as_the_test_of_every_point_against_every_box():
    """The x-window shortcut changes no answer: against the plain test of all P x K pairs
    (the formula the function had before it), on a crowd of boxes and points scattered
    around and exactly on their faces and corners."""
    rng = np.random.default_rng(3)
    boxes = np.column_stack([rng.uniform(0, 40, 60), rng.uniform(-10, 10, 60), rng.uniform(-1, 1, 60),
                             rng.uniform(0.5, 6, (60, 3)), rng.uniform(-math.pi, math.pi, 60)])
    # And boxes turned so that a diagonal lies along x: a corner then sits at the very
    # edge of the x-window the function searches (half the diagonal from the centre).
    diagonal = np.array([[5.0, 2.0, 0.0, 4.0, 3.0, 1.5, -math.atan2(3.0, 4.0)],
                         [9.0, -3.0, 0.5, 4.4, 1.8, 1.6, math.atan2(1.8, 4.4)]])
    boxes = np.vstack([boxes, diagonal])
    scattered = np.column_stack([rng.uniform(-2, 42, 20000), rng.uniform(-12, 12, 20000), rng.uniform(-3, 3, 20000)])
    # Points on each box's corners and face centres, in the box's own frame then rotated.
    signs = np.array([[sx, sy, sz] for sx in (-1, 0, 1) for sy in (-1, 0, 1) for sz in (-1, 0, 1)], float)
    on = []
    for b in boxes:
        local = signs * (0.5 * b[3:6])
        c, s = math.cos(b[6]), math.sin(b[6])
        on.append(np.column_stack([b[0] + local[:, 0] * c - local[:, 1] * s,
                                   b[1] + local[:, 0] * s + local[:, 1] * c, b[2] + local[:, 2]]))
    points = np.vstack([scattered, *on])
    d = points[:, None, :] - boxes[None, :, :3]
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    u, v = d[..., 0] * cos + d[..., 1] * sin, d[..., 1] * cos - d[..., 0] * sin
    half = 0.5 * boxes[:, 3:6]
    every_pair = (np.abs(u) <= half[:, 0]) & (np.abs(v) <= half[:, 1]) & (np.abs(d[..., 2]) <= half[:, 2])
    got = g.points_in_boxes(points, boxes)
    assert every_pair.sum() > 1000  # the crowd overlaps: many points in several boxes
    np.testing.assert_array_equal(got, every_pair)


def test_points_in_boxes_many_boxes_and_extra_columns():
    boxes = np.array(
        [[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, math.pi / 4], [2.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]]
    )
    # The diamond (yaw 45 deg) reaches x = +-sqrt 2 on the x axis; it excludes (0.9, 0.9).
    points = np.array(
        [[1.4, 0.0, 0.0, 0.5], [0.9, 0.9, 0.0, 0.1], [1.0, 0.0, 0.0, 0.3], [3.0, 1.0, -1.0, 0.0]]
    )
    inside = g.points_in_boxes(points, boxes)
    assert inside.tolist() == [[True, True], [False, False], [True, True], [False, True]]
    assert g.points_in_boxes(np.zeros((0, 3)), boxes).shape == (0, 2)
    with pytest.raises(ValueError, match="points"):
        g.points_in_boxes(np.zeros((4, 2)), boxes)
