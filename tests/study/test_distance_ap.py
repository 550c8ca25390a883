"""AP per range bin of a finished study's checkpoints (alwork.study.distance_ap and
scripts/distance_ap.py): the rounds' own evaluation path, resumable, checkpoints verified."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest
from sqlalchemy import select, update

from alwork.backends.detector import DetectorBackend
from alwork.errors import AlworkError
from alwork.pool import open_db, transaction
from alwork.pool.schema import Experiment, Frame, FrameResult, Metric, Round
from alwork.study.distance_ap import (
    DISTANCE_AP_CSV,
    DISTANCE_AP_CSV_COLUMNS,
    DISTANCE_AP_MD,
    LAST,
    distance_ap_markdown,
    paired_by_bin,
    round_indices,
    write_distance_ap,
)
from tiny import STUDY, write_tiny

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"


def _stored(engine, experiment: str, round_index: int) -> tuple[dict[str, float], int]:
    """The round's stored urban metrics and its urban GT count at 3D IoU 0.5 (tp + fn)."""
    with transaction(engine, read_only=True) as s:
        rnd = s.execute(select(Round).join(Experiment).where(
            Experiment.name == experiment, Round.round_index == round_index)).scalar_one()
        metrics = dict(s.execute(select(Metric.name, Metric.value).where(
            Metric.round_id == rnd.id, Metric.split == "test_urban")).all())
        counts = s.execute(select(FrameResult.tp, FrameResult.fn).join(Frame).where(
            FrameResult.round_id == rnd.id, FrameResult.iou == 0.5, Frame.split == "test_urban")).all()
    return metrics, sum(tp + fn for tp, fn in counts)


def _stored_counts(engine, experiment: str, round_index: int) -> list[tuple]:
    """The round's stored per-frame (key, iou, tp, fp, fn) of its urban test frames."""
    with transaction(engine, read_only=True) as s:
        rnd = s.execute(select(Round).join(Experiment).where(
            Experiment.name == experiment, Round.round_index == round_index)).scalar_one()
        return sorted(s.execute(select(Frame.key, FrameResult.iou, FrameResult.tp, FrameResult.fp, FrameResult.fn)
                                .join(Frame).where(FrameResult.round_id == rnd.id,
                                                   Frame.split == "test_urban")).all())


def test_rounds_asked_for_are_those_the_run_finished():
    assert round_indices([0, LAST], [0, 1, 2]) == [0, 2]
    assert round_indices([0, LAST], [0]) == [0]
    assert round_indices([1, 5, LAST, 2], [2, 0, 1]) == [1, 2]
    assert round_indices([0, LAST], []) == []


