"""``DetectorBackend.score`` / ``.evaluate`` with the real (untrained, tiny) detector on
three simulated frames: the rows a round stores are the frames' MC-dropout frame scores,
and the metrics a round logs are the evaluation of the right detections under the right
names (checked against hand-designed detections with known P/R/F1 and AP)."""

import math
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch

import alwork.model.train
from alwork.backends.detector import DetectorBackend, frame_id_of
from alwork.data.bev import BevGrid
from alwork.model.checkpoint import load_checkpoint, save_checkpoint
from alwork.data.dataset import KittiDataset
from alwork.eval.run import evaluate_detections, headline, predict
from alwork.model.detector import ScoredBoxes
from alwork.uncertainty.mc import as_detections, mc_over_samples
from alwork.model import ModelConfig
from alwork.pool import FrameRef
from alwork.data.samples import load_samples
from alwork.uncertainty.frame_scores import ScoringConfig, frame_scores
from alwork.seeding import derive_seed
from alwork.config.settings import Settings
from alwork.sim import LidarConfig, write_dataset
from alwork.model.train import TrainConfig, build_detector, load_detector, resolved_config

GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), resolution=0.25)
SMALL = {"rpn_pre_nms_top_n_test": 200, "rpn_post_nms_top_n_test": 20, "fc_width": 64}
METRIC_KEYS = {"f1@0.5", "f1@0.7", "ap", "ap@0.7", "f1_bev@0.5", "ap_bev@0.7"}


@pytest.fixture(autouse=True)
def no_memo(monkeypatch):
    """These tests replace the model's outputs; the memo (alwork.memo) would hand back the
    real ones computed earlier for the same checkpoint and frames."""
    monkeypatch.setenv("ALWORK_MEMO", "0")


@dataclass
class World:
    refs: list  # FrameRefs of the three frames, pool ids 10, 11, 12
    settings: Settings
    ckpts: dict  # variant name -> untrained checkpoint
    root: Path
    samples: list  # the frames as Samples, read independently of the backend
    backend: DetectorBackend  # shared, so each frame is encoded once for the module


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("backend")
    # A short-range, coarse scan keeps the frames cheap to encode; the 16 m grid sees it all.
    write_dataset(root / "pool_urban", "urban", 3, seed=5,
                  lidar_cfg=LidarConfig(max_range=24.0, azimuth_resolution_deg=0.4))
    ds = KittiDataset(root / "pool_urban")
    refs = [FrameRef(10 + i, f"pool_urban/{i:06d}", str(ds.split_dir), "sim", "urban", "pool", None, None)
            for i in range(3)]
    settings = Settings(seed=7, grid=GRID, scoring=ScoringConfig(mc_samples=3, batch_size=2, aggregate="sum"))
    ckpts = {}
    for name, cfg in {
        "epistemic_aleatoric": ModelConfig(variant="epistemic_aleatoric", **SMALL),
        "epistemic": ModelConfig(variant="epistemic", **SMALL),
        "baseline": ModelConfig(variant="baseline", **SMALL),
        "strict": ModelConfig(variant="epistemic", score_threshold=0.9, **SMALL),
        "lenient": ModelConfig(variant="baseline", score_threshold=0.25, **SMALL),
    }.items():
        model = build_detector(cfg, GRID, seed=1)
        ckpts[name] = root / f"{name}.pt"
        config = resolved_config(GRID, cfg, TrainConfig(), settings.labels, 1)
        save_checkpoint(ckpts[name], {"config": config, "model_state": model.state_dict()})
    samples = load_samples(ds, GRID, settings.labels, ["000000", "000001", "000002"])
    return World(refs, settings, ckpts, root, samples, DetectorBackend(settings, root))




