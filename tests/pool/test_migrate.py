"""Schema migrations with Alembic: a database from before Alembic (schema 1, 2, 3 or 4,
only the ``alwork_schema.version`` marker) is recognised, refused while older than this
alwork until ``alwork db upgrade`` stamps and migrates it in place keeping every row, and
can run rounds afterwards; a new database is made at the head revision; a database from a
newer alwork (a higher marker, an unknown revision) is refused by everything.

The old databases are made the way the engine writes one today, then stripped of what
schemas 2, 3 and 4 added and of Alembic's version table, with plain SQL (sqlite3, psycopg;
not through the package). The tests ending in ``_on_either_backend`` run on SQLite and
PostgreSQL (``db_url``), so the revisions' SQL is checked on both.
"""

from __future__ import annotations

import shutil
import sqlite3
from contextlib import closing
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from alwork import __version__
from alwork.cli import main
from alwork.errors import AlworkError
from alwork.pool import (
    Budget,
    RoundPlan,
    add_frames,
    create_experiment,
    import_labels,
    open_db,
    run_round,
    transaction,
)
from alwork.pool import migrate
from alwork.pool.db import DatabaseUnavailable, make_engine, upgrade_db
from alwork.pool.migrate import downgrade, history, upgrade
from alwork.pool.schema import SCHEMA_VERSION, Base

import plain_sql
from pool_driver import DeterministicBackend, frame_rows

REVISIONS = ("0001_base", "0002_frame_results", "0003_frame_drives", "0004_frame_scores",
             "0005_label_files", "0006_ensemble_scores")  # schema 1..6
HEAD = REVISIONS[-1]
VERSION_TABLE = "alembic_version"
NEW_ROUND_COLUMNS = ("init", "train_steps")  # schema 2
NEW_FRAME_COLUMNS = ("drive_id", "scenario")  # schema 3
LABEL_COLUMNS = ("label_sha256",)  # schema 5, with the table label_files
HEAD_IS = f"this alwork writes revision {HEAD} = schema 6"
AT_HEAD = f"revision {HEAD} = schema 6 (current; {HEAD_IS})\n"
NOTHING_TO_DO = f"already at revision {HEAD} = schema 6; nothing to do\n"
UP_2 = "upgraded: schema 1 -> 2 (revision 0002_frame_results)"
UP_3 = "upgraded: schema 2 -> 3 (revision 0003_frame_drives)"
UP_4 = "upgraded: schema 3 -> 4 (revision 0004_frame_scores)"
UP_5 = "upgraded: schema 4 -> 5 (revision 0005_label_files)"
UP_6 = "upgraded: schema 5 -> 6 (revision 0006_ensemble_scores)"


def stamped(schema: int) -> str:
    """The line of an upgrade that recognised a database from before Alembic."""
    return f"stamped: schema {schema}, from before Alembic, as revision {REVISIONS[schema - 1]}"


# Round index -> (strategy, init asked for, finetune that today's engine stores for it).
ROUNDS_OF_E = {
    0: ("initial", None, 0),  # round 0 always starts from the seeded initialisation
    1: ("mi", "round0", 1),
    2: ("random", "scratch", 0),
    3: ("tv", "previous", 1),
    4: ("entropy", "scratch", 0),  # left waiting for people's labels
}


def q(db: Path, sql: str, *args) -> list[tuple]:
    with closing(sqlite3.connect(db)) as con:
        return con.execute(sql, args).fetchall()


def columns(db: Path, table: str) -> list[str]:
    return [r[1] for r in q(db, f"PRAGMA table_info({table})")]


# Schema 6's additions: the new heuristics' columns of scores (and their indexes).
SCHEMA_6_COLUMNS = ("miss_mass", "ens_mi", "ens_entropy", "mi_fused")


def dump(db: Path, skip_round_columns: tuple[str, ...] = (),
         skip_frame_columns: tuple[str, ...] = ()) -> dict[str, list[dict]]:
    """Every row of every table (alwork_schema and Alembic's table aside) as column ->
    value, in rowid order; the rounds table without ``skip_round_columns``, frames without
    ``skip_frame_columns``, scores without schema 6's columns (NULL in every upgraded row)."""
    skip = {"rounds": skip_round_columns, "frames": skip_frame_columns, "scores": SCHEMA_6_COLUMNS}
    with closing(sqlite3.connect(db)) as con:
        con.row_factory = sqlite3.Row
        tables = [r[0] for r in con.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' "
            "AND name NOT IN ('alwork_schema', 'alembic_version') ORDER BY name")]
        out = {}
        for t in tables:
            rows = [dict(r) for r in con.execute(f"SELECT * FROM {t} ORDER BY rowid")]
            rows = [{k: v for k, v in r.items() if k not in skip.get(t, ())} for r in rows]
            out[t] = rows
        return out


def schema_objects(db: Path) -> set[tuple[str, str, str]]:
    """(type, name, table) of every table and index: the schema, whatever the column order."""
    return set(q(db, "SELECT type, name, tbl_name FROM sqlite_master WHERE type IN ('table', 'index')"))


def moved_scores(frame_score_rows: list) -> dict[tuple[int, int], float | None]:
    """(round id, frame id) -> score of ``frame_scores`` rows (``(round_id, frame_ids,
    scores)`` tuples or dicts), the blobs unpacked with plain numpy."""
    rows = [(r["round_id"], r["frame_ids"], r["scores"]) if isinstance(r, dict) else r for r in frame_score_rows]
    return {(r, f): v for r, ids, values in rows for f, v in plain_sql.unpack(ids, values)}


