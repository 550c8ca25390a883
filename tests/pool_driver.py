"""A deterministic test backend and a driver that runs one round in its own process.

The backend's scores are fixed formulas of the frame key and the round whose checkpoint
scores them, so two runs agree bit for bit and a crashed run can be compared with an
uninterrupted one. ``train`` writes a small text checkpoint naming its round and labeled
set; ``evaluate`` derives metrics from that file. This exercises the engine, not a model.

Run as a script (the crash tests do)::

    python tests/pool_driver.py DB_URL NAME WORKDIR --strategy random --boxes 30

:func:`at_crash_point` runs an action at one of the engine's step boundaries
(``alwork.crash``) instead of killing the process there; ``POOL_DRIVER_PAUSE_AT``
makes the script pause at one, so a test can restart the database server mid-round.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pandas as pd

from alwork.errors import AlworkError
from alwork.pool import Budget, FrameRef, RoundPlan, add_frames, create_experiment, open_db, run_round, transaction
from alwork.pool.backend import Evaluation

# Set to a directory: train() writes <dir>/ready and waits for <dir>/go (concurrency tests).
BLOCK_ENV = "POOL_DRIVER_BLOCK_DIR"
# Seconds each backend call sleeps, so that a kill from outside can land in any step.
DELAY_ENV = "POOL_DRIVER_DELAY"
# A crash point: there the script writes <POOL_DRIVER_BLOCK_DIR>/paused and waits for
# <POOL_DRIVER_BLOCK_DIR>/go, then goes on (what the test did meanwhile hits the round).
PAUSE_ENV = "POOL_DRIVER_PAUSE_AT"


def at_crash_point(point: str, action: Callable[[], None]) -> Callable[[], None]:
    """Run ``action`` (once) when a round passes crash point ``point``; returns the undo.

    The engine's modules call ``crash_point`` through their own globals, so replacing it
    there is enough; the original still runs after the action (``ALWORK_CRASH_AT``).
    """
    from alwork import crash
    from alwork.pool import rounds, steps

    if point not in crash.CRASH_POINTS:
        raise ValueError(f"unknown crash point {point!r}")
    original = crash.crash_point
    fired = False

    def hooked(p: str) -> None:
        nonlocal fired
        if p == point and not fired:
            fired = True
            action()
        original(p)

    modules = (steps, rounds)
    for module in modules:
        module.crash_point = hooked  # type: ignore[attr-defined]

    def undo() -> None:
        for module in modules:
            module.crash_point = original  # type: ignore[attr-defined]

    return undo


def _wait_for(path: Path, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline:
            raise RuntimeError(f"nobody made {path}")
        time.sleep(0.02)


def _pause_here(gate: Path) -> None:
    (gate / "paused").write_text(str(os.getpid()))
    _wait_for(gate / "go")


def _delay() -> None:
    time.sleep(float(os.environ.get(DELAY_ENV, "0")))


def checkpoint_round(checkpoint: Path) -> int:
    return int(checkpoint.read_text().split()[1])


class DeterministicBackend:
    """Scores from the frame key and the scoring model's round by fixed formulas."""

    def __init__(self, workdir: Path, with_features: bool = True, aleatoric: bool = True):
        self.workdir = Path(workdir)
        self.with_features = with_features
        self.aleatoric = aleatoric
        self.calls: list[tuple[str, int]] = []

    def score(self, checkpoint: Path, frames: list[FrameRef]) -> pd.DataFrame:
        r = checkpoint_round(checkpoint)
        self.calls.append(("score", len(frames)))
        _delay()
        rows = []
        for f in frames:
            k = int(f.key.rsplit("/", 1)[-1])
            mi = ((k * 7919 + r * 104729) % 1009) / 1009 * 0.5
            row = {
                "frame_id": f.id,
                "se": mi + ((k * 31) % 7) / 70,
                "mi": mi,
                "tv": ((k * 13 + r) % 17) / 17,  # 17 values: many ties
                "aleatoric": ((k * 5) % 11) / 11 if self.aleatoric else math.nan,
                "softmax_entropy": ((k * 37 + r * 3) % 101) / 101 * math.log(2),
                "miss_mass": ((k * 11 + r) % 23) / 23,
                "ens_mi": ((k * 17 + r * 5) % 29) / 29 * 0.5,
                "ens_entropy": ((k * 19 + r * 7) % 31) / 31 * math.log(2),
                "mi_fused": ((k * 23 + r * 11) % 37) / 37 * 0.5,
                "n_detections": k % 4,
            }
            if self.with_features:
                row["feature"] = [math.cos(k), math.sin(k), (k % 5) / 5]
            rows.append(row)
        return pd.DataFrame(rows)

    def train(self, labeled: list[FrameRef], init_checkpoint: Path | None, round_index: int) -> Path:
        self.calls.append(("train", round_index))
        _delay()
        block = os.environ.get(BLOCK_ENV)
        if block and not os.environ.get(PAUSE_ENV):
            Path(block, "ready").write_text(str(os.getpid()))
            _wait_for(Path(block, "go"))
        keys = ",".join(f.key for f in labeled)
        parent = "none" if init_checkpoint is None else str(checkpoint_round(init_checkpoint))
        self.workdir.mkdir(parents=True, exist_ok=True)
        path = self.workdir / f"round_{round_index:03d}.ckpt"
        path.write_text(
            f"round {round_index} labeled {len(labeled)} from {parent} "
            f"{hashlib.sha256(keys.encode()).hexdigest()}\n"
        )
        return path

    def planned_steps(self, labeled: list[FrameRef], round_index: int, from_checkpoint: bool) -> None:
        return None  # no optimiser: the round stores no step count

    def evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> Evaluation:
        self.calls.append(("evaluate", len(frames)))
        _delay()
        n = int(checkpoint.read_text().split()[3])
        base = n / (n + 20)
        shift = 0.0 if split.endswith("highway") else 0.1
        return Evaluation({"f1@0.5": base - shift, "f1@0.7": base / 2 - shift, "ap": base * 0.8 - shift,
                           "n_frames": len(frames)})