def test_score_rows_are_the_frame_scores_of_the_frames_in_the_order_given(world):
    """Each row is frame_scores of that frame's MC result (the configured N, seed and
    aggregation), its frame id and its pooled backbone feature, in the order asked for."""
    w = world
    order = [2, 0, 1]
    df = w.backend.score(w.ckpts["epistemic_aleatoric"], [w.refs[i] for i in order])
    assert df["frame_id"].tolist() == [12, 10, 11]

    model, _ = load_detector(w.ckpts["epistemic_aleatoric"])
    samples = [w.samples[i] for i in order]
    floor = w.settings.scoring.prob_floor
    mc = mc_over_samples(model, samples, 3, w.settings.seed, 2, score_threshold=floor)
    for (_, row), f in zip(df.iterrows(), mc):
        for key, value in frame_scores(f, w.settings.scoring).items():
            assert row[key] == pytest.approx(value, rel=1e-6, abs=1e-12, nan_ok=True), key
        # The count a user reads is the number of fused detections at the floor.
        assert row["n_detections"] == int((f.scores >= floor).sum())
        assert row["feature"].dtype == np.float32
        np.testing.assert_array_equal(row["feature"], f.pooled.numpy())
    assert all(np.isfinite(df[c]).all() for c in ("se", "mi", "tv", "aleatoric", "softmax_entropy"))
    # The frames differ, and so do their rows (no row was computed from another frame).
    assert df["tv"].nunique() == 3
    # Another MC sample count gives other scores: the setting reaches the sampler.
    other = frame_scores(mc_over_samples(model, samples[:1], 4, w.settings.seed)[0], w.settings.scoring)
    assert other["mi"] != pytest.approx(df["mi"].iloc[0], rel=1e-6)


def test_score_of_a_model_without_aleatoric_head_leaves_that_column_missing(world):
    df = world.backend.score(world.ckpts["epistemic"], world.refs)
    assert df["aleatoric"].isna().all()
    assert np.isfinite(df["mi"]).all() and (df["se"] > 0).all()


def test_detections_down_to_the_scoring_floor_count_even_below_the_model_threshold(world):
    """``scoring.prob_floor`` decides which detections count. A model whose detection
    threshold (0.9) lies above the floor (0.3) must not hide the detections in between;
    before the fix every frame of this untrained model (p ~ 0.5) had n_detections = 0 and
    was scored by the fallback."""
    w = world
    s = replace(w.settings, scoring=replace(w.settings.scoring, prob_floor=0.3))
    df = DetectorBackend(s, w.root).score(w.ckpts["strict"], w.refs)
    assert (df["n_detections"] > 0).all()
    model, _ = load_detector(w.ckpts["strict"])
    mc = mc_over_samples(model, w.samples, 3, s.seed, 2, score_threshold=0.3)
    assert df["se"].tolist() == pytest.approx([frame_scores(f, s.scoring)["se"] for f in mc], rel=1e-6)


def _designed_detections(samples):
    """Every valid vehicle detected exactly (score 0.9), except frame 0's first one,
    raised by h/4 (3D IoU 0.6, BEV IoU 1, score 0.8), and frame 1's first one, raised by
    h/2 (3D IoU 1/3, BEV IoU 1, score 0.7); plus one false positive far from any box
    (score 0.6) in frame 2."""
    out = []
    for i, s in enumerate(samples):
        boxes = s.targets.astype(np.float64).copy()
        scores = np.full(len(boxes), 0.9)
        if i in (0, 1):
            boxes[0, 2] += boxes[0, 5] * (0.25 if i == 0 else 0.5)
            scores[0] = 0.8 if i == 0 else 0.7
        if i == 2:
            boxes = np.vstack([boxes, [8.0, 400.0, -1.0, 4.0, 1.8, 1.5, 0.0]])
            scores = np.append(scores, 0.6)
        out.append(ScoredBoxes(boxes, scores))
    return out


def _designed_metrics(n_valid: int) -> dict[str, float]:
    """By hand. At 3D 0.5 the h/2 box is a FP and its vehicle missed; at 3D 0.7 the h/4
    box too; in BEV only the far box is a FP. AP_R40: precision is 1 up to the recall of
    the TPs ranked before the first FP, and that recall is never exceeded."""
    t = n_valid
    f1 = lambda tp, fp, fn: 2 * tp / (2 * tp + fp + fn)
    r40 = lambda recall: sum(i / 40 <= recall for i in range(1, 41)) / 40
    return {
        "f1@0.5": f1(t - 1, 2, 1), "f1@0.7": f1(t - 2, 3, 2), "f1_bev@0.5": f1(t, 1, 0),
        "ap": r40((t - 1) / t), "ap@0.7": r40((t - 2) / t), "ap_bev@0.7": 1.0,
    }


