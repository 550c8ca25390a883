"""Head-only MC-dropout equals N naive full passes, and its scores behave as the paper's."""

import math

import pytest
import torch

from alwork.bev import BevGrid
from alwork.mc import mc_predict
from alwork.model import ModelConfig
from alwork.train import build_detector

GRID = BevGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0), resolution=0.25)


def _model(variant: str, dropout: float = 0.5):
    cfg = ModelConfig(variant=variant, dropout=dropout, score_threshold=0.0)
    model = build_detector(cfg, GRID, seed=0)
    model.eval()
    return model


def _bev(seed: int, batch: int = 2) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    bev = torch.rand((batch, *GRID.shape), generator=g)
    return bev * (bev > 0.9)  # sparse, like a scan


@pytest.mark.parametrize("variant", ["epistemic", "epistemic_aleatoric"])
def test_head_only_mc_equals_naive_full_passes(variant):
    model = _model(variant)
    bev = _bev(1)
    n = 5
    feats = model.features(bev)
    r_total, width = feats.h1.shape
    g = torch.Generator().manual_seed(3)
    masks = model.head.draw_masks((n, r_total, width), g, feats.h1.device)
    frames = mc_predict(model, bev, n, seed=0, masks=masks)

    # Naive: N complete forward passes, each recomputing the backbone, RPN and ROI features.
    start = 0
    for b, frame in enumerate(frames):
        r = frame.proposals.shape[0]
        for i in range(n):
            f = model.features(bev)
            h1 = f.h1[start : start + r]
            m = tuple(mk[i, start : start + r] for mk in masks)
            cls, off, _ = model.head(h1, masks=m)
            prob = torch.softmax(cls, dim=-1)[:, 1]
            corners = model.decode_corners(off, f.proposals[b])
            assert torch.allclose(frame.probs[:, i], prob, atol=1e-5)
            assert torch.allclose(frame.corners[:, i], corners, atol=1e-5)
        start += r


def test_zero_dropout_gives_identical_passes_and_zero_epistemic_scores():
    model = _model("epistemic", dropout=0.0)
    (frame,) = mc_predict(model, _bev(2, batch=1), 8, seed=0)
    assert torch.equal(frame.probs, frame.probs[:, :1].expand_as(frame.probs))
    assert torch.allclose(frame.mi, torch.zeros_like(frame.mi), atol=1e-6)
    assert torch.allclose(frame.tv, torch.zeros_like(frame.tv), atol=1e-8)
    assert torch.allclose(frame.p, frame.det_p, atol=1e-6)


def test_scores_respect_their_bounds_and_the_seed():
    model = _model("epistemic_aleatoric")
    bev = _bev(4)
    a = mc_predict(model, bev, 10, seed=7, frame_keys=["f0", "f1"])
    b = mc_predict(model, bev, 10, seed=7, frame_keys=["f0", "f1"])
    c = mc_predict(model, bev[1:], 10, seed=7, frame_keys=["f1"])
    for fa, fb in zip(a, b):
        assert torch.equal(fa.probs, fb.probs)
    # A frame's masks depend on its key, not on its batch companions (the convolutions
    # may round differently for another batch size, hence a tolerance, not equality).
    assert torch.allclose(a[1].probs, c[0].probs, atol=1e-5)
    for f in a:
        assert (f.mi <= f.se + 1e-6).all() and (f.se <= math.log(2) + 1e-6).all()
        assert (f.tv >= 0).all() and torch.allclose(f.tv_axis.sum(-1), f.tv)
        assert (f.ale > 0).all() and f.sigma2.shape == (f.proposals.shape[0], 8, 3)
        assert f.boxes.shape[1] == 7 and f.index.shape[0] == f.boxes.shape[0]


def test_model_mode_is_restored():
    model = _model("epistemic")
    model.train()
    mc_predict(model, _bev(5, batch=1), 2, seed=0)
    assert model.training and model.backbone.training
