"""Head-only MC-dropout (alwork.uncertainty.mc): the masks users get, the scores fused from them, and
their units.

The reference throughout is the textbook procedure: for frame ``b``, draw N keep-masks from
the generator ``(seed, "mc", frame_key)`` (one ``[1, F]`` mask per layer and pass, shared by
the frame's proposals), run N separate single-pass head calls, decode each pass's corners
in metres and compute the paper's scores from those N passes by hand.
"""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from alwork.data.bev import BevGrid
from alwork.uncertainty.mc import as_detections, mc_over_samples, mc_predict
from alwork.model import ModelConfig
from alwork.model.targets import proposal_diagonal
from alwork.seeding import torch_generator
from alwork.model.train import build_detector

GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), resolution=0.25)  # 64 x 64


def _model(variant: str, dropout: float = 0.5, score_threshold: float = 0.0):
    # 40 test-time proposals per frame instead of 100: the same code paths, less NMS.
    cfg = ModelConfig(variant=variant, dropout=dropout, score_threshold=score_threshold,
                      rpn_pre_nms_top_n_test=300, rpn_post_nms_top_n_test=40)
    return build_detector(cfg, GRID, seed=0).eval()


def _bev(seed: int, batch: int = 2) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    bev = torch.rand((batch, *GRID.shape), generator=g)
    return bev * (bev > 0.9)  # sparse, like a scan


def _entropy(p: torch.Tensor) -> torch.Tensor:
    return -(p * p.log() + (1 - p) * (1 - p).log())


@torch.no_grad()
def _reference(model, bev, n, seed, keys, full_passes=False):
    """Per frame: N independent single-pass head calls with the documented masks.

    ``full_passes`` recomputes the backbone, RPN and ROI features for every pass, as N
    complete forward passes of the network would.
    """
    f = model.features(bev)
    per_pass = [model.features(bev) if full_passes else f for _ in range(n)]
    width = f.h1.shape[1]
    frames = []
    for b, key in enumerate(keys):
        masks = model.head.draw_masks((n, 1, width), torch_generator(seed, "mc", key), f.h1.device)
        props = f.proposals[b]
        passes = [model.head(fi.h1.split(fi.counts)[b], masks=tuple(m[i] for m in masks))
                  for i, fi in enumerate(per_pass)]
        cls, off, lv = zip(*passes)
        probs = torch.stack([torch.softmax(c, -1)[:, 1] for c in cls], dim=1)  # [R, N]
        offsets = torch.stack(off)  # [N, R, 24]
        det_p = torch.softmax(model.head(f.h1.split(f.counts)[b])[0], -1)[:, 1]
        frames.append(SimpleNamespace(
            proposals=props, probs=probs, offsets=offsets, masks=masks,
            log_var=None if lv[0] is None else torch.stack(lv),
            corners=model.decode_corners(offsets, props).transpose(0, 1),  # [R, N, 8, 3]
            det_p=det_p, pooled=f.feature_map[b].mean(dim=(1, 2)),
        ))
    return frames


@pytest.mark.parametrize("variant", ["epistemic", "epistemic_aleatoric"])
def test_mc_predict_equals_n_complete_passes_with_the_generators_masks(variant):
    """mc_predict's passes are N full network passes, each with its own masks drawn from
    ``(seed, "mc", key)``: any other masks (e.g. one mask for all passes) would differ."""
    model = _model(variant)
    bev = _bev(1)
    n = 4
    frames = mc_predict(model, bev, n, seed=3, frame_keys=["a", "b"])
    refs = _reference(model, bev, n, seed=3, keys=["a", "b"], full_passes=True)
    for frame, ref in zip(frames, refs):
        torch.testing.assert_close(frame.proposals, ref.proposals)
        torch.testing.assert_close(frame.probs, ref.probs, atol=1e-5, rtol=0)
        torch.testing.assert_close(frame.corners, ref.corners, atol=1e-4, rtol=0)
        # The masks themselves differ from pass to pass and keep about 1 - p of the units.
        m0 = ref.masks[0][:, 0]  # [N, F]
        assert all(not torch.equal(m0[i], m0[j]) for i in range(n) for j in range(i))
        assert 0.4 < m0.mean() < 0.6


def test_dropout_makes_every_proposals_passes_disagree():
    """With p = 0.5 every proposal's passes differ, so MI > 0 and TV > 0 everywhere; a
    shared mask (or no dropout at test time) would make both exactly 0."""
    (frame,) = mc_predict(_model("epistemic"), _bev(2, batch=1), 6, seed=0)
    r = frame.proposals.shape[0]
    assert r > 10
    assert (frame.probs.std(dim=1) > 0).all()
    assert (frame.mi > 0).all() and (frame.tv > 0).all()
    assert (frame.tv_axis > 0).all()  # x, y and z corners all move