def test_evaluate_of_a_deterministic_model_scores_one_pass_under_the_logged_names(world, monkeypatch):
    w = world
    result = w.backend.evaluate(w.ckpts["baseline"], "test_urban", w.refs)
    got = result.metrics
    assert set(got) == METRIC_KEYS
    model, _ = load_detector(w.ckpts["baseline"])
    dets = predict(model, w.samples, score_floor=0.05)
    assert got == pytest.approx((headline(evaluate_detections(w.samples, dets, 0.5))))
    # Per-frame counts: one row per frame and 3D IoU, summing to the logged F1s exactly.
    per_frame = result.per_frame
    assert sorted(per_frame["frame_id"].unique()) == [r.id for r in w.refs]
    assert sorted(per_frame["iou"].unique()) == [0.5, 0.7]
    for iou in (0.5, 0.7):
        tp, fp, fn = per_frame[per_frame["iou"] == iou][["tp", "fp", "fn"]].sum()
        assert (2 * tp / (2 * tp + fp + fn) if tp else 0.0) == got[f"f1@{iou}"]

    # With detections of known quality every name holds its own, distinct number.
    n_valid = sum(len(s.targets) for s in w.samples)
    assert n_valid >= 3
    monkeypatch.setattr("alwork.backends.detector.predict", lambda model, samples, **kw: _designed_detections(samples))
    expected = _designed_metrics(n_valid)
    assert len(set(expected.values())) == 6
    designed = w.backend.evaluate(w.ckpts["baseline"], "test_urban", w.refs)
    assert designed.metrics == pytest.approx(expected)
    # The designed detections' counts, by hand: at 0.5 one miss and two false alarms in
    # all, at 0.7 two misses and three false alarms (see _designed_detections).
    at = designed.per_frame.groupby("iou")[["tp", "fp", "fn"]].sum()
    assert at.loc[0.5].tolist() == [n_valid - 1, 2, 1]
    assert at.loc[0.7].tolist() == [n_valid - 2, 3, 2]


def test_ap_counts_detections_below_the_f1_threshold(world, monkeypatch):
    """P/R/F1 use detections at the model's threshold (0.5); AP ranks all of them down to
    a low floor. Exact detections all scored 0.3: F1 = 0 but AP = 1."""
    w = world

    def low(model, samples, score_floor=None, **kw):
        # Like predict: nothing below the floor asked for (the model's threshold if none).
        floor = model.config.score_threshold if score_floor is None else score_floor
        out = []
        for s in samples:
            boxes = s.targets.astype(np.float64) if 0.3 >= floor else np.zeros((0, 7))
            out.append(ScoredBoxes(boxes, np.full(len(boxes), 0.3)))
        return out

    monkeypatch.setattr("alwork.backends.detector.predict", low)
    got = w.backend.evaluate(w.ckpts["baseline"], "test_urban", w.refs).metrics
    assert got == pytest.approx({"f1@0.5": 0.0, "f1@0.7": 0.0, "f1_bev@0.5": 0.0,
                                 "ap": 1.0, "ap@0.7": 1.0, "ap_bev@0.7": 1.0})


def test_perfect_detections_score_one_and_ignored_vehicles_do_not_count(world, monkeypatch):
    """Detecting exactly the vehicles gives F1 = AP = 1, also when the ignored ones
    (too few points, outside the grid) are detected too: neither TP nor FP."""
    w = world
    assert any(s.ignore.any() for s in w.samples)

    def perfect(model, samples, **kw):
        return [ScoredBoxes(s.boxes.astype(np.float64), np.full(len(s.boxes), 0.9)) for s in samples]

    monkeypatch.setattr("alwork.backends.detector.predict", perfect)
    got = w.backend.evaluate(w.ckpts["baseline"], "test_urban", w.refs).metrics
    assert got == pytest.approx(dict.fromkeys(METRIC_KEYS, 1.0))


