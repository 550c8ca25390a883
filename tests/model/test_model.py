"""Tests of alwork.model: encodings, ROI align, the head's MC sampling, the detector end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from alwork.data.bev import BevGrid, encode_bev
from alwork.config.load import from_dict
from alwork.errors import ConfigError
from alwork.geometry_torch import box_corners, iou_3d, iou_bev
from alwork.model import Detector, Head, ModelConfig
from alwork.model.anchors import anchor_shapes, bev_envelope, grid_anchors, lift_to_3d
from alwork.model.roi_align import METHODS, roi_align
from alwork.model.targets import (
    BACKGROUND,
    FOREGROUND,
    IGNORE,
    corners_to_vector,
    decode_boxes,
    decode_corners,
    decode_deltas,
    encode_corners,
    encode_deltas,
    match,
    nearer_heading,
    sample_balanced,
    vector_to_corners,
)

GROUND_Z = -1.73
VARIANTS = ["baseline", "epistemic", "aleatoric", "epistemic_aleatoric"]
SMALL_GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), resolution=0.25)  # 64 x 64


# ---- synthetic scans: points on the visible faces of boxes standing on flat ground --------


def car(x: float, y: float, yaw: float, l: float = 3.9, w: float = 1.6, h: float = 1.56) -> list[float]:
    return [x, y, GROUND_Z + h / 2, l, w, h, yaw]


def synthetic_points(
    boxes: list[list[float]], rng: np.random.Generator, grid: BevGrid, density: float = 40.0,
    ground_points: int = 2000,
) -> np.ndarray:
    """``[P, 4]`` scan: the roof and the side faces turned to the sensor, plus flat ground."""
    parts = []
    for x, y, z, l, w, h, yaw in boxes:
        fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        ctr = np.array([x, y, z])
        faces = [  # (centre, outward normal, in-plane axes, half extents)
            (ctr + fwd * l / 2, fwd, left, up, w / 2, h / 2),
            (ctr - fwd * l / 2, -fwd, left, up, w / 2, h / 2),
            (ctr + left * w / 2, left, fwd, up, l / 2, h / 2),
            (ctr - left * w / 2, -left, fwd, up, l / 2, h / 2),
            (ctr + up * h / 2, up, fwd, left, l / 2, w / 2),
        ]
        for centre, normal, u, v, hu, hv in faces:
            if normal[2] == 0 and np.dot(normal, -centre) <= 0:  # faces away from the sensor
                continue
            k = int(density * 4 * hu * hv)
            a = rng.uniform(-hu, hu, (k, 1))
            b = rng.uniform(-hv, hv, (k, 1))
            parts.append(np.c_[centre + a * u + b * v, rng.uniform(0.3, 0.9, k)])
    parts.append(np.c_[
        rng.uniform(*grid.x_range, ground_points), rng.uniform(*grid.y_range, ground_points),
        GROUND_Z + rng.normal(0.0, 0.02, ground_points), rng.uniform(0.0, 0.3, ground_points),
    ])
    return np.concatenate(parts).astype(np.float32)


def make_bev(scenes: list[list[list[float]]], grid: BevGrid, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(np.stack([encode_bev(synthetic_points(s, rng, grid), grid) for s in scenes]))


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ---- config ---------------------------------------------------------------------------------


def test_config_defaults_and_validation():
    c = ModelConfig()
    assert c.widths == (16, 32, 64, 128)
    assert ModelConfig(width_multiplier=1.0).widths == (64, 128, 256, 512)
    assert c.total_stride == 8 and c.feature_stride == 4 and c.num_anchors == 9
    assert c.loss_weights == (1.0, 0.05, 1.0, 0.05)
    assert (ModelConfig(variant="aleatoric").aleatoric, ModelConfig(variant="aleatoric").epistemic) == (True, False)
    assert (ModelConfig(variant="epistemic").aleatoric, ModelConfig(variant="epistemic").epistemic) == (False, True)
    with pytest.raises(ConfigError, match="model.dropout"):
        ModelConfig(dropout=1.0)
    with pytest.raises(ConfigError, match="rpn_fg_iou"):
        ModelConfig(rpn_fg_iou=0.2, rpn_bg_iou=0.3)
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(ModelConfig, {"dropuot": 0.1}, "model")
    with pytest.raises(ConfigError, match="variant"):
        from_dict(ModelConfig, {"variant": "bayesian"}, "model")
    built = from_dict(ModelConfig, {"variant": "aleatoric", "anchor_sides": [2.0, 4.0]}, "model")
    assert built.anchor_sides == (2.0, 4.0) and built.num_anchors == 6


def test_grid_not_divisible_by_stride_raises_config_error():
    grid = BevGrid(x_range=(0.0, 60.0), y_range=(-24.0, 23.0), resolution=0.25)  # 240 x 188
    with pytest.raises(ConfigError, match="not divisible by the backbone's total stride 8"):
        Detector(ModelConfig(), grid)


# ---- anchors --------------------------------------------------------------------------------


def test_anchors_nine_per_pixel_in_metres():
    shapes = anchor_shapes((1.6, 3.2, 4.8), (1.0, 0.5, 2.0))
    assert shapes.shape == (9, 2)
    torch.testing.assert_close(shapes.prod(dim=1), torch.tensor([1.6, 1.6, 1.6, 3.2, 3.2, 3.2, 4.8, 4.8, 4.8]) ** 2)
    torch.testing.assert_close(shapes[4], torch.tensor([3.2 * math.sqrt(0.5), 3.2 / math.sqrt(0.5)]))
    anchors = grid_anchors((15, 12), (0.0, 60.0), (-24.0, 24.0), shapes)
    assert anchors.shape == (15 * 12 * 9, 4)
    centres = 0.5 * (anchors[:, :2] + anchors[:, 2:])
    # Pixel (i, j) = (2, 5) sits at x = 4 * 2.5, y = -24 + 4 * 5.5; its anchors share that centre.
    first = (2 * 12 + 5) * 9
    torch.testing.assert_close(centres[first : first + 9], torch.tensor([[10.0, -2.0]]).expand(9, 2))


def test_grid_anchor_iou_is_the_dense_iou_bit_for_bit():
    """The RPN's anchor IoU, computed near the boxes only, equals the dense one exactly:
    boxes inside, straddling the grid's edge, outside it, tiny and large, and none."""
    from alwork.geometry_torch import iou_aligned
    from alwork.model.anchors import grid_anchor_iou

    grid = BevGrid()
    shapes = anchor_shapes((1.6, 3.2, 4.8), (1.0, 0.5, 2.0))
    size = (60, 48)
    anchors = grid_anchors(size, grid.x_range, grid.y_range, shapes)
    g = gen(11)
    for count in (0, 1, 5, 14):
        lo = torch.rand((count, 2), generator=g) * torch.tensor([80.0, 70.0]) - torch.tensor([10.0, 35.0])
        boxes = torch.cat((lo, lo + 0.1 + torch.rand((count, 2), generator=g) * 8.0), dim=1)
        dense = iou_aligned(anchors, boxes)
        assert torch.equal(grid_anchor_iou(boxes, size, grid.x_range, grid.y_range, shapes, anchors), dense)
    assert dense.shape == (60 * 48 * 9, 14) and (dense > 0).any()


