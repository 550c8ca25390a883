"""Opening the pool database, refusing what is not ours, experiments, frames, the lock.

The file checks are SQLite's own; experiments, frames and the lock run on SQLite and on
PostgreSQL (``db_url``: the latter skipped unless ``ALWORK_TEST_PG`` names a server).
"""

from __future__ import annotations

import hashlib
import os
import re
import sqlite3
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import text, update
from sqlalchemy.exc import IntegrityError

from alwork.errors import AlworkError
from alwork.pool import SCHEMA_VERSION, acquire_lock, add_frames, create_experiment, open_db, resolve_url
from alwork.pool.db import transaction
from alwork.pool.lock import lock_holder
from alwork.pool.store import pool_size_at, split_counts
from alwork.pool.schema import Lock, utcnow


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _new_db(path: Path) -> str:
    url = f"sqlite:///{path}"
    engine = open_db(url, create=True)
    with transaction(engine) as session:
        create_experiment(session, "exp", 1, {})
    engine.dispose()  # closes the last connection: WAL checkpointed into the file
    return url


def test_url_resolution_order(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ALWORK_DB", raising=False)
    assert resolve_url() == f"sqlite:///{tmp_path}/db/alwork.sqlite"
    monkeypatch.setenv("ALWORK_DB", "sqlite:///elsewhere.sqlite")
    assert resolve_url() == "sqlite:///elsewhere.sqlite"
    assert resolve_url("postgresql://u@h/alwork") == "postgresql://u@h/alwork"


def test_default_database_is_created_under_db_in_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ALWORK_DB", raising=False)
    engine = open_db(create=True)
    engine.dispose()
    assert (tmp_path / "db" / "alwork.sqlite").is_file()


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    engine = open_db(f"sqlite:///{tmp_path / 'a.sqlite'}", create=True)
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    with pytest.raises(IntegrityError):
        with transaction(engine) as s:
            s.execute(
                text(
                    "INSERT INTO frames (experiment_id, key, path, source, domain, split) "
                    "VALUES (999, 'k', 'p', 's', 'd', 'pool')"
                )
            )
    engine.dispose()


def test_missing_database_is_not_created_without_create(tmp_path):
    path = tmp_path / "none.sqlite"
    with pytest.raises(AlworkError, match="no alwork database at .*run `alwork init`"):
        open_db(f"sqlite:///{path}")
    assert not path.exists()


def test_newer_schema_is_refused_and_file_left_unchanged(tmp_path):
    path = tmp_path / "a.sqlite"
    url = _new_db(path)
    with sqlite3.connect(path) as con:
        con.execute("UPDATE alwork_schema SET version = ?", (SCHEMA_VERSION + 1,))
    before = _digest(path)
    with pytest.raises(
        AlworkError,
        match=rf"database was written by a newer alwork \(schema {SCHEMA_VERSION + 1} > {SCHEMA_VERSION}\)",
    ):
        open_db(url)
    assert _digest(path) == before


def test_sqlite_file_of_another_application_is_refused_unchanged(tmp_path):
    path = tmp_path / "other.sqlite"
    with sqlite3.connect(path) as con:
        con.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)")
    before = _digest(path)
    for create in (False, True):
        with pytest.raises(AlworkError, match=r"is not an alwork database \(it has tables customers"):
            open_db(f"sqlite:///{path}", create=create)
    assert _digest(path) == before
    with sqlite3.connect(path) as con:
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # not switched to WAL


def test_empty_sqlite_database_is_refused_unless_creating(tmp_path):
    path = tmp_path / "empty.sqlite"
    sqlite3.connect(path).close()  # 0 bytes, no tables
    with pytest.raises(AlworkError, match="is not an alwork database \\(it is empty"):
        open_db(f"sqlite:///{path}")
    open_db(f"sqlite:///{path}", create=True).dispose()
    open_db(f"sqlite:///{path}").dispose()


def test_file_that_is_not_sqlite_is_refused_unchanged(tmp_path):
    path = tmp_path / "notes.sqlite"
    path.write_text("these are my notes, not a database\n" * 10)
    before = _digest(path)
    with pytest.raises(AlworkError, match=r"is not an alwork database \(not an SQLite file\)"):
        open_db(f"sqlite:///{path}", create=True)
    assert _digest(path) == before


def test_read_only_file_is_refused_before_any_change(tmp_path):
    path = tmp_path / "a.sqlite"
    url = _new_db(path)
    before = _digest(path)
    os.chmod(path, 0o444)
    try:
        with pytest.raises(AlworkError, match=r"database file .*a\.sqlite is read-only"):
            open_db(url)
        assert _digest(path) == before
        assert not Path(f"{path}-wal").exists() and not Path(f"{path}-shm").exists()
    finally:
        os.chmod(path, 0o644)


def test_experiment_names_are_unique_and_unknown_ones_listed(db_url):
    engine = open_db(db_url, create=True)
    with transaction(engine) as session:
        create_experiment(session, "alpha", 1, {"a": 1})
    with pytest.raises(AlworkError, match="experiment 'alpha' already exists"):
        with transaction(engine) as session:
            create_experiment(session, "alpha", 2, {})
    with pytest.raises(AlworkError, match=r"unknown experiment 'beta' \(known: alpha\)"):
        with transaction(engine) as session:
            add_frames(session, "beta", [])
    engine.dispose()


