"""SIGTERM and Ctrl-C: the command stops finishing nothing half-way, says in one line
what was kept and how to resume, exits 143 (SIGTERM) or 130 (SIGINT); the same command
then completes, with the pool's invariants and no temporary file left. ``init`` resumes
as a round does; a second init with another config is refused naming the difference."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from faults import cli, one_line, pool_invariants, table_rows, temp_files, tiny_config

REPO = Path(__file__).resolve().parents[1]


def _alwork(work: Path, *argv: str, env: dict | None = None, wait: bool = True):
    full = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1",
            "ALWORK_RUNS": str(work / "runs"), **(env or {})}
    cmd = [sys.executable, "-m", "alwork", *argv]
    if not wait:
        return subprocess.Popen(cmd, cwd=work, env=full, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return subprocess.run(cmd, cwd=work, env=full, capture_output=True, text=True, timeout=300)


def _init(work: Path, env: dict | None = None):
    return _alwork(work, "init", "e", "--config", str(work / "tiny.toml"), "--db", f"sqlite:///{work}/a.sqlite",
                   env=env)


def _stop_at(point: str, sig: str = "TERM") -> dict:
    return {"ALWORK_CRASH_AT": point, "ALWORK_CRASH_SIGNAL": sig}


def _check_finished(work: Path, rounds: int) -> None:
    db = work / "a.sqlite"
    pool_invariants(db)
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT status FROM rounds ORDER BY round_index").fetchall() == [("done",)] * rounds
        assert con.execute("SELECT COUNT(*) FROM frames").fetchone() == (6,)
    assert temp_files(work / "data", work / "runs") == []


# Each case runs alwork twice in a subprocess (35 s or more on 2 cores), so all of them run
# under -m slow; the default run keeps the in-process signal test below (one line, the
# exit status) to stay within the suite's 10 minutes.
INIT_FAST: list[str] = []
INIT_SLOW = ["train:inside", "sim:frame", "init:created", "train:before", "train:after", "evaluate:split",
             "evaluate:after", "done:inside"]


@pytest.mark.parametrize("point", INIT_FAST + [pytest.param(p, marks=pytest.mark.slow) for p in INIT_SLOW])
def test_sigterm_at_a_stage_of_init_keeps_what_is_done_and_the_same_init_finishes(tmp_path, point):
    tiny_config(tmp_path)
    stopped = _init(tmp_path, _stop_at(point))
    assert stopped.returncode == 143, stopped.stderr
    one_line(stopped.stderr, "interrupted by SIGTERM: the data written so far and every finished step are "
             "kept; run the same alwork init e to continue")
    assert temp_files(tmp_path / "data", tmp_path / "runs") == []
    again = _init(tmp_path)
    assert again.returncode == 0, again.stderr
    assert "e round 0 [initial] done" in again.stdout
    _check_finished(tmp_path, 1)


@pytest.mark.slow
def test_the_temporary_folder_of_a_killed_init_is_removed_by_the_next(tmp_path):
    tiny_config(tmp_path)
    killed = _init(tmp_path, _stop_at("sim:frame", "KILL"))
    assert killed.returncode == -signal.SIGKILL
    assert len(temp_files(tmp_path / "data")) == 1  # SIGKILL: no clean-up ran
    again = _init(tmp_path)
    assert again.returncode == 0, again.stderr
    _check_finished(tmp_path, 1)


def test_an_init_begun_with_another_config_is_refused_naming_the_difference(tmp_path, capsys, monkeypatch):
    from alwork.experiment import init_experiment
    from alwork.pool import open_db
    from alwork.config.settings import load_settings

    cfg = tiny_config(tmp_path)
    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    init_experiment(engine, "e", load_settings(cfg))  # as if stopped before round 0
    engine.dispose()
    before = table_rows(tmp_path / "a.sqlite")
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    code, _, err = cli(capsys, "init", "e", "--config", cfg, "--seed", "7", "--db", f"sqlite:///{tmp_path}/a.sqlite")
    assert code == 1
    one_line(err, "error: experiment 'e' was begun with another config (seed: 0 there, 7 now)")
    assert table_rows(tmp_path / "a.sqlite") == before and not (tmp_path / "runs").exists()


@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_in_process_is_one_line_and_its_status(capsys, monkeypatch, sig, status):
    """The handler itself: SIGTERM (or SIGINT) delivered while a command runs becomes the
    one line and 128 + the signal, and the previous handlers are back afterwards."""
    import alwork.commands.pool as pool_cmd

    def stopped(*args, **kwargs):
        os.kill(os.getpid(), sig)
        time.sleep(5)  # the handler raises before this ends
        raise AssertionError(f"{sig.name} was not handled")

    # As a terminal's Ctrl-C meets Python (a shell's background job starts with SIGINT ignored).
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    previous_term = signal.getsignal(signal.SIGTERM)
    try:
        monkeypatch.setattr(pool_cmd, "_engine", stopped)
        code, _, err = cli(capsys, "status", "e")
        assert code == status
        one_line(err, f"interrupted by {sig.name}: every step finished so far is kept; "
                 "run the same command again to resume")
        assert signal.getsignal(signal.SIGTERM) is previous_term
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous_int)


ROUND_FAST: list[str] = []
ROUND_SLOW = ["score:chunk", "train:inside", "select:inside", "label:after", "evaluate:split", "done:before"]


@pytest.fixture(scope="module")
def after_init(tmp_path_factory):
    work = tmp_path_factory.mktemp("round0")
    tiny_config(work)
    done = _init(work)
    assert done.returncode == 0, done.stderr
    return work


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst / "w", symlinks=True)
    # The config names the data by absolute path: the copy reads the original's frames,
    # which nothing here writes.
    with sqlite3.connect(dst / "w" / "a.sqlite") as con:
        con.execute("UPDATE rounds SET checkpoint_path = replace(checkpoint_path, ?, ?)",
                    (str(src), str(dst / "w")))
    return dst / "w"


@pytest.mark.parametrize("point", ROUND_FAST + [pytest.param(p, marks=pytest.mark.slow) for p in ROUND_SLOW])
def test_sigterm_at_a_step_of_a_round_says_how_to_finish_it_and_the_rerun_does(after_init, tmp_path, point):
    work = _copy(after_init, tmp_path)
    db = f"sqlite:///{work}/a.sqlite"
    stopped = _alwork(work, "round", "e", "--db", db, env=_stop_at(point))
    assert stopped.returncode == 143, stopped.stderr
    one_line(stopped.stderr, "interrupted by SIGTERM: every finished step of the round is kept in the "
             "database; run alwork round e to finish it")
    assert temp_files(work / "runs") == []
    again = _alwork(work, "round", "e", "--db", db)
    assert again.returncode == 0, again.stderr
    assert "e round 1 [mi] done" in again.stdout
    _check_finished(work, 2)


@pytest.mark.slow
def test_ctrl_c_in_a_round_says_so_and_exits_130(after_init, tmp_path):
    work = _copy(after_init, tmp_path)
    stopped = _alwork(work, "round", "e", "--db", f"sqlite:///{work}/a.sqlite", env=_stop_at("score:chunk", "INT"))
    assert stopped.returncode == 130, stopped.stderr
    one_line(stopped.stderr, "interrupted by SIGINT: every finished step of the round is kept")


@pytest.mark.slow
def test_sigterm_from_outside_while_simulating_leaves_no_temporary_folder(tmp_path):
    """A real `kill -TERM PID` at an unplanned moment: the first temporary folder seen."""
    tiny_config(tmp_path)
    proc = _alwork(tmp_path, "init", "e", "--config", str(tmp_path / "tiny.toml"),
                   "--db", f"sqlite:///{tmp_path}/a.sqlite", wait=False)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not temp_files(tmp_path / "data") and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    one_line(err, "interrupted by SIGTERM")
    assert temp_files(tmp_path / "data", tmp_path / "runs") == []
    assert _init(tmp_path).returncode == 0
    _check_finished(tmp_path, 1)


def test_only_the_temporary_files_of_writers_no_longer_running_are_removed(tmp_path):
    from alwork.fileio import remove_stale_temps

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead, alive = int(gone.stdout), os.getpid()
    names = [f".round_001.pt.{dead}.0123abcd.tmp", f".round_001.pt.{alive}.0123abcd.tmp",
             f"pool_urban.tmp-{dead}-x1y2", f"pool_urban.tmp-{alive}-x1y2", "round_001.pt", "notes.tmp"]
    for n in names:
        (tmp_path / n).mkdir() if ".tmp-" in n else (tmp_path / n).write_text("x")
    (tmp_path / f"pool_urban.tmp-{dead}-x1y2" / "frame.bin").write_text("x")
    removed = remove_stale_temps(tmp_path)
    assert sorted(p.name for p in removed) == sorted([names[0], names[2]])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([names[1], names[3], names[4], names[5]])
    assert remove_stale_temps(tmp_path, "other") == []