def test_a_studys_rounds_per_range_bin_resumable_and_verified(finished_tiny_study, tmp_path, monkeypatch):
    tmp, _, db, _ = finished_tiny_study
    monkeypatch.setenv("ALWORK_RUNS", str(tmp / "a" / "runs"))
    engine = open_db(db)
    calls = []
    evaluate = DetectorBackend.test_results
    monkeypatch.setattr(DetectorBackend, "test_results",
                        lambda self, ckpt, split, frames: calls.append(Path(ckpt).parent.name)
                        or evaluate(self, ckpt, split, frames))
    out = tmp_path / "report"
    path = write_distance_ap(engine, "tiny", out)
    table = pd.read_csv(path)
    assert list(table.columns) == DISTANCE_AP_CSV_COLUMNS
    runs = table.drop_duplicates(["strategy", "seed", "round"])
    # Round 0 and the last of each run: random 3 rounds (random_rounds), mi and the A/A
    # control 2, the full-pool reference 1; three bins at two thresholds each.
    last = {"random": 3, "mi": 2, "random_aa": 2, "full": 1}
    assert sorted(runs[["strategy", "seed", "round"]].itertuples(index=False, name=None)) == sorted(
        (st, seed, r) for st in last for seed in (0, 1) for r in (0, last[st]))
    assert (table.groupby(["strategy", "seed", "round"]).size() == 6).all()
    # Round 0 is one checkpoint per seed, shared by its four runs: evaluated once a seed;
    # so is any later checkpoint two runs trained alike (same picks, same weights).
    with transaction(engine, read_only=True) as s:
        digests = dict(s.execute(select(Experiment.name, Round.checkpoint_sha256).join(Round)
                                 .where(Round.round_index == 0)).all())
        ends = {(name, r): sha for name, r, sha in s.execute(
            select(Experiment.name, Round.round_index, Round.checkpoint_sha256).join(Round)).all()}
    assert len(set(digests.values())) == 2
    evaluated = {ends[(f"tiny-{st}-s{seed}", r)] for st, seed, r in runs[["strategy", "seed", "round"]]
                 .itertuples(index=False, name=None)}
    assert len(calls) == len(evaluated) <= 2 + 2 * len(last)
    # Labeled frames: 3 highway frames, then 2 more per round; the reference labels all 6 pool frames.
    labeled = runs.set_index(["strategy", "round"])["labeled_frames"]
    assert labeled[("mi", 0)].tolist() == [3, 3] and labeled[("mi", 2)].tolist() == [7, 7]
    assert labeled[("full", 1)].tolist() == [9, 9]
    # The tiny grid reaches 16 m ahead and 8 m aside, so every box is in 0-20 m: its AP is
    # the one the round stored from the same detections, and the other bins are empty.
    near = table[table["bin"] == "0-20"]
    for row in near[near["iou"] == 0.5].itertuples(index=False):
        metrics, n_gt = _stored(engine, f"tiny-{row.strategy}-s{row.seed}", row.round)
        assert row.ap_r40 == metrics["ap"] and row.n_gt == n_gt
        (far,) = near[(near["strategy"] == row.strategy) & (near["seed"] == row.seed)
                      & (near["round"] == row.round) & (near["iou"] == 0.7)]["ap_r40"]
        assert far == metrics["ap@0.7"]
    # The detections are the round's own: the per-frame counts they give (at the model's
    # score threshold) are the ones the round stored.
    from alwork.eval.run import frame_counts
    from alwork.experiment import experiment_settings
    from alwork.model.train import load_detector
    from alwork.names import runs_dir
    from alwork.pool.store import frame_refs, get_experiment, get_round

    with transaction(engine, read_only=True) as s:
        exp = get_experiment(s, "tiny-mi-s0")
        ckpt, frames = Path(get_round(s, exp, 2).checkpoint_path), frame_refs(s, exp.id, "test_urban")
        settings = experiment_settings(s, "tiny-mi-s0")
    backend = DetectorBackend(settings, runs_dir("tiny-mi-s0"))
    results = backend.test_results(ckpt, "test_urban", frames)
    again = frame_counts(results, score_threshold=load_detector(ckpt)[0].config.score_threshold)
    stored = _stored_counts(engine, "tiny-mi-s0", 2)
    assert sorted((frames[f].key, iou, tp, fp, fn) for f, iou, tp, fp, fn in again.itertuples(index=False)) == stored
    assert sum(len(r.det_scores) for r in results) > 0
    empty = table[table["bin"] != "0-20"]
    assert (empty["n_gt"] == 0).all() and empty["ap_r40"].isna().all()
    md = (out / DISTANCE_AP_MD).read_text()
    assert "| strategy | round | seeds | labeled_frames | AP@0.5 0-20 m |" in md

    # Resumed: the rows written are kept, and only a missing run's round is evaluated.
    before = path.read_bytes()
    calls.clear()
    assert write_distance_ap(engine, "tiny", out) == path and not calls
    assert path.read_bytes() == before
    table[~((table["strategy"] == "mi") & (table["seed"] == 1) & (table["round"] == 2))].to_csv(path, index=False)
    write_distance_ap(engine, "tiny", out)
    assert calls == ["tiny-mi-s1"] and path.read_bytes() == before
    engine.dispose()

    # A checkpoint whose bytes are not what its round stored is refused: the runs before
    # it are kept, its round is not written.
    copy = tmp_path / "copy.sqlite"
    shutil.copyfile(db.removeprefix("sqlite:///"), copy)
    changed = open_db(f"sqlite:///{copy}")
    with transaction(changed) as s:
        exp_id = s.execute(select(Experiment.id).where(Experiment.name == "tiny-mi-s0")).scalar_one()
        s.execute(update(Round).where(Round.experiment_id == exp_id, Round.round_index == 2)
                  .values(checkpoint_sha256="0" * 64))
    with pytest.raises(AlworkError, match="round_002.pt of round 2 has changed since it was stored"):
        write_distance_ap(changed, "tiny", tmp_path / "changed", rounds=[LAST])
    kept = pd.read_csv(tmp_path / "changed" / DISTANCE_AP_CSV)
    assert "random" in set(kept["strategy"]) and "mi" not in set(kept["strategy"])
    changed.dispose()

    # The script: the study's report folder by default (the shared study's config with
    # another out), the rows already there kept.
    monkeypatch.syspath_prepend(str(SCRIPTS))
    import distance_ap

    config = write_tiny(tmp_path / "study.toml", STUDY, tmp / "a", study={"out": str(tmp_path / "reports")})
    report = tmp_path / "reports" / "tiny"
    report.mkdir(parents=True)
    shutil.copyfile(path, report / DISTANCE_AP_CSV)
    calls.clear()
    distance_ap.main([str(config), "--db", db])
    assert not calls and (report / DISTANCE_AP_MD).read_text() == md