def scores_as_schema_3(rows: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """``rows`` (a :func:`dump` of schema 4) with ``frame_scores`` folded back into
    ``scores.score`` as schema 3 had it: each score row's value, or None where it has none;
    schema 5's additions (``label_files``, empty after an upgrade, ``frames.label_sha256``)
    left out."""
    rows = dict(rows)
    assert rows.pop("label_files", []) == []
    rows["frames"] = [{k: v for k, v in r.items() if k not in LABEL_COLUMNS} for r in rows["frames"]]
    moved = moved_scores(rows.pop("frame_scores"))
    rows["scores"] = [{**r, "score": moved.get((r["round_id"], r["frame_id"]))} for r in rows["scores"]]
    return rows


def differences_from_models(url: str) -> list:
    """What Alembic's autogenerate finds between the database and ``schema.py``: types,
    nullability, keys, uniques, indexes (empty: the database is the models' schema)."""
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return compare_metadata(MigrationContext.configure(conn), Base.metadata)
    finally:
        engine.dispose()


# The column a heuristic round's scoring wrote into schema 3's scores.score (the
# strategies of make_rounds that rank by a column): schema 3 stored it for every round.
SCHEMA_3_SCORE_COLUMN = {"mi": "mi", "tv": "tv", "entropy": "se"}


# What schema 4 lacked, as plain SQL both backends accept.
# Schemas 5 and 6 taken away (plain SQL on both backends): schema 6's indexes and columns
# of scores, then schema 5's label_files and frames.label_sha256.
TO_SCHEMA_4 = (*(f"DROP INDEX ix_scores_round_{c}" for c in SCHEMA_6_COLUMNS),
               *(f"ALTER TABLE scores DROP COLUMN {c}" for c in SCHEMA_6_COLUMNS),
               "DROP TABLE label_files", "ALTER TABLE frames DROP COLUMN label_sha256")


def to_schema_3(target: plain_sql.Target) -> list[str]:
    """Plain SQL (both backends; SQLite takes DOUBLE PRECISION as REAL) giving a schema-4
    database schema 3's ``scores.score`` in place of ``frame_scores``, as schema 3 wrote
    it: the heuristic's value in a heuristic round, the select step's frame score (NULL
    where NaN) in an array-path round; the column appended last, where schemas 1-3 had
    it. The blobs are read now (with numpy) and their values written out as literals."""
    statements = [*TO_SCHEMA_4, "ALTER TABLE scores ADD COLUMN score DOUBLE PRECISION"]
    statements += [f"UPDATE scores SET score = {column} WHERE round_id IN "
                   f"(SELECT id FROM rounds WHERE strategy = '{strategy}')"
                   for strategy, column in SCHEMA_3_SCORE_COLUMN.items()]
    statements += [f"UPDATE scores SET score = {value!r} WHERE round_id = {round_id} AND frame_id = {frame_id}"
                   for round_id, pairs in plain_sql.frame_scores(target).items()
                   for frame_id, value in pairs if value is not None]
    return [*statements, "DROP TABLE frame_scores"]


def make_v3(db: Path, work: Path) -> None:
    """Experiment 'e' with rounds 0..3 done and round 4 waiting for labels, experiment 'f'
    with round 0; then schema 4's frame_scores folded back into scores.score
    (:func:`to_schema_3`), Alembic's version table removed and the version set to 3."""
    make_rounds(f"sqlite:///{db}", work)
    plain_sql.execute(db, [*to_schema_3(db), f"DROP TABLE {VERSION_TABLE}", "UPDATE alwork_schema SET version = 3"])


def make_v2(db: Path, work: Path) -> None:
    """The database of :func:`make_v3`, also stripped of schema 3's additions
    (frames.drive_id, frames.scenario), version 2."""
    make_v3(db, work)
    with closing(sqlite3.connect(db)) as con:
        con.executescript(
            "ALTER TABLE frames DROP COLUMN drive_id;"
            "ALTER TABLE frames DROP COLUMN scenario;"
            "UPDATE alwork_schema SET version = 2;"
        )


def make_rounds(url: str, work: Path) -> None:
    """The rows of :func:`make_v3`, written by today's engine at ``url`` (any backend)."""
    engine = open_db(url, create=True)
    try:
        with transaction(engine) as session:
            create_experiment(session, "e", 7, {"test": True})
        with transaction(engine) as session:
            add_frames(session, "e", frame_rows())
        backend = DeterministicBackend(work / "e")
        run_round(engine, "e", backend)
        run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 3)))
        run_round(engine, "e", backend, RoundPlan("random", Budget("frames", 2), init="scratch"))
        run_round(engine, "e", backend, RoundPlan("tv", Budget("boxes", 6), init="previous"))
        waiting = run_round(engine, "e", backend,
                            RoundPlan("entropy", Budget("frames", 2), init="scratch", label_source="people"))
        assert waiting.status == "awaiting_labels"
        with transaction(engine) as session:
            create_experiment(session, "f", 3, {"test": True})
        with transaction(engine) as session:
            add_frames(session, "f", frame_rows(n_labeled=2, n_pool=4, n_test=1))
        run_round(engine, "f", DeterministicBackend(work / "f"))
    finally:
        engine.dispose()


def make_v1(db: Path, work: Path) -> None:
    """The database of :func:`make_v2`, also stripped of schema 2's additions, version 1."""
    make_v2(db, work)
    with closing(sqlite3.connect(db)) as con:
        con.executescript(
            "ALTER TABLE rounds DROP COLUMN init;"
            "ALTER TABLE rounds DROP COLUMN train_steps;"
            "DROP TABLE frame_results;"
            "UPDATE alwork_schema SET version = 1;"
        )


def after_step(monkeypatch, revision: str, action) -> None:
    """Run ``action`` inside the upgrade's transaction right after ``revision`` is applied
    (its changes made and Alembic's version moved, nothing committed yet)."""
    real = migrate._step_line

    def hooked(step):
        line = real(step)
        if step.up_revision_id == revision:
            action()
        return line

    monkeypatch.setattr(migrate, "_step_line", hooked)


def break_step(monkeypatch, revision: str) -> None:
    """Make the upgrade fail just after ``revision`` did all its changes, before the commit."""
    def fail():
        raise RuntimeError("disk full")

    after_step(monkeypatch, revision, fail)