def test_evaluate_of_an_epistemic_model_scores_the_fused_mc_detections(world, monkeypatch):
    """The epistemic variants are evaluated on their fused MC detections (mean
    probability, mean corners, down to 0.05 for AP), not on a deterministic pass."""
    w = world
    model, _ = load_detector(w.ckpts["epistemic"])
    mc = mc_over_samples(model, w.samples, 3, w.settings.seed, 2, score_threshold=0.05)
    want = (headline(evaluate_detections(w.samples, as_detections(mc), 0.5)))

    def no_predict(*a, **kw):
        raise AssertionError("an epistemic model was evaluated on a deterministic pass")

    monkeypatch.setattr("alwork.backends.detector.predict", no_predict)
    evaluated = []

    def spy(frames):
        evaluated.extend(as_detections(frames))
        return evaluated[-len(frames):]

    monkeypatch.setattr("alwork.backends.detector.as_detections", spy)
    assert w.backend.evaluate(w.ckpts["epistemic"], "test_urban", w.refs).metrics == pytest.approx(want)
    # AP sees fused detections below the model's 0.5 threshold (this untrained model's
    # probabilities lie just under 0.5), down to a low floor.
    scores = np.concatenate([d.scores for d in evaluated])
    assert len(scores) > 0 and scores.min() >= 0.05 and (scores < 0.5).all()
    # ... and they are the MC-dropout passes of the configured N and seed, fused.
    for got_d, want_d in zip(evaluated, as_detections(mc)):
        np.testing.assert_array_equal(got_d.boxes, want_d.boxes)
        np.testing.assert_array_equal(got_d.scores, want_d.scores)

    # What is evaluated is exactly what as_detections makes of the frames' MC results.
    seen = []

    def designed(frames):
        seen.append([f.pooled.shape for f in frames])
        return _designed_detections(w.samples)

    monkeypatch.setattr("alwork.backends.detector.as_detections", designed)
    got = w.backend.evaluate(w.ckpts["epistemic"], "test_urban", w.refs).metrics
    assert len(seen) == 1 and len(seen[0]) == 3
    assert got == pytest.approx(_designed_metrics(sum(len(s.targets) for s in w.samples)))
    assert not any(math.isnan(v) for v in got.values())


def test_f1_counts_detections_at_the_model_threshold(world, monkeypatch):
    """P/R/F1 use the checkpoint's own ``score_threshold``: exact detections scored 0.3
    give F1 = 1 for a model that detects at 0.25 (and 0 at 0.5, above)."""
    w = world

    def exact(model, samples, **kw):
        return [ScoredBoxes(s.targets.astype(np.float64), np.full(len(s.targets), 0.3)) for s in samples]

    monkeypatch.setattr("alwork.backends.detector.predict", exact)
    got = w.backend.evaluate(w.ckpts["lenient"], "test_urban", w.refs).metrics
    assert got == pytest.approx(dict.fromkeys(METRIC_KEYS, 1.0))


def test_frame_id_is_the_last_part_of_the_pool_key():
    ref = FrameRef(1, "kitti/pool/part_a/000123", "/data/x", "kitti", "kitti", "pool", None, None)
    assert frame_id_of(ref) == "000123"
    assert frame_id_of(ref._replace(key="000007")) == "000007"


class Progress:
    """The CLI's progress protocol: ``progress(stage, total)`` returns ``advance(n, info)``;
    records ``[stage, total, advanced]`` per stage."""

    def __init__(self):
        self.calls = []

    def __call__(self, stage, total):
        self.calls.append([stage, total, 0])

        def advance(n=1, info=""):
            self.calls[-1][2] += n

        return advance


def test_progress_reports_every_frame_of_each_stage(world):
    w = world
    progress = Progress()
    backend = DetectorBackend(w.settings, w.root, progress=progress)
    backend.score(w.ckpts["epistemic"], w.refs)
    backend.evaluate(w.ckpts["epistemic"], "test_urban", w.refs[:2])
    backend.evaluate(w.ckpts["baseline"], "test_highway", w.refs)
    assert progress.calls == [["score", 3, 3], ["eval test_urban", 2, 2], ["eval test_highway", 3, 3]]


def test_frames_of_a_folder_with_unlabeled_frames_are_served(world, tmp_path):
    """A pool folder may hold frames nobody labeled yet: the labeled ones still load."""
    w = world
    folder = tmp_path / "pool"
    shutil.copytree(w.refs[0].path, folder)
    (folder / "label_2" / "000002.txt").unlink()
    refs = [r._replace(path=str(folder)) for r in w.refs[:2]]
    df = DetectorBackend(w.settings, w.root).score(w.ckpts["epistemic"], refs)
    assert df["frame_id"].tolist() == [10, 11]


