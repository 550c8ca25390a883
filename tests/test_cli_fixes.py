"""The command line as a new user meets it: --version, init on the README's study
config, status within 100 columns, the strategies in round --help, the report and plan
agreeing on a target, a warning when the detector finds nothing."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from alwork import __version__
from alwork.cli import main
from alwork.errors import AlworkError
from alwork.pool import Budget, RoundPlan, open_db, run_round
from alwork.config.settings import Settings
from alwork.acquire.strategies import STRATEGIES

from pool_driver import DeterministicBackend, make_experiment

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_version_prints_the_version(capsys):
    assert _run(capsys, "--version") == (0, f"alwork {__version__}\n", "")


@pytest.mark.parametrize("config", CONFIGS, ids=[c.name for c in CONFIGS])
def test_init_reads_the_experiment_part_of_every_shipped_config(config):
    from alwork.commands.common import experiment_config
    from alwork.study.design import load_study

    settings = experiment_config(config)
    assert isinstance(settings, Settings)
    # The experiment part is what a study builds its runs from.
    assert settings == load_study(config)[1]


def test_init_refuses_an_unknown_study_key_and_runs_a_study_config(tmp_path, capsys, monkeypatch, tiny_study):
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    url = f"sqlite:///{tmp_path}/alwork.sqlite"
    bad = tiny_study("bad.toml", study={"runds": 3})
    code, out, err = _run(capsys, "init", "x", "--config", bad, "--db", url)
    assert (code, out) == (1, "") and err.count("\n") == 1 and "study.runds: unknown key" in err, err
    assert not (tmp_path / "alwork.sqlite").exists()

    cfg = tiny_study()
    code, out, err = _run(capsys, "init", "x", "--config", cfg, "--db", url)
    assert code == 0, err
    assert f"note: {cfg} is a study config; using its experiment part (all but [study])" in err
    assert out.startswith("x: ") and "x round 0 [initial] done" in out


def test_status_fits_100_columns_and_keeps_every_number(tmp_path, capsys, deterministic_backend):
    url = f"sqlite:///{tmp_path}/pool.sqlite"
    make_experiment(url, "e", tmp_path / "work")
    engine = open_db(url)
    run_round(engine, "e", deterministic_backend, RoundPlan("mi_diverse", Budget("frames", 5)))
    engine.dispose()
    code, out, _ = _run(capsys, "status", "e", "--db", url)
    assert code == 0
    assert max(len(line) for line in out.splitlines()) <= 100, out
    # The deterministic backend's highway F1@0.5 is n / (n + 20) with n labeled frames.
    metrics = [line.split() for line in out.splitlines() if line.split()[:1] in (["0"], ["1"])
               and "test_highway" in line]
    assert [(int(r[0]), r[1], float(r[2])) for r in metrics] == [
        (0, "test_highway", round(8 / 28, 3)), (1, "test_highway", round(13 / 33, 3))]
    assert any(line.split()[:3] == ["1", "mi_diverse", "done"] for line in out.splitlines())


def test_round_help_lists_every_registered_strategy(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "300")  # one help line per option: no word is wrapped
    for command in ("round", "run"):
        code, out, _ = _run(capsys, command, "--help")
        assert code == 0
        (line,) = [line for line in out.splitlines() if "--strategy" in line]
        listed = line.split("al.strategy):", 1)[1].split(";", 1)[0]
        assert [s.strip() for s in listed.split(",")] == list(STRATEGIES)


def _study_table(urban_f1: float) -> pd.DataFrame:
    """A rounds table of one seed: random over rounds 0..3, the full-pool reference,
    every urban F1@0.5 ``urban_f1``."""
    rows = [{"experiment": "s-random-s0", "strategy": "random", "seed": 0, "round": r,
             "acquired_frames": 10 * r, "acquired_boxes": 30 * r, "test_urban f1@0.5": urban_f1}
            for r in range(4)]
    rows.append({"experiment": "s-full-s0", "strategy": "full", "seed": 0, "round": 1,
                 "acquired_frames": 100, "acquired_boxes": 300, "test_urban f1@0.5": urban_f1})
    return pd.DataFrame(rows)


def test_a_reference_of_zero_is_no_target_for_the_report_and_for_plan():
    """A detector that finds nothing (F1 0 everywhere, the full-pool reference too): the
    report said the target was reached with 0 frames, plan that it was unreachable."""
    from alwork.study.budget import labels_saved
    from alwork.study.planner import plan_table
    from alwork.study.report_sections import saved_markdown

    table = _study_table(0.0)
    saved = labels_saved(table)
    assert saved["frames"].isna().all() and saved["reference"].isna().all()
    shown = saved_markdown(saved)
    assert shown["frames"].tolist() == ["not reached", "not reached"]
    assert shown["target"].tolist() == ["90% (no reference)", "95% (no reference)"]
    with pytest.raises(AlworkError, match="no evaluated full-pool reference of 'test_urban f1@0.5' above 0"):
        plan_table(table, target=0.9)
    # A real reference is still a target for both.
    saved = labels_saved(_study_table(0.5))
    assert saved["frames"].tolist() == [0.0, 0.0] and saved["threshold"].tolist() == pytest.approx([0.45, 0.475])


class BlindBackend(DeterministicBackend):
    """A model that detects nothing: every pool frame scores 0 with no detection."""

    def score(self, checkpoint, frames):
        df = super().score(checkpoint, frames)
        for col in ("se", "mi", "tv", "aleatoric", "softmax_entropy"):
            df[col] = 0.0
        df["n_detections"] = 0
        return df


def test_a_round_whose_model_finds_nothing_says_so(tmp_path, deterministic_backend):
    url = f"sqlite:///{tmp_path}/pool.sqlite"
    make_experiment(url, "e", tmp_path / "work")
    engine = open_db(url)
    blind = run_round(engine, "e", BlindBackend(tmp_path / "work"), RoundPlan("mi", Budget("frames", 3)))
    seeing = run_round(engine, "e", deterministic_backend, RoundPlan("mi", Budget("frames", 3)))
    engine.dispose()
    assert [n for n in blind.notes if "found no vehicle" in n] == [
        "the model of round 0 found no vehicle in any of the 60 pool frames, so every uncertainty score is 0 "
        "and the selection is arbitrary; check its training (train.steps, the labeled set) and the model's "
        "score_threshold"]
    assert not any("found no vehicle" in n for n in seeing.notes)



def test_a_target_round_0_already_reaches_needs_0_labels_in_the_report_and_in_plan():
    """Round 0 at 0.5, then rounds that fall (a fit whose plateau is below the target):
    the report read 0 frames, plan 'unreachable'."""
    from alwork.study.budget import labels_saved
    from alwork.study.planner import seed_plan

    table = _study_table(0.5)
    table.loc[(table["strategy"] == "random") & (table["round"] >= 1), "test_urban f1@0.5"] = [0.3, 0.25, 0.2]
    table.loc[table["strategy"] == "full", "test_urban f1@0.5"] = 0.52
    assert labels_saved(table)["frames"].tolist() == [0.0, 0.0]
    row = seed_plan(table, target=0.9, anchor=False).iloc[0]
    assert (row["n_star"], row["status"]) == (0.0, "interpolated")
    # A target above round 0 is the fit's to answer: here, a falling curve never gets there.
    assert seed_plan(table, target_f1=0.51, anchor=False).iloc[0]["status"] == "unreachable"