@pytest.fixture
def v1(tmp_path):
    """(url, db path, workdir) of the version-1 database."""
    db, work = tmp_path / "old.sqlite", tmp_path / "work"
    make_v1(db, work)
    assert q(db, "SELECT version FROM alwork_schema") == [(1,)]
    assert not set(NEW_ROUND_COLUMNS) & set(columns(db, "rounds"))
    assert not set(NEW_FRAME_COLUMNS) & set(columns(db, "frames"))
    assert "score" in columns(db, "scores") and "frame_scores" not in plain_sql.tables(db)
    assert VERSION_TABLE not in plain_sql.tables(db)
    return f"sqlite:///{db}", db, work


@pytest.fixture
def v2(tmp_path):
    """(url, db path, workdir) of the version-2 database."""
    db, work = tmp_path / "old2.sqlite", tmp_path / "work"
    make_v2(db, work)
    assert q(db, "SELECT version FROM alwork_schema") == [(2,)]
    assert set(NEW_ROUND_COLUMNS) <= set(columns(db, "rounds"))
    assert not set(NEW_FRAME_COLUMNS) & set(columns(db, "frames"))
    assert "score" in columns(db, "scores") and "frame_scores" not in plain_sql.tables(db)
    return f"sqlite:///{db}", db, work


@pytest.fixture
def v3(tmp_path):
    """(url, db path, workdir) of the version-3 database."""
    db, work = tmp_path / "old3.sqlite", tmp_path / "work"
    make_v3(db, work)
    assert q(db, "SELECT version FROM alwork_schema") == [(3,)]
    assert set(NEW_FRAME_COLUMNS) <= set(columns(db, "frames"))
    assert columns(db, "scores")[-1] == "score" and "frame_scores" not in plain_sql.tables(db)
    assert VERSION_TABLE not in plain_sql.tables(db)
    return f"sqlite:///{db}", db, work


@pytest.fixture
def fresh(tmp_path) -> Path:
    """A database created by this alwork (the schema an upgrade must arrive at)."""
    db = tmp_path / "fresh.sqlite"
    open_db(f"sqlite:///{db}", create=True).dispose()
    return db


def cli(capsys, *argv) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


# -- the history ---------------------------------------------------------------------------


def test_the_history_is_one_revision_per_schema_version():
    hist = history()
    assert hist.revisions == REVISIONS and hist.head == HEAD
    assert [hist.schema_of(r) for r in REVISIONS] == [1, 2, 3, 4, 5, 6] and hist.schema_of("0099_x") is None
    assert [hist.revision_of(v) for v in (1, 2, 3, 4, 5, 6)] == list(REVISIONS)
    assert SCHEMA_VERSION == 6
    with pytest.raises(AlworkError, match="schema 0, which no alwork ever wrote"):
        hist.revision_of(0)


def test_a_revision_that_miscounts_its_schema_is_reported(tmp_path, monkeypatch):
    copy = tmp_path / "migrations"
    shutil.copytree(migrate.MIGRATIONS, copy, ignore=shutil.ignore_patterns("__pycache__"))
    path = copy / "versions" / "0003_frame_drives.py"
    path.write_text(path.read_text().replace("schema_version = 3", "schema_version = 4"))
    monkeypatch.setattr(migrate, "MIGRATIONS", copy)
    history.cache_clear()
    try:
        with pytest.raises(RuntimeError, match="revision 0003_frame_drives declares schema_version = 4; "
                                               "as revision 3 of the history it must be 3"):
            history()
    finally:
        monkeypatch.undo()
        history.cache_clear()
    assert history().head == HEAD


# -- an old database is refused until upgraded ---------------------------------------------


def test_open_db_refuses_schema_1_with_one_line_and_changes_nothing(v1, capsys):
    url, db, _ = v1
    before, raw = dump(db), db.read_bytes()
    for create in (False, True):
        with pytest.raises(AlworkError) as info:
            open_db(url, create=create)
        message = str(info.value)
        assert "\n" not in message
        assert f"{db} has schema 1, older than this alwork's 6" in message
        assert "run `alwork db upgrade`" in message
    # A command that opens the database says the same in one line, exit status 1.
    code, out, err = cli(capsys, "status", "e", "--db", url)
    assert (code, out) == (1, "")
    assert err.count("\n") == 1 and "alwork db upgrade" in err and "Traceback" not in err
    assert dump(db) == before and db.read_bytes() == raw
    assert q(db, "SELECT version FROM alwork_schema") == [(1,)]
    assert VERSION_TABLE not in plain_sql.tables(db)  # not even stamped


def test_db_current_reports_schema_1_as_older_and_writes_nothing(v1, capsys):
    url, db, _ = v1
    raw = db.read_bytes()
    code, out, err = cli(capsys, "db", "current", "--db", url)
    assert (code, err) == (0, "")
    assert out == f"no revision yet (from before Alembic), schema 1 (older: run `alwork db upgrade`; {HEAD_IS})\n"
    assert db.read_bytes() == raw


# -- the upgrade ---------------------------------------------------------------------------


