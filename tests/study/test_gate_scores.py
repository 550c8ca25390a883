"""The gate measured on a study's own round-0 models: gate_scores.csv written once by the
study, read by the gate, kept by later reports, and the fallback without checkpoints."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import select

from alwork.pool import open_db, transaction
from alwork.pool.schema import Experiment, Frame, FrameResult, Round
from alwork.study.gate import MIN_FRAMES, NOT_RANKING, study_gates
from alwork.study.gate_scores import GATE_SCORE_KEYS, GATE_SCORES, write_gate_scores
from alwork.study.report import write_report
from alwork.study.tables import study_experiments
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from html_study import build_study

PLANTED = 12  # urban test frames per experiment with planted errors


def _plant_errors(engine, tmp_path) -> None:
    """Per experiment, PLANTED more urban test frames whose round-0 errors are i + seed % 2
    (FP i, FN seed % 2)."""
    with transaction(engine) as s:
        for exp in s.execute(select(Experiment)).scalars():
            r0 = s.execute(select(Round).where(Round.experiment_id == exp.id, Round.round_index == 0)).scalar_one()
            seed = int(exp.config["seed"])
            for i in range(PLANTED):
                f = Frame(experiment_id=exp.id, key=f"test_urban/x{i:05d}", path=str(tmp_path), source="sim",
                          domain="urban", split="test_urban", n_boxes=2)
                s.add(f)
                s.flush()
                s.add(FrameResult(round_id=r0.id, frame_id=f.id, iou=0.5, tp=0, fp=i, fn=seed % 2))


def _gates(engine, study: str = "pg", **kwargs):
    """:func:`study_gates` of ``study``, read in one read-only transaction as a report reads it."""
    with transaction(engine, read_only=True) as s:
        return study_gates(s, study_experiments(s, study), **kwargs)


def test_planted_scores_equal_to_the_errors_rank_them_perfectly(tmp_path):
    """mi equal to the errors gives Spearman 1 on each seed, se their negative -1; the
    source names this study's round-0 models, frames and seeds."""
    engine = build_study(tmp_path, seeds={"random": (0, 1), "mi": (0, 1), "entropy": (0,)}, full=False)
    _plant_errors(engine, tmp_path)
    rows = [{"seed": seed, "experiment": f"pg-random-s{seed}", "frame_key": f"test_urban/x{i:05d}",
             "mi": float(i + seed % 2), "se": -float(i)} for seed in (0, 1) for i in range(PLANTED)]
    path = tmp_path / GATE_SCORES
    pd.DataFrame(rows).to_csv(path, index=False)
    gates = {g.strategy: g for g in _gates(engine, scores_csv=path)}
    assert sorted(gates) == ["entropy", "mi"]
    assert gates["mi"].spearman == pytest.approx(1.0) and gates["mi"].sentence is None
    assert gates["mi"].source == "measured on this study's round-0 models: 24 urban test frames, 2 seeds"
    assert gates["entropy"].spearman == pytest.approx(-1.0) and gates["entropy"].sentence == NOT_RANKING
    assert gates["entropy"].source == "measured on this study's round-0 models: 12 urban test frames, 1 seed"
    # Seed 1's scores reversed: the mean of the per-seed Spearman, (1 + -1) / 2.
    flipped = pd.DataFrame(rows).assign(mi=lambda d: np.where(d["seed"] == 1, -d["mi"], d["mi"]))
    flipped.to_csv(path, index=False)
    (mi,) = [g for g in _gates(engine, scores_csv=path) if g.strategy == "mi"]
    assert mi.spearman == pytest.approx(0.0)
    engine.dispose()


def test_without_round0_checkpoints_nothing_is_scored_and_the_report_says_why(tmp_path):
    engine = build_study(tmp_path, seeds={"random": (0, 1), "mi": (0, 1)}, full=False)  # no checkpoints
    out = tmp_path / "out"
    assert write_gate_scores(engine, "pg", out) is None
    assert not (out / GATE_SCORES).exists()
    write_report(engine, "pg", out, detect_top=0)
    gate = pd.read_csv(out / "gate.csv")
    assert gate["gate"].tolist() == [NOT_RANKING] and math.isnan(gate["spearman"].iloc[0])
    why = "no gate_scores.csv: no round-0 checkpoint of seeds 0, 1 is on disk"
    assert why in gate["source"].iloc[0]
    assert why in (out / "report.md").read_text()
    engine.dispose()


def test_the_study_scores_its_round0_models_once_and_the_gate_reads_them(finished_tiny_study, tmp_path,
                                                                         monkeypatch):
    tmp, _, db, _ = finished_tiny_study
    report = tmp / "a" / "reports" / "tiny"
    written = report / GATE_SCORES
    scores = pd.read_csv(written)
    assert list(scores.columns) == [*GATE_SCORE_KEYS, *SCORE_COLUMNS]
    # Every seed's urban test frames (test_urban = 2), as its runs' database holds them.
    engine = open_db(db)
    with transaction(engine, read_only=True) as s:
        keys = set(s.execute(select(Frame.key).join(Experiment).where(
            Experiment.name == "tiny-mi-s0", Frame.split == "test_urban")).scalars())
    assert scores.groupby("seed").size().to_dict() == {0: 2, 1: 2}
    assert set(scores.loc[scores["seed"] == 0, "frame_key"]) == keys
    assert scores[["mi", "se", "tv", "softmax_entropy"]].notna().all().all()
    assert (scores["mi"] >= 0).all()
    # Two frames a seed are fewer than the gate needs: the gate says so and falls back.
    gate = pd.read_csv(report / "gate.csv")
    assert gate["strategy"].tolist() == ["mi"]
    assert f"gate_scores.csv has fewer than {MIN_FRAMES} urban test frames" in gate["source"].iloc[0]

    # A second report keeps the file: nothing is scored again.
    out = tmp_path / "again"
    shutil.copytree(report, out)
    before = (out / GATE_SCORES).read_bytes()

    def no_scoring(*args, **kwargs):
        raise AssertionError("scored again")

    monkeypatch.setenv("ALWORK_RUNS", str(tmp / "a" / "runs"))
    monkeypatch.setattr("alwork.backends.plugins.make_backend", no_scoring)
    assert write_gate_scores(engine, "tiny", out) == out / GATE_SCORES
    assert (out / GATE_SCORES).read_bytes() == before
    # A seed the file lacks is scored, and only that one: the same numbers as the study's.
    monkeypatch.undo()
    monkeypatch.setenv("ALWORK_RUNS", str(tmp / "a" / "runs"))
    from alwork.backends import plugins

    made, make = [], plugins.make_backend
    monkeypatch.setattr(plugins, "make_backend", lambda settings, run_dir, **kw: made.append(run_dir.name)
                        or make(settings, run_dir, **kw))
    scores[scores["seed"] == 0].to_csv(out / GATE_SCORES, index=False)
    write_gate_scores(engine, "tiny", out)
    assert made == [scores.loc[scores["seed"] == 1, "experiment"].iloc[0]]
    pd.testing.assert_frame_equal(pd.read_csv(out / GATE_SCORES), scores)
    engine.dispose()
