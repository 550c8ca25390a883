"""A whole study on a tiny config: every (strategy, seed) runs, the report exists, and a
study killed mid-round resumes to the same selections as an uninterrupted one."""

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import select

from alwork.pool import open_db

from tiny import _query, _selections, _setup, run_tiny_study  # noqa: F401 (run_tiny_study: conftest's fixture)

def _sql(path: Path, query: str, *args) -> list[tuple]:
    with sqlite3.connect(path) as con:
        return con.execute(query, args).fetchall()


def _spreads_by_hand(path: Path) -> dict[tuple[str, int, int], float]:
    """Per acquisition round: mean pairwise distance of the picks' stored features over
    that of all features the round scored, from the raw rows."""
    rows = _sql(path, """
        SELECT e.name, r.round_index, x.vector,
               EXISTS (SELECT 1 FROM acquisitions a WHERE a.round_id = r.id AND a.frame_id = x.frame_id)
        FROM features x JOIN rounds r ON r.id = x.round_id JOIN experiments e ON e.id = r.experiment_id
        WHERE r.round_index >= 1 AND e.name NOT LIKE '%-full-%'""")
    by_round: dict[tuple[str, int], list] = {}
    for name, index, blob, picked in rows:
        by_round.setdefault((name, index), []).append((np.frombuffer(blob, "<f4").astype(float), picked))

    def mean_distance(vectors):
        return np.mean([np.linalg.norm(a - b) for i, a in enumerate(vectors) for b in vectors[i + 1:]])

    out = {}
    for (name, index), items in by_round.items():
        _, strategy, seed = name.split("-")
        out[strategy, int(seed[1:]), index] = (
            mean_distance([v for v, picked in items if picked]) / mean_distance([v for v, _ in items]))
    return out


@pytest.fixture
def finished(finished_tiny_study):
    return finished_tiny_study


def test_every_run_finishes_and_the_report_holds_its_rows(finished):
    tmp, _, db, stdout = finished
    assert "report:" in stdout
    # What each rule picked, printed after the verdicts (2 seeds: no one-seed note).
    assert "What each rule picked" in stdout and "| distinct drives |" in stdout
    assert "One seed:" not in stdout
    report = tmp / "a" / "reports" / "tiny"
    for name in ("report.md", "rounds.csv", "labels_saved.csv", "paired.csv", "curves_frames.png",
                 "mi_before.csv"):
        assert (report / name).exists(), name
    rounds = pd.read_csv(report / "rounds.csv")
    # Per seed: random (round 0 + random_rounds 3), mi and the A/A control (round 0 + 2
    # rounds), the full reference (round 0 + 1).
    assert len(rounds) == 2 * (4 + 3 + 3 + 2)
    assert set(rounds["strategy"]) == {"random", "random_aa", "mi", "full"}
    sel = _selections(db)
    acquired = sel[sel.round_index > 0].groupby("name").size()
    assert acquired.loc["tiny-mi-s0"] == 4 and acquired.loc["tiny-random_aa-s0"] == 4
    assert acquired.loc["tiny-random-s1"] == 6
    assert acquired.loc["tiny-full-s0"] == 6  # the whole urban pool
    assert not sel.duplicated(["name", "key"]).any()  # no frame labeled twice
    # MI before adaptation covers the whole pool, including the frames acquired since
    mi = pd.read_csv(report / "mi_before.csv")
    assert mi.groupby("seed").size().to_dict() == {0: 6 + 2, 1: 6 + 2}
    assert (mi["split"] == "test_highway").sum() == 2 * 2


def test_a_full_pool_that_finds_nothing_gives_no_plan_and_the_report_says_why(finished):
    """The tiny study's 3-step detectors find no vehicle, so every seed's full-pool F1 is 0:
    there is no reference to plan against (``alwork plan`` refuses it too), the report says
    so and writes no plan.csv instead of plans "reached with 0 frames"."""
    tmp, _, _, _ = finished
    report = tmp / "a" / "reports" / "tiny"
    rounds = pd.read_csv(report / "rounds.csv")
    assert (rounds.loc[rounds["strategy"] == "full", "test_urban f1@0.5"] == 0).all()
    assert not (report / "plan.csv").exists()
    text = (report / "report.md").read_text()
    assert "## Label budget plan" not in text
    assert "no label budget plan:" in text