def test_db_upgrade_migrates_schema_1_in_place_keeping_every_row(v1, fresh, capsys):
    url, db, _ = v1
    before = dump(db)
    [(created,)] = q(db, "SELECT created FROM alwork_schema")
    assert len(before["experiments"]) == 2 and len(before["rounds"]) == 6
    assert before["scores"] and before["acquisitions"] and before["metrics"] and before["queries"]

    code, out, err = cli(capsys, "db", "upgrade", "--db", url)
    assert (code, out, err) == (0, "\n".join([stamped(1), UP_2, UP_3, UP_4, UP_5, UP_6]) + "\n", "")

    # Every table of schema 1 holds the same rows, column for column (new ones aside;
    # scores.score is read back from frame_scores, where it moved).
    after = dump(db, skip_round_columns=NEW_ROUND_COLUMNS, skip_frame_columns=NEW_FRAME_COLUMNS)
    assert after.pop("frame_results") == []
    assert scores_as_schema_3(after) == before
    # The schema is the one a new database gets: same tables, indexes and columns, and
    # Alembic finds nothing between it and the models.
    assert schema_objects(db) == schema_objects(fresh)
    for table in ("rounds", "frame_results", "frames", "scores", "frame_scores"):
        assert sorted(columns(db, table)) == sorted(columns(fresh, table))
    assert differences_from_models(url) == []
    assert q(db, f"SELECT version_num FROM {VERSION_TABLE}") == [(HEAD,)]
    assert q(db, "SELECT id, version, alwork_version, created FROM alwork_schema") == [
        (1, 6, __version__, created)]
    # Old frames have no drive and no scenario on record: each is its own drive.
    assert q(db, "SELECT COUNT(*) FROM frames WHERE drive_id IS NOT NULL OR scenario IS NOT NULL") == [(0,)]

    # init says where version 1 trained from: the previous round when it fine-tuned,
    # else from scratch; nobody knows the steps old rounds took.
    rows = q(db, "SELECT r.round_index, r.strategy, r.finetune, r.init, r.train_steps FROM rounds r "
                 "JOIN experiments e ON e.id = r.experiment_id WHERE e.name = 'e' ORDER BY r.round_index")
    assert rows == [
        (0, "initial", 0, "scratch", None),
        (1, "mi", 1, "previous", None),
        (2, "random", 0, "scratch", None),
        (3, "tv", 1, "previous", None),
        (4, "entropy", 0, "scratch", None),
    ]
    assert q(db, "SELECT r.round_index, r.init FROM rounds r JOIN experiments e "
                 "ON e.id = r.experiment_id WHERE e.name = 'f'") == [(0, "scratch")]

    # Current now: reported so, opened without complaint, and a second upgrade does nothing.
    assert cli(capsys, "db", "current", "--db", url) == (0, AT_HEAD, "")
    raw = db.read_bytes()
    assert cli(capsys, "db", "upgrade", "--db", url) == (0, NOTHING_TO_DO, "")
    assert upgrade_db(url) == []
    assert db.read_bytes() == raw
    open_db(url).dispose()
    # The connections the upgrade used went back to the pool with foreign keys on again.
    engine = make_engine(url)
    try:
        upgrade(engine)
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    finally:
        engine.dispose()


def test_rounds_continue_on_the_upgraded_database(v1, tmp_path):
    url, db, work = v1
    assert upgrade_db(url) == [stamped(1), UP_2, UP_3, UP_4, UP_5, UP_6]
    engine = open_db(url)
    backend = DeterministicBackend(work / "e")
    try:
        # Round 4 was waiting for labels under version 1 (finetune false: from scratch).
        keys = [k for (k,) in q(db, "SELECT f.key FROM queries x JOIN frames f ON f.id = x.frame_id "
                                    "JOIN rounds r ON r.id = x.round_id WHERE r.round_index = 4 "
                                    "ORDER BY x.rank")]
        assert len(keys) == 2
        labels = tmp_path / "labels"
        labels.mkdir()
        car = "Car 0.00 0 -1.57 100.0 150.0 200.0 250.0 1.50 1.60 3.90 1.00 1.70 20.00 -1.57\n"
        for k in keys:
            (labels / f"{k}.txt").write_text(car)
        assert import_labels(engine, "e", labels, store=tmp_path / "store").status == "labeled"
        r4 = run_round(engine, "e", backend)
        assert (r4.round_index, r4.status, r4.frames_acquired) == (4, "done", 2)
        assert " from none " in r4.checkpoint.read_text()  # trained from scratch, as stored

        # New rounds start where init says: the previous round's weights, or round 0's.
        r5 = run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 2), init="previous"))
        r6 = run_round(engine, "e", backend, RoundPlan("random", Budget("frames", 3), init="round0"))
        assert (r5.round_index, r5.status, r6.round_index, r6.status) == (5, "done", 6, "done")
        assert " from 4 " in r5.checkpoint.read_text()
        assert " from 0 " in r6.checkpoint.read_text()
    finally:
        engine.dispose()
    assert q(db, "SELECT round_index, finetune, init FROM rounds r JOIN experiments e "
                 "ON e.id = r.experiment_id WHERE e.name = 'e' AND round_index >= 4 ORDER BY 1") == [
        (4, 0, "scratch"), (5, 1, "previous"), (6, 1, "round0")]
    # 8 initial frames + 3 + 2 (round 2) + round 3's box budget + 2 + 2 + 3, each labeled once.
    (labeled,) = q(db, "SELECT COUNT(*) FROM frames f JOIN experiments e ON e.id = f.experiment_id "
                       "WHERE e.name = 'e' AND f.split = 'labeled'")[0]
    (r3,) = q(db, "SELECT frames_acquired FROM rounds r JOIN experiments e ON e.id = r.experiment_id "
                  "WHERE e.name = 'e' AND round_index = 3")[0]
    assert labeled == 8 + 3 + 2 + r3 + 2 + 2 + 3
    assert q(db, "SELECT COUNT(*) FROM acquisitions a JOIN experiments e ON e.id = a.experiment_id "
                 "WHERE e.name = 'e'") == [(labeled,)]


@pytest.mark.parametrize(("old", "version", "failing"), [
    ("v1", 1, "0002_frame_results"),
    ("v1", 1, "0003_frame_drives"),  # revision 0002's changes, already made, go too
    ("v1", 1, "0004_frame_scores"),  # and those of 0002 and 0003, the scores table rebuilt
    ("v2", 2, "0003_frame_drives"),
    ("v2", 2, "0004_frame_scores"),
    ("v3", 3, "0004_frame_scores"),
    ("v3", 3, "0005_label_files"),
])
def test_an_upgrade_that_fails_half_way_leaves_the_old_schema(old, version, failing, request, monkeypatch):
    url, db, _ = request.getfixturevalue(old)
    before, schema = dump(db), schema_objects(db)
    rounds, frames, scores = columns(db, "rounds"), columns(db, "frames"), columns(db, "scores")

    break_step(monkeypatch, failing)
    with pytest.raises(RuntimeError, match="disk full"):
        upgrade_db(url)
    # One transaction: the stamp, every revision and its marker are rolled back together.
    assert q(db, "SELECT version FROM alwork_schema") == [(version,)]
    assert (columns(db, "rounds"), columns(db, "frames"), columns(db, "scores")) == (rounds, frames, scores)
    assert schema_objects(db) == schema and dump(db) == before
    assert VERSION_TABLE not in plain_sql.tables(db)
    monkeypatch.undo()
    assert upgrade_db(url) == [stamped(version)] + [UP_2, UP_3, UP_4, UP_5, UP_6][version - 1:]


