"""The [uncertainty] section: its checks, and what each MC-dropout design option changes
(and leaves alone) against the paper's default path."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from alwork.data.bev import BevGrid
from alwork.errors import ConfigError
from alwork.uncertainty.estimators import UncertaintyConfig, model_config
from alwork.uncertainty.mc import design_masks, head_sample, mc_predict
from alwork.model import ModelConfig
from alwork.uncertainty.sampling import pass_detections
from alwork.seeding import torch_generator
from alwork.config.settings import Settings, settings_from_dict
from alwork.model.train import build_detector, resolved_config

GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), resolution=0.25)  # 64 x 64
CFG = ModelConfig(variant="epistemic_aleatoric", score_threshold=0.0, rpn_pre_nms_top_n_test=300,
                  rpn_post_nms_top_n_test=40)


def _bev(seed: int, batch: int = 2) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    bev = torch.rand((batch, *GRID.shape), generator=g)
    return bev * (bev > 0.9)


def test_the_section_is_read_from_a_config_and_refuses_what_cannot_run():
    s = settings_from_dict({"uncertainty": {"estimator": "multihead", "heads": 4, "masks": "proposal"}})
    assert s.uncertainty == UncertaintyConfig(estimator="multihead", heads=4, masks="proposal")
    assert Settings().uncertainty == UncertaintyConfig()
    with pytest.raises(ConfigError, match="fusion = 'cluster'"):
        UncertaintyConfig(dropout_layers=("fc1", "rpn"))
    with pytest.raises(ConfigError, match="dropout_layers"):
        settings_from_dict({"uncertainty": {"dropout_layers": ["fc4"]}})
    with pytest.raises(ConfigError, match="dropout_layers"):
        UncertaintyConfig(dropout_layers=())
    with pytest.raises(ConfigError, match="uncertainty.dropout"):
        UncertaintyConfig(dropout=1.0)
    with pytest.raises(ConfigError, match="uncertainty.heads"):
        UncertaintyConfig(heads=1)
    with pytest.raises(ConfigError, match="estimator"):
        settings_from_dict({"uncertainty": {"estimator": "bagging"}})
    # A deep ensemble is trained in rounds: K members per round (tests/pool/test_deep_ensemble.py).
    assert settings_from_dict({"uncertainty": {"estimator": "deep_ensemble"}}).uncertainty.n_members == 3
    assert settings_from_dict({"uncertainty": {"members": 4}}).uncertainty.n_members == 1
    with pytest.raises(ConfigError, match="uncertainty.members"):
        UncertaintyConfig(estimator="deep_ensemble", members=1)


def test_passes_and_rate_default_to_the_scoring_and_model_settings():
    u = UncertaintyConfig()
    assert u.n_passes(20) == 20 and u.rate(0.5) == 0.5
    u = UncertaintyConfig(passes=40, dropout=0.1)
    assert u.n_passes(20) == 40 and u.rate(0.5) == 0.1


def test_the_default_design_is_the_papers_masks_bit_for_bit():
    """Default [uncertainty]: the same [N, 1, F] masks from (seed, "mc", key) as always,
    applied to all three head dropouts, so every stored score is reproduced exactly."""
    model = build_detector(CFG, GRID, seed=0).eval()
    bev = _bev(1)
    frames = mc_predict(model, bev, 4, seed=3, frame_keys=["a", "b"])
    explicit = mc_predict(model, bev, 4, seed=3, frame_keys=["a", "b"], design=UncertaintyConfig())
    f = model.features(bev)
    for b, (frame, key) in enumerate(zip(frames, ["a", "b"])):
        masks = model.head.draw_masks((4, 1, model.head.width), torch_generator(3, "mc", key), f.h1.device)
        cls, _, _ = model.head.sample(f.h1.split(f.counts)[b], masks=masks)
        assert torch.equal(frame.probs, torch.softmax(cls, dim=-1)[..., 1].transpose(0, 1))
        assert torch.equal(frame.probs, explicit[b].probs)
        assert torch.equal(frame.mi, explicit[b].mi) and torch.equal(frame.tv, explicit[b].tv)


def test_a_dropout_layer_option_changes_only_which_masks_vary():
    """dropout_layers = ["fc2"]: fc2's mask is the one the default draws; fc1's and fc3's
    keep every unit, so only what follows fc2 varies across passes."""
    model = build_detector(CFG, GRID, seed=0)
    default, _ = design_masks(model.head, UncertaintyConfig(), 5, 7, torch_generator(1, "mc", 0), torch.device("cpu"))
    only_fc2, p = design_masks(model.head, UncertaintyConfig(dropout_layers=("fc2",)), 5, 7,
                         torch_generator(1, "mc", 0), torch.device("cpu"))
    assert p is None
    assert torch.equal(only_fc2[1], default[1])
    # An unsampled layer's "mask" is 1 - p: times the dropout scale it is the identity.
    half = torch.full_like(default[0], 0.5)
    assert torch.equal(only_fc2[0], half) and torch.equal(only_fc2[2], half)
    h1 = torch.randn(7, model.head.width)
    design = UncertaintyConfig(dropout_layers=("fc2",))
    cls, offsets, _ = head_sample(model.head.eval(), h1, (half, half, half), None, design)
    det_cls, det_offsets, _ = model.head(h1)
    torch.testing.assert_close(cls, det_cls.expand_as(cls), atol=1e-5, rtol=0)
    torch.testing.assert_close(offsets, det_offsets.expand_as(offsets), atol=1e-5, rtol=0)
    bev = _bev(2, batch=1)
    (frame,) = mc_predict(model.eval(), bev, 6, seed=0, design=UncertaintyConfig(dropout_layers=("fc2",)))
    (base,) = mc_predict(model, bev, 6, seed=0)
    assert torch.equal(frame.proposals, base.proposals) and torch.equal(frame.det_p, base.det_p)
    assert (frame.probs.std(dim=1) > 0).all()
    assert not torch.equal(frame.probs, base.probs)


def test_masks_per_proposal_and_a_test_time_rate():
    model = build_detector(CFG, GRID, seed=0)
    masks, p = design_masks(model.head, UncertaintyConfig(masks="proposal", dropout=0.1), 50, 9,
                      torch_generator(1, "mc", 0), torch.device("cpu"))
    assert p == 0.1
    assert masks[0].shape == (50, 9, model.head.width)
    assert 0.88 < float(masks[0].mean()) < 0.92  # keeps 1 - 0.1 of the units
    # Proposals no longer share a pass's mask.
    assert not torch.equal(masks[0][:, 0], masks[0][:, 1])


def test_rpn_dropout_makes_the_proposals_vary_and_head_only_passes_share_them():
    model = build_detector(CFG, GRID, seed=0).eval()
    bev = _bev(3, batch=1)
    head_only = pass_detections(model, bev, 3, 0, ["f"], UncertaintyConfig(fusion="cluster"), 0.0)[0]
    with_rpn = pass_detections(model, bev, 3, 0, ["f"],
                               UncertaintyConfig(dropout_layers=("rpn",), fusion="cluster"), 0.0)[0]
    assert len(head_only) == len(with_rpn) == 3
    # Head-only passes differ in their boxes' probabilities on the same proposals; with
    # only the RPN sampled the head is deterministic, so any difference comes from the
    # proposals themselves.
    boxes = [b for b, _ in with_rpn]
    assert any(len(boxes[i]) != len(boxes[0]) or not (boxes[i] == boxes[0]).all() for i in (1, 2))


def test_one_head_keeps_the_config_hash_and_the_initial_weights():
    """heads = 1 (the default) leaves the resolved config (hence checkpoint hashes and
    round-0 keys) as it was; further heads are built after everything else, so the shared
    layers start from the same weights whatever K."""
    assert "heads" not in resolved_config(GRID, CFG, Settings().train, Settings().labels, 0)["model"]
    assert resolved_config(GRID, replace(CFG, heads=3), Settings().train, Settings().labels, 0)["model"]["heads"] == 3
    one = build_detector(CFG, GRID, seed=4).state_dict()
    three = build_detector(replace(CFG, heads=3), GRID, seed=4).state_dict()
    assert not any(k.startswith("extra_heads") for k in one)
    assert all(torch.equal(one[k], three[k]) for k in one)
    assert sum(k.startswith("extra_heads.1.") for k in three) == sum(k.startswith("head.") for k in one)
    assert model_config(CFG, UncertaintyConfig(estimator="multihead", heads=3)).heads == 3
    assert model_config(CFG, UncertaintyConfig(heads=3)).heads == 1
