"""The deep ensemble trained in rounds (``[uncertainty] estimator = "deep_ensemble"``): a
round trains K members from their own seeds, member 0 exactly as a single detector; the
round's checkpoint is a manifest that verifies every member; a killed round resumes
member by member to the same files; ``ens_mi`` / ``ens_entropy`` score the members'
cluster-fused disagreement."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import alwork.backends.detector as detector_module
from alwork.backends.detector import DetectorBackend, member_seed
from alwork.config.settings import Settings
from alwork.data.bev import BevGrid
from alwork.data.dataset import KittiDataset
from alwork.errors import AlworkError
from alwork.fileio import sha256_file
from alwork.model import ModelConfig
from alwork.model.checkpoint import load_checkpoint
from alwork.model.members import member_path, member_paths, save_manifest
from alwork.model.train import TrainConfig, load_detector
from alwork.pool import FrameRef
from alwork.seeding import derive_seed
from alwork.sim import LidarConfig, write_dataset
from alwork.uncertainty.estimators import UncertaintyConfig
from alwork.uncertainty.frame_scores import ScoringConfig
from alwork.uncertainty.scores import binary_entropy

GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), resolution=0.25)
MODEL = ModelConfig(variant="epistemic", rpn_pre_nms_top_n_test=200, rpn_post_nms_top_n_test=20, fc_width=64,
                    rpn_pre_nms_top_n_train=200, rpn_post_nms_top_n_train=16, rpn_batch_size=32,
                    head_batch_size=16)
SINGLE = Settings(seed=7, grid=GRID, model=MODEL, scoring=ScoringConfig(mc_samples=2, batch_size=2),
                  train=TrainConfig(steps=2, batch_size=1, lr=1e-3, checkpoint_every=1))
SINGLE = replace(SINGLE, al=replace(SINGLE.al, epochs=0, finetune_steps=1, finetune_lr=1e-12))
DEEP = replace(SINGLE, uncertainty=UncertaintyConfig(estimator="deep_ensemble", members=2))


@pytest.fixture(autouse=True)
def no_memo(monkeypatch):
    monkeypatch.setenv("ALWORK_MEMO", "0")


@pytest.fixture(scope="module")
def refs(tmp_path_factory) -> list[FrameRef]:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("deep")
    write_dataset(root / "pool_urban", "urban", 3, seed=5,
                  lidar_cfg=LidarConfig(max_range=24.0, azimuth_resolution_deg=0.4))
    ds = KittiDataset(root / "pool_urban")
    return [FrameRef(10 + i, f"pool_urban/{i:06d}", str(ds.split_dir), "sim", "urban", "pool", None, None, 0)
            for i in range(3)]


@pytest.fixture(scope="module")
def rounds(refs, tmp_path_factory) -> dict[str, Path]:
    """Round 0 and round 1 of the single detector and of the 2-member ensemble."""
    root = tmp_path_factory.mktemp("rounds")
    out = {}
    for name, s in (("single", SINGLE), ("deep", DEEP)):
        backend = DetectorBackend(s, root / name)
        out[f"{name}0"] = backend.train(refs[:2], None, 0)
        out[f"{name}1"] = backend.train(refs[:2], out[f"{name}0"], 1)
    return out


def _weights(path: Path) -> dict:
    return load_checkpoint(path)["model_state"]


def test_a_two_member_round_trains_both_members_from_their_own_seeds(rounds):
    m0, m1 = member_paths(rounds["deep0"], 2)
    assert (m0, m1) == (member_path(rounds["deep0"], 0), member_path(rounds["deep0"], 1))
    p0, p1 = load_checkpoint(m0), load_checkpoint(m1)
    assert p0["config"]["seed"] == derive_seed(7, "round", 0) == member_seed(7, 0, 0)
    assert p1["config"]["seed"] == derive_seed(7, "member", 1, "round", 0)
    assert p0["step"] == p1["step"] == 2
    key = next(k for k, v in p0["model_state"].items() if v.is_floating_point() and v.numel() > 100)
    assert not torch.equal(p0["model_state"][key], p1["model_state"][key])
    # Member 0 is the single detector's round, bit for bit: same weights, same file.
    single = load_checkpoint(rounds["single0"])
    assert p0["weights_hash"] == single["weights_hash"]
    assert sha256_file(m0) == sha256_file(rounds["single0"])
    # The single detector's round is an ordinary checkpoint, with no member files.
    assert not member_path(rounds["single0"], 0).exists()
    # Round 1 fine-tunes each member from its own round-0 member (a step of 1e-12 stays there).
    r1 = member_paths(rounds["deep1"], 2)
    for k in range(2):
        before, after = _weights(member_path(rounds["deep0"], k)), _weights(r1[k])
        assert torch.allclose(before[key], after[key], atol=1e-9)
        assert load_checkpoint(r1[k])["config"]["seed"] == member_seed(7, k, 1)
    # Evaluation and detection load member 0.
    assert load_detector(rounds["deep0"])[1]["weights_hash"] == p0["weights_hash"]


def test_steps_and_progress_count_every_member(refs, tmp_path):
    class Progress:
        calls = []

        def __call__(self, stage, total):
            self.calls.append([stage, total, 0])

            def advance(n=1, info=""):
                self.calls[-1][2] += n
            return advance

    progress = Progress()
    backend = DetectorBackend(DEEP, tmp_path / "run", progress=progress)
    assert backend.planned_steps(refs[:2], 0, False) == 4
    assert DetectorBackend(SINGLE, tmp_path).planned_steps(refs[:2], 0, False) == 2
    assert DetectorBackend(DEEP, tmp_path).planned_steps(refs[:2], 1, True) == 2  # finetune_steps x 2
    backend.train(refs[:2], None, 0)
    assert progress.calls == [["train", 4, 4]]


def test_a_missing_or_changed_member_is_refused(rounds, tmp_path):
    import shutil

    folder = tmp_path / "copy"
    folder.mkdir()
    for p in [rounds["deep0"], *member_paths(rounds["deep0"])]:
        shutil.copy(p, folder / p.name)
    manifest = folder / rounds["deep0"].name
    assert [p.name for p in member_paths(manifest, 2)] == ["round_000.member_0.pt", "round_000.member_1.pt"]
    with pytest.raises(AlworkError, match="an ensemble of 2 members where 3 are configured"):
        member_paths(manifest, 3)
    m1 = member_path(manifest, 1)
    m1.write_bytes(m1.read_bytes() + b"\0")
    with pytest.raises(AlworkError, match=r"member 1 \(.*round_000.member_1.pt\) has changed"):
        member_paths(manifest)
    with pytest.raises(AlworkError, match="member 1"):
        load_detector(manifest)
    with pytest.raises(AlworkError, match="member 1"):
        DetectorBackend(DEEP, folder).train([], manifest, 1)
    m1.unlink()
    with pytest.raises(AlworkError, match=r"member 1 \(.*\) is missing"):
        member_paths(manifest)
    (folder / "bad.pt").write_text('{"format": "something else"}')
    with pytest.raises(AlworkError, match="not an alwork ensemble manifest"):
        member_paths(folder / "bad.pt")


def test_a_copied_round_0_brings_its_members_and_is_not_trained_again(refs, rounds, tmp_path, monkeypatch):
    """A study's runs of one seed share round 0 by copying it (alwork.study.run): an
    ensemble is copied as its members and a manifest naming the copies."""
    from alwork.fileio import atomic_write
    from alwork.model.members import copy_checkpoint

    def copy(a, b):
        atomic_write(b, Path(a).read_bytes())

    shared = tmp_path / "_round0-s7-x.pt"
    copy_checkpoint(rounds["deep0"], shared, copy)
    assert [p.name for p in member_paths(shared, 2)] == ["_round0-s7-x.member_0.pt", "_round0-s7-x.member_1.pt"]
    (tmp_path / "run").mkdir()
    own = tmp_path / "run" / "round_000.pt"
    copy_checkpoint(shared, own, copy)
    assert sha256_file(own) == sha256_file(rounds["deep0"])  # the manifest training writes
    steps = []
    real = detector_module.train
    monkeypatch.setattr(detector_module, "train", lambda *a, progress=None, **kw: real(
        *a, progress=lambda n=1, info="": steps.append(n), **kw))
    assert DetectorBackend(DEEP, tmp_path / "run").train(refs[:2], None, 0) == own
    assert steps == [] and sha256_file(own) == sha256_file(rounds["deep0"])
    single = tmp_path / "single.pt"
    copy_checkpoint(rounds["single0"], single, copy)
    assert sha256_file(single) == sha256_file(rounds["single0"])


def test_a_round_killed_after_member_0_resumes_to_the_same_files(refs, rounds, tmp_path, monkeypatch):
    real, calls = detector_module.train, []

    def killed_at_member_1(samples, grid, model, cfg, labels, seed, out, **kw):
        calls.append(out.name)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the process is stopped before member 1 trains
        return real(samples, grid, model, cfg, labels, seed, out, **kw)

    monkeypatch.setattr(detector_module, "train", killed_at_member_1)
    backend = DetectorBackend(DEEP, tmp_path / "run")
    with pytest.raises(KeyboardInterrupt):
        backend.train(refs[:2], None, 0)
    ckpt = tmp_path / "run" / "round_000.pt"
    assert member_path(ckpt, 0).is_file() and not member_path(ckpt, 1).exists() and not ckpt.exists()

    steps = []

    def counted(*args, progress=None, **kw):
        return real(*args, progress=lambda n=1, info="": steps.append(n), **kw)

    monkeypatch.setattr(detector_module, "train", counted)
    assert DetectorBackend(DEEP, tmp_path / "run").train(refs[:2], None, 0) == ckpt
    assert len(steps) == 2  # member 0 was kept; only member 1's two steps ran
    assert sha256_file(ckpt) == sha256_file(rounds["deep0"])
    for k in range(2):
        assert sha256_file(member_path(ckpt, k)) == sha256_file(member_path(rounds["deep0"], k))


def test_equal_members_disagree_by_zero_and_the_other_columns_are_member_0s(refs, rounds, tmp_path):
    import shutil

    m0 = member_path(rounds["deep0"], 0)
    twin = tmp_path / "twin.pt"
    shutil.copy(m0, tmp_path / m0.name)
    save_manifest(twin, [tmp_path / m0.name, tmp_path / m0.name])
    deep = DetectorBackend(DEEP, tmp_path).score(twin, refs)
    assert (deep["ens_mi"] == 0.0).all() and deep["ens_entropy"].notna().all()
    single = DetectorBackend(SINGLE, tmp_path).score(rounds["single0"], refs)
    assert single["ens_mi"].isna().all()
    for col in ("se", "mi", "tv", "softmax_entropy", "miss_mass", "n_detections"):
        assert deep[col].tolist() == single[col].tolist(), col
    trained = DetectorBackend(DEEP, tmp_path).score(rounds["deep0"], refs)
    assert trained["ens_mi"].notna().all() and (trained["ens_mi"] >= 0).all()


def test_ens_mi_is_the_members_cluster_disagreement_by_hand(refs, rounds, tmp_path, monkeypatch):
    """Planted member detections: frame 0, both members find one box at p = 0.9 (MI 0);
    frame 1, member 0 finds it at 0.9 and member 1 at 0.7; frame 2, only member 0 finds
    it (member 1 counts p = 0)."""
    box = np.array([[8.0, 0.0, -0.9, 4.0, 1.8, 1.5, 0.0]])
    none = (np.zeros((0, 7)), np.zeros(0))
    planted = {10: [(box, np.array([0.9])), (box, np.array([0.9]))],
                11: [(box, np.array([0.9])), (box, np.array([0.7]))],
                12: [(box, np.array([0.9])), none]}
    order = iter([planted[10], planted[11], planted[12]])

    def member_detections(models, bev, floor):
        assert len(models) == 2
        return [next(order) for _ in range(bev.shape[0])]

    monkeypatch.setattr(detector_module, "member_detections", member_detections)
    s = replace(DEEP, scoring=replace(DEEP.scoring, batch_size=3))
    df = DetectorBackend(s, tmp_path).score(rounds["deep0"], refs)

    def h(p):
        return float(binary_entropy(np.float64(p)))

    assert df["ens_mi"].tolist() == pytest.approx([0.0, h(0.8) - (h(0.9) + h(0.7)) / 2, h(0.45) - h(0.9) / 2],
                                                  abs=1e-9)
    assert df["ens_entropy"].tolist() == pytest.approx([h(0.9), h(0.8), h(0.45)], abs=1e-9)
    # The ens_mi rule takes frame 12 first (the members disagree on whether the box exists).
    assert df.sort_values("ens_mi", ascending=False)["frame_id"].tolist()[0] == 12
    assert not math.isnan(df["ens_mi"].iloc[0])


@pytest.mark.slow
def test_rounds_of_a_deep_ensemble_experiment_store_its_manifest_and_select_by_ens_mi(tmp_path, monkeypatch, capsys):
    """``alwork init`` + two ``alwork round --strategy ens_mi`` on the tiny experiment with a
    2-member deep ensemble: each round stores its manifest and hash, the acquisition takes
    the pool frame of highest ens_mi (the members' disagreement), and a member changed
    after its round is refused before it is reused."""
    import pandas as pd
    from sqlalchemy import text

    from alwork.cli import main
    from alwork.pool import open_db
    from tiny import EXPERIMENT, write_tiny

    monkeypatch.chdir(tmp_path)  # runs/ goes here
    cfg = write_tiny(tmp_path / "tiny.toml", EXPERIMENT, data={"pool_urban": 3},
                     uncertainty={"estimator": "deep_ensemble", "members": 2})
    db = f"sqlite:///{tmp_path / 'al.sqlite'}"
    assert main(["init", "e", "--config", str(cfg), "--db", db]) == 0
    assert main(["round", "e", "--strategy", "ens_mi", "--db", db]) == 0
    with open_db(db).connect() as c:
        rounds = pd.read_sql(text("SELECT round_index, checkpoint_path, checkpoint_sha256, train_steps "
                                  "FROM rounds ORDER BY round_index"), c)
        scores = pd.read_sql(text("SELECT s.frame_id, s.ens_mi FROM scores s JOIN rounds r ON r.id = s.round_id "
                                  "WHERE r.round_index = 1"), c)
        taken = pd.read_sql(text("SELECT a.frame_id FROM acquisitions a JOIN rounds r ON r.id = a.round_id "
                                 "WHERE r.round_index = 1"), c)
    # round 0 trains 1 step per member, round 1 (min_steps) 1 more from each round-0 member.
    assert rounds["train_steps"].tolist() == [2, 2]
    r0 = rounds.iloc[0]
    manifest = Path(r0["checkpoint_path"])
    assert r0["checkpoint_sha256"] == sha256_file(manifest)
    assert len(member_paths(manifest, 2)) == 2
    assert scores["ens_mi"].notna().all() and len(scores) == 3
    assert taken["frame_id"].tolist() == [int(scores.sort_values("ens_mi", ascending=False, kind="stable")
                                              ["frame_id"].iloc[0])]
    # Round 2 scores the pool with round 1's ensemble: a member changed since is refused.
    m1 = member_path(rounds.iloc[1]["checkpoint_path"], 1)
    m1.write_bytes(m1.read_bytes() + b"\0")
    capsys.readouterr()
    assert main(["round", "e", "--strategy", "ens_mi", "--db", db]) == 1
    assert "member 1" in capsys.readouterr().err
