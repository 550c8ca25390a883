"""The parallel study path (``workers = 2``, as the shipped configs run) while a user watches
its database: killed, it says so in one line per run, and resumed it selects exactly what
the one-process study selected."""

import os
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

import pandas as pd

from tiny import STUDY, _selections, _setup, write_tiny


class _Watcher:
    """Reads the study's SQLite file as a user would until stopped: plain ``sqlite3`` queries
    (connect, read, close) every 0.2 s, and ``alwork status`` (a new Python process, about a
    second of CPU) every 2 s."""

    def __init__(self, db_file: Path, experiment: str, env: dict) -> None:
        self.db_file, self.experiment, self.env = db_file, experiment, env
        self.reads = 0
        self.status_runs = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._raw), threading.Thread(target=self._status)]

    def _raw(self) -> None:
        while not self._stop.wait(0.2):
            if not self.db_file.exists():
                continue
            try:
                con = sqlite3.connect(self.db_file, timeout=30)
                con.execute("SELECT count(*) FROM rounds").fetchall()
                con.close()
                self.reads += 1
            except sqlite3.OperationalError:
                pass  # schema not made yet

    def _status(self) -> None:
        while not self._stop.wait(2.0):
            subprocess.run([sys.executable, "-m", "alwork", "status", self.experiment,
                            "--db", f"sqlite:///{self.db_file}"], capture_output=True, env=self.env)
            self.status_runs += 1

    def __enter__(self) -> "_Watcher":
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join()


def test_two_workers_killed_then_resumed_under_readers_select_what_one_worker_did(finished_tiny_study, tmp_path):
    # Seed 0 alone: a run's selections depend on its own seed only, so they are the seed-0
    # rows of the one-worker study, and the kill and resume cost half as much.
    _, _, db_ref, _ = finished_tiny_study
    cfg, db = _setup(tmp_path, "p")
    write_tiny(cfg, STUDY, study={"workers": 2, "seeds": [0]})
    env = dict(os.environ, ALWORK_RUNS=str(tmp_path / "p" / "runs"))
    study = [sys.executable, "-m", "alwork", "study", str(cfg), "--db", db]
    db_file = tmp_path / "p" / "alwork.sqlite"

    with _Watcher(db_file, "tiny-mi-s0", env) as watcher:
        killed = subprocess.run(study, capture_output=True, text=True, cwd=tmp_path,
                                env=dict(env, ALWORK_CRASH_AT="label:inside"))
        resumed = subprocess.run(study, capture_output=True, text=True, cwd=tmp_path, env=env)

    # Round 0 has no labeling step, so the seed's round-0 model is trained and every run
    # dies in its round 1; a dead worker breaks the pool, so all four runs stop. One line
    # each, no traceback, and a last line that says how to go on.
    runs = sorted(f"tiny-{s}-s0" for s in ("random", "random_aa", "mi", "full"))
    assert killed.returncode == 1, killed.stderr[-2000:]
    assert "Traceback" not in killed.stderr
    errors = [line for line in killed.stderr.splitlines() if line.startswith("error: ")]
    assert sorted(errors[:-1]) == [
        f"error: {run} failed: its worker process died (killed, or out of memory); "
        "what it committed is kept" for run in runs
    ]
    assert errors[-1] == (f"error: 4 of 4 runs failed ({', '.join(runs)}); "
                          "run the same study command again to resume them")

    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "Traceback" not in resumed.stderr
    assert watcher.reads > 10 and watcher.status_runs >= 3  # the readers really ran beside the workers
    reference = _selections(db_ref)
    reference = reference[reference["name"].str.endswith("-s0")].reset_index(drop=True)
    assert len(reference) > 0
    pd.testing.assert_frame_equal(_selections(db), reference)