def test_the_paired_table_and_the_per_frame_results_of_the_finished_study(finished):
    """paired.csv has a row per strategy and metric (random's diff 0); per-frame results
    sum to every stored urban F1 exactly; the highway split is evaluated after round 0
    and a run's last round only; the random-vs-random_aa pair is the only difference in
    selection, so the A/A rows exist; with 2 seeds the report draws no verdict."""
    tmp, _, db, _ = finished
    report = tmp / "a" / "reports" / "tiny"
    paired = pd.read_csv(report / "paired.csv")
    assert list(paired.columns) == ["strategy", "metric", "n_seeds", "aubc", "aubc_diff", "ci_low", "ci_high",
                                     "p_holm", "role", "baseline", "t_low", "t_high", "p_t", "p_signflip",
                                     "sd_diff", "mde"]
    assert sorted(zip(paired["strategy"], paired["metric"])) == sorted(
        (s, m) for s in ("random", "random_aa", "mi") for m in ("f1@0.5", "f1@0.7"))
    assert (paired["n_seeds"] == 2).all()
    base = paired[paired["strategy"] == "random"]
    assert (base[["aubc_diff", "ci_low", "ci_high"]] == 0).all().all()
    assert (paired["ci_low"] <= paired["aubc_diff"]).all() and (paired["aubc_diff"] <= paired["ci_high"]).all()
    # random and its A/A draw pool into the baseline of mi; the A/A control is checked
    # against random alone; no rule was pre-registered, so mi is exploratory.
    roles = paired.drop_duplicates("strategy").set_index("strategy")
    assert roles["role"].to_dict() == {"random": "baseline", "random_aa": "control", "mi": "exploratory"}
    assert roles.loc["mi", "baseline"] == "random + random_aa" and roles.loc["random_aa", "baseline"] == "random"
    assert paired["p_holm"].isna().all()  # no primary: nothing Holm-corrected
    text = (report / "report.md").read_text()
    assert "fewer than 3 seeds, no verdict is possible" in text
    assert "Goal met" not in text

    path = tmp / "a" / "alwork.sqlite"
    stored = _sql(path, """
        SELECT m.round_id, m.value, SUM(x.tp), SUM(x.fp), SUM(x.fn), COUNT(*)
        FROM metrics m JOIN frame_results x ON x.round_id = m.round_id AND x.iou = 0.5
        JOIN frames f ON f.id = x.frame_id AND f.split = m.split
        WHERE m.split = 'test_urban' AND m.name = 'f1@0.5' GROUP BY m.round_id, m.value""")
    n_rounds = _sql(path, "SELECT COUNT(DISTINCT round_id) FROM metrics WHERE split = 'test_urban'")[0][0]
    assert len(stored) == n_rounds == 24
    for _, f1, tp, fp, fn, n in stored:
        assert n == 2  # test_urban has 2 frames
        assert f1 == (2 * tp / (2 * tp + fp + fn) if tp else 0.0)
    highway = _sql(path, """
        SELECT e.name, r.round_index FROM metrics m JOIN rounds r ON r.id = m.round_id
        JOIN experiments e ON e.id = r.experiment_id
        WHERE m.split = 'test_highway' AND m.name = 'f1@0.5' ORDER BY e.name, r.round_index""")
    rounds_of = {}
    for name, idx in highway:
        rounds_of.setdefault(name, []).append(idx)
    assert rounds_of["tiny-mi-s0"] == [0, 2] and rounds_of["tiny-random-s0"] == [0, 3]
    assert rounds_of["tiny-full-s1"] == [0, 1]
    steps = _sql(path, """
        SELECT r.round_index, r.init, r.train_steps FROM rounds r JOIN experiments e ON e.id = r.experiment_id
        WHERE e.name = 'tiny-random-s0' ORDER BY r.round_index""")
    # [al] epochs = 1, min_steps = 2, batch 2 of which 1 acquired: max(2, 2r) steps.
    assert steps == [(0, "scratch", 3), (1, "round0", 2), (2, "round0", 4), (3, "round0", 6)]