def test_zero_dropout_gives_identical_passes_and_zero_epistemic_scores():
    """p = 0: every keep-mask is 1, the N passes are the deterministic pass."""
    (frame,) = mc_predict(_model("epistemic", dropout=0.0), _bev(2, batch=1), 8, seed=0)
    assert torch.equal(frame.probs, frame.probs[:, :1].expand_as(frame.probs))
    assert torch.equal(frame.corners, frame.corners[:, :1].expand_as(frame.corners))
    # Only the rounding of a mean of 8 equal numbers remains (TV is ~0.05 m^2 at p = 0.5).
    assert frame.mi.abs().max() < 1e-6 and frame.tv.abs().max() < 1e-9
    torch.testing.assert_close(frame.p, frame.det_p, atol=1e-6, rtol=0)


def test_scores_equal_the_papers_formulas_on_the_passes():
    """p, SE, MI (Eq. 1-3), TV (Eq. 4-5, m^2), per-axis TV and the aleatoric variance
    (mean over passes of exp(lambda) * d^2) from the N passes, by hand."""
    model = _model("epistemic_aleatoric")
    bev = _bev(4)
    n = 5
    frames = mc_predict(model, bev, n, seed=7, frame_keys=["f0", "f1"])
    for frame, ref in zip(frames, _reference(model, bev, n, seed=7, keys=["f0", "f1"])):
        d2 = proposal_diagonal(ref.proposals).square()  # [R]
        p = ref.probs.mean(dim=1)
        se = _entropy(p)
        mi = se - _entropy(ref.probs).mean(dim=1)
        torch.testing.assert_close(frame.p, p, atol=1e-6, rtol=0)
        torch.testing.assert_close(frame.se, se, atol=1e-6, rtol=0)
        torch.testing.assert_close(frame.mi, mi, atol=1e-6, rtol=0)
        # Population variance (1/N) of each of the 24 offsets, in metres via x d^2.
        var = ref.offsets.var(dim=0, unbiased=False)  # [R, 24], axis-major
        tv_axis = var.unflatten(-1, (3, 8)).sum(dim=-1) * d2[:, None]
        torch.testing.assert_close(frame.tv_axis, tv_axis, rtol=1e-3, atol=1e-6)
        torch.testing.assert_close(frame.tv, tv_axis.sum(dim=-1), rtol=1e-3, atol=1e-6)
        sigma2 = ref.log_var.exp().mean(dim=0).unflatten(-1, (3, 8)).transpose(-1, -2) * d2[:, None, None]
        torch.testing.assert_close(frame.sigma2, sigma2, rtol=1e-4, atol=0)
        torch.testing.assert_close(frame.ale, sigma2.sum(dim=(1, 2)), rtol=1e-4, atol=0)
        # The deterministic baseline pass and the pooled features for core-set selection.
        torch.testing.assert_close(frame.det_p, ref.det_p)
        torch.testing.assert_close(frame.det_se, _entropy(ref.det_p))
        torch.testing.assert_close(frame.pooled, ref.pooled)


def test_detections_fuse_mean_probability_and_mean_corners():
    """Detections come from the MC mean (probability and corners), at the proposals they
    index; ``detection(name)`` reads a per-proposal score at them."""
    model = _model("epistemic_aleatoric")
    bev = _bev(4, batch=1)
    (frame,) = mc_predict(model, bev, 5, seed=1)
    (ref,) = _reference(model, bev, 5, seed=1, keys=[0])
    expected = model.postprocess(ref.proposals, ref.probs.mean(dim=1), ref.offsets.mean(dim=0))
    assert frame.boxes.shape[0] >= 2
    torch.testing.assert_close(frame.index, expected.proposal_index)
    torch.testing.assert_close(frame.boxes, expected.boxes, atol=1e-4, rtol=0)
    torch.testing.assert_close(frame.scores, frame.p[frame.index])
    torch.testing.assert_close(frame.det_corners, frame.corners.mean(dim=1)[frame.index], atol=1e-4, rtol=0)
    torch.testing.assert_close(frame.detection("tv"), frame.tv[frame.index])
    torch.testing.assert_close(frame.detection("corners"), frame.corners[frame.index])


def test_score_threshold_overrides_the_models_floor():
    """No vehicle probability of an untrained model reaches 1.0 (nor 1.1); None keeps the
    config's floor."""
    bev = _bev(4, batch=1)
    strict = _model("epistemic", score_threshold=1.0)
    assert mc_predict(strict, bev, 3, seed=0)[0].boxes.shape == (0, 7)
    assert mc_predict(strict, bev, 3, seed=0, score_threshold=0.0)[0].boxes.shape[0] > 0
    assert mc_predict(_model("epistemic"), bev, 3, seed=0, score_threshold=1.1)[0].boxes.shape == (0, 7)


def _doubled_proposals(model, monkeypatch):
    """Make the model propose every box at twice its size and position (same ``h1``)."""
    features = model.features

    def doubled(bev):
        f = features(bev)
        return replace(f, proposals=[p * 2 for p in f.proposals])

    monkeypatch.setattr(model, "features", doubled)


