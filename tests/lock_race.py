"""One racer of ``test_pool_db``'s lock race: wait at a gate, take the lock, report.

    python tests/lock_race.py DB_URL EXPERIMENT GATE_DIR

Writes ``GATE_DIR/ready-<pid>``, waits for ``GATE_DIR/go`` (so every racer reads the
same stale lock at once), then tries the lock. A winner prints ``took over ... <pid>``
and holds the lock until ``GATE_DIR/release`` appears, so that every loser finds it
held by a live process; a loser prints ``busy: <the refusal>``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from alwork.errors import AlworkError
from alwork.pool import acquire_lock, open_db


def wait_for(path: Path, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out waiting for {path}")
        time.sleep(0.005)


def main(url: str, experiment: str, gate: Path) -> int:
    engine = open_db(url)
    (gate / f"ready-{os.getpid()}").touch()
    wait_for(gate / "go")
    try:
        lock = acquire_lock(engine, experiment, round_index=5, stale_after_s=60, heartbeat=False)
    except AlworkError as exc:
        print(f"busy: {exc}")
        engine.dispose()
        return 0
    print(f"{lock.taken_over} {os.getpid()}")
    wait_for(gate / "release")
    lock.release()
    engine.dispose()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], Path(sys.argv[3])))
