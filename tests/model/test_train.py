"""Training: seeded, resumable, refuses a foreign checkpoint, stops on NaN keeping the last good one."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from alwork.data.bev import BevGrid
from alwork.model.checkpoint import load_checkpoint, weights_hash
from alwork.errors import AlworkError
from alwork.model import ModelConfig
from alwork.data.samples import LabelRules, make_sample
from alwork.model.train import TrainConfig, TrainingDiverged, batch_indices, make_optimizer, train

GRID = BevGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0), resolution=0.25)
RULES = LabelRules()


def _car_points(box, rng, n=300):
    """Points on the four side faces and the roof of a yaw-0 box."""
    x, y, z, l, w, h, _ = box
    u = rng.uniform(-0.5, 0.5, (n, 3)) * [l, w, h]
    face = rng.integers(0, 3, n)
    u[face == 0, 0] = -l / 2  # rear
    u[face == 1, 1] = np.sign(u[face == 1, 1]) * w / 2  # sides
    u[face == 2, 2] = h / 2  # roof
    return np.column_stack([u + [x, y, z], np.full(n, 0.5)])


def _samples(n_frames=3, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_frames):
        boxes = np.array([[8.0 + 6 * i, -3.0, -0.98, 4.0, 1.7, 1.5, 0.0], [20.0, 5.0, -0.98, 4.2, 1.8, 1.5, 0.0]])
        ground = np.column_stack([rng.uniform(0, 32, (2000, 2)) - [0, 16], np.full(2000, -1.73), np.full(2000, 0.2)])
        pts = np.vstack([ground] + [_car_points(b, rng) for b in boxes]).astype(np.float32)
        out.append(make_sample(pts, boxes, ["Car", "Car"], GRID, RULES, f"{i:06d}"))
    return out


MODEL = ModelConfig(variant="baseline", dropout=0.0)
FAST = TrainConfig(steps=6, batch_size=2, lr=1e-3, checkpoint_every=3)


def test_batches_cover_each_epoch_once_and_are_seeded():
    steps = [batch_indices(5, 2, s, seed=1) for s in range(5)]  # 10 picks = 2 epochs of 5
    flat = np.concatenate(steps)
    assert sorted(flat[:5]) == list(range(5)) and sorted(flat[5:]) == list(range(5))
    assert np.array_equal(batch_indices(5, 2, 3, seed=1), steps[3])
    assert not all(np.array_equal(a, b) for a, b in zip(steps, [batch_indices(5, 2, s, 2) for s in range(5)]))


def test_same_seed_same_weights_and_resume_equals_uninterrupted(tmp_path):
    samples = _samples()
    full = train(samples, GRID, MODEL, FAST, RULES, 0, tmp_path / "a.pt")
    again = train(samples, GRID, MODEL, FAST, RULES, 0, tmp_path / "b.pt")
    assert weights_hash(full["model_state"]) == weights_hash(again["model_state"])

    # Stop after 3 steps, then resume with the full schedule into the same file.
    half = replace(FAST, steps=3)
    train(samples, GRID, MODEL, half, RULES, 0, tmp_path / "c.pt")
    payload = torch.load(tmp_path / "c.pt", weights_only=False)
    payload["config"]["train"] = dict(payload["config"]["train"], steps=FAST.steps)
    from alwork.model.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "c.pt", payload)  # as if the 6-step run had been killed at step 3
    resumed = train(samples, GRID, MODEL, FAST, RULES, 0, tmp_path / "c.pt")
    assert resumed["step"] == 6
    assert weights_hash(resumed["model_state"]) == weights_hash(full["model_state"])
    assert load_checkpoint(tmp_path / "c.pt")["variant"] == "baseline"


def test_fused_adam_makes_the_loop_adams_update():
    """``fused_adam`` only changes how Adam runs: after three steps on the same gradients the
    weights match the per-parameter loop's to float rounding, and the flag reaches torch."""
    g = torch.Generator().manual_seed(0)
    init = torch.nn.Linear(6, 3)
    grads = [[torch.randn(p.shape, generator=g) for p in init.parameters()] for _ in range(3)]
    weights = {}
    for fused in (True, False):
        model = torch.nn.Linear(6, 3)
        model.load_state_dict(init.state_dict())
        opt = make_optimizer(model, replace(FAST, fused_adam=fused, weight_decay=0.1))
        assert bool(opt.param_groups[0]["fused"]) is fused
        for step in grads:
            for p, grad in zip(model.parameters(), step):
                p.grad = grad.clone()
            opt.step()
        weights[fused] = torch.cat([p.detach().flatten() for p in model.parameters()])
    assert not torch.equal(weights[True], torch.cat([p.detach().flatten() for p in init.parameters()]))
    torch.testing.assert_close(weights[True], weights[False], atol=1e-6, rtol=1e-6)