def test_db_upgrade_migrates_schema_2_keeping_every_row_and_frames_take_drives(v2, fresh, capsys):
    url, db, work = v2
    before = dump(db)
    assert len(before["frames"]) == (8 + 60 + 5 + 5) + (2 + 4 + 1 + 1)
    with pytest.raises(AlworkError, match=f"{db} has schema 2, older than this alwork's 6"):
        open_db(url)

    assert cli(capsys, "db", "upgrade", "--db", url) == (0, f"{stamped(2)}\n{UP_3}\n{UP_4}\n{UP_5}\n{UP_6}\n", "")
    assert scores_as_schema_3(dump(db, skip_frame_columns=NEW_FRAME_COLUMNS)) == before
    assert schema_objects(db) == schema_objects(fresh)
    assert sorted(columns(db, "frames")) == sorted(columns(fresh, "frames"))
    assert q(db, "SELECT DISTINCT drive_id, scenario FROM frames") == [(None, None)]
    assert q(db, "SELECT version FROM alwork_schema") == [(6,)]

    # New frames carry their drive; rounds go on.
    engine = open_db(url)
    try:
        with transaction(engine) as session:
            add_frames(session, "f", [{"key": "900000", "path": "/d/900000.bin", "source": "sim",
                                       "domain": "urban", "split": "pool", "n_boxes": 2,
                                       "drive_id": "2011_09_26_drive_0005", "scenario": "queue"}])
        r = run_round(engine, "f", DeterministicBackend(work / "f"),
                      RoundPlan("mi", Budget("frames", 2), strategy_options={"max_per_drive": 1}))
        assert (r.round_index, r.status, r.frames_acquired) == (1, "done", 2)
    finally:
        engine.dispose()
    assert q(db, "SELECT drive_id, scenario FROM frames WHERE key = '900000'") == [
        ("2011_09_26_drive_0005", "queue")]


def test_db_upgrade_migrates_schema_3_moving_frame_scores(v3, fresh, capsys):
    """scores.score moves to frame_scores, one row per round: its blobs unpack to exactly
    the round's non-NULL (frame id, score) of schema 3, frame ids ascending; scores keeps
    every other column value for value, its indexes as a new database's."""
    url, db, work = v3
    rounds_of_e = dict(q(db, "SELECT r.strategy, r.id FROM rounds r JOIN experiments e "
                             "ON e.id = r.experiment_id WHERE e.name = 'e' AND r.round_index >= 1"))
    # A NULL among a round's values (a heuristic the model lacks for a frame): left out.
    mi_id = rounds_of_e["mi"]
    plain_sql.execute(db, [f"UPDATE scores SET score = NULL WHERE round_id = {mi_id} AND frame_id = "
                           f"(SELECT MIN(frame_id) FROM scores WHERE round_id = {mi_id})"])
    before = dump(db)
    moved: dict[int, list[tuple[int, float]]] = {}
    for round_id, frame_id, score in q(db, "SELECT round_id, frame_id, score FROM scores "
                                           "WHERE score IS NOT NULL ORDER BY round_id, frame_id"):
        moved.setdefault(round_id, []).append((frame_id, score))
    # Every round of 'e' that scored wrote scores.score under schema 3: the random round
    # (array path) its score of every candidate, the heuristic rounds their heuristic's.
    assert set(moved) == set(rounds_of_e.values()) and len(moved) == 4
    for strategy, round_id in rounds_of_e.items():
        (n_scored,) = q(db, "SELECT COUNT(*) FROM scores WHERE round_id = ?", round_id)[0]
        assert len(moved[round_id]) == n_scored - (strategy == "mi") > 1
    with pytest.raises(AlworkError, match=f"{db} has schema 3, older than this alwork's 6"):
        open_db(url)

    assert cli(capsys, "db", "upgrade", "--db", url) == (0, f"{stamped(3)}\n{UP_4}\n{UP_5}\n{UP_6}\n", "")
    assert q(db, "SELECT COUNT(*) FROM frame_scores") == [(len(moved),)]
    assert plain_sql.frame_scores(db) == moved
    after = dump(db)
    assert after["scores"] == [{k: v for k, v in r.items() if k != "score"} for r in before["scores"]]
    assert scores_as_schema_3(after) == before
    # The schema of a new database: the rebuilt scores table kept its top-k indexes, DESC
    # and all; and Alembic finds nothing between it and the models.
    assert schema_objects(db) == schema_objects(fresh)
    for table in ("scores", "frame_scores"):
        assert columns(db, table) == columns(fresh, table)
    index_sql = "SELECT name, sql FROM sqlite_master WHERE type = 'index' AND tbl_name = ? ORDER BY name"
    for table in ("scores", "frame_scores"):
        assert q(db, index_sql, table) == q(fresh, index_sql, table)
    assert differences_from_models(url) == []
    assert q(db, "SELECT version FROM alwork_schema") == [(6,)]
    assert q(db, f"SELECT version_num FROM {VERSION_TABLE}") == [(HEAD,)]

    # Rounds go on: a random round of 'f' stores its score of each of its 4 candidates.
    engine = open_db(url)
    try:
        r = run_round(engine, "f", DeterministicBackend(work / "f"), RoundPlan("random", Budget("frames", 2)))
    finally:
        engine.dispose()
    assert (r.round_index, r.status, r.frames_acquired) == (1, "done", 2)
    [(f_round,)] = q(db, "SELECT r.id FROM rounds r JOIN experiments e ON e.id = r.experiment_id "
                         "WHERE e.name = 'f' AND r.round_index = 1")
    assert [f for f, _ in plain_sql.frame_scores(db)[f_round]] == [
        f for (f,) in q(db, "SELECT frame_id FROM scores WHERE round_id = ? ORDER BY frame_id", f_round)]
    assert len(plain_sql.frame_scores(db)[f_round]) == 4