def test_lift_and_envelope():
    lifted = lift_to_3d(torch.tensor([[0.0, 0.0, 4.0, 2.0]]), (-1.73, 1.9))
    torch.testing.assert_close(lifted, torch.tensor([[2.0, 1.0, 0.085, 4.0, 2.0, 3.63, 0.0]]))
    box = torch.tensor([[10.0, 5.0, -1.0, 4.0, 2.0, 1.5, math.pi / 2]])
    torch.testing.assert_close(bev_envelope(box), torch.tensor([[9.0, 3.0, 11.0, 7.0]]))
    diag = torch.tensor([[0.0, 0.0, -1.0, 2.0, 2.0, 1.5, math.pi / 4]])
    half = math.sqrt(2.0)
    torch.testing.assert_close(bev_envelope(diag), torch.tensor([[-half, -half, half, half]]))


# ---- targets --------------------------------------------------------------------------------


def test_deltas_roundtrip():
    g = gen(1)
    anchors = torch.rand(50, 2, generator=g) * 20
    anchors = torch.cat((anchors, anchors + 1 + 3 * torch.rand(50, 2, generator=g)), dim=1)
    boxes = torch.rand(50, 2, generator=g) * 20
    boxes = torch.cat((boxes, boxes + 0.5 + 4 * torch.rand(50, 2, generator=g)), dim=1)
    d = encode_deltas(anchors, boxes)
    torch.testing.assert_close(decode_deltas(anchors, d, clip=10.0), boxes)
    assert torch.all(encode_deltas(anchors, anchors) == 0)


def test_match_thresholds_and_low_quality():
    iou = torch.tensor([[0.7, 0.1], [0.4, 0.2], [0.1, 0.25], [0.0, 0.0]])
    labels, matched = match(iou, fg_iou=0.6, bg_iou=0.3)
    assert labels.tolist() == [FOREGROUND, IGNORE, BACKGROUND, BACKGROUND]
    assert matched[0] == 0
    labels, matched = match(iou, fg_iou=0.6, bg_iou=0.3, allow_low_quality=True)
    # GT 1's best candidate (row 2, IoU 0.25) becomes foreground matched to GT 1.
    assert labels.tolist() == [FOREGROUND, IGNORE, FOREGROUND, BACKGROUND]
    assert matched[2] == 1
    labels, _ = match(torch.zeros(5, 0), 0.6, 0.3, allow_low_quality=True)
    assert labels.tolist() == [BACKGROUND] * 5


