"""Crash injection for tests: ``ALWORK_CRASH_AT=<point>`` kills the process there.

The round engine calls :func:`crash_point` at every step boundary. When the variable
names that point, the process sends itself SIGKILL: no ``finally``, no ``atexit``, no
flush, no rollback, the way an out-of-memory kill or a power cut ends it. Tests use it to
check that a rerun finishes the round with the database's invariants intact.

Points are ``<step>:<phase>``. ``before``: the step is about to start (the previous
status is committed). ``inside``: inside the step's first writing transaction, its rows
sent to the database, before COMMIT. ``after``: the step's final commit is done.
``score:chunk`` follows the first committed chunk of scores; ``evaluate:split`` the first
test split's committed metrics. ``sim:frame`` follows a simulated data set's first frame
(its temporary folder in place), ``init:created`` the experiment's row, before its frames.

``ALWORK_CRASH_SIGNAL=TERM`` (or ``INT``) sends that signal instead of SIGKILL: the way
a service manager or Ctrl-C stops the process, which may then clean up.
"""

from __future__ import annotations

import os
import signal

from alwork.errors import ConfigError

ENV_VAR = "ALWORK_CRASH_AT"
SIGNAL_VAR = "ALWORK_CRASH_SIGNAL"

CRASH_POINTS = (
    "lock:after",
    "score:before", "score:inside", "score:chunk",
    "select:before", "select:inside", "select:after",
    "label:before", "label:inside", "label:after",
    "train:before", "train:inside", "train:after",
    "evaluate:before", "evaluate:inside", "evaluate:split", "evaluate:after",
    "done:before", "done:inside", "done:after",
)  # fmt: skip
# Points of `alwork init` before its round 0 (the round's points above follow them).
INIT_POINTS = ("sim:frame", "init:created")


def check_crash_env() -> None:
    """Refuse a misspelt ``ALWORK_CRASH_AT`` up front (a test would otherwise pass vacuously)."""
    target = os.environ.get(ENV_VAR)
    if target and target not in INIT_POINTS + CRASH_POINTS:
        raise ConfigError(f"{ENV_VAR}={target!r} is not a crash point "
                          f"(known: {', '.join(INIT_POINTS + CRASH_POINTS)})")
    sig = os.environ.get(SIGNAL_VAR)
    if sig and sig not in ("KILL", "TERM", "INT"):
        raise ConfigError(f"{SIGNAL_VAR}={sig!r}: must be KILL, TERM or INT")


def crash_point(point: str) -> None:
    """Die with SIGKILL (or ``ALWORK_CRASH_SIGNAL``) if ``ALWORK_CRASH_AT`` names ``point``."""
    if point not in CRASH_POINTS and point not in INIT_POINTS:
        raise ValueError(f"unknown crash point {point!r}")
    if os.environ.get(ENV_VAR) == point:
        os.kill(os.getpid(), getattr(signal, f"SIG{os.environ.get(SIGNAL_VAR) or 'KILL'}"))
