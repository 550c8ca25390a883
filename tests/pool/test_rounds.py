"""The round engine: a full run, resuming after SIGKILL at every step boundary, refusal
of a concurrent round, bad input leaving the database unchanged, labels from people.

Every test on the ``exp`` fixture runs twice, on SQLite and on PostgreSQL (the latter
skipped unless ``ALWORK_TEST_PG`` names a server; see ``conftest.db_url``). Invariants
are checked with plain SQL (``plain_sql``: sqlite3 / psycopg), not through the package.
"""

from __future__ import annotations

import hashlib
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from alwork.errors import AlworkError, DataError, PluginError
from alwork.pool import (
    STRATEGIES,
    Budget,
    RoundPlan,
    export_queries,
    import_labels,
    open_db,
    run_round,
    run_rounds,
    status_table,
)
from alwork.crash import CRASH_POINTS
from alwork.pool.db import transaction
from alwork.pool.selection import load_candidates, select_by_column_sql
from alwork.pool.schema import Round, pack_frame_scores, unpack_frame_scores
from alwork.acquire.ranking import SelectContext

import plain_sql
from plain_sql import dump, q
from pool_driver import BLOCK_ENV, DELAY_ENV, DeterministicBackend, make_experiment

DRIVER = Path(__file__).parents[1].joinpath("pool_driver.py")
SEED = 7
BOX_BUDGET = 30


@pytest.fixture
def exp(db_url, tmp_path):
    """A fresh database (SQLite, then PostgreSQL) with experiment 'e' after round 0:
    (url, db, workdir), where ``db`` is what :func:`plain_sql.q` reads (the URL)."""
    work = tmp_path / "work"
    make_experiment(db_url, "e", work, seed=SEED)
    return db_url, db_url, work


def selection(db: str, round_index: int) -> list[tuple]:
    return q(
        db,
        "SELECT a.rank, f.key, a.score FROM acquisitions a JOIN frames f ON f.id = a.frame_id "
        "JOIN rounds r ON r.id = a.round_id WHERE r.round_index = ? ORDER BY a.rank",
        round_index,
    )


def check_invariants(db: str, box_budget: int | None = None) -> None:
    # Every labeled frame has exactly one acquisition, in the round that labeled it.
    assert q(db, "SELECT frame_id FROM acquisitions GROUP BY frame_id HAVING COUNT(*) > 1") == []
    n_labeled = q(db, "SELECT COUNT(*) FROM frames WHERE split = 'labeled'")[0][0]
    assert q(db, "SELECT COUNT(*) FROM acquisitions")[0][0] == n_labeled
    assert q(
        db,
        "SELECT COUNT(*) FROM acquisitions a JOIN frames f ON f.id = a.frame_id "
        "JOIN rounds r ON r.id = a.round_id "
        "WHERE f.split != 'labeled' OR f.labeled_round != r.round_index",
    )[0][0] == 0
    # Each round's counters equal what its acquisitions and the labeled set say.
    for rid, idx, frames_acq, boxes_acq, unit, budget, status in q(
        db, "SELECT id, round_index, frames_acquired, boxes_acquired, budget_unit, budget, status FROM rounds"
    ):
        n, boxes = q(db, "SELECT COUNT(*), COALESCE(SUM(n_boxes), 0) FROM acquisitions WHERE round_id = ?", rid)[0]
        if status in ("labeled", "trained", "evaluated", "done"):
            assert (n, boxes) == (frames_acq, boxes_acq)
            if unit == "boxes":
                assert boxes <= budget
            if unit == "frames":
                assert n <= budget
            if idx > 0:  # every query was acquired, and nothing else
                assert q(db, "SELECT frame_id, rank FROM queries WHERE round_id = ? ORDER BY rank", rid) == q(
                    db, "SELECT frame_id, rank FROM acquisitions WHERE round_id = ? ORDER BY rank", rid
                )
    last = q(db, "SELECT frames_labeled, boxes_labeled FROM rounds ORDER BY round_index DESC LIMIT 1")[0]
    assert last == q(db, "SELECT COUNT(*), SUM(n_boxes) FROM frames WHERE split = 'labeled'")[0]
    if box_budget is not None:
        assert q(
            db, "SELECT SUM(f.n_boxes) FROM acquisitions a JOIN frames f ON f.id = a.frame_id "
            "JOIN rounds r ON r.id = a.round_id WHERE r.round_index = 1"
        )[0][0] <= box_budget


def drive(url: str, work: Path, *args: str, env: dict | None = None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(DRIVER), url, "e", str(work), *args],
        env={**os.environ, **(env or {})}, capture_output=True, text=True, timeout=120, **kw,
    )


# -- a full run ----------------------------------------------------------------------------