def test_a_current_database_from_before_alembic_opens_as_it_is_and_upgrade_only_stamps_it(fresh, capsys):
    """A database at this alwork's schema with only the marker (what every one written
    before Alembic at its then current schema 3 was, db/alwork.sqlite): it is used as it
    is, never written to on opening, and its first upgrade only stamps it."""
    url = f"sqlite:///{fresh}"
    engine = open_db(url)
    try:
        with transaction(engine) as session:
            create_experiment(session, "e", 7, {"test": True})
        with transaction(engine) as session:
            add_frames(session, "e", frame_rows(n_labeled=2, n_pool=4, n_test=1))
    finally:
        engine.dispose()
    plain_sql.execute(fresh, [f"DROP TABLE {VERSION_TABLE}"])
    before, schema, raw = dump(fresh), schema_objects(fresh), fresh.read_bytes()

    open_db(url).dispose()
    open_db(url, create=True).dispose()
    assert cli(capsys, "status", "e", "--db", url)[0] == 0
    assert cli(capsys, "db", "current", "--db", url) == (
        0, f"no revision yet (from before Alembic), schema 6 (current; `alwork db upgrade` stamps its "
           f"revision; {HEAD_IS})\n", "")
    assert fresh.read_bytes() == raw

    assert cli(capsys, "db", "upgrade", "--db", url) == (0, f"{stamped(6)}\n", "")
    assert q(fresh, f"SELECT version_num FROM {VERSION_TABLE}") == [(HEAD,)]
    assert dump(fresh) == before
    assert schema_objects(fresh) - schema == {("table", VERSION_TABLE, VERSION_TABLE),
                                              ("index", f"sqlite_autoindex_{VERSION_TABLE}_1", VERSION_TABLE)}
    assert cli(capsys, "db", "current", "--db", url) == (0, AT_HEAD, "")


# -- a database from a newer alwork --------------------------------------------------------


def test_a_newer_schema_is_refused_by_open_db_and_by_upgrade(fresh, capsys):
    url = f"sqlite:///{fresh}"
    with closing(sqlite3.connect(fresh)) as con:
        con.executescript("UPDATE alwork_schema SET version = 99;")
    before, raw = dump(fresh), fresh.read_bytes()

    newer = r"written by a newer alwork \(schema 99 > 6\); upgrade alwork"
    with pytest.raises(AlworkError, match=newer):
        open_db(url)
    with pytest.raises(AlworkError, match=newer):
        upgrade_db(url)
    engine = make_engine(url)  # the migration itself refuses too, whoever calls it
    try:
        with pytest.raises(AlworkError, match=newer):
            upgrade(engine)
        with pytest.raises(AlworkError, match=newer):
            downgrade(engine, "0001_base")
    finally:
        engine.dispose()

    code, out, err = cli(capsys, "db", "upgrade", "--db", url)
    assert (code, out) == (1, "")
    assert err.count("\n") == 1 and "schema 99 > 6" in err and "Traceback" not in err
    assert cli(capsys, "db", "current", "--db", url) == (
        0, f"revision {HEAD} = schema 6, but alwork_schema says schema 99 (newer than this alwork; {HEAD_IS})\n", "")
    assert dump(fresh) == before and fresh.read_bytes() == raw
    assert q(fresh, "SELECT version FROM alwork_schema") == [(99,)]


def test_an_unknown_revision_is_refused_unchanged_on_either_backend(db_url, capsys):
    """A newer alwork's database: its head revision is not in this alwork's history."""
    open_db(db_url, create=True).dispose()
    plain_sql.execute(db_url, [f"UPDATE {VERSION_TABLE} SET version_num = '0099_from_the_future'",
                               "UPDATE alwork_schema SET version = 6"])
    before = plain_sql.dump(db_url)

    newer = (r"written by a newer alwork \(revision 0099_from_the_future is not in this alwork's history, "
             rf"whose newest is {HEAD} = schema 6\); upgrade alwork to open it")
    with pytest.raises(AlworkError, match=newer):
        open_db(db_url)
    with pytest.raises(AlworkError, match=newer):
        upgrade_db(db_url)
    code, out, err = cli(capsys, "db", "upgrade", "--db", db_url)
    assert (code, out) == (1, "") and err.count("\n") == 1 and "0099_from_the_future" in err
    assert cli(capsys, "db", "current", "--db", db_url) == (
        0, "revision 0099_from_the_future, which this alwork does not know, schema 6 "
           f"(newer than this alwork; {HEAD_IS})\n", "")
    # Even with the marker left at 4, the revision alone is enough to refuse it.
    plain_sql.execute(db_url, ["UPDATE alwork_schema SET version = 4"])
    with pytest.raises(AlworkError, match=newer):
        open_db(db_url)
    plain_sql.execute(db_url, ["UPDATE alwork_schema SET version = 6"])
    assert plain_sql.dump(db_url) == before


# -- `alwork db current` on what is no database --------------------------------------------


def test_db_current_on_a_missing_file_creates_nothing(tmp_path, capsys):
    missing = tmp_path / "nothere.sqlite"
    code, _, err = cli(capsys, "db", "current", "--db", f"sqlite:///{missing}")
    assert code == 1 and err.count("\n") == 1
    assert not missing.exists() and "no alwork database at" in err


def test_db_current_on_a_bad_url_gives_one_line(capsys):
    code, _, err = cli(capsys, "db", "current", "--db", "nonsense")
    assert code == 1
    assert err.count("\n") == 1 and "not a database URL" in err


