"""SIGTERM handled as SIGINT: the command stops where it is, finishing nothing half-way.

A service manager, ``kill`` or a batch scheduler ends a process with SIGTERM, whose
default action kills it on the spot: no ``finally``, so temporary files and folders stay
behind. :func:`handling_signals` turns SIGTERM (and SIGINT, where Python's own handler
is in place) into :class:`KeyboardInterrupt` in the main thread, so every transaction
rolls back and every temporary file is removed on the way out, as for Ctrl-C. A second
signal during that clean-up is ignored, so the clean-up itself is never cut short.

The CLI then prints one line: what was kept and how to resume (:func:`kept`, which a
command may state more precisely with :func:`say_kept`), and exits 128 + the signal
number (130 for SIGINT, 143 for SIGTERM).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

KEPT = "every step finished so far is kept; run the same command again to resume"

_state: dict[str, object] = {"signal": None, "kept": KEPT}


def _handler(signum: int, frame: object) -> None:
    _state["signal"] = signum
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_IGN)
    raise KeyboardInterrupt


@contextmanager
def handling_signals() -> Iterator[None]:
    """Within the block, SIGTERM (and SIGINT, unless ignored) raise KeyboardInterrupt;
    the previous handlers come back afterwards. Outside the main thread: no change."""
    _state.update(signal=None, kept=KEPT)
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    signal.signal(signal.SIGTERM, _handler)
    if previous[signal.SIGINT] is signal.default_int_handler:
        signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def say_kept(text: str) -> None:
    """What this command keeps when interrupted, and how to resume (one clause)."""
    _state["kept"] = text


def received() -> int:
    """The signal that interrupted the command (SIGINT for a KeyboardInterrupt raised
    without one, e.g. by a test)."""
    sig = _state["signal"]
    return int(sig) if sig is not None else int(signal.SIGINT)


def interrupted_line() -> tuple[str, int]:
    """The CLI's line for an interrupted command and its exit status."""
    sig = received()
    return f"interrupted by {signal.Signals(sig).name}: {_state['kept']}", 128 + sig