def test_rounds_label_within_budget_and_status_reports_them(exp):
    url, db, work = exp
    engine = open_db(url)
    backend = DeterministicBackend(work)
    r1 = run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 5)))
    r2 = run_round(engine, "e", backend, RoundPlan("random", Budget("boxes", 12)))
    assert (r1.round_index, r1.status, r1.frames_acquired) == (1, "done", 5)
    assert r2.boxes_acquired <= 12 and r2.frames_labeled == 8 + 5 + r2.frames_acquired
    # Round 1 took the five highest MI of the pool (the model of round 0 scored it).
    mi = q(db, "SELECT f.key, s.mi FROM scores s JOIN frames f ON f.id = s.frame_id "
               "JOIN rounds r ON r.id = s.round_id WHERE r.round_index = 1")
    top = [k for k, _ in sorted(mi, key=lambda t: (-t[1], t[0]))[:5]]
    assert [k for _, k, _ in selection(db, 1)] == top
    # Every heuristic is stored for every pool frame, every round.
    for idx, pool in ((1, 60), (2, 55)):
        assert q(db, "SELECT COUNT(se), COUNT(mi), COUNT(tv), COUNT(aleatoric), COUNT(softmax_entropy) "
                     "FROM scores s JOIN rounds r ON r.id = s.round_id WHERE r.round_index = ?", idx)[0] == (pool,) * 5
    check_invariants(db)

    with transaction(engine, read_only=True) as s:
        table = status_table(s, "e")
    assert table["round"].tolist() == [0, 1, 2]
    assert table["frames"].tolist() == [8, 13, r2.frames_labeled]
    assert table["+frames"].tolist() == [8, 5, r2.frames_acquired]
    assert np.isnan(table["pool MI"][0])
    assert table["pool MI"][1] == pytest.approx(np.mean([v for _, v in mi]))
    # The test backend's F1@0.5 on the highway split is n / (n + 20).
    assert table["test_highway F1@0.5"].tolist() == pytest.approx([8 / 28, 13 / 33, table["frames"][2] / (table["frames"][2] + 20)])
    assert {"test_urban F1@0.7", "test_urban AP", "test_highway AP"} <= set(table.columns)
    assert set(r2.timings) == {"score", "select", "label", "train", "evaluate"}
    engine.dispose()


def test_training_fine_tunes_from_the_previous_round_unless_told_not_to(exp):
    url, db, work = exp
    engine = open_db(url)
    r1 = run_round(engine, "e", DeterministicBackend(work), RoundPlan("mi", Budget("frames", 2)))
    r2 = run_round(engine, "e", DeterministicBackend(work), RoundPlan("mi", Budget("frames", 2), init="scratch"))
    assert "from 0" in r1.checkpoint.read_text()
    assert "from none" in r2.checkpoint.read_text()
    engine.dispose()


def test_sql_top_k_equals_the_pure_strategy(exp):
    url, db, work = exp
    engine = open_db(url)
    # Labels from people: the round stops with its scores stored and the pool intact.
    run_round(engine, "e", DeterministicBackend(work), RoundPlan("mi", Budget("frames", 2), label_source="people"))
    budgets = [Budget("frames", 9), Budget("frames", 60), Budget("boxes", 17), Budget("boxes", 1)]
    with transaction(engine) as s:
        rnd = s.query(Round).filter_by(round_index=1).one()
        for strategy in (s for s in STRATEGIES.values() if s.column):
            cands = load_candidates(s, rnd, strategy)
            for budget in budgets:
                sql = select_by_column_sql(s, rnd.id, strategy.column, budget)
                pure = strategy.select(cands, budget, SelectContext(SEED, 1))
                assert [f for f, _ in sql] == pure.frame_id.tolist(), (strategy.name, budget)
                assert [v for _, v in sql] == pure.score.tolist(), (strategy.name, budget)
    engine.dispose()


def _frame_scores(db: str, round_index: int) -> list[tuple[int, float | None]]:
    """(frame id, score) of a round's ``frame_scores`` row, by frame id (plain SQL and
    numpy; NaN as None); empty where the round has none."""
    [(round_id,)] = q(db, "SELECT id FROM rounds WHERE round_index = ?", round_index)
    return plain_sql.frame_scores(db).get(round_id, [])


def _stale_frame_scores(db: str, round_id: int, frame_ids: list[int]) -> None:
    """Give round ``round_id`` a ``frame_scores`` row scoring ``frame_ids`` 999.0 (what a
    round migrated from schema 3 mid-scoring carries), written as plain SQL."""
    ids = np.asarray(frame_ids, dtype="<i8").tobytes().hex()
    values = np.full(len(frame_ids), 999.0, dtype="<f8").tobytes().hex()
    blob = (lambda h: f"decode('{h}', 'hex')") if plain_sql.is_postgres(db) else (lambda h: f"X'{h}'")
    plain_sql.execute(db, [f"INSERT INTO frame_scores (round_id, frame_ids, scores) "
                           f"VALUES ({round_id}, {blob(ids)}, {blob(values)})"])


