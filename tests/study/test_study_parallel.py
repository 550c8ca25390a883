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

from tiny import _selections, _setup


class _Watcher:
    """Reads the study's SQLite file as a user would, every 0.2 s: plain ``sqlite3`` queries
    (connect, read, close) and ``alwork status``, until stopped."""

    def __init__(self, db_file: Path, experiment: str, env: dict) -> None:
        self.db_file, self.experiment, self.env = db_file, experiment, env
        self.reads = 0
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
        while not self._stop.wait(0.2):
            subprocess.run([sys.executable, "-m", "alwork", "status", self.experiment,
                            "--db", f"sqlite:///{self.db_file}"], capture_output=True, env=self.env)

    def __enter__(self) -> "_Watcher":
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join()


def test_two_workers_killed_then_resumed_under_readers_select_what_one_worker_did(finished_tiny_study, tmp_path):
    _, _, db_ref, _ = finished_tiny_study
    cfg, db = _setup(tmp_path, "p")
    cfg.write_text(cfg.read_text().replace("workers = 1", "workers = 2"))
    env = dict(os.environ, ALWORK_RUNS=str(tmp_path / "p" / "runs"))
    study = [sys.executable, "-m", "alwork", "study", str(cfg), "--db", db]
    db_file = tmp_path / "p" / "alwork.sqlite"

    with _Watcher(db_file, "tiny-mi-s0", env) as watcher:
        killed = subprocess.run(study, capture_output=True, text=True, cwd=tmp_path,
                                env=dict(env, ALWORK_CRASH_AT="label:inside"))
        resumed = subprocess.run(study, capture_output=True, text=True, cwd=tmp_path, env=env)

    # Round 0 has no labeling step, so the seeds' round-0 models are trained and every run
    # dies in its round 1; a dead worker breaks the pool, so all eight runs stop. One line
    # each, no traceback, and a last line that says how to go on.
    runs = sorted(f"tiny-{s}-s{seed}" for s in ("random", "random_aa", "mi", "full") for seed in (0, 1))
    assert killed.returncode == 1, killed.stderr[-2000:]
    assert "Traceback" not in killed.stderr
    errors = [line for line in killed.stderr.splitlines() if line.startswith("error: ")]
    assert sorted(errors[:-1]) == [
        f"error: {run} failed: its worker process died (killed, or out of memory); "
        "what it committed is kept" for run in runs
    ]
    assert errors[-1] == (f"error: 8 of 8 runs failed ({', '.join(runs)}); "
                          "run the same study command again to resume them")

    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "Traceback" not in resumed.stderr
    assert watcher.reads > 10  # the readers really ran beside the workers
    pd.testing.assert_frame_equal(_selections(db), _selections(db_ref))