def test_checkpoint_with_another_config_is_refused(tmp_path):
    samples = _samples(2)
    train(samples, GRID, MODEL, FAST, RULES, 0, tmp_path / "a.pt")
    with pytest.raises(AlworkError, match=r"different config \(first difference: model.dropout\)"):
        train(samples, GRID, replace(MODEL, dropout=0.5), FAST, RULES, 0, tmp_path / "a.pt")


def test_checkpoint_from_before_a_setting_existed_resumes_at_its_legacy_value(tmp_path):
    """A checkpoint written before ``model.roi_align``, ``model.channels_last`` and
    ``train.fused_adam`` existed was trained the way the old code trained (grid_sample, the
    contiguous layout, Adam's loop), whatever today's defaults: it resumes under those
    settings, and is refused under today's defaults, which train differently."""
    from alwork.model.checkpoint import save_checkpoint
    from alwork.model.train import LEGACY_VALUES

    samples = _samples(2)
    ckpt = tmp_path / "a.pt"
    cfg = replace(FAST, steps=2, checkpoint_every=2)
    old_model = replace(MODEL, roi_align="grid_sample", channels_last=False)
    old_train = replace(cfg, fused_adam=False)
    first = train(samples, GRID, old_model, old_train, RULES, 0, ckpt)
    payload = load_checkpoint(ckpt)
    for key in ("roi_align", "channels_last"):
        del payload["config"]["model"][key]
    del payload["config"]["train"]["fused_adam"]
    save_checkpoint(ckpt, payload)
    assert LEGACY_VALUES["model"]["roi_align"] != ModelConfig().roi_align  # the case that matters
    again = train(samples, GRID, old_model, old_train, RULES, 0, ckpt)  # resumed: nothing left
    assert again["step"] == 2 and weights_hash(again["model_state"]) == weights_hash(first["model_state"])
    with pytest.raises(AlworkError, match=r"first difference: model.channels_last"):
        train(samples, GRID, replace(old_model, channels_last=True), old_train, RULES, 0, ckpt)


def test_nan_loss_stops_naming_the_step_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    samples = _samples(2)
    ckpt = tmp_path / "a.pt"
    import alwork.model.detector as detector

    real = detector.Detector.losses
    calls = {"n": 0}

    def poisoned(self, *args, **kwargs):
        out = real(self, *args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 5:  # step index 4, after the checkpoint at step 3
            out["total"] = out["total"] * float("nan")
        return out

    monkeypatch.setattr(detector.Detector, "losses", poisoned)
    with pytest.raises(TrainingDiverged, match="step 4"):
        train(samples, GRID, MODEL, FAST, RULES, 0, ckpt)
    kept = load_checkpoint(ckpt)
    assert kept["step"] == 3 and all(np.isfinite(h["total"]) for h in kept["history"])


def test_empty_labeled_set_is_refused(tmp_path):
    with pytest.raises(AlworkError, match="empty"):
        train([], GRID, MODEL, FAST, RULES, 0, tmp_path / "a.pt")


def test_frames_without_vehicles_train_as_background(tmp_path):
    s = _samples(2)
    empty = [replace(x, boxes=x.boxes[:0], ignore=x.ignore[:0], num_points=x.num_points[:0]) for x in s]
    out = train(empty, GRID, MODEL, replace(FAST, steps=2), RULES, 0, tmp_path / "a.pt")
    assert all(np.isfinite(h["total"]) for h in out["history"])