def test_running_a_finished_study_again_changes_nothing(finished):
    tmp, cfg, db, _ = finished
    before = _selections(db)
    env = dict(os.environ, ALWORK_RUNS=str(tmp / "a" / "runs"))
    again = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                           capture_output=True, text=True, env=env, cwd=tmp)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "report:" in again.stdout
    # Each run's summary line is printed once (as the run finishes), not twice.
    runs = [line.split(":", 1)[0] for line in (again.stdout + again.stderr).splitlines()
            if " rounds, " in line and " frames labeled, " in line]
    assert len(runs) == 2 * 4 and len(set(runs)) == len(runs), runs
    pd.testing.assert_frame_equal(_selections(db), before)


# Two more whole studies (about a minute of CPU): the default run resumes a killed study in
# test_study_parallel.py (the same crash point, two workers), and the killed round's rollback
# at every step in tests/pool/test_rounds.py.
@pytest.mark.slow
def test_a_killed_study_resumes_to_the_same_selections(finished, tmp_path):
    _, _, db_ref, _ = finished
    cfg, db = _setup(tmp_path, "b")
    env = dict(os.environ, ALWORK_RUNS=str(tmp_path / "b" / "runs"), ALWORK_CRASH_AT="label:inside")
    killed = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                            capture_output=True, text=True, env=env, cwd=tmp_path)
    # SIGKILL at the crash point, not an error exit on the way there ...
    assert killed.returncode == -9, (killed.returncode, killed.stderr[-2000:])
    # ... with the labeling transaction rolled back: one round stopped after selecting,
    # its queries stored and nothing acquired.
    path = tmp_path / "b" / "alwork.sqlite"
    assert _sql(path, "SELECT status FROM rounds WHERE status != 'done'") == [("selected",)]
    assert _sql(path, "SELECT COUNT(*) FROM queries q JOIN rounds r ON r.id = q.round_id "
                      "WHERE r.status = 'selected'") == [(2,)]
    assert _sql(path, "SELECT COUNT(*) FROM acquisitions a JOIN rounds r ON r.id = a.round_id "
                      "WHERE r.round_index > 0") == [(0,)]
    env.pop("ALWORK_CRASH_AT")
    resumed = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                             capture_output=True, text=True, env=env, cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    pd.testing.assert_frame_equal(_selections(db), _selections(db_ref))


def _metrics(db: str) -> pd.DataFrame:
    return _query(db, "SELECT e.name, r.round_index, m.split, m.name AS metric, m.value FROM metrics m "
                      "JOIN rounds r ON r.id = m.round_id JOIN experiments e ON e.id = r.experiment_id "
                      "ORDER BY e.name, r.round_index, m.split, m.name")


def test_the_memo_shares_each_seeds_round_0(finished):
    """The finished study ran with the memo (alwork.memo): round 0's evaluation was
    computed once per seed and split, not once per run."""
    tmp, _, db_ref, _ = finished
    memo = tmp / "a" / "runs" / "_memo"
    evaluated = _metrics(db_ref)[["name", "round_index", "split"]].drop_duplicates()
    digests = pd.DataFrame(_sql(tmp / "a" / "alwork.sqlite",
                                "SELECT e.name, r.round_index, r.checkpoint_sha256 FROM rounds r "
                                "JOIN experiments e ON e.id = r.experiment_id"),
                           columns=["name", "round_index", "sha256"])
    evaluated = evaluated.merge(digests, on=["name", "round_index"])
    # One entry per checkpoint and split: the 4 runs of a seed (random, mi, random_aa,
    # full) share round 0's.
    distinct = evaluated[["sha256", "split"]].drop_duplicates()
    assert len(list(memo.glob("evaluate-*.pkl"))) == len(distinct)
    round0 = evaluated[evaluated["round_index"] == 0]
    assert round0["name"].nunique() == 8 and round0["sha256"].nunique() == 2
    assert len(distinct) <= len(evaluated) - len(round0) + 2 * round0["split"].nunique()


# A whole second study (about a minute of CPU); tests/pool/test_memo.py checks in the
# default run that a memo hit gives what computing afresh gives.
@pytest.mark.slow
def test_without_the_memo_a_study_selects_the_same_frames_and_logs_the_same_metrics(finished, tmp_path):
    """The same study with the memo off selects the same frames and logs the same
    metrics as the finished one, bit for bit."""
    _, _, db_ref, _ = finished
    cfg, db = _setup(tmp_path, "c")
    env = dict(os.environ, ALWORK_RUNS=str(tmp_path / "c" / "runs"), ALWORK_MEMO="0")
    out = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                         capture_output=True, text=True, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert not (tmp_path / "c" / "runs" / "_memo").exists()
    pd.testing.assert_frame_equal(_selections(db), _selections(db_ref))
    pd.testing.assert_frame_equal(_metrics(db), _metrics(db_ref), check_exact=True)