def test_train_from_scratch_then_fine_tune_from_the_previous_round(world, tmp_path):
    """Round 0 trains ``train.steps`` from the seeded initialisation; a later round
    fine-tunes the given checkpoint for ``al.finetune_steps`` at ``al.finetune_lr`` under
    version 1's rule (``al.epochs = 0``); the same round trains to the same weights (a
    crashed round is trained again)."""
    w = world
    cheap = SMALL | {"rpn_pre_nms_top_n_train": 200, "rpn_post_nms_top_n_train": 16, "rpn_batch_size": 32,
                     "head_batch_size": 16}
    s = replace(w.settings, model=ModelConfig(variant="baseline", **cheap),
                train=TrainConfig(steps=2, batch_size=1, lr=1e-3, checkpoint_every=2),
                al=replace(w.settings.al, epochs=0, finetune_steps=1, finetune_lr=1e-12))
    progress = Progress()
    backend = DetectorBackend(s, tmp_path / "run", progress=progress)
    c0 = backend.train(w.refs[:2], None, 0)
    assert c0 == tmp_path / "run" / "round_000.pt"
    p0 = load_checkpoint(c0)
    assert p0["step"] == 2 and p0["n_train_frames"] == 2 and p0["config"]["train"]["lr"] == 1e-3

    c1 = backend.train(w.refs[:2], c0, 1)
    assert c1.name == "round_001.pt"
    p1 = load_checkpoint(c1)
    assert p1["step"] == 1 and p1["config"]["train"]["steps"] == 1 and p1["config"]["train"]["lr"] == 1e-12
    # Each round has its own seed, derived from the experiment's.
    assert p0["config"]["seed"] == derive_seed(s.seed, "round", 0)
    assert p1["config"]["seed"] == derive_seed(s.seed, "round", 1)
    # A step of 1e-12 leaves the weights where round 0 left them, far from a fresh start.
    init = build_detector(s.model, GRID, p0["config"]["seed"]).state_dict()
    key = next(k for k, v in p0["model_state"].items() if v.is_floating_point() and v.numel() > 100)
    assert torch.allclose(p1["model_state"][key], p0["model_state"][key], atol=1e-9)
    assert not torch.allclose(p0["model_state"][key], init[key], atol=1e-6)

    assert progress.calls == [["train", 2, 2], ["train", 1, 1]]  # one advance per step

    again = DetectorBackend(s, tmp_path / "rerun").train(w.refs[:2], None, 0)
    assert load_checkpoint(again)["weights_hash"] == p0["weights_hash"]


def test_a_round_trains_by_the_epochs_rule_with_acquired_frames_in_every_batch(world, tmp_path, monkeypatch):
    """``[al] epochs``: steps = max(min_steps, ceil(epochs * n_acquired / k)) with k
    acquired frames per batch; batches hold k acquired frames (labeled_round > 0) and the
    rest from the initial set (labeled_round 0), and the rule is in the checkpoint."""
    w = world
    s = replace(w.settings, model=ModelConfig(variant="baseline", **SMALL),
                train=TrainConfig(steps=1, batch_size=2, lr=1e-3, checkpoint_every=50),
                al=replace(w.settings.al, epochs=3.5, target_share=0.5, min_steps=4, finetune_lr=1e-12))
    initial = [r._replace(labeled_round=0) for r in w.refs[1:2]]
    acquired = [r._replace(labeled_round=r.id - 9) for r in (w.refs[0], w.refs[2])]
    labeled = [acquired[0], initial[0], acquired[1]]  # in id order the sets interleave
    backend = DetectorBackend(s, tmp_path / "run")
    # ceil(3.5 * 2 / 1) = 7 steps (one acquired frame per batch of 2).
    assert backend.planned_steps(labeled, 1, True) == 7
    assert backend.planned_steps(labeled[:2], 1, True) == 4  # ceil(3.5 * 1) = 4 = min_steps
    assert backend.planned_steps(labeled, 0, False) == 1  # round 0: train.steps
    batches = []
    make = alwork.model.train.make_batch

    def spy_batch(samples, idx, flips):
        batches.append([samples[int(i)].frame_id for i in idx])
        return make(samples, idx, flips)

    monkeypatch.setattr("alwork.model.train.make_batch", spy_batch)
    c0 = backend.train(initial, None, 0)
    batches.clear()
    c1 = backend.train(labeled, c0, 1)
    payload = load_checkpoint(c1)
    assert payload["step"] == 7 and payload["config"]["mix"] == {"n_initial": 1, "target_per_batch": 1}
    ids = {r.id: frame_id_of(r) for r in w.refs}
    acquired_ids = [ids[r.id] for r in acquired]
    assert len(batches) == 7
    assert all(b[0] in acquired_ids and b[1] == ids[initial[0].id] for b in batches)
    # Each epoch over the acquired frames sees every one of them once.
    seen = [b[0] for b in batches]
    assert all(sorted(seen[i:i + 2]) == sorted(acquired_ids) for i in (0, 2, 4))
    # The same round trained again (a crashed round is) gives the same weights, bit for bit.
    again = DetectorBackend(s, tmp_path / "rerun").train(labeled, c0, 1)
    assert load_checkpoint(again)["weights_hash"] == payload["weights_hash"]
