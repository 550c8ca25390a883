"""Ctrl-C on ``alwork study``: the workers stop at once, nothing queued starts, and the
command says how to resume (a study's runs take hours; waiting for them is not stopping)."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from alwork.cli import main
from alwork.study.executor import run_local
from alwork.study.design import Run

SLEEP_S = 300.0


def _sleeping_run(run: Run, db: str, only_round0: bool, device: str | None) -> str:
    """Stands in for run_one in a worker: says it started, then runs 'for hours'."""
    (Path(db) / f"{run.name}.pid").write_text(str(os.getpid()))
    time.sleep(SLEEP_S)
    return run.name


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text()


@pytest.fixture
def sigint_raises():
    """SIGINT as a terminal's Ctrl-C meets Python: as KeyboardInterrupt. A shell without
    job control starts its background jobs with SIGINT ignored, and Python then keeps it
    ignored, so without this a suite started that way would wait out the runs."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_sigint_to_the_study_process_ends_its_workers_and_starts_nothing_queued(tmp_path, sigint_raises):
    runs = [Run(f"study-r{i}-s0", "random", 0, 1, settings=None) for i in range(3)]

    def interrupt_when_both_started() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(list(tmp_path.glob("*.pid"))) < 2:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)  # this process only, as `kill -INT PID` does

    threading.Thread(target=interrupt_when_both_started, daemon=True).start()
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        run_local(runs, str(tmp_path), 2, 1, False, None, _sleeping_run)
    elapsed = time.monotonic() - t0
    pids = sorted(int(p.read_text()) for p in tmp_path.glob("*.pid"))
    assert len(pids) == 2, "two workers, so exactly two runs started; the third stayed queued"
    assert elapsed < SLEEP_S / 3, f"returned after {elapsed:.0f} s: it waited for the runs"
    assert not any(_alive(pid) for pid in pids)


def test_the_study_command_says_how_to_resume_after_an_interrupt(monkeypatch, capsys):
    import alwork.study.run as study_run

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(study_run, "run_study", interrupted)
    config = Path(__file__).resolve().parents[2] / "configs" / "demo.toml"
    assert main(["study", str(config), "--device", "cpu"]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "run the same command to resume" in err