def test_sample_balanced_counts_and_determinism():
    labels = torch.tensor([FOREGROUND] * 30 + [BACKGROUND] * 300 + [IGNORE] * 5)
    pos, neg = sample_balanced(labels, 64, 0.25, gen(3))
    assert len(pos) == 16 and len(neg) == 48
    assert torch.all(labels[pos] == FOREGROUND) and torch.all(labels[neg] == BACKGROUND)
    assert len(set(neg.tolist())) == 48
    pos2, neg2 = sample_balanced(labels, 64, 0.25, gen(3))
    assert torch.equal(pos, pos2) and torch.equal(neg, neg2)
    pos, neg = sample_balanced(labels, 256, 0.5, gen(3))  # 30 < 128 positives: negatives fill
    assert len(pos) == 30 and len(neg) == 226


def test_corner_vector_layout_is_axis_major():
    corners = torch.arange(24.0).reshape(8, 3)  # corner i = (3i, 3i + 1, 3i + 2)
    v = corners_to_vector(corners)
    assert v[:8].tolist() == [3.0 * i for i in range(8)]
    assert v[8:16].tolist() == [3.0 * i + 1 for i in range(8)]
    assert torch.equal(vector_to_corners(v), corners)


def test_corner_encoding_hand_case():
    z_range = (-1.73, 1.9)
    proposal = torch.tensor([[10.0, -1.0, 14.0, 1.0]])  # 4 m x 2 m, d = sqrt(20)
    same = lift_to_3d(proposal, z_range)
    assert torch.allclose(encode_corners(same, proposal, z_range), torch.zeros(1, 24), atol=1e-6)
    # Turned by pi: the same footprint; the nearer heading is the proposal's, so v is 0 again.
    turned = same.clone()
    turned[:, 6] = math.pi
    assert torch.allclose(encode_corners(turned, proposal, z_range), torch.zeros(1, 24), atol=1e-6)
    # A car 1 m further along x, on the ground, 1.5 m tall.
    gt = torch.tensor([[13.0, 0.0, -1.73 + 0.75, 4.0, 2.0, 1.5, 0.0]])
    v = encode_corners(gt, proposal, z_range)
    d = math.sqrt(20.0)
    expected = torch.zeros(24)
    expected[:8] = 1.0 / d  # every x moves +1 m
    expected[20:] = (-1.73 + 1.5 - 1.9) / d  # top face drops from 1.9 to -0.23; bottom stays
    torch.testing.assert_close(v[0], expected)
    torch.testing.assert_close(decode_boxes(v, proposal, z_range), gt)


def test_corner_encoding_roundtrip_random():
    g = gen(7)
    n = 200
    z_range = (-1.73, 1.9)
    centre = torch.rand(n, 2, generator=g) * 40
    size = torch.stack((3 + 2 * torch.rand(n, generator=g), 1.4 + 0.6 * torch.rand(n, generator=g)), 1)
    h = 1.3 + 1.5 * torch.rand(n, generator=g)
    yaw = (torch.rand(n, generator=g) * 2 - 1) * math.pi
    gt = torch.cat((centre, (GROUND_Z + h / 2)[:, None], size, h[:, None], yaw[:, None]), dim=1)
    jitter = torch.rand(n, 4, generator=g) - 0.5
    proposals = bev_envelope(gt) + jitter
    v = encode_corners(gt, proposals, z_range)
    chosen = nearer_heading(gt, box_corners(lift_to_3d(proposals, z_range)))
    # The chosen representation is the same box (yaw or yaw + pi), so IoU with the GT is 1.
    assert torch.allclose(iou_bev(chosen.double(), gt.double()).diagonal(), torch.ones(n, dtype=torch.float64), atol=1e-6)
    torch.testing.assert_close(decode_corners(v, proposals, z_range), box_corners(chosen), atol=1e-4, rtol=0)
    decoded = decode_boxes(v, proposals, z_range)
    torch.testing.assert_close(box_corners(decoded), box_corners(chosen), atol=1e-4, rtol=0)
    # The chosen heading never puts corners farther from the proposal than the other one.
    ref = box_corners(lift_to_3d(proposals, z_range))
    other = chosen.clone()
    other[:, 6] += math.pi
    d_chosen = ((box_corners(chosen) - ref) ** 2).sum(dim=(1, 2))
    d_other = ((box_corners(other) - ref) ** 2).sum(dim=(1, 2))
    assert torch.all(d_chosen <= d_other + 1e-4)
    # Leading MC dims broadcast over the proposals.
    assert decode_corners(v.expand(5, n, 24), proposals, z_range).shape == (5, n, 8, 3)


# ---- ROI align ------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_roi_align_constant_map(method):
    feats = torch.full((2, 3, 10, 8), 2.5)
    rois = [torch.tensor([[0.0, -4.0, 20.0, 4.0], [3.0, 1.0, 5.5, 2.0]]), torch.tensor([[19.0, 3.0, 20.0, 4.0]])]
    out = roi_align(feats, rois, (0.0, 20.0), (-4.0, 4.0), output_size=7, sampling_ratio=2, method=method)
    assert out.shape == (3, 3, 7, 7)
    torch.testing.assert_close(out, torch.full((3, 3, 7, 7), 2.5))


