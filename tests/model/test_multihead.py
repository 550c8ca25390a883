"""A multi-head ensemble detector: its checkpoint saves, verifies and resumes like a
single head's, its heads differ, and its members' disagreement is what ens_mi scores."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from alwork.model.checkpoint import load_checkpoint, save_checkpoint, weights_hash
from alwork.errors import AlworkError
from alwork.uncertainty.mc import ensemble_predict
from alwork.uncertainty.frame_scores import ScoringConfig, frame_scores
from alwork.model.train import load_detector, train
from alwork.uncertainty.scores import classification_uncertainty
from test_train import FAST, GRID, MODEL, RULES, _samples

ENSEMBLE = replace(MODEL, variant="epistemic", dropout=0.5, heads=3, score_threshold=0.0)
SHORT = replace(FAST, steps=4, checkpoint_every=2)


def test_a_k_head_checkpoint_saves_verifies_and_resumes_like_one_head(tmp_path):
    samples = _samples(2)
    full = train(samples, GRID, ENSEMBLE, SHORT, RULES, 0, tmp_path / "a.pt")
    assert sum(k.startswith("extra_heads.") for k in full["model_state"]) > 0
    assert full["config"]["model"]["heads"] == 3

    train(samples, GRID, ENSEMBLE, replace(SHORT, steps=2), RULES, 0, tmp_path / "c.pt")
    payload = torch.load(tmp_path / "c.pt", weights_only=False)
    payload["config"]["train"] = dict(payload["config"]["train"], steps=SHORT.steps)
    save_checkpoint(tmp_path / "c.pt", payload)  # as if the 4-step run had stopped at step 2
    resumed = train(samples, GRID, ENSEMBLE, SHORT, RULES, 0, tmp_path / "c.pt")
    assert resumed["step"] == 4
    assert weights_hash(resumed["model_state"]) == weights_hash(full["model_state"])

    # Verified on load like any checkpoint: a corrupted head is refused.
    bad = torch.load(tmp_path / "a.pt", weights_only=False)
    key = next(k for k in bad["model_state"] if k.startswith("extra_heads.1."))
    bad["model_state"][key] = bad["model_state"][key] + 1.0
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(AlworkError, match="do not match their stored hash"):
        load_checkpoint(tmp_path / "bad.pt")
    # A one-head config does not resume a three-head checkpoint.
    with pytest.raises(AlworkError):
        train(samples, GRID, replace(ENSEMBLE, heads=1), replace(SHORT, steps=6), RULES, 0, tmp_path / "a.pt")

    model, _ = load_detector(tmp_path / "a.pt")
    assert len(model.members) == 3
    w = [h.cls.weight for h in model.members]
    assert not torch.equal(w[0], w[1]) and not torch.equal(w[1], w[2])


def test_members_disagreement_is_the_ensembles_mi(tmp_path):
    samples = _samples(2)
    train(samples, GRID, ENSEMBLE, replace(SHORT, steps=1), RULES, 0, tmp_path / "m.pt")
    model, _ = load_detector(tmp_path / "m.pt")
    bev = torch.from_numpy(np.stack([s.bev for s in samples]))
    frames = ensemble_predict(model, bev, score_threshold=0.0)
    f = model.features(bev)
    probs = torch.stack([torch.softmax(h(h.embed(f.rois))[0], -1)[:, 1] for h in model.members], dim=1)
    r0 = f.counts[0]
    p, _, mi = classification_uncertainty(probs[:r0])
    torch.testing.assert_close(frames[0].p, p)
    torch.testing.assert_close(frames[0].mi, mi)
    assert frames[0].probs.shape == (r0, 3)
    cfg = ScoringConfig(aggregate="sum", prob_floor=0.0)
    row = frame_scores(frames[0], cfg, members=frames[0])
    idx = frames[0].index
    assert row["ens_mi"] == pytest.approx(float(mi[idx].detach().sum()), rel=1e-5)
    assert np.isnan(frame_scores(frames[0], cfg)["ens_mi"])