def test_add_frames_is_all_or_nothing(db_url):
    engine = open_db(db_url, create=True)
    with transaction(engine) as session:
        create_experiment(session, "e", 1, {})
    good = {"key": "1", "path": "p", "source": "sim", "domain": "urban", "split": "pool"}
    with pytest.raises(AlworkError, match="split 'train' is not 'labeled', 'pool' or a test split"):
        with transaction(engine) as session:
            add_frames(session, "e", [good, {**good, "key": "2", "split": "train"}])
    with pytest.raises(AlworkError, match="unknown field 'boxes'"):
        with transaction(engine) as session:
            add_frames(session, "e", [{**good, "boxes": 3}])
    with transaction(engine) as session:
        assert add_frames(session, "e", [good, {**good, "key": "2", "split": "test_urban"}]) == 2
    with pytest.raises(AlworkError, match="already has a frame with one of these keys"):
        with transaction(engine) as session:
            add_frames(session, "e", [{**good, "key": "3"}, good])
    with engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT COUNT(*) FROM frames").scalar() == 2
    engine.dispose()


def test_the_caller_owns_the_transaction_so_an_experiment_and_its_frames_commit_together(db_url):
    engine = open_db(db_url, create=True)
    good = {"key": "1", "path": "p", "source": "sim", "domain": "urban", "split": "pool", "n_boxes": 4}
    with pytest.raises(AlworkError, match="frame key '1' appears twice"):
        with transaction(engine) as session:
            create_experiment(session, "e", 1, {})
            add_frames(session, "e", [good, good])
    with engine.connect() as conn:  # the refused frames took the experiment with them
        assert conn.exec_driver_sql("SELECT COUNT(*) FROM experiments").scalar() == 0
    with transaction(engine) as session:
        create_experiment(session, "e", 1, {})
        add_frames(session, "e", [good, {**good, "key": "2", "split": "test_urban"}])
        # Read in the same transaction, before it commits.
        assert split_counts(session, "e").values.tolist() == [["pool", 1, 4], ["test_urban", 1, 4]]
    with transaction(engine, read_only=True) as session:
        assert pool_size_at(session, "e", 0) == 1
    engine.dispose()


# -- the experiment lock -------------------------------------------------------------------


def _lock_engine(url):
    engine = open_db(url, create=True)
    with transaction(engine) as session:
        create_experiment(session, "e", 1, {})
    return engine


def _holder(engine):
    with transaction(engine, read_only=True) as s:
        return lock_holder(s, "e")


def _dump(engine) -> list:
    with engine.connect() as conn:
        return conn.exec_driver_sql("SELECT * FROM locks").all()


def _plant_lock(engine, pid, host, heartbeat_age_s, round_index=3):
    now = utcnow()
    with transaction(engine) as s:
        s.add(
            Lock(experiment_id=1, token="x" * 32, pid=pid, host=host, purpose="round",
                 round_index=round_index, acquired=now - timedelta(seconds=heartbeat_age_s + 5),
                 heartbeat=now - timedelta(seconds=heartbeat_age_s))
        )


def test_second_holder_is_refused_with_who_holds_it_and_nothing_changes(db_url):
    engine = _lock_engine(db_url)
    with acquire_lock(engine, "e", round_index=4, heartbeat=False):
        before = _dump(engine)
        with pytest.raises(
            AlworkError,
            match=rf"experiment 'e' is busy: round 4 running in pid {os.getpid()} since \d{{4}}-\d\d-\d\d ",
        ):
            acquire_lock(engine, "e")
        assert _dump(engine) == before
    assert _dump(engine) == []
    engine.dispose()


def test_lock_of_a_dead_pid_on_this_host_is_taken_over(db_url):
    engine = _lock_engine(db_url)
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(proc.stdout)
    from alwork.pool.lock import this_host

    _plant_lock(engine, dead_pid, this_host(), heartbeat_age_s=1)
    with acquire_lock(engine, "e", heartbeat=False) as lock:
        assert f"pid {dead_pid} is gone" in lock.taken_over
        assert _holder(engine).pid == os.getpid()
    engine.dispose()


def test_lock_with_an_old_heartbeat_on_another_host_is_taken_over(db_url):
    engine = _lock_engine(db_url)
    _plant_lock(engine, 12345, "elsewhere", heartbeat_age_s=120)
    with acquire_lock(engine, "e", stale_after_s=60, heartbeat=False) as lock:
        assert lock.taken_over == "took over the lock of pid 12345 on elsewhere (no heartbeat for 120 s)"
    engine.dispose()