@pytest.mark.parametrize("method", METHODS)
def test_roi_align_linear_ramps_exact(method):
    hf, wf = 10, 8  # pixels of 2 m along x (0..20) and 1 m along y (-4..4)
    rows = torch.arange(hf, dtype=torch.float32)[:, None].expand(hf, wf)
    cols = torch.arange(wf, dtype=torch.float32)[None, :].expand(hf, wf)
    feats = torch.stack((rows, cols, 3 * rows - 2 * cols + 1))[None]  # [1, 3, 10, 8]
    roi = torch.tensor([[4.0, -2.0, 12.0, 1.5]])  # inside the pixel centres: no border effects
    s = 4
    out = roi_align(feats, [roi], (0.0, 20.0), (-4.0, 4.0), output_size=s, sampling_ratio=3, method=method)
    # A bin's mean of a linear function = its value at the bin centre; in pixel units the
    # centre x maps to (x - 0) / 2 - 0.5 and y to (y + 4) / 1 - 0.5.
    bx = 4.0 + (torch.arange(s) + 0.5) * 8.0 / s
    by = -2.0 + (torch.arange(s) + 0.5) * 3.5 / s
    u = (bx / 2.0 - 0.5)[:, None].expand(s, s)
    v = (by + 4.0 - 0.5)[None, :].expand(s, s)
    torch.testing.assert_close(out[0, 0], u)
    torch.testing.assert_close(out[0, 1], v)
    torch.testing.assert_close(out[0, 2], 3 * u - 2 * v + 1)


@pytest.mark.parametrize("method", METHODS)
def test_roi_align_per_frame_and_empty(method):
    feats = torch.stack((torch.zeros(1, 4, 4), torch.ones(1, 4, 4)))  # frame b holds value b
    rois = [torch.zeros(0, 4), torch.tensor([[1.0, 1.0, 3.0, 3.0]] * 2)]
    out = roi_align(feats, rois, (0.0, 4.0), (0.0, 4.0), 2, 2, method=method)
    assert out.shape == (2, 1, 2, 2) and torch.all(out == 1)


def test_roi_align_gather_equals_grid_sample_values_and_gradients():
    """The gather path is a drop-in for the grid_sample one: same pooled values and the
    same gradient w.r.t. the feature map (1e-5), for ROIs inside, across and beyond the
    map's border (clamped samples), a sampling ratio of 3 and an empty frame."""
    g = torch.Generator().manual_seed(3)
    feats = torch.randn(3, 5, 12, 10, generator=g, dtype=torch.float64).float()
    x_range, y_range = (0.0, 24.0), (-5.0, 5.0)

    def random_rois(n: int) -> torch.Tensor:
        centre = torch.rand(n, 2, generator=g) * torch.tensor([30.0, 14.0]) + torch.tensor([-3.0, -7.0])
        size = torch.rand(n, 2, generator=g) * torch.tensor([8.0, 4.0]) + 0.1
        return torch.cat((centre - size / 2, centre + size / 2), dim=1)

    border = torch.tensor([
        [0.0, -5.0, 24.0, 5.0],     # the whole map
        [23.5, 4.6, 24.0, 5.0],     # inside the last half pixel: clamped samples only
        [-2.0, -6.0, 1.0, -4.0],    # sticks out of the lower corner
        [22.0, -1.0, 26.0, 6.0],    # sticks out of the upper edges
    ])
    rois = [torch.cat((border, random_rois(20))), torch.zeros(0, 4), random_rois(7)]
    grad_out = torch.randn(31, 5, 7, 7, generator=g)
    pooled, grads = {}, {}
    for method in METHODS:
        f = feats.clone().requires_grad_(True)
        pooled[method] = roi_align(f, rois, x_range, y_range, 7, 3, method=method)
        (grads[method],) = torch.autograd.grad(pooled[method], f, grad_out)
    assert pooled["gather"].shape == (31, 5, 7, 7)
    torch.testing.assert_close(pooled["gather"], pooled["grid_sample"], atol=1e-5, rtol=0)
    torch.testing.assert_close(grads["gather"], grads["grid_sample"], atol=1e-5, rtol=1e-5)
    assert grads["gather"].abs().sum() > 0


def test_roi_align_unknown_method_and_config():
    """A misspelt method fails loudly, in the function and in the model config."""
    with pytest.raises(ValueError, match="unknown method"):
        roi_align(torch.zeros(1, 1, 4, 4), [torch.zeros(1, 4)], (0.0, 4.0), (0.0, 4.0), 2, 2, method="nearest")
    with pytest.raises(ConfigError, match="model.roi_align"):
        ModelConfig(roi_align="nearest")


# ---- head -----------------------------------------------------------------------------------


def make_head(p: float, aleatoric: bool = True) -> Head:
    torch.manual_seed(0)  # parameter init only
    return Head(in_features=3 * 2 * 2, width=32, dropout=p, aleatoric=aleatoric, log_var_clamp=(-10.0, 10.0))