# -- the same on either backend (SQLite, PostgreSQL) -------------------------------------------

# What schema 1 lacked (after to_schema_3), as plain SQL both backends accept (DROP COLUMN:
# SQLite >= 3.35), and no Alembic: a schema-1 database as alwork wrote it before Alembic.
SCHEMA_3_TO_1 = (
    "ALTER TABLE frames DROP COLUMN drive_id",
    "ALTER TABLE frames DROP COLUMN scenario",
    "ALTER TABLE rounds DROP COLUMN init",
    "ALTER TABLE rounds DROP COLUMN train_steps",
    "DROP TABLE frame_results",
    f"DROP TABLE {VERSION_TABLE}",
    "UPDATE alwork_schema SET version = 1",
)


def make_v1_at(url: str, work: Path) -> None:
    make_rounds(url, work)
    plain_sql.execute(url, [*to_schema_3(url), *SCHEMA_3_TO_1])
    assert plain_sql.q(url, "SELECT version FROM alwork_schema") == [(1,)]


@pytest.fixture
def v1_anywhere(db_url, tmp_path):
    """(url, workdir) of a version-1 database on SQLite, then on PostgreSQL."""
    work = tmp_path / "work"
    make_v1_at(db_url, work)
    return db_url, work


def _old_rows(url: str, upgraded: bool) -> dict[str, list[tuple]]:
    """Every table's rows as schema 1 had them (alwork_schema and Alembic's table aside).
    After the upgrade the columns schemas 2, 3 and 5 added are cut off: ADD COLUMN appends
    them, on both backends, so they are the last ones; and scores.score, the last column of
    scores until schema 4 moved it, is appended again from the frame_scores blobs (None
    where they have no value)."""
    rows = plain_sql.dump(url)
    rows.pop("alwork_schema")
    rows.pop(VERSION_TABLE, None)
    if upgraded:
        assert rows.pop("frame_results") == [] and rows.pop("label_files") == []
        for table, new in (("rounds", NEW_ROUND_COLUMNS), ("frames", NEW_FRAME_COLUMNS + LABEL_COLUMNS),
                           ("scores", SCHEMA_6_COLUMNS)):
            assert tuple(plain_sql.columns(url, table)[-len(new):]) == new
            rows[table] = [r[:-len(new)] for r in rows[table]]
        assert plain_sql.columns(url, "frame_scores") == ["round_id", "frame_ids", "scores"]
        moved = moved_scores(rows.pop("frame_scores"))
        rows["scores"] = [(*r, moved.get((r[0], r[1]))) for r in rows["scores"]]
    return rows


def _same_schema(url: str, other: str) -> None:
    """``url`` has ``other``'s tables, columns (in any order) and indexes."""
    assert plain_sql.tables(url) == plain_sql.tables(other)
    for table in plain_sql.tables(other):
        assert sorted(plain_sql.columns(url, table)) == sorted(plain_sql.columns(other, table)), table
    assert plain_sql.indexes(url) == plain_sql.indexes(other)


def test_db_upgrade_from_schema_1_on_either_backend(v1_anywhere, new_database, capsys):
    url, work = v1_anywhere
    before = _old_rows(url, upgraded=False)
    assert len(before["rounds"]) == 6 and before["scores"] and before["acquisitions"]
    assert {t: len(r) for t, r in before.items()}["frames"] == (8 + 60 + 5 + 5) + (2 + 4 + 1 + 1)
    with pytest.raises(AlworkError, match=r"has schema 1, older than this alwork's 6; run `alwork db upgrade`"):
        open_db(url)
    assert cli(capsys, "db", "current", "--db", url) == (
        0, f"no revision yet (from before Alembic), schema 1 (older: run `alwork db upgrade`; {HEAD_IS})\n", "")

    assert cli(capsys, "db", "upgrade", "--db", url) == (0, "\n".join([stamped(1), UP_2, UP_3, UP_4, UP_5, UP_6]) + "\n", "")
    # Every row, value for value (and so every count), is still there.
    assert _old_rows(url, upgraded=True) == before
    # The schema a new database of the same kind gets: tables, columns, indexes; and
    # Alembic finds nothing between it and the models (types, nullability, keys).
    fresh = new_database()
    open_db(fresh, create=True).dispose()
    _same_schema(url, fresh)
    assert differences_from_models(url) == []
    assert plain_sql.q(url, f"SELECT version_num FROM {VERSION_TABLE}") == [(HEAD,)]
    assert plain_sql.q(url, "SELECT version, alwork_version FROM alwork_schema") == [(6, __version__)]
    assert plain_sql.q(url, "SELECT r.round_index, r.init FROM rounds r JOIN experiments e "
                            "ON e.id = r.experiment_id WHERE e.name = 'e' ORDER BY r.round_index") == [
        (0, "scratch"), (1, "previous"), (2, "scratch"), (3, "previous"), (4, "scratch")]
    assert cli(capsys, "db", "current", "--db", url) == (0, AT_HEAD, "")

    # Idempotent: a second upgrade does nothing and changes nothing.
    upgraded = plain_sql.dump(url)
    assert cli(capsys, "db", "upgrade", "--db", url) == (0, NOTHING_TO_DO, "")
    assert plain_sql.dump(url) == upgraded

    # Rounds go on: experiment 'f' (round 0 only) takes a new round.
    engine = open_db(url)
    try:
        r = run_round(engine, "f", DeterministicBackend(work / "f"), RoundPlan("mi", Budget("frames", 2)))
    finally:
        engine.dispose()
    assert (r.round_index, r.status, r.frames_acquired) == (1, "done", 2)