def test_paired_by_bin_pairs_the_last_round_with_random_and_its_control_seed_by_seed():
    rows = []
    # Seed s: random 0.40 + s/100, random_aa 0.42 + s/100, mi 0.45 + s/100 in bin 0-20;
    # bin 20-40 has no vehicle on seed 1 (nan AP), so it pairs on seed 0 only.
    for s in (0, 1):
        for strategy, ap in (("random", 0.40), ("random_aa", 0.42), ("mi", 0.45), ("full", 0.9)):
            rows.append(dict(strategy=strategy, seed=s, round=0, labeled_frames=10, bin="0-20", iou=0.5,
                             ap_r40=0.3, n_gt=5))
            rows.append(dict(strategy=strategy, seed=s, round=2, labeled_frames=14, bin="0-20", iou=0.5,
                             ap_r40=ap + s / 100, n_gt=5))
            rows.append(dict(strategy=strategy, seed=s, round=2, labeled_frames=14, bin="20-40", iou=0.5,
                             ap_r40=float("nan") if s else ap, n_gt=0 if s else 3))
    paired = paired_by_bin(pd.DataFrame(rows))
    mi = paired[paired["strategy"] == "mi"].set_index("bin")
    # mi - (random + random_aa) / 2 = 0.45 - 0.41 on both seeds: +0.04, no spread.
    assert mi.loc["0-20", "aubc_diff"] == pytest.approx(0.04) and mi.loc["0-20", "n_seeds"] == 2
    assert mi.loc["20-40", "n_seeds"] == 1 and mi["round"].tolist() == [2, 2]
    aa = paired[paired["strategy"] == "random_aa"].set_index("bin")
    assert aa.loc["0-20", "aubc_diff"] == pytest.approx(0.02) and aa.loc["0-20", "baseline"] == "random"
    assert set(paired["strategy"]) == {"random", "random_aa", "mi"}  # the reference is not a rule
    text = distance_ap_markdown(pd.DataFrame(rows), paired)
    assert "## Paired with random per bin, round 2 (exploratory)" in text
    assert "| mi | random + random_aa | 2 | +0.040 [+0.040, +0.040] |" in text
