"""A whole study on a tiny config: every (strategy, seed) runs, the report exists, and a
study killed mid-round resumes to the same selections as an uninterrupted one."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import text

from alwork.pool import open_db

TINY = """
seed = 0
[study]
name = "tiny"
strategies = ["random", "mi"]
seeds = [0, 1]
rounds = 2
workers = 1
out = "{root}/reports"
[grid]
x_range = [0.0, 16.0]
y_range = [-8.0, 8.0]
[model]
variant = "epistemic"
rpn_pre_nms_top_n_test = 200
rpn_post_nms_top_n_test = 20
[train]
steps = 3
checkpoint_every = 3
lr = 1e-3
[scoring]
mc_samples = 3
[data]
root = "{root}/data"
labeled_highway = 3
pool_urban = 6
test_highway = 2
test_urban = 2
[al]
batch_frames = 2
finetune_steps = 2
"""


def _setup(tmp_path: Path, name: str) -> tuple[Path, str]:
    root = tmp_path / name
    root.mkdir()
    cfg = root / "study.toml"
    cfg.write_text(TINY.format(root=root))
    return cfg, f"sqlite:///{root}/alwork.sqlite"


def _selections(db: str) -> pd.DataFrame:
    engine = open_db(db)
    with engine.connect() as c:
        return pd.read_sql(text(
            "SELECT e.name, r.round_index, f.key, a.rank FROM acquisitions a "
            "JOIN rounds r ON r.id = a.round_id JOIN experiments e ON e.id = a.experiment_id "
            "JOIN frames f ON f.id = a.frame_id ORDER BY e.name, r.round_index, a.rank"
        ), c)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study")
    cfg, db = _setup(tmp, "a")
    env = dict(os.environ, ALWORK_RUNS=str(tmp / "a" / "runs"))
    out = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                         capture_output=True, text=True, env=env, cwd=tmp)
    assert out.returncode == 0, out.stderr[-2000:]
    return tmp, cfg, db, out.stdout


def test_every_run_finishes_and_the_report_holds_its_rows(finished):
    tmp, _, db, stdout = finished
    assert "report:" in stdout
    report = tmp / "a" / "reports" / "tiny"
    for name in ("report.md", "rounds.csv", "labels_saved.csv", "curves_frames.png", "mi_before.csv"):
        assert (report / name).exists(), name
    rounds = pd.read_csv(report / "rounds.csv")
    # 2 strategies x 2 seeds x (round 0 + 2 rounds) + 2 full references x (round 0 + 1).
    assert len(rounds) == 2 * 2 * 3 + 2 * 2
    assert set(rounds["strategy"]) == {"random", "mi", "full"}
    sel = _selections(db)
    acquired = sel[sel.round_index > 0].groupby("name").size()
    assert acquired.loc["tiny-mi-s0"] == 4 and acquired.loc["tiny-random-s1"] == 4
    assert acquired.loc["tiny-full-s0"] == 6  # the whole urban pool
    assert not sel.duplicated(["name", "key"]).any()  # no frame labeled twice
    # MI before adaptation covers the whole pool, including the frames acquired since
    mi = pd.read_csv(report / "mi_before.csv")
    assert mi.groupby("seed").size().to_dict() == {0: 6 + 2, 1: 6 + 2}
    assert (mi["split"] == "test_highway").sum() == 2 * 2


def test_running_a_finished_study_again_changes_nothing(finished):
    tmp, cfg, db, _ = finished
    before = _selections(db)
    env = dict(os.environ, ALWORK_RUNS=str(tmp / "a" / "runs"))
    again = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                           capture_output=True, text=True, env=env, cwd=tmp)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "report:" in again.stdout
    pd.testing.assert_frame_equal(_selections(db), before)


def test_a_killed_study_resumes_to_the_same_selections(finished, tmp_path):
    _, _, db_ref, _ = finished
    cfg, db = _setup(tmp_path, "b")
    env = dict(os.environ, ALWORK_RUNS=str(tmp_path / "b" / "runs"), ALWORK_CRASH_AT="label:inside")
    killed = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                            capture_output=True, text=True, env=env, cwd=tmp_path)
    assert killed.returncode != 0
    env.pop("ALWORK_CRASH_AT")
    resumed = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                             capture_output=True, text=True, env=env, cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    pd.testing.assert_frame_equal(_selections(db), _selections(db_ref))


def test_diagnostics_read_the_finished_study(finished, monkeypatch):
    from alwork.pool.schema import SCORE_COLUMNS
    from alwork.study.diagnose import redundancy_table, signal_table

    tmp, _, db, _ = finished
    monkeypatch.setenv("ALWORK_RUNS", str(tmp / "a" / "runs"))
    engine = open_db(db)
    spread = redundancy_table(engine, "tiny")
    # 2 strategies x 2 seeds x rounds 1 and 2, each picking 2 of the pool's frames
    assert len(spread) == 8 and set(spread["round"]) == {1, 2}
    assert (spread["spread"] > 0).all()
    signal = signal_table(engine, "tiny", 0)
    assert list(signal["heuristic"]) == list(SCORE_COLUMNS) and (signal["seed"] == 0).all()
    rho = signal.filter(like="rho_").to_numpy(dtype=float)
    assert np.all(np.isnan(rho) | (np.abs(rho) <= 1.0 + 1e-12))
