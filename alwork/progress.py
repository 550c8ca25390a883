"""Progress bars for long work (simulation, training, scoring), one style everywhere."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

# Progress goes to stderr so that stdout stays the command's result (tables, paths).
_console = Console(stderr=True)


@contextmanager
def progress_bar(total: int, description: str) -> Iterator[Callable[..., None]]:
    """Yield ``advance(n=1, info="")``; ``info`` is shown after the bar (e.g. running losses)."""
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
    ]
    if not sys.stderr.isatty():
        # On a pipe (CI, logs) a live bar would only print its final frame: print a plain
        # line at every tenth of the work instead.
        yield _plain_lines(total, description)
        return
    with Progress(*columns, console=_console, transient=False) as prog:
        task = prog.add_task(description, total=total, info="")

        def advance(n: int = 1, info: str = "") -> None:
            prog.update(task, advance=n, info=info)

        yield advance


def _plain_lines(total: int, description: str) -> Callable[..., None]:
    done = 0
    step = max(1, total // 10)
    start = time.perf_counter()

    def advance(n: int = 1, info: str = "") -> None:
        nonlocal done
        before, done = done, done + n
        if done // step > before // step or done == total:
            elapsed = time.perf_counter() - start
            print(f"{description}: {done}/{total} ({elapsed:.0f} s) {info}".rstrip(),
                  file=sys.stderr, flush=True)

    return advance


class StageProgress:
    """One bar per stage of a long command (simulate, train, score, evaluate).

    ``stages(name, total)`` returns an ``advance(n=1, info="")`` for a new bar. Use as a
    context manager around the whole command.
    """

    def __init__(self) -> None:
        self._live = sys.stderr.isatty()
        self._prog: Progress | None = None

    def __enter__(self) -> StageProgress:
        if self._live:
            self._prog = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                console=_console,
            )
            self._prog.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._prog is not None:
            self._prog.stop()

    def __call__(self, stage: str, total: int) -> Callable[..., None]:
        if self._prog is None:
            return _plain_lines(total, stage)
        task = self._prog.add_task(stage, total=total, info="")
        prog = self._prog

        def advance(n: int = 1, info: str = "") -> None:
            prog.update(task, advance=n, info=info)

        return advance