def test_frame_scores_pack_to_little_endian_int64_and_float64_and_back():
    """The blobs' bytes, written out by hand: frame ids int64 and scores float64, little
    endian, sorted by frame id, NaN kept; and unpacked to the same arrays."""
    ids_blob, scores_blob = pack_frame_scores(np.array([7, 3]), np.array([math.nan, 0.5]))
    assert ids_blob == b"\x03\x00\x00\x00\x00\x00\x00\x00" b"\x07\x00\x00\x00\x00\x00\x00\x00"
    assert scores_blob == b"\x00\x00\x00\x00\x00\x00\xe0\x3f" b"\x00\x00\x00\x00\x00\x00\xf8\x7f"
    assert len(ids_blob) == len(scores_blob) == 16
    ids, scores = unpack_frame_scores(ids_blob, scores_blob)
    assert ids.dtype == np.int64 and scores.dtype == np.float64
    assert ids.tolist() == [3, 7] and scores[0] == 0.5 and math.isnan(scores[1])
    # Large ids and negative, infinite scores survive too; nothing is nothing.
    ids, scores = unpack_frame_scores(*pack_frame_scores([2**40, 1], [-math.inf, -1.25]))
    assert ids.tolist() == [1, 2**40] and scores.tolist() == [-1.25, -math.inf]
    assert pack_frame_scores([], []) == (b"", b"")
    assert [a.tolist() for a in unpack_frame_scores(b"", b"")] == [[], []]


def test_frame_scores_refuse_what_they_cannot_pack_or_unpack():
    with pytest.raises(ValueError, match="must be"):
        pack_frame_scores([1, 2], [0.5])
    with pytest.raises(ValueError, match="given twice"):
        pack_frame_scores([4, 1, 4], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="integers"):
        pack_frame_scores([1.5], [0.1])
    with pytest.raises(ValueError, match="1 frame ids but 2 scores"):
        unpack_frame_scores(bytes(8), bytes(16))
    with pytest.raises(ValueError):
        unpack_frame_scores(bytes(7), bytes(7))


def test_frame_scores_are_the_array_paths_candidates_and_none_of_the_sql_top_k(exp):
    """An array-path round (random) stores its strategy's score of every candidate in
    ``frame_scores``, exactly; a heuristic's SQL top-k (mi) stores none: the column is it."""
    url, db, work = exp
    engine = open_db(url)
    backend = DeterministicBackend(work)
    try:
        run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 3)))
        assert _frame_scores(db, 1) == []
        # Labels from people: the round stops after selecting, its candidates still the pool.
        run_round(engine, "e", backend, RoundPlan("random", Budget("frames", 4), label_source="people"))
        with transaction(engine) as s:
            rnd = s.query(Round).filter_by(round_index=2).one()
            strategy = STRATEGIES["random"]
            cands = load_candidates(s, rnd, strategy)
            sel = strategy.select(cands, Budget("frames", 4), SelectContext(SEED, 2, dict(rnd.strategy_options)))
    finally:
        engine.dispose()
    want = sorted(zip(cands.frame_id.tolist(), sel.frame_score.tolist()))
    assert len(want) == 60 - 3 and all(np.isfinite(v) for _, v in want)
    assert _frame_scores(db, 2) == want
    # The queries are the frames those scores ranked first, with the scores they were chosen by.
    assert q(db, "SELECT x.frame_id, x.score FROM queries x JOIN rounds r ON r.id = x.round_id "
                 "WHERE r.round_index = 2 ORDER BY x.rank") == list(zip(sel.frame_id.tolist(), sel.score.tolist()))
    # One row, round 2's: 8 bytes a candidate in each blob.
    assert q(db, "SELECT r.round_index, LENGTH(fs.frame_ids), LENGTH(fs.scores) FROM frame_scores fs "
                 "JOIN rounds r ON r.id = fs.round_id") == [(2, 8 * len(want), 8 * len(want))]


# -- crash safety --------------------------------------------------------------------------

# (strategy, budget flag, amount): random exercises the seed, mi_diverse the features.
RANDOM_BOXES = ("random", "--boxes", BOX_BUDGET)
DIVERSE_FRAMES = ("mi_diverse", "--batch", 6)


def _plan(strategy: str, flag: str, amount: int) -> RoundPlan:
    return RoundPlan(strategy, Budget("boxes" if flag == "--boxes" else "frames", amount), score_chunk=7)


def _keyed_frame_scores(db: str, round_index: int) -> list[tuple[str, float | None]]:
    """(frame key, score) of a round's frame scores, by key: frame ids differ between
    databases, keys do not."""
    keys = dict(q(db, "SELECT id, key FROM frames"))
    return sorted((keys[f], v) for f, v in _frame_scores(db, round_index))


