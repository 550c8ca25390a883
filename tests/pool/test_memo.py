"""The memo of scores and evaluations (:mod:`alwork.memo`): a second run of one seed gets
its sibling's results, with its own frame ids, without running the model; anything that
could change a result (a label, the checkpoint, the settings) makes it compute afresh."""

import shutil
from dataclasses import replace

import pandas as pd
import pytest
import torch

import alwork.backends.detector
from alwork.backends.detector import DetectorBackend
from alwork.data.bev import BevGrid
from alwork.model.checkpoint import load_checkpoint, save_checkpoint
from alwork.memo import Memo
from alwork.model import ModelConfig
from alwork.pool import FrameRef
from alwork.uncertainty.frame_scores import ScoringConfig
from alwork.config.settings import Settings
from alwork.sim import LidarConfig, write_dataset
from alwork.model.train import TrainConfig, build_detector, resolved_config

GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), resolution=0.25)
MODEL = ModelConfig(variant="epistemic_aleatoric", rpn_pre_nms_top_n_test=200,
                    rpn_post_nms_top_n_test=20, fc_width=64)
SETTINGS = Settings(seed=7, grid=GRID, scoring=ScoringConfig(mc_samples=3, batch_size=2, aggregate="sum"))


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """Three simulated urban frames and an untrained checkpoint."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("memo_src")
    write_dataset(root / "pool_urban", "urban", 3, seed=5,
                  lidar_cfg=LidarConfig(max_range=24.0, azimuth_resolution_deg=0.4))
    ckpt = root / "round_000.pt"
    config = resolved_config(GRID, MODEL, TrainConfig(), SETTINGS.labels, 1)
    save_checkpoint(ckpt, {"config": config, "model_state": build_detector(MODEL, GRID, 1).state_dict()})
    return root


def _run(source, tmp_path, name: str, first_id: int, settings: Settings = SETTINGS):
    """A run of its own: a copy of the frames and the checkpoint, its pool ids from
    ``first_id``, and a backend whose run folder sits under the shared ``tmp_path/runs``."""
    data = tmp_path / "data" / name
    if not data.exists():
        shutil.copytree(source / "pool_urban", data / "pool_urban")
    run_dir = tmp_path / "runs" / name
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = run_dir / "round_000.pt"
    shutil.copyfile(source / "round_000.pt", ckpt)
    split = str(data / "pool_urban" / "training")
    refs = [FrameRef(first_id + i, f"pool_urban/{i:06d}", split, "sim", "urban", "pool", None, None)
            for i in range(3)]
    return DetectorBackend(settings, run_dir), ckpt, refs


class Counting:
    """Wraps ``mc_over_samples`` to count how often the model really runs."""

    def __init__(self, monkeypatch):
        self.calls = 0
        real = alwork.backends.detector.mc_over_samples

        def counted(*args, **kwargs):
            self.calls += 1
            return real(*args, **kwargs)

        monkeypatch.setattr(alwork.backends.detector, "mc_over_samples", counted)


def test_a_sibling_run_gets_the_same_scores_and_evaluation_with_its_own_frame_ids(source, tmp_path, monkeypatch):
    mc = Counting(monkeypatch)
    a, ckpt_a, refs_a = _run(source, tmp_path, "a", 10)
    b, ckpt_b, refs_b = _run(source, tmp_path, "b", 50)
    scores_a, eval_a = a.score(ckpt_a, refs_a), a.evaluate(ckpt_a, "test_urban", refs_a)
    assert mc.calls == 2
    scores_b, eval_b = b.score(ckpt_b, refs_b), b.evaluate(ckpt_b, "test_urban", refs_b)
    assert mc.calls == 2  # nothing ran for b
    assert scores_b["frame_id"].tolist() == [50, 51, 52]
    assert eval_b.per_frame["frame_id"].tolist() == [i + 40 for i in eval_a.per_frame["frame_id"]]
    pd.testing.assert_frame_equal(scores_a.drop(columns=["frame_id", "feature"]),
                                  scores_b.drop(columns=["frame_id", "feature"]))
    assert all((fa == fb).all() for fa, fb in zip(scores_a["feature"], scores_b["feature"]))
    assert eval_b.metrics == eval_a.metrics
    # And what b got is what it would have computed itself.
    fresh = Memo(None)
    b.memo = fresh
    pd.testing.assert_frame_equal(b.score(ckpt_b, refs_b).drop(columns="feature"), scores_b.drop(columns="feature"))
    assert mc.calls == 3


def test_a_changed_label_another_checkpoint_or_other_settings_compute_afresh(source, tmp_path, monkeypatch):
    mc = Counting(monkeypatch)
    a, ckpt_a, refs_a = _run(source, tmp_path, "a", 10)
    base = a.evaluate(ckpt_a, "test_urban", refs_a)
    assert mc.calls == 1

    b, ckpt_b, refs_b = _run(source, tmp_path, "b", 10)
    label = tmp_path / "data" / "b" / "pool_urban" / "training" / "label_2" / "000001.txt"
    label.write_text(label.read_text().splitlines()[0] + "\n")  # one object left of frame 1
    changed = b.evaluate(ckpt_b, "test_urban", refs_b)
    assert mc.calls == 2
    gt = lambda e: e.per_frame.groupby("frame_id")[["tp", "fn"]].sum().sum(axis=1)  # noqa: E731
    assert gt(changed)[11] < gt(base)[11]  # the new label was read, not the memo's

    c, ckpt_c, refs_c = _run(source, tmp_path, "c", 10)
    state = load_checkpoint(ckpt_c)
    next(iter(state["model_state"].values())).add_(1.0)
    save_checkpoint(ckpt_c, state)
    c.evaluate(ckpt_c, "test_urban", refs_c)
    assert mc.calls == 3

    more_passes = replace(SETTINGS, scoring=replace(SETTINGS.scoring, mc_samples=4))
    d, ckpt_d, refs_d = _run(source, tmp_path, "d", 10, more_passes)
    d.evaluate(ckpt_d, "test_urban", refs_d)
    assert mc.calls == 4
    # The frames in another order are another entry (each frame keeps its own counts).
    e, ckpt_e, refs_e = _run(source, tmp_path, "e", 10)
    e.evaluate(ckpt_e, "test_urban", refs_e[::-1])
    assert mc.calls == 5


def test_memo_off_or_a_broken_entry_computes(source, tmp_path, monkeypatch):
    mc = Counting(monkeypatch)
    monkeypatch.setenv("ALWORK_MEMO", "0")
    a, ckpt_a, refs_a = _run(source, tmp_path, "a", 10)
    a.score(ckpt_a, refs_a)
    a.score(ckpt_a, refs_a)
    assert mc.calls == 2
    assert not (tmp_path / "runs" / "_memo").exists()

    monkeypatch.delenv("ALWORK_MEMO")
    b, ckpt_b, refs_b = _run(source, tmp_path, "b", 10)
    first = b.score(ckpt_b, refs_b)
    (entry,) = (tmp_path / "runs" / "_memo").glob("score-*.pkl")
    entry.write_bytes(entry.read_bytes()[:100])  # a truncated file, as a full disk leaves
    again = b.score(ckpt_b, refs_b)
    assert mc.calls == 4
    pd.testing.assert_frame_equal(first.drop(columns="feature"), again.drop(columns="feature"))