def frame_rows(n_labeled: int = 8, n_pool: int = 60, n_test: int = 5) -> list[dict]:
    """Frames with keys 000000.. and n_boxes = key % 6 (some frames have none)."""
    rows = []
    k = 0
    for split, n, domain in (
        ("labeled", n_labeled, "highway"),
        ("pool", n_pool, "urban"),
        ("test_highway", n_test, "highway"),
        ("test_urban", n_test, "urban"),
    ):
        for _ in range(n):
            key = f"{k:06d}"
            rows.append(
                {"key": key, "path": f"/data/velodyne/{key}.bin", "source": "sim",
                 "domain": domain, "split": split, "n_boxes": k % 6}
            )
            k += 1
    return rows


def make_experiment(url: str, name: str, workdir: Path, seed: int = 7, **frames) -> None:
    """Create the experiment, its frames, and run round 0 (in this process)."""
    engine = open_db(url, create=True)
    try:
        with transaction(engine) as session:
            create_experiment(session, name, seed, {"test": True})
        with transaction(engine) as session:
            add_frames(session, name, frame_rows(**frames))
        run_round(engine, name, DeterministicBackend(workdir))
    finally:
        engine.dispose()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("db")
    p.add_argument("name")
    p.add_argument("workdir", type=Path)
    p.add_argument("--strategy")
    p.add_argument("--batch", type=int)
    p.add_argument("--boxes", type=int)
    p.add_argument("--chunk", type=int, default=7)
    p.add_argument("--stale-after", type=float, default=60.0)
    args = p.parse_args(argv)
    budget = None
    if args.batch:
        budget = Budget("frames", args.batch)
    elif args.boxes:
        budget = Budget("boxes", args.boxes)
    plan = RoundPlan(
        strategy=args.strategy, budget=budget, score_chunk=args.chunk, stale_after_s=args.stale_after,
    )
    pause = os.environ.get(PAUSE_ENV)
    if pause:
        at_crash_point(pause, lambda: _pause_here(Path(os.environ[BLOCK_ENV])))
    engine = open_db(args.db)
    try:
        result = run_round(engine, args.name, DeterministicBackend(args.workdir), plan)
    except AlworkError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        engine.dispose()
    print(f"round {result.round_index} {result.status}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