ROUND1 = {
    "selection": lambda db: selection(db, 1),
    "scores": lambda db: q(
        db, "SELECT f.key, s.se, s.mi, s.tv, s.aleatoric, s.softmax_entropy, s.n_detections "
        "FROM scores s JOIN frames f ON f.id = s.frame_id JOIN rounds r ON r.id = s.round_id "
        "WHERE r.round_index = 1 ORDER BY f.key"),
    "frame_scores": lambda db: _keyed_frame_scores(db, 1),
    "features": lambda db: q(
        db, "SELECT f.key, x.vector FROM features x JOIN frames f ON f.id = x.frame_id "
        "JOIN rounds r ON r.id = x.round_id WHERE r.round_index = 1 ORDER BY f.key"),
    "metrics": lambda db: q(
        db, "SELECT split, name, value FROM metrics m JOIN rounds r ON r.id = m.round_id "
        "WHERE r.round_index = 1 ORDER BY split, name"),
    "round": lambda db: q(
        db, "SELECT strategy, status, budget_unit, budget, pool_size, pool_mi_mean, frames_acquired, "
        "boxes_acquired, frames_labeled, boxes_labeled, checkpoint_sha256 FROM rounds WHERE round_index = 1"),
}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Round 1 of a plan run without interruption, as plain rows, on the same kind of
    database as the test's (an average or a float may differ in its last bit between
    SQLite and PostgreSQL); cached per (kind, plan). Call as ``reference(spec, new_database)``."""
    cache: dict[tuple, dict] = {}

    def get(spec: tuple, new_database) -> dict:
        key = (new_database.kind, spec)
        if key not in cache:
            tmp = tmp_path_factory.mktemp("reference")
            url = new_database()
            # The checkpoint names its labeled set, so the same workdir name is not needed.
            make_experiment(url, "e", tmp / "work", seed=SEED)
            engine = open_db(url)
            run_round(engine, "e", DeterministicBackend(tmp / "work"), _plan(*spec))
            engine.dispose()
            cache[key] = {k: f(url) for k, f in ROUND1.items()}
        return cache[key]

    return get


def _crash_and_resume(exp, reference, new_database, point, spec=RANDOM_BOXES):
    url, db, work = exp
    strategy, flag, amount = spec
    args = ("--strategy", strategy, flag, str(amount), "--chunk", "7")
    crashed = drive(url, work, *args, env={"ALWORK_CRASH_AT": point})
    assert crashed.returncode == -9, (point, crashed.returncode, crashed.stderr[-2000:])
    # The killed process left its lock behind; the rerun takes it over (its pid is gone).
    assert q(db, "SELECT COUNT(*) FROM locks")[0][0] == 1
    # Rerun in this process (the driver's own path is what just crashed).
    engine = open_db(url)
    resumed = run_round(engine, "e", DeterministicBackend(work), _plan(*spec))
    engine.dispose()
    # Killed after round 1 was done, the rerun goes on to round 2.
    assert (resumed.round_index, resumed.status) == (2 if point == "done:after" else 1, "done")
    assert any("is gone" in n for n in resumed.notes)

    check_invariants(db, box_budget=amount if flag == "--boxes" else None)
    expected = reference(spec, new_database)
    for name, read in ROUND1.items():
        assert read(db) == expected[name], name
    assert q(db, "SELECT COUNT(*) FROM locks")[0][0] == 0
    path, sha = q(db, "SELECT checkpoint_path, checkpoint_sha256 FROM rounds WHERE round_index = 1")[0]
    assert hashlib.sha256(Path(path).read_bytes()).hexdigest() == sha


def _crash_cases() -> list:
    """Every step boundary for both plans. Each case is one driver process killed, then a
    resume in this process. From labeling on, a round does the same whatever chose its
    frames, so the diversity plan's cases there repeat the random plan's and run under
    ``-m slow``; its scoring and selection cases (features, k-center) stay in the default run."""
    cases = []
    for spec, name in ((RANDOM_BOXES, "random-boxes"), (DIVERSE_FRAMES, "mi_diverse-frames")):
        for point in CRASH_POINTS:
            same_as_random = spec is DIVERSE_FRAMES and not point.startswith(("score:", "select:"))
            marks = [pytest.mark.slow] if same_as_random else []
            cases.append(pytest.param(spec, point, id=f"{name}-{point}", marks=marks))
    return cases


@pytest.mark.parametrize("spec, point", _crash_cases())
def test_round_killed_at_a_step_boundary_resumes_to_the_same_result(exp, reference, new_database, spec, point):
    _crash_and_resume(exp, reference, new_database, point, spec)


@pytest.mark.slow
def test_round_killed_at_random_moments_until_it_finishes(exp, reference, new_database):
    """SIGKILL from outside at random times (the backend slowed down so kills land in
    every step), rerunning until a run gets through; then the same checks."""
    url, db, work = exp
    strategy, flag, amount = RANDOM_BOXES
    args = [sys.executable, str(DRIVER), url, "e", str(work), "--strategy", strategy, flag, str(amount), "--chunk", "7"]
    rng = np.random.default_rng(0)
    env = {**os.environ, DELAY_ENV: "0.1"}
    kills = 0
    for _ in range(8):
        proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        # Kill at a random moment after the run took the lock (past its imports).
        deadline = time.monotonic() + 60
        while proc.poll() is None and not q(db, "SELECT 1 FROM locks WHERE pid = ?", proc.pid):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        try:
            proc.wait(timeout=float(rng.uniform(0.0, 1.5)))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            kills += 1
            continue
        assert proc.returncode == 0, proc.stderr.read()
        break
    else:
        assert subprocess.run(args, env=env, capture_output=True, timeout=120).returncode == 0
    assert kills >= 1
    check_invariants(db, box_budget=amount)
    expected = reference(RANDOM_BOXES, new_database)
    for name, read in ROUND1.items():
        assert read(db) == expected[name], name


def test_misspelt_crash_point_is_refused(exp):
    url, db, work = exp
    before = dump(db)
    out = drive(url, work, "--strategy", "mi", "--batch", "3", env={"ALWORK_CRASH_AT": "labelled:after"})
    assert out.returncode == 1 and "is not a crash point" in out.stderr
    assert dump(db) == before


def test_second_concurrent_round_is_refused_and_changes_nothing(exp, tmp_path):
    url, db, work = exp
    gate = tmp_path / "gate"
    gate.mkdir()
    first = subprocess.Popen(
        [sys.executable, str(DRIVER), url, "e", str(work), "--strategy", "mi", "--batch", "4",
         "--stale-after", "600"],
        env={**os.environ, BLOCK_ENV: str(gate)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while not (gate / "ready").exists():  # the first round is now training, lock held
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.02)
        before = dump(db)
        engine = open_db(url)
        with pytest.raises(AlworkError) as err:
            run_round(engine, "e", DeterministicBackend(work), RoundPlan("random", Budget("frames", 3)))
        engine.dispose()
        assert str(err.value).startswith(f"experiment 'e' is busy: round 1 running in pid {first.pid} since ")
        assert dump(db) == before
    finally:
        (gate / "go").touch()
        out, errout = first.communicate(timeout=60)
    assert first.returncode == 0, errout
    assert q(db, "SELECT status FROM rounds WHERE round_index = 1") == [("done",)]


# -- bad input leaves the database unchanged -----------------------------------------------


def _refused(exp, plan: RoundPlan, match: str, name: str = "e", backend=None) -> None:
    url, db, work = exp
    engine = open_db(url)
    before = dump(db)
    with pytest.raises(AlworkError, match=match):
        run_round(engine, name, backend or DeterministicBackend(work), plan)
    engine.dispose()
    assert dump(db) == before


def test_unknown_experiment_and_strategy(exp):
    _refused(exp, RoundPlan("mi", Budget("frames", 3)), r"unknown experiment 'x' \(known: e\)", name="x")
    _refused(exp, RoundPlan("bald", Budget("frames", 3)), r"unknown strategy 'bald' \(known: random, ")


def test_a_rule_given_as_an_object_selects_without_a_name_lookup(exp):
    """The plan's strategy is resolved once, in run_round: the steps select with the
    object itself, so a rule no registry knows (get_strategy refuses its name) runs."""
    from alwork.acquire.strategies import Strategy, get_strategy, select_by_score

    def least_mi(cands, budget, ctx):
        return select_by_score(cands, -cands.column("mi"), budget, None)

    rule = Strategy("least_mi", least_mi, "lowest MI first", needs=("mi",))
    with pytest.raises(AlworkError, match="unknown strategy 'least_mi'"):
        get_strategy(rule.name)
    url, db, work = exp
    engine = open_db(url)
    result = run_round(engine, "e", DeterministicBackend(work), RoundPlan(rule, Budget("frames", 3)))
    engine.dispose()
    assert (result.status, result.strategy) == ("done", "least_mi")
    lowest = q(db, "SELECT f.key FROM scores s JOIN frames f ON f.id = s.frame_id JOIN rounds r ON "
                   "r.id = s.round_id WHERE r.round_index = 1 ORDER BY s.mi, f.id LIMIT 3")
    assert [key for _, key, _ in selection(db, 1)] == [key for (key,) in lowest]


def test_budget_the_pool_cannot_meet(exp):
    _refused(exp, RoundPlan("mi", Budget("frames", 61)), r"a batch of 61 frames is larger than the pool \(60 unlabeled frames\)")
    _refused(exp, RoundPlan("mi", Budget("boxes", 10_000)), r"a budget of 10000 boxes is larger than the pool")


def test_exhausted_pool(exp):
    url, db, work = exp
    engine = open_db(url)
    run_round(engine, "e", DeterministicBackend(work), RoundPlan("mi", Budget("frames", 60)))
    engine.dispose()
    _refused(exp, RoundPlan("mi", Budget("frames", 1)), r"the pool of experiment 'e' is exhausted")


def test_missing_or_altered_checkpoint(exp):
    url, db, work = exp
    ckpt = Path(q(db, "SELECT checkpoint_path FROM rounds WHERE round_index = 0")[0][0])
    original = ckpt.read_bytes()
    ckpt.write_bytes(original + b"tampered")
    _refused(exp, RoundPlan("mi", Budget("frames", 3)), r"checkpoint .*round_000\.ckpt of round 0 has changed since it was stored")
    ckpt.unlink()
    _refused(exp, RoundPlan("mi", Budget("frames", 3)), r"checkpoint .*round_000\.ckpt of round 0 is missing")


def test_checkpoint_altered_during_an_interrupted_round_is_refused_unchanged(exp):
    url, db, work = exp
    crashed = drive(url, work, "--strategy", "mi", "--batch", "3", env={"ALWORK_CRASH_AT": "train:after"})
    assert crashed.returncode == -9
    Path(q(db, "SELECT checkpoint_path FROM rounds WHERE round_index = 1")[0][0]).write_text("other")
    # The stale lock of the killed run is taken over, then given back: compare without it.
    before = {k: v for k, v in dump(db).items() if k != "locks"}
    engine = open_db(url)
    with pytest.raises(AlworkError, match="of round 1 has changed"):
        run_round(engine, "e", DeterministicBackend(work))
    engine.dispose()
    after = dump(db)
    assert after.pop("locks") == [] and after == before


def test_resuming_with_another_strategy_after_selection_is_refused(exp):
    url, db, work = exp
    assert drive(url, work, "--strategy", "mi", "--batch", "3", env={"ALWORK_CRASH_AT": "select:after"}).returncode == -9
    engine = open_db(url)
    with pytest.raises(AlworkError, match="interrupted in 'selected' after selecting with strategy mi"):
        run_round(engine, "e", DeterministicBackend(work), RoundPlan("tv", Budget("frames", 3)))
    result = run_round(engine, "e", DeterministicBackend(work))  # no strategy: finish as stored
    assert (result.status, result.resumed_from, result.strategy) == ("done", "selected", "mi")
    engine.dispose()


def test_round_stuck_on_a_score_the_model_lacks_can_switch_strategy(exp):
    url, db, work = exp
    engine = open_db(url)
    no_aleatoric = DeterministicBackend(work, aleatoric=False)
    with pytest.raises(AlworkError, match="60 pool frames have no 'aleatoric' score"):
        run_round(engine, "e", no_aleatoric, RoundPlan("aleatoric", Budget("frames", 3)))
    assert q(db, "SELECT status, strategy FROM rounds WHERE round_index = 1") == [("scoring", "aleatoric")]
    # A frame score the old strategy left (a round migrated from schema 3 while scoring
    # carries its scoring's scores.score) must not outlive the switch.
    [(rid, fid)] = q(db, "SELECT round_id, MIN(frame_id) FROM scores GROUP BY round_id")
    _stale_frame_scores(db, rid, [fid])
    result = run_round(engine, "e", no_aleatoric, RoundPlan("mi", Budget("frames", 3)))
    assert result.status == "done" and result.strategy == "mi"
    assert any("switched from aleatoric" in n for n in result.notes)
    # What the round ranked by follows the new strategy: mi's SQL top-k stores no frame
    # scores (the column is its score), and each query carries its frame's MI.
    assert q(db, "SELECT COUNT(*) FROM frame_scores")[0][0] == 0
    assert q(db, "SELECT COUNT(*), SUM(CASE WHEN x.score = s.mi THEN 1 ELSE 0 END) FROM queries x "
                 "JOIN scores s ON s.round_id = x.round_id AND s.frame_id = x.frame_id")[0] == (3, 3)
    engine.dispose()


def test_a_resumed_array_path_selection_replaces_frame_scores_already_there(exp):
    """Killed before selecting, with frame scores already stored for the round (as a round
    migrated from schema 3 mid-scoring has them): the resumed random round stores its own
    score of every candidate, once, in place of those."""
    url, db, work = exp
    crashed = drive(url, work, "--strategy", "random", "--batch", "3", env={"ALWORK_CRASH_AT": "select:before"})
    assert crashed.returncode == -9, crashed.stderr[-2000:]
    assert q(db, "SELECT status FROM rounds WHERE round_index = 1") == [("scoring",)]
    [(rid,)] = q(db, "SELECT id FROM rounds WHERE round_index = 1")
    stale = q(db, "SELECT frame_id FROM scores WHERE round_id = ? ORDER BY frame_id LIMIT 2", rid)
    _stale_frame_scores(db, rid, [f for (f,) in stale])
    assert _frame_scores(db, 1) == [(f, 999.0) for (f,) in stale]
    engine = open_db(url)
    try:
        result = run_round(engine, "e", DeterministicBackend(work), RoundPlan("random", Budget("frames", 3)))
    finally:
        engine.dispose()
    assert (result.round_index, result.status) == (1, "done")
    rows = _frame_scores(db, 1)
    assert len(rows) == 60 and len({f for f, _ in rows}) == 60
    assert all(v is not None and v != 999.0 for _, v in rows)
    assert [f for f, _ in rows] == [f for (f,) in q(db, "SELECT frame_id FROM scores WHERE round_id = ? "
                                                        "ORDER BY frame_id", rid)]
    assert q(db, "SELECT COUNT(*) FROM frame_scores") == [(1,)]
    check_invariants(db)


# -- labels from people --------------------------------------------------------------------


def _kitti_line(cls: str = "Car") -> str:
    return f"{cls} 0.00 0 -1.57 100.0 150.0 200.0 250.0 1.50 1.60 3.90 1.00 1.70 20.00 -1.57\n"


def test_people_label_exported_queries_and_the_round_waits_for_them(exp, tmp_path):
    url, db, work = exp
    engine = open_db(url)
    backend = DeterministicBackend(work)
    result = run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 4), label_source="people"))
    assert (result.status, result.waiting_for) == ("awaiting_labels", 4)
    assert q(db, "SELECT COUNT(*) FROM acquisitions a JOIN rounds r ON r.id = a.round_id WHERE r.round_index = 1")[0][0] == 0

    csv = tmp_path / "queries.csv"
    table = export_queries(engine, "e", 1, csv)
    exported = pd.read_csv(csv, dtype={"key": str})
    assert exported["rank"].tolist() == [1, 2, 3, 4]
    assert exported["path"].tolist() == [f"/data/velodyne/{k}.bin" for k in exported["key"]]
    assert table["key"].tolist() == exported["key"].tolist()

    # Still waiting: another round call changes nothing.
    before = dump(db)
    assert run_round(engine, "e", backend).status == "awaiting_labels"
    assert {k: v for k, v in dump(db).items() if k != "locks"} == {k: v for k, v in before.items() if k != "locks"}

    labels = tmp_path / "labels"
    labels.mkdir()
    keys = exported["key"].tolist()
    (labels / f"{keys[0]}.txt").write_text(_kitti_line() * 2 + _kitti_line("DontCare"))
    partial = import_labels(engine, "e", labels, store=tmp_path / "store")
    assert (partial.imported, partial.missing, partial.status) == ([keys[0]], keys[1:], "awaiting_labels")
    assert q(db, "SELECT split, n_boxes, labeled_round FROM frames WHERE key = ?", keys[0]) == [("labeled", 2, 1)]

    (labels / f"{keys[1]}.txt").write_text("Car 0 0\n")  # malformed: nothing is imported
    before = dump(db)
    with pytest.raises(DataError, match=rf"{keys[1]}\.txt:1: expected 15 label fields"):
        import_labels(engine, "e", labels, store=tmp_path / "store")
    assert dump(db) == before

    for k in keys[1:]:
        (labels / f"{k}.txt").write_text(_kitti_line("Van"))
    done = import_labels(engine, "e", labels, store=tmp_path / "store")
    assert (done.missing, done.status) == ([], "labeled")
    final = run_round(engine, "e", backend)
    assert (final.status, final.frames_acquired, final.boxes_acquired) == ("done", 4, 5)
    check_invariants(db)
    with pytest.raises(AlworkError, match="no round of experiment 'e' is waiting for labels"):
        import_labels(engine, "e", labels, store=tmp_path / "store")
    engine.dispose()


def test_run_rounds_stops_at_a_round_waiting_for_labels(exp):
    url, db, work = exp
    engine = open_db(url)
    results = run_rounds(engine, "e", DeterministicBackend(work), 3,
                         RoundPlan("entropy", Budget("frames", 2), label_source="people"))
    assert [r.status for r in results] == ["awaiting_labels"]
    results = run_rounds(engine, "e", DeterministicBackend(work), 2, RoundPlan("entropy", Budget("frames", 2)))
    # The awaiting round still waits (its label source is stored), so nothing moves on.
    assert [r.status for r in results] == ["awaiting_labels"]
    engine.dispose()


def test_in_memory_database_runs_rounds(tmp_path):
    from alwork.pool import add_frames, create_experiment

    from pool_driver import frame_rows

    engine = open_db("sqlite://", create=True)
    with transaction(engine) as session:
        create_experiment(session, "m", 3, {})
    with transaction(engine) as session:
        add_frames(session, "m", frame_rows(n_pool=20))
    backend = DeterministicBackend(tmp_path)
    results = run_rounds(engine, "m", backend, 3, RoundPlan("mi_tv", Budget("frames", 4)))
    assert [(r.round_index, r.status, r.frames_labeled) for r in results] == [(0, "done", 8), (1, "done", 12), (2, "done", 16)]
    engine.dispose()


def test_round_awaiting_people_can_be_finished_by_the_oracle(exp, tmp_path):
    url, db, work = exp
    engine = open_db(url)
    backend = DeterministicBackend(work)
    run_round(engine, "e", backend, RoundPlan("tv", Budget("frames", 3), label_source="people"))
    keys = export_queries(engine, "e")["key"].tolist()
    labels = tmp_path / "labels"
    labels.mkdir()
    (labels / f"{keys[0]}.txt").write_text(_kitti_line())
    import_labels(engine, "e", labels, store=tmp_path / "store")
    result = run_round(engine, "e", backend, RoundPlan(label_source="oracle"))
    assert (result.status, result.frames_acquired) == ("done", 3)
    assert "labels now come from oracle" in result.notes[0]
    # The frame people labeled keeps their box count (1); the others keep the data set's.
    assert q(db, "SELECT n_boxes, label_path IS NOT NULL FROM frames WHERE key = ?", keys[0]) == [(1, 1)]
    check_invariants(db)
    engine.dispose()


def test_config_defaults_fill_new_rounds_but_never_change_an_interrupted_one(exp):
    url, db, work = exp
    config = RoundPlan("mi", Budget("frames", 3), label_source="oracle", init="round0", strategy_options={})
    for point in ("score:chunk", "select:after"):
        crashed = drive(url, work, "--strategy", "tv", "--batch", "4", env={"ALWORK_CRASH_AT": point})
        assert crashed.returncode == -9
        engine = open_db(url)
        # A rerun with no flags finishes the round as it was started, not as configured.
        resumed = run_round(engine, "e", DeterministicBackend(work), RoundPlan(), defaults=config)
        assert (resumed.strategy, resumed.budget, resumed.status) == ("tv", Budget("frames", 4), "done")
        assert not any("switched" in n for n in resumed.notes)
        fresh = run_round(engine, "e", DeterministicBackend(work), RoundPlan(), defaults=config)
        assert (fresh.strategy, fresh.budget, fresh.resumed_from) == ("mi", Budget("frames", 3), None)
        engine.dispose()
    check_invariants(db)


def test_diversity_round_stores_features_and_selects_by_k_center_on_them(exp):
    url, db, work = exp
    engine = open_db(url)
    result = run_round(engine, "e", DeterministicBackend(work),
                       RoundPlan("coreset", Budget("frames", 5), label_source="people"))
    assert result.status == "awaiting_labels"
    # Features of the whole pool and of the labeled set (the initial centres).
    assert q(db, "SELECT f.split, COUNT(*) FROM features x JOIN frames f ON f.id = x.frame_id "
                 "GROUP BY f.split ORDER BY f.split") == [("labeled", 8), ("pool", 60)]
    with transaction(engine) as s:
        rnd = s.query(Round).filter_by(round_index=1).one()
        strategy = STRATEGIES["coreset"]
        pure = strategy.select(load_candidates(s, rnd, strategy), Budget("frames", 5), SelectContext(SEED, 1))
    assert [f for f, _ in q(db, "SELECT frame_id, rank FROM queries ORDER BY rank")] == pure.frame_id.tolist()
    engine.dispose()


class _BrokenBackend(DeterministicBackend):
    def score(self, checkpoint, frames):
        return super().score(checkpoint, frames).iloc[1:]  # drops a frame


def test_backend_breaking_the_score_protocol_writes_no_scores(exp):
    url, db, work = exp
    engine = open_db(url)
    with pytest.raises(ValueError, match="unlike those asked for"):
        run_round(engine, "e", _BrokenBackend(work), RoundPlan("mi", Budget("frames", 3)))
    assert q(db, "SELECT COUNT(*) FROM scores") == [(0,)]
    assert q(db, "SELECT COUNT(*) FROM locks") == [(0,)]
    engine.dispose()


class _DictEvaluation(DeterministicBackend):
    def evaluate(self, checkpoint, split, frames):
        return dict(super().evaluate(checkpoint, split, frames).metrics)


class _KnownSteps(DeterministicBackend):
    def planned_steps(self, labeled, round_index, from_checkpoint):
        return 100 + len(labeled) if from_checkpoint else -1


def test_a_backend_returning_a_bare_dict_from_evaluate_is_named_and_the_rerun_resumes(exp):
    url, db, work = exp
    engine = open_db(url)
    with pytest.raises(PluginError, match=r"backend \S*_DictEvaluation\.evaluate returned a dict, "
                                          r"not an alwork.api.Evaluation; return Evaluation\(metrics\)"):
        run_round(engine, "e", _DictEvaluation(work), RoundPlan("mi", Budget("frames", 3)))
    assert q(db, "SELECT status FROM rounds WHERE round_index = 1") == [("trained",)]
    assert q(db, "SELECT COUNT(*) FROM metrics m JOIN rounds r ON r.id = m.round_id WHERE r.round_index = 1") == [(0,)]
    backend = DeterministicBackend(work)
    assert run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 3))).status == "done"
    assert [c for c, _ in backend.calls] == ["evaluate", "evaluate"]  # no second scoring or training
    engine.dispose()


def test_planned_steps_are_stored_with_the_round_and_a_bad_count_is_refused(exp):
    url, db, work = exp
    engine = open_db(url)
    # Round 1 fine-tunes from round 0 on 8 + 3 labeled frames: 111 steps.
    run_round(engine, "e", _KnownSteps(work), RoundPlan("mi", Budget("frames", 3)))
    assert q(db, "SELECT round_index, train_steps FROM rounds ORDER BY round_index") == [(0, None), (1, 111)]
    with pytest.raises(PluginError, match=r"_KnownSteps.planned_steps returned -1; it must return an int >= 0, "
                                          "or None when it cannot know"):
        run_round(engine, "e", _KnownSteps(work), RoundPlan("mi", Budget("frames", 3), init="scratch"))
    assert q(db, "SELECT status, train_steps FROM rounds WHERE round_index = 2") == [("labeled", None)]
    engine.dispose()