def test_an_upgrade_that_fails_half_way_changes_nothing_on_either_backend(v1_anywhere, monkeypatch):
    url, _ = v1_anywhere
    before = plain_sql.dump(url)
    columns_before = {t: plain_sql.columns(url, t) for t in ("rounds", "frames", "scores")}
    break_step(monkeypatch, "0004_frame_scores")
    with pytest.raises(RuntimeError, match="disk full"):
        upgrade_db(url)
    # Every revision's ALTER TABLEs, CREATE TABLEs and copied rows, and the stamp, are rolled back.
    assert {t: plain_sql.columns(url, t) for t in ("rounds", "frames", "scores")} == columns_before
    assert "frame_results" not in plain_sql.tables(url) and VERSION_TABLE not in plain_sql.tables(url)
    assert "frame_scores" not in plain_sql.tables(url)
    assert plain_sql.dump(url) == before


def test_a_new_database_is_made_at_the_head_on_either_backend(db_url, capsys):
    open_db(db_url, create=True).dispose()
    assert plain_sql.q(db_url, f"SELECT version_num FROM {VERSION_TABLE}") == [(HEAD,)]
    assert plain_sql.q(db_url, "SELECT version FROM alwork_schema") == [(SCHEMA_VERSION,)]
    assert differences_from_models(db_url) == []
    assert cli(capsys, "db", "current", "--db", db_url) == (0, AT_HEAD, "")
    before = plain_sql.dump(db_url)
    assert cli(capsys, "db", "upgrade", "--db", db_url) == (0, NOTHING_TO_DO, "")
    assert plain_sql.dump(db_url) == before


def test_the_history_replayed_on_an_empty_database_builds_the_models_schema_on_either_backend(
        db_url, new_database):
    """Revision 0001 is schema 1 written out in full, so every revision together must
    arrive where ``schema.py`` is: the check that the revisions say what the models say."""
    engine = make_engine(db_url)
    try:
        with engine.begin() as conn:
            command.upgrade(migrate.alembic_config(conn), "head")
    finally:
        engine.dispose()
    fresh = new_database()
    open_db(fresh, create=True).dispose()
    _same_schema(db_url, fresh)
    assert differences_from_models(db_url) == []
    assert plain_sql.q(db_url, "SELECT id, version FROM alwork_schema") == [(1, 6)]
    assert plain_sql.q(db_url, f"SELECT version_num FROM {VERSION_TABLE}") == [(HEAD,)]
    engine = open_db(db_url)
    try:
        with transaction(engine) as session:
            create_experiment(session, "e", 7, {"test": True})
        with transaction(engine) as session:
            add_frames(session, "e", frame_rows(n_labeled=2, n_pool=4, n_test=1))
    finally:
        engine.dispose()


def test_downgrade_and_upgrade_again_keep_every_row_on_either_backend(v1_anywhere):
    """Dropping a column rebuilds the table on SQLite (batch mode), with frames and
    rounds referred to by every other table: the rows referring to them must survive."""
    url, _ = v1_anywhere
    schema_1 = _old_rows(url, upgraded=False)
    columns_1 = {t: plain_sql.columns(url, t) for t in ("rounds", "frames", "scores")}
    indexes_1 = plain_sql.indexes(url)
    assert upgrade_db(url) == [stamped(1), UP_2, UP_3, UP_4, UP_5, UP_6]
    upgraded = _old_rows(url, upgraded=True)

    engine = make_engine(url)
    try:
        assert downgrade(engine, "0001_base") == [
            "downgraded: schema 6 -> 5 (to revision 0005_label_files)",
            "downgraded: schema 5 -> 4 (to revision 0004_frame_scores)",
            "downgraded: schema 4 -> 3 (to revision 0003_frame_drives)",
            "downgraded: schema 3 -> 2 (to revision 0002_frame_results)",
            "downgraded: schema 2 -> 1 (to revision 0001_base)"]
        assert _old_rows(url, upgraded=False) == schema_1
        assert {t: plain_sql.columns(url, t) for t in ("rounds", "frames", "scores")} == columns_1
        assert plain_sql.indexes(url) == indexes_1
        assert "frame_scores" not in plain_sql.tables(url)
        assert plain_sql.q(url, "SELECT version FROM alwork_schema") == [(1,)]
        assert plain_sql.q(url, f"SELECT version_num FROM {VERSION_TABLE}") == [("0001_base",)]
        assert upgrade(engine) == [UP_2, UP_3, UP_4, UP_5, UP_6]
    finally:
        engine.dispose()
    assert _old_rows(url, upgraded=True) == upgraded
    assert differences_from_models(url) == []


def test_a_lost_connection_during_the_upgrade_is_one_line_and_a_rerun_finishes(pg_databases, pg_url, tmp_path,
                                                                                monkeypatch, capsys):
    """The server ends the upgrade's connection after its first revision (as a restart
    would): one line, the database as it was, and the command run again finishes."""
    make_v1_at(pg_url, tmp_path / "work")
    before, old = plain_sql.dump(pg_url), _old_rows(pg_url, upgraded=False)
    database = pg_url.rsplit("/", 1)[1]

    def cut_connection():
        # The upgrade's connection is the one sitting inside a transaction.
        killed = plain_sql.q(pg_databases.admin_url, "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                                                     "WHERE datname = ? AND state = 'idle in transaction'", database)
        assert killed == [(True,)]

    after_step(monkeypatch, "0002_frame_results", cut_connection)
    with pytest.raises(DatabaseUnavailable, match="^lost the connection to the database at "):
        upgrade_db(pg_url)
    code, out, err = cli(capsys, "db", "upgrade", "--db", pg_url)
    assert (code, out) == (1, "")
    assert err.startswith("error: lost the connection to the database at ") and err.count("\n") == 1
    assert "run the command again" in err and "Traceback" not in err
    assert plain_sql.dump(pg_url) == before and VERSION_TABLE not in plain_sql.tables(pg_url)

    monkeypatch.undo()
    assert cli(capsys, "db", "upgrade", "--db", pg_url) == (0, "\n".join([stamped(1), UP_2, UP_3, UP_4, UP_5, UP_6]) + "\n", "")
    assert _old_rows(pg_url, upgraded=True) == old