def test_spatial_scores_are_in_square_metres(monkeypatch):
    """The same offsets on proposals twice as large (d doubled) spread the corners twice
    as far: TV, per-axis TV and the aleatoric variance are m^2 and grow 4x, while the
    classification scores, which have no unit, stay put."""
    model = _model("epistemic_aleatoric")
    bev = _bev(5, batch=1)
    (base,) = mc_predict(model, bev, 5, seed=2)
    _doubled_proposals(model, monkeypatch)
    (big,) = mc_predict(model, bev, 5, seed=2)
    assert (base.tv > 0).all()
    torch.testing.assert_close(big.proposals, 2 * base.proposals)
    torch.testing.assert_close(big.tv, 4 * base.tv, rtol=1e-3, atol=0)
    torch.testing.assert_close(big.tv_axis, 4 * base.tv_axis, rtol=1e-3, atol=1e-7)
    torch.testing.assert_close(big.sigma2, 4 * base.sigma2, rtol=1e-4, atol=0)
    torch.testing.assert_close(big.ale, 4 * base.ale, rtol=1e-4, atol=0)
    torch.testing.assert_close(big.probs, base.probs)
    torch.testing.assert_close(big.mi, base.mi)


def test_without_log_variance_head_aleatoric_is_nan():
    (frame,) = mc_predict(_model("epistemic"), _bev(2, batch=1), 3, seed=0)
    assert frame.sigma2 is None and torch.isnan(frame.ale).all()
    assert frame.ale.shape == frame.tv.shape
    arrays = frame.numpy()
    assert arrays["sigma2"] is None and isinstance(arrays["mi"], np.ndarray)
    np.testing.assert_array_equal(arrays["tv"], frame.tv.numpy())


def test_a_frames_masks_depend_on_seed_and_key_not_on_its_batch():
    model = _model("epistemic")
    bev = _bev(4)
    a = mc_predict(model, bev, 6, seed=7, frame_keys=["f0", "f1"])
    again = mc_predict(model, bev, 6, seed=7, frame_keys=["f0", "f1"])
    alone = mc_predict(model, bev[1:], 6, seed=7, frame_keys=["f1"])
    for fa, fb in zip(a, again):
        assert torch.equal(fa.probs, fb.probs)
    # The convolutions may round differently for another batch size: a tolerance.
    torch.testing.assert_close(a[1].probs, alone[0].probs, atol=1e-5, rtol=0)
    other_seed = mc_predict(model, bev, 6, seed=8, frame_keys=["f0", "f1"])
    other_key = mc_predict(model, bev, 6, seed=7, frame_keys=["f1", "f0"])
    assert not torch.allclose(other_seed[0].probs, a[0].probs, atol=1e-5)
    assert not torch.allclose(other_key[0].probs, a[0].probs, atol=1e-5)
    # Without keys, frame b is keyed by its position b.
    default = mc_predict(model, bev, 6, seed=7)
    torch.testing.assert_close(default[1].probs, mc_predict(model, bev, 6, seed=7, frame_keys=[0, 1])[1].probs)


def test_one_pass_and_invalid_pass_counts():
    model = _model("epistemic")
    (one,) = mc_predict(model, _bev(2, batch=1), 1, seed=0)
    assert one.probs.shape[1] == 1 and torch.equal(one.mi, torch.zeros_like(one.mi))
    assert torch.equal(one.tv, torch.zeros_like(one.tv))
    with pytest.raises(ValueError, match="n_samples must be >= 1"):
        mc_predict(model, _bev(2, batch=1), 0, seed=0)


def test_model_mode_is_restored():
    model = _model("epistemic")
    model.train()
    mc_predict(model, _bev(5, batch=1), 2, seed=0)
    assert model.training and model.backbone.training and model.head.training
    model.eval()
    mc_predict(model, _bev(5, batch=1), 2, seed=0)
    assert not model.training and not model.head.training


def test_mc_over_samples_batches_by_frame_id():
    """Fixed-size batches, masks keyed by frame id, progress per batch, and the fused
    detections in the evaluation's format."""
    model = _model("epistemic")
    bev = _bev(6, batch=3).numpy()
    samples = [SimpleNamespace(bev=bev[i], frame_id=f"{i:06d}") for i in range(3)]
    done = []
    frames = mc_over_samples(model, samples, 3, seed=4, batch_size=2, progress=done.append)
    assert done == [2, 1] and len(frames) == 3
    direct = mc_predict(model, torch.from_numpy(bev), 3, seed=4, frame_keys=["000000", "000001", "000002"])
    for f, g in zip(frames, direct):
        torch.testing.assert_close(f.probs, g.probs, atol=1e-5, rtol=0)
    strict = mc_over_samples(model, samples[:1], 3, seed=4, score_threshold=1.1)
    assert strict[0].boxes.shape == (0, 7)
    dets = as_detections(frames)
    assert len(dets) == 3
    for det, f in zip(dets, frames):
        assert isinstance(det.boxes, np.ndarray) and det._fields == ("boxes", "scores")
        np.testing.assert_array_equal(det.boxes, f.boxes.numpy())
        np.testing.assert_array_equal(det.scores, f.scores.numpy())
    assert math.isfinite(float(dets[0].scores.sum()))