def test_diagnostics_read_the_finished_study(finished, monkeypatch):
    """The diagnostics agree with a recomputation from the raw rows: the batch spread
    from the stored features, and each heuristic's Spearman with the round-0 model's
    errors and vehicle counts, matched frame by frame (the frames fed in reverse order,
    so a mix-up of rows shows)."""
    from alwork.backends.detector import DetectorBackend
    from alwork.eval.run import frame_results, predict
    from alwork.experiment import experiment_settings
    from alwork.names import runs_dir
    from alwork.pool import transaction
    from alwork.pool.schema import SCORE_COLUMNS, Experiment, Frame
    from alwork.pool.store import FrameRef
    from alwork.study.diagnose import frame_errors, redundancy_table, signal_table
    from alwork.model.train import load_detector

    tmp, _, db, _ = finished
    monkeypatch.setenv("ALWORK_RUNS", str(tmp / "a" / "runs"))
    path = tmp / "a" / "alwork.sqlite"
    engine = open_db(db)
    with transaction(engine, read_only=True) as s:
        spread = redundancy_table(s, "tiny")
    # 2 seeds x (random's rounds 1..3, mi's and random_aa's 1..2), each picking 2 frames
    assert len(spread) == 2 * (3 + 2 + 2) and set(spread["round"]) == {1, 2, 3}
    by_hand = _spreads_by_hand(path)
    assert len(by_hand) == 14
    assert spread.set_index(["strategy", "seed", "round"])["spread"].to_dict() == pytest.approx(by_hand)

    # Round 1 of every strategy of a seed is scored by the same round-0 model.
    columns = ", ".join(f"s.{h}" for h in SCORE_COLUMNS)
    scores = {name: pd.DataFrame(_sql(path, f"""
        SELECT f.key, {columns} FROM scores s JOIN frames f ON f.id = s.frame_id
        JOIN rounds r ON r.id = s.round_id JOIN experiments e ON e.id = r.experiment_id
        WHERE e.name = ? AND r.round_index = 1 ORDER BY f.key""", name), columns=["key", *SCORE_COLUMNS])
        for name in ("tiny-random-s0", "tiny-mi-s0")}
    pd.testing.assert_frame_equal(scores["tiny-random-s0"], scores["tiny-mi-s0"])
    table = scores["tiny-mi-s0"].set_index("key").astype(float)
    assert len(table) == 6  # the urban pool

    experiment = "tiny-mi-s0"
    with transaction(engine, read_only=True) as s:
        rows = s.execute(select(Frame).join(Experiment, Experiment.id == Frame.experiment_id).where(
            Experiment.name == experiment, Frame.key.in_(list(table.index))).order_by(Frame.key.desc()))
        refs = [FrameRef.from_row(f) for f in rows.scalars()]
        settings = experiment_settings(s, experiment)
    assert [r.key for r in refs] == list(table.index[::-1])
    model, _ = load_detector(runs_dir(experiment) / "round_000.pt")
    samples = DetectorBackend(settings, runs_dir(experiment)).samples(refs)
    errors = frame_errors(frame_results(samples, predict(model, samples)))
    key_of = {ref.key.split("/")[-1]: ref.key for ref in refs}  # frame id within its split
    table = table.join(errors.set_index(errors["frame_key"].map(key_of)))

    with transaction(engine, read_only=True) as s:
        signal = signal_table(s, "tiny", 0)
    assert list(signal["heuristic"]) == list(SCORE_COLUMNS) and (signal["seed"] == 0).all()
    signal = signal.set_index("heuristic")
    finite = 0
    for h in SCORE_COLUMNS:
        ok = table[h].notna()
        for target in ("errors", "one_minus_f1", "n_gt"):
            want = table.loc[ok, h].rank().corr(table.loc[ok, target].rank())
            got = signal.loc[h, f"rho_{target}"]
            assert (np.isnan(got) and np.isnan(want)) or got == pytest.approx(want), (h, target, got, want)
            finite += not np.isnan(want)
    assert finite >= 4  # real correlations were compared, not only undefined ones
