"""Scores and evaluations shared by the runs that would compute them alike.

A study's runs of one seed start from the same round-0 checkpoint and meet the same pool
and test frames (each run has its own folder of the simulated data, identical file for
file: hard links to one copy, ``alwork.sim.share``). So every run would evaluate round 0
on every test split, and score the whole pool at round 1, exactly as its siblings did:
about a minute per run of the frame study on 2 cores, a sixth of a two-round rule's
cost. The memo keeps each result under a digest of everything it depends on and hands it
to the next run that asks:

- the checkpoint's bytes (weights and model config);
- every frame's files (scan, label, calib) in the order asked, so another order, another
  label or another data set misses;
- the settings that shape the result (``params``: seed, grid, label rules, scoring);
- the device, autocast, the CPU (model and the kernels torch dispatches to), torch's
  thread count and version, since float rounding differs across them (a cluster of
  unlike nodes shares no entry between them);
- alwork's own source: a result of other code is never reused.

Entries live under ``<runs root>/_memo/``, one pickle per result, written atomically so
that two workers racing on one entry each leave a whole file. They hold no pool frame
ids (those differ between runs): the caller puts its own back on a hit. Set
``ALWORK_MEMO=0`` to compute everything afresh.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pickle
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from alwork.fileio import atomic_path, sha256_file
from alwork.names import path_under

MEMO_ENV = "ALWORK_MEMO"


def memo_enabled() -> bool:
    """False when ``$ALWORK_MEMO`` is ``0``."""
    return os.environ.get(MEMO_ENV, "1").strip() != "0"


@functools.cache
def cpu_identity() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), architecture and torch's kernel level."""
    import platform

    import torch

    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        model = platform.processor()
    return f"{model} | {platform.machine()} | {torch.backends.cpu.get_cpu_capability()}"


@functools.cache
def code_digest() -> str:
    """SHA-256 over alwork's ``.py`` files (path and bytes), read once per process."""
    pkg = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(pkg.rglob("*.py")):
        h.update(str(path.relative_to(pkg)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


# A study scores the same pool files every round: each file is read once per process,
# again only when its size or modification time changes.
_file_digests: dict[tuple[str, int, int], str] = {}


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes, or ``"-"`` where there is no file."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        return "-"
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _file_digests:
        _file_digests[key] = sha256_file(path)
    return _file_digests[key]


def frame_files(split_dir: str | Path, frame_id: str) -> tuple[Path, Path, Path]:
    """A KITTI frame's scan, label and calib paths in ``split_dir``."""
    d = Path(split_dir)
    return d / "velodyne" / f"{frame_id}.bin", d / "label_2" / f"{frame_id}.txt", d / "calib" / f"{frame_id}.txt"


def frame_digests(split_dir: str | Path, frame_id: str) -> list[str]:
    """SHA-256 of a KITTI frame's scan, label and calib files (``"-"`` for a missing one):
    what a result computed on the frame depends on besides the code and the weights."""
    return [file_digest(path) for path in frame_files(split_dir, frame_id)]


class Memo:
    """A content-addressed store of results under ``root`` (None, or ``$ALWORK_MEMO`` 0
    when a method is called: stores nothing).

    :meth:`key` names an entry; :meth:`get` returns it (None on a miss or an unreadable
    entry, which is then computed again); :meth:`put` writes it.
    """

    def __init__(self, root: str | Path | None) -> None:
        self._root = None if root is None else Path(root)

    @property
    def root(self) -> Path | None:
        return self._root if memo_enabled() else None

    def key(self, kind: str, checkpoint: str | Path, frames: Iterable[tuple[str, str]],
            params: dict[str, Any], runtime: dict[str, Any]) -> str | None:
        """The entry for ``kind`` of ``checkpoint`` on ``frames`` (``(split_dir, frame_id)``
        pairs, in order) under ``params`` and ``runtime``; None when the memo is off."""
        if self.root is None:
            return None
        import torch

        ident = {
            "kind": kind,
            "checkpoint": file_digest(checkpoint),
            "frames": [[fid, *frame_digests(d, fid)] for d, fid in frames],
            "params": params,
            "runtime": {**runtime, "threads": torch.get_num_threads(), "torch": torch.__version__,
                        "cpu": cpu_identity()},
            "code": code_digest(),
        }
        blob = json.dumps(ident, sort_keys=True, default=str).encode()
        return f"{kind}-{hashlib.sha256(blob).hexdigest()}"

    def _path(self, key: str) -> Path:
        return path_under(self.root, self.root / f"{key}.pkl", "memo")

    def get(self, key: str | None) -> Any | None:
        if key is None or self.root is None:
            return None
        try:
            with self._path(key).open("rb") as fh:
                return pickle.load(fh)
        except Exception:  # missing, truncated or foreign: an entry is only ever a shortcut
            return None

    def put(self, key: str | None, value: Any) -> None:
        if key is None or self.root is None:
            return
        self.root.mkdir(parents=True, exist_ok=True)  # type: ignore[union-attr]
        with atomic_path(self._path(key)) as tmp, tmp.open("wb") as fh:
            pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)

    def get_or_compute(self, key: str | None, compute: Callable[[], Any]) -> Any:
        """The entry under ``key``, else ``compute()``, stored there for the next caller."""
        value = self.get(key)
        if value is None:
            value = compute()
            self.put(key, value)
        return value