def test_head_sample_without_dropout_gives_identical_passes():
    head = make_head(0.0).eval()
    h1 = head.embed(torch.randn(6, 3, 2, 2, generator=gen(1)))
    cls, off, lv = head.sample(h1, n=5, generator=gen(2))
    assert cls.shape == (5, 6, 2) and off.shape == (5, 6, 24) and lv.shape == (5, 6, 24)
    for x in (cls, off, lv):
        assert torch.equal(x, x[:1].expand_as(x))
    ref = head(h1)
    torch.testing.assert_close(cls[0], ref[0])
    torch.testing.assert_close(off[0], ref[1])


def test_head_sample_equals_naive_passes_with_the_same_masks():
    p = 0.5
    head = make_head(p).eval()
    x = torch.randn(7, 3, 2, 2, generator=gen(1))
    h1 = head.embed(x)
    n = 4
    masks = head.draw_masks((n, 7, 32), gen(5), h1.device)
    assert 0.3 < masks[0].mean() < 0.7
    cls, off, lv = head.sample(h1, masks=masks)
    scale = 1.0 / (1.0 - p)
    relu = torch.relu
    for i in range(n):
        # The textbook pass: flatten -> fc1 -> ReLU -> drop -> fc2 -> ReLU -> drop -> fc3 -> ReLU -> drop.
        a = relu(head.fc1(x.flatten(1))) * masks[0][i] * scale
        a = relu(head.fc2(a)) * masks[1][i] * scale
        a = relu(head.fc3(a)) * masks[2][i] * scale
        torch.testing.assert_close(cls[i], head.cls(a), atol=1e-5, rtol=0)
        torch.testing.assert_close(off[i], head.reg(a), atol=1e-5, rtol=0)
        torch.testing.assert_close(lv[i], head.log_var(a).clamp(-10, 10), atol=1e-5, rtol=0)
        one = head(h1, masks=tuple(m[i] for m in masks))
        torch.testing.assert_close(cls[i], one[0], atol=1e-5, rtol=0)
    # Different masks give different passes; the same generator seed gives the same ones.
    assert not torch.allclose(cls[0], cls[1])
    again = head.sample(h1, n=n, generator=gen(5))
    torch.testing.assert_close(again[0], cls)


def test_pruned_passes_equal_the_dense_ones_for_shared_masks():
    """Computing each pass on its kept units only is the same function as the masked dense
    pass: a dropped unit contributes zero either way."""
    head = make_head(0.5).eval()
    h1 = head.embed(torch.randn(9, 3, 2, 2, generator=gen(2)))
    masks = head.draw_masks((6, 1, 32), gen(7), h1.device)
    with torch.no_grad():
        dense = head.sample(h1, masks=masks, pruned=False)
        pruned = head.sample(h1, masks=masks, pruned=True)
        auto = head.sample(h1, masks=masks)  # the CPU default
    for d, p, a in zip(dense, pruned, auto):
        assert p.shape == d.shape == (6, 9, d.shape[-1])
        torch.testing.assert_close(p, d, atol=1e-5, rtol=0)
        torch.testing.assert_close(a, p, atol=0, rtol=0)
    with pytest.raises(ValueError, match="shared by every row"):
        head.sample(h1, masks=head.draw_masks((6, 9, 32), gen(7), h1.device), pruned=True)


def test_pruned_passes_handle_a_layer_that_keeps_no_unit_or_every_unit():
    """Pass 0 drops every unit of fc2's output: fc3 sees only zeros, so its output is
    ReLU(b3) scaled, whatever h1; pass 1 keeps everything: the deterministic layers with
    every activation doubled at p = 0.5 (the inverted-dropout scale)."""
    head = make_head(0.5).eval()
    h1 = head.embed(torch.randn(5, 3, 2, 2, generator=gen(3)))
    ones = torch.ones(2, 1, 32)
    drop_fc2 = ones.clone()
    drop_fc2[0] = 0.0
    masks = (ones, drop_fc2, ones)
    with torch.no_grad():
        cls, offsets, log_var = head.sample(h1, masks=masks, pruned=True)
        dense = head.sample(h1, masks=masks, pruned=False)
        x3 = 2.0 * torch.relu(head.fc3.bias).expand(5, 32)  # pass 0 after fc3
        torch.testing.assert_close(cls[0], head.cls(x3))
        x = 2.0 * h1
        x = 2.0 * torch.relu(head.fc2(x))
        x = 2.0 * torch.relu(head.fc3(x))
        torch.testing.assert_close(offsets[1], head.reg(x))
        torch.testing.assert_close(log_var[1], head.log_var(x).clamp(-10, 10))
    for d, p in zip(dense, (cls, offsets, log_var)):
        torch.testing.assert_close(p, d, atol=1e-5, rtol=0)


def test_head_train_mode_dropout_needs_generator_and_is_reproducible():
    head = make_head(0.5, aleatoric=False).train()
    h1 = head.embed(torch.randn(5, 3, 2, 2, generator=gen(1)))
    with pytest.raises(ValueError, match="Generator"):
        head(h1)
    a = head(h1, generator=gen(9))
    b = head(h1, generator=gen(9))
    assert a[2] is None
    torch.testing.assert_close(a[0], b[0])
    assert not torch.allclose(a[0], head.eval()(h1)[0])