def test_lock_left_behind_by_this_process_is_taken_back(db_url):
    """A release that could not reach the database leaves the row; this process's pid is
    alive, so only the token tells that no lock object of the process holds it now."""
    from alwork.pool.lock import this_host

    engine = _lock_engine(db_url)
    _plant_lock(engine, os.getpid(), this_host(), heartbeat_age_s=1)
    with acquire_lock(engine, "e", heartbeat=False) as lock:
        assert lock.taken_over.endswith("(left behind by this process)")
        with pytest.raises(AlworkError, match=rf"busy: round running in pid {os.getpid()} "):
            acquire_lock(engine, "e")  # a lock this process does hold is respected
    engine.dispose()


def test_live_lock_on_another_host_is_respected(db_url):
    engine = _lock_engine(db_url)
    _plant_lock(engine, 12345, "elsewhere", heartbeat_age_s=5)
    before = _dump(engine)
    with pytest.raises(AlworkError, match="busy: round 3 running in pid 12345 on host elsewhere"):
        acquire_lock(engine, "e", stale_after_s=60)
    assert _dump(engine) == before
    engine.dispose()


def test_holder_whose_lock_was_taken_over_cannot_write(db_url):
    engine = _lock_engine(db_url)
    first = acquire_lock(engine, "e", heartbeat=False)
    # Age the first holder's heartbeat past the limit, as if it had been paused.
    with transaction(engine) as s:
        s.execute(update(Lock).values(heartbeat=utcnow() - timedelta(seconds=600)))
    second = acquire_lock(engine, "e", stale_after_s=60, heartbeat=False)
    with pytest.raises(AlworkError, match="was taken over by another process"):
        with transaction(engine) as s:
            first.assert_held(s)
    first.release()  # deletes nothing: the row is not its own any more
    assert _holder(engine).token == second.token
    second.release()
    engine.dispose()


def test_heartbeat_keeps_a_long_holder_fresh(db_url):
    engine = _lock_engine(db_url)
    with acquire_lock(engine, "e", stale_after_s=0.4) as lock:
        start = _holder(engine).heartbeat
        time.sleep(0.5)
        assert _holder(engine).heartbeat > start
        with transaction(engine) as s:
            lock.assert_held(s)
    engine.dispose()


def test_processes_racing_for_a_stale_lock_leave_exactly_one_holder(db_url, tmp_path):
    """The compare-and-swap under real concurrency: three processes, released together,
    all read the same stale lock; one takes it over, the others are told who has it."""
    engine = _lock_engine(db_url)
    _plant_lock(engine, 12345, "elsewhere", heartbeat_age_s=600)
    engine.dispose()
    gate = tmp_path / "gate"
    gate.mkdir()
    race = Path(__file__).parents[1].joinpath("lock_race.py")
    procs = [subprocess.Popen([sys.executable, str(race), db_url, "e", str(gate)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(3)]
    try:
        deadline = time.monotonic() + 60
        while len(list(gate.glob("ready-*"))) < len(procs):  # every racer has imported and connected
            assert all(p.poll() is None for p in procs), [p.communicate() for p in procs]
            assert time.monotonic() < deadline
            time.sleep(0.02)
        (gate / "go").touch()
        while sum(p.poll() is not None for p in procs) < len(procs) - 1:  # the losers are done
            assert time.monotonic() < deadline
            time.sleep(0.02)
    finally:
        (gate / "release").touch()
        outcomes = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), outcomes
    lines = sorted(out.strip() for out, _ in outcomes)
    winners = [line for line in lines if line.startswith("took over")]
    assert len(winners) == 1, lines
    # The old holder is named (not the new one: a bug once reported the winner's own pid).
    # The heartbeat was left 600 s old; a loaded machine may take seconds more to start the racers.
    took = re.fullmatch(r"took over the lock of pid 12345 on elsewhere \(no heartbeat for (\d+) s\) \d+", winners[0])
    assert took and 600 <= int(took.group(1)) < 700, winners[0]
    winner_pid = int(winners[0].rsplit(" ", 1)[1])
    for line in lines:
        if line not in winners:
            assert line.startswith(f"busy: experiment 'e' is busy: round 5 running in pid {winner_pid} "), line
    engine = open_db(db_url)
    assert _holder(engine) is None  # the winner released it
    engine.dispose()


def test_readers_do_not_wait_for_a_writer_and_a_stuck_writer_is_one_line(tmp_path, monkeypatch):
    from alwork.pool import db as pool_db
    from alwork.pool import status_table

    monkeypatch.setattr(pool_db, "BUSY_TIMEOUT_MS", 300)
    path = tmp_path / "a.sqlite"
    engine = open_db(f"sqlite:///{path}", create=True)
    with transaction(engine) as session:
        create_experiment(session, "e", 1, {})
    other = sqlite3.connect(path, isolation_level=None)
    other.execute("BEGIN IMMEDIATE")  # another process holds the write lock
    try:
        # A snapshot read: were it to take the write lock it would fail after 0.3 s.
        with transaction(engine, read_only=True) as s:
            assert status_table(s, "e").empty
        with pytest.raises(AlworkError, match="stayed locked by another process"):
            with transaction(engine) as session:
                create_experiment(session, "f", 1, {})
    finally:
        other.execute("ROLLBACK")
        other.close()
    with transaction(engine) as session:
        create_experiment(session, "f", 1, {})
    engine.dispose()