# ---- detector -------------------------------------------------------------------------------


def test_rpn_flattening_matches_anchor_order():
    det = Detector(ModelConfig(), SMALL_GRID)
    feats = torch.randn(1, 128, 16, 16, generator=gen(0))
    logits, deltas = det.rpn(feats)
    x = torch.relu(det.rpn.conv(feats))
    obj = det.rpn.objectness(x)  # [1, A, Hf, Wf]
    dl = det.rpn.deltas(x)  # [1, 4A, Hf, Wf]
    i, j, a = 5, 11, 7
    idx = (i * 16 + j) * 9 + a
    torch.testing.assert_close(logits[0, idx], obj[0, a, i, j])
    torch.testing.assert_close(deltas[0, idx], dl[0, 4 * a : 4 * a + 4, i, j])
    # ...and that anchor sits on pixel (i, j): centre (x_min + (i + 0.5) * 1 m, y_min + (j + 0.5) * 1 m).
    centre = 0.5 * (det.anchors[idx, :2] + det.anchors[idx, 2:])
    torch.testing.assert_close(centre, torch.tensor([5.5, -8.0 + 11.5]))


@pytest.mark.parametrize("variant", VARIANTS)
def test_detector_shapes_per_variant(variant):
    cfg = ModelConfig(variant=variant, score_threshold=0.0, rpn_post_nms_top_n_test=20, max_detections=7)
    det = Detector(cfg, SMALL_GRID)
    assert det.anchors.shape == (16 * 16 * 9, 4)
    scenes = [[car(6.0, 2.0, 0.3)], [car(10.0, -3.0, -1.2), car(4.0, 4.0, 2.0)]]
    bev = make_bev(scenes, SMALL_GRID)
    targets = [torch.tensor(s) for s in scenes]

    det.train()
    loss = det(bev, targets, generator=gen(0))
    assert set(loss) == {"rpn_cls", "rpn_reg", "head_cls", "head_reg", "total"}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in loss.values())
    g1, g2, g3, g4 = cfg.loss_weights
    expected = g1 * loss["rpn_cls"] + g2 * loss["rpn_reg"] + g3 * loss["head_cls"] + g4 * loss["head_reg"]
    torch.testing.assert_close(loss["total"], expected)
    loss["total"].backward()
    assert det.head.fc1.weight.grad is not None and det.backbone.stem[0][0].weight.grad is not None

    det.eval()
    with torch.no_grad():
        out = det(bev)
    assert len(out) == 2
    for frame in out:
        d = frame.boxes.shape[0]
        assert 1 <= d <= 7
        assert frame.boxes.shape == (d, 7) and frame.scores.shape == (d,)
        assert frame.corners.shape == (d, 8, 3) and frame.diag.shape == (d,)
        assert frame.proposals.shape[1] == 4 and frame.proposals.shape[0] <= 20
        assert (frame.log_var is not None) == cfg.aleatoric
        if cfg.aleatoric:
            assert frame.log_var.shape == (d, 24)
        assert torch.all(frame.scores[:-1] >= frame.scores[1:])


def test_features_then_head_reproduce_forward_and_sample():
    det = Detector(ModelConfig(variant="epistemic_aleatoric", score_threshold=0.0), SMALL_GRID).eval()
    bev = make_bev([[car(6.0, 2.0, 0.3)], [car(10.0, -3.0, -1.2)]], SMALL_GRID)
    with torch.no_grad():
        out = det(bev)
        f = det.features(bev)
        cls, off, lv = det.head(f.h1)
        r = sum(f.counts)
        assert f.h1.shape == (r, 512) and f.feature_map.shape == (2, 128, 16, 16)
        assert [p.shape[0] for p in f.proposals] == f.counts
        probs = torch.softmax(cls, -1)[:, 1]
        again = det.postprocess(f.proposals[1], probs.split(f.counts)[1], off.split(f.counts)[1], lv.split(f.counts)[1])
        for key in ("boxes", "scores", "corners", "log_var"):
            torch.testing.assert_close(getattr(again, key), getattr(out[1], key))
        strict = det.postprocess(f.proposals[1], probs.split(f.counts)[1], off.split(f.counts)[1], score_threshold=1.1)
        assert strict.boxes.shape == (0, 7) and strict.log_var is None
        # forward's override reaches postprocess: nothing reaches probability 1.1
        assert [o.boxes.shape[0] for o in det(bev, score_threshold=1.1)] == [0, 0]
        mc = det.head.sample(f.h1, n=6, generator=gen(0))
        assert mc[0].shape == (6, r, 2) and mc[1].shape == (6, r, 24) and mc[2].shape == (6, r, 24)
        corners = det.decode_corners(mc[1].split(f.counts, dim=1)[0], f.proposals[0])
        assert corners.shape == (6, f.counts[0], 8, 3)


def test_channels_last_is_the_same_detector_in_another_layout(tmp_path):
    """model.channels_last changes where values sit in memory, not what they are: the same
    weights give the same losses, gradients and detections, and the layout survives a
    state-dict round trip."""
    scenes = [[car(6.0, 2.0, 0.3)], [car(10.0, -3.0, -1.2), car(4.0, -5.0, 0.1)]]
    bev = make_bev(scenes, SMALL_GRID)
    targets = [torch.tensor(s, dtype=torch.float32) for s in scenes]
    torch.manual_seed(0)
    plain = Detector(ModelConfig(variant="aleatoric", score_threshold=0.0), SMALL_GRID)
    fast = Detector(ModelConfig(variant="aleatoric", score_threshold=0.0, channels_last=True), SMALL_GRID)
    fast.load_state_dict(plain.state_dict())
    weight = fast.backbone.stem[0][0].weight
    assert weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous()
    loss = {name: det.train()(bev, targets, generator=gen(3)) for name, det in (("plain", plain), ("fast", fast))}
    for key in loss["plain"]:
        torch.testing.assert_close(loss["fast"][key], loss["plain"][key], atol=1e-5, rtol=1e-5)
    for det in (plain, fast):
        det.zero_grad()
    loss["plain"]["total"].backward()
    loss["fast"]["total"].backward()
    for (name, p), q in zip(plain.named_parameters(), fast.parameters()):
        torch.testing.assert_close(q.grad, p.grad, atol=1e-4, rtol=1e-4, msg=name)
    with torch.no_grad():
        out = {name: det.eval()(bev) for name, det in (("plain", plain), ("fast", fast))}
    for a, b in zip(out["plain"], out["fast"]):
        torch.testing.assert_close(b.scores, a.scores, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(b.boxes, a.boxes, atol=1e-4, rtol=1e-4)
    torch.save(fast.state_dict(), tmp_path / "w.pt")
    again = Detector(fast.config, SMALL_GRID)
    again.load_state_dict(torch.load(tmp_path / "w.pt"))
    assert again.backbone.stem[0][0].weight.is_contiguous(memory_format=torch.channels_last)


def test_frame_without_vehicles_and_empty_bev_train_finite():
    det = Detector(ModelConfig(variant="epistemic_aleatoric"), SMALL_GRID).train()
    bev = torch.cat((make_bev([[]], SMALL_GRID), torch.zeros(1, *SMALL_GRID.shape)))
    loss = det(bev, [torch.zeros(0, 7), torch.zeros(0, 7)], generator=gen(0))
    assert all(torch.isfinite(v) for v in loss.values())
    assert loss["rpn_reg"].item() == 0.0 and loss["head_reg"].item() == 0.0
    loss["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in det.parameters() if p.grad is not None)
    det.eval()
    with torch.no_grad():
        out = det(torch.zeros(1, *SMALL_GRID.shape))
    assert out[0].boxes.shape[1] == 7


def test_no_surviving_proposals_gives_empty_detections_and_trains_on_gt():
    # Every decoded proposal is under the minimum size: eval finds nothing, training still
    # learns from the GT envelopes that join the proposals.
    det = Detector(ModelConfig(variant="aleatoric", rpn_min_size=100.0), SMALL_GRID).eval()
    with torch.no_grad():
        out = det(torch.zeros(2, *SMALL_GRID.shape))
    assert out[0].proposals.shape == (0, 4) and out[0].boxes.shape == (0, 7)
    assert out[0].log_var.shape == (0, 24)
    det.train()
    loss = det(torch.zeros(2, *SMALL_GRID.shape), [torch.zeros(0, 7), torch.tensor([car(5.0, 0.0, 0.0)])], generator=gen(0))
    assert all(torch.isfinite(v) for v in loss.values()) and loss["head_reg"].item() != 0.0


def test_detector_input_checks():
    det = Detector(ModelConfig(), SMALL_GRID).train()
    bev = torch.zeros(1, *SMALL_GRID.shape)
    with pytest.raises(ValueError, match="Generator"):
        det(bev, [torch.zeros(0, 7)])
    with pytest.raises(ValueError, match="expected BEV"):
        det(torch.zeros(1, 6, 64, 60), [torch.zeros(0, 7)], generator=gen(0))


# ---- overfitting a handful of frames -----------------------------------------------------


OVERFIT_SCENES = [
    [car(5.0, 3.0, 0.2), car(12.0, -4.0, 1.2)],
    [car(6.0, -3.0, 3.0), car(11.0, 3.0, -0.6), car(13.5, -4.5, 2.2)],
]


@pytest.fixture
def one_thread():
    """Training loops run on one intra-op thread: on a shared 2-core machine, two spinning
    OpenMP threads per process stall each other (10x slower steps under load)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# Fewer candidates, a narrower head and 4 x 4 ROI bins than the paper's: the same parts,
# a third of the time per step.
FAST_FIT = {"head_batch_size": 32, "rpn_batch_size": 64, "rpn_pre_nms_top_n_train": 200,
            "rpn_post_nms_top_n_train": 30, "fc_width": 128, "roi_size": 4}


def overfit(
    cfg: ModelConfig, steps: int, scenes: list = OVERFIT_SCENES, lr: float = 1e-3
) -> tuple[list[dict[str, float]], Detector, torch.Tensor, list[torch.Tensor]]:
    """Adam on all of ``scenes`` per step; the loss dict of every step."""
    torch.manual_seed(0)  # parameter init only
    det = Detector(cfg, SMALL_GRID)
    bev = make_bev(scenes, SMALL_GRID)
    targets = [torch.tensor(s) for s in scenes]
    opt = torch.optim.Adam(det.parameters(), lr=lr)
    g = gen(0)
    history = []
    det.train()
    for _ in range(steps):
        loss = det(bev, targets, generator=g)
        opt.zero_grad()
        loss["total"].backward()
        opt.step()
        history.append({k: v.item() for k, v in loss.items()})
    return history, det.eval(), bev, targets


def total(history: list[dict[str, float]]) -> np.ndarray:
    return np.array([h["total"] for h in history])


def assert_detects(
    det: Detector, bev: torch.Tensor, targets: list[torch.Tensor], min_bev_share: float, min_3d_share: float
) -> None:
    """At least these shares of the vehicles have a detection at BEV / 3D IoU >= 0.5."""
    with torch.no_grad():
        out = det(bev)
    hits_bev = hits_3d = total = 0
    for frame, gt in zip(out, targets):
        assert frame.boxes.shape[0] >= 1
        hits_bev += int((iou_bev(gt, frame.boxes).max(dim=1).values >= 0.5).sum())
        hits_3d += int((iou_3d(gt, frame.boxes).max(dim=1).values >= 0.5).sum())
        total += gt.shape[0]
    assert hits_bev >= min_bev_share * total, (hits_bev, total)
    assert hits_3d >= min_3d_share * total, (hits_3d, total)


def test_overfit_one_frame(one_thread):
    """Dropout off, one frame with two cars, 50 steps: the loss falls tenfold and both
    cars are found (the detector's parts fit together and can fit data)."""
    cfg = ModelConfig(variant="baseline", dropout=0.0, **FAST_FIT)
    history, det, bev, targets = overfit(cfg, steps=50, scenes=OVERFIT_SCENES[:1], lr=2e-3)
    loss = total(history)
    assert loss[-5:].mean() < loss[:3].mean() / 10
    assert_detects(det, bev, targets, min_bev_share=1.0, min_3d_share=0.5)


def envelope_log_var(det: Detector, bev: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """The head's lambda ``[G, 24]`` at the cars' own envelopes (one frame), the positive
    ROIs that every training step sees."""
    c = det.config
    with torch.no_grad():
        rois = roi_align(det.backbone(bev), [bev_envelope(gt)], SMALL_GRID.x_range,
                         SMALL_GRID.y_range, c.roi_size, c.roi_sampling_ratio)
        return det.head(det.head.embed(rois))[2]


def test_aleatoric_head_learns_its_log_variances(one_thread):
    """The variance head starts near lambda = 0 (sigma = 1 offset unit, far more than a
    car's residuals) and in a few steps learns lambda well below 0 at the cars: lambda =
    ln |r| minimises the aleatoric loss, whose value turns negative on the way. A head
    left out of the loss would stay at 0; a loss missing its residual term would drive
    lambda onto the clamp at -10."""
    cfg = ModelConfig(variant="aleatoric", dropout=0.0, **FAST_FIT)
    _, untrained, bev, targets = overfit(cfg, steps=0, scenes=OVERFIT_SCENES[:1])
    assert envelope_log_var(untrained, bev, targets[0]).abs().max() < 0.5
    history, det, bev, targets = overfit(cfg, steps=10, scenes=OVERFIT_SCENES[:1], lr=2e-3)
    assert history[0]["head_reg"] > 0 > history[-1]["head_reg"]
    assert -9.0 < envelope_log_var(det, bev, targets[0]).mean() < -1.0


@pytest.mark.slow
def test_overfit_a_few_frames(one_thread):
    # Dropout off: this checks that the detector's parts fit together and can fit the
    # data; the paper's dropout only slows this down (see the slow test below).
    cfg = ModelConfig(variant="baseline", dropout=0.0, head_batch_size=64,
                      rpn_pre_nms_top_n_train=500, rpn_post_nms_top_n_train=100)
    history, det, bev, targets = overfit(cfg, steps=100)
    loss = total(history)
    assert loss[-10:].mean() < loss[:3].mean() / 10
    assert_detects(det, bev, targets, min_bev_share=1.0, min_3d_share=1.0)


@pytest.mark.slow
def test_overfit_with_paper_dropout_and_aleatoric_head(one_thread):
    cfg = ModelConfig(variant="epistemic_aleatoric", head_batch_size=64,
                      rpn_pre_nms_top_n_train=500, rpn_post_nms_top_n_train=100)
    history, det, bev, targets = overfit(cfg, steps=600)
    # The aleatoric loss goes negative as the log variances fall: compare differences.
    loss = total(history)
    assert loss[-20:].mean() < loss[:3].mean() - 1.0
    assert_detects(det, bev, targets, min_bev_share=0.8, min_3d_share=0.6)
