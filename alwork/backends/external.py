"""Scores computed elsewhere: score files, and the team's own train / evaluate commands.

:class:`ExternalBackend` (the ``external`` entry point of ``alwork.backends``) is a
backend whose model lives outside alwork. ``[backend] options``:

- ``scores``: the score file of a round, ``{round}`` its index (``farm/round{round}.parquet``);
  round ``r`` selects with the scores of the checkpoint round ``r - 1`` trained;
- ``train``: a command, ``{labeled_list}`` (a file alwork writes: one ``key<TAB>path`` line
  per labeled frame), ``{checkpoint}`` (the file it must write), ``{init_checkpoint}``
  (the one to start from, '' for scratch), ``{round}``;
- ``evaluate``: a command, ``{checkpoint}``, ``{split}``, ``{frame_list}`` (as above),
  ``{metrics}`` (a JSON object of numbers it must write), ``{round}``.

A command is split like a shell line (``shlex``) and each word filled in, so a path with
spaces stays one argument; it runs without a shell, in the current folder.

A score file (Parquet ``.parquet`` / ``.pq``, else CSV) names frames by ``frame_key`` (the
pool key, ``pool_urban/000012``) or ``frame_id`` (the data set's id, ``000012``, when one
frame of those scored has it) and holds any of the score columns of
:data:`alwork.uncertainty.score_columns.SCORE_COLUMNS`, plus optionally ``n_detections``; other columns
and other frames are ignored. :func:`read_score_file` refuses a frame listed twice and a
score that is NaN, infinite or not a number; :func:`scores_for` a frame it lacks.
:class:`FileScores` is ``alwork round --scores FILE``: one file in place of a backend's
scoring, the rest of the round the backend's.
"""

from __future__ import annotations

import json
import math
import re
import shlex
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from alwork.errors import AlworkError, ConfigError, DataError
from alwork.pool.backend import Evaluation, checked_evaluation
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.pool.store import FrameRef

OPTIONS = ("scores", "train", "evaluate")
ID_COLUMNS = ("frame_key", "frame_id")


# -- score files ----------------------------------------------------------------------


def read_score_file(path: str | Path) -> pd.DataFrame:
    """A score file checked: ``[N]`` rows with ``frame_key`` or ``frame_id`` (text), the
    score columns it has (float64, finite) and ``n_detections`` (int64, 0 if absent).

    Raises DataError naming the file and the first bad frame.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"score file {path} not found")
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            raw = pd.read_parquet(path)
        else:
            raw = pd.read_csv(path, dtype={c: str for c in ID_COLUMNS}, keep_default_na=False,
                              na_values=["", "nan", "NaN", "NA"])
    except ImportError:
        raise DataError(f"score file {path}: reading Parquet needs pyarrow (pip install 'alwork[parquet]'), "
                        "or give a CSV") from None
    except (ValueError, OSError) as exc:
        raise DataError(f"score file {path}: cannot be read ({type(exc).__name__}: {exc})") from None
    id_col = next((c for c in ID_COLUMNS if c in raw.columns), None)
    if id_col is None:
        raise DataError(f"score file {path}: needs a frame_key or frame_id column, has {', '.join(map(str, raw.columns))}")
    ids = raw[id_col].astype(str).str.strip()
    repeated = ids[ids.duplicated()]
    if len(repeated):
        raise DataError(f"score file {path}: frame {repeated.iloc[0]!r} is listed twice")
    out = pd.DataFrame({id_col: ids})
    for col in (*SCORE_COLUMNS, "n_detections"):
        if col not in raw.columns:
            continue
        values = pd.to_numeric(raw[col], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(f"score file {path}: {col} of frame {ids.iloc[i]!r} is {raw[col].tolist()[i]!r}, "
                            "not a finite number (leave the column out for a score the model does not give)")
        out[col] = values
    if not any(c in out.columns for c in SCORE_COLUMNS):
        raise DataError(f"score file {path}: no score column (one of {', '.join(SCORE_COLUMNS)})")
    n_det = out["n_detections"].to_numpy() if "n_detections" in out.columns else np.zeros(len(out))
    if (n_det < 0).any() or (n_det != np.round(n_det)).any():
        raise DataError(f"score file {path}: n_detections must be integers >= 0")
    out["n_detections"] = n_det.astype(np.int64)
    out.attrs["path"] = str(path)
    return out


def _frame_id(ref: FrameRef) -> str:
    return ref.key.rsplit("/", 1)[-1]


def scores_for(table: pd.DataFrame, frames: Sequence[FrameRef]) -> pd.DataFrame:
    """The rows of ``table`` (:func:`read_score_file`) for ``frames``, as a
    ``Backend.score`` table (``frame_id`` = :attr:`FrameRef.id`), in ``frames``' order.

    Raises DataError for a frame the file lacks, or a ``frame_id`` two frames share.
    """
    where = table.attrs.get("path", "score file")
    if "frame_key" in table.columns:
        wanted = [f.key for f in frames]
        index = pd.Index(table["frame_key"])
    else:
        wanted = [_frame_id(f) for f in frames]
        seen: dict[str, str] = {}
        for f, fid in zip(frames, wanted):
            if seen.setdefault(fid, f.key) != f.key:
                raise DataError(f"score file {where}: frame_id {fid!r} names both {seen[fid]} and {f.key}; "
                                "give a frame_key column instead")
        index = pd.Index(table["frame_id"])
    pos = index.get_indexer(wanted)
    if (pos < 0).any():
        i = int(np.flatnonzero(pos < 0)[0])
        n = int((pos < 0).sum())
        raise DataError(f"score file {where}: no scores for pool frame {frames[i].key}"
                        + (f" and {n - 1} more" if n > 1 else ""))
    rows = table.iloc[pos].drop(columns=[c for c in ID_COLUMNS if c in table.columns])
    rows.insert(0, "frame_id", [f.id for f in frames])
    return rows.reset_index(drop=True)


class FileScores:
    """``backend`` with its scoring replaced by one score file (``alwork round --scores``);
    ``train`` and ``evaluate`` are the backend's."""

    def __init__(self, backend: Any, path: str | Path) -> None:
        self.backend = backend
        self.table = read_score_file(path)

    def score(self, checkpoint: Path, frames: list[FrameRef]) -> pd.DataFrame:
        return scores_for(self.table, frames)

    def train(self, labeled: list[FrameRef], init_checkpoint: Path | None, round_index: int) -> Path:
        return self.backend.train(labeled, init_checkpoint, round_index)

    def planned_steps(self, labeled: list[FrameRef], round_index: int, from_checkpoint: bool) -> int | None:
        return self.backend.planned_steps(labeled, round_index, from_checkpoint)

    def evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> Evaluation:
        return checked_evaluation(self.backend.evaluate(checkpoint, split, frames), self.backend)


def check_pool_covered(engine, experiment: str, table: pd.DataFrame) -> None:
    """Refuse ``table`` unless it scores every frame now in ``experiment``'s pool, before
    a round stores anything (the round's scoring commits chunk by chunk)."""
    from alwork.pool import get_experiment, transaction
    from alwork.pool.store import frame_refs

    with transaction(engine, read_only=True) as s:
        pool = frame_refs(s, get_experiment(s, experiment).id, "pool")
    scores_for(table, pool)


# -- the team's commands ----------------------------------------------------------------


def _run(template: str, values: Mapping[str, str], what: str) -> None:
    """Run ``template`` with ``values`` filled into each word; AlworkError on failure."""
    try:
        argv = [word.format(**values) for word in shlex.split(template)]
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"backend.options.{what}: cannot fill {template!r} ({type(exc).__name__}: {exc}); "
                          f"it may use {', '.join('{' + k + '}' for k in values)}") from None
    if not argv:
        raise ConfigError(f"backend.options.{what}: the command is empty")
    try:
        done = subprocess.run(argv, capture_output=True, text=True, check=False)
    except OSError as exc:
        raise AlworkError(f"{what} command {argv[0]!r} could not start: {exc.strerror or exc}") from None
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()
        raise AlworkError(f"{what} command exited with status {done.returncode}"
                          + (f": {tail[-1]}" if tail else ""))


def _write_list(path: Path, frames: Sequence[FrameRef]) -> Path:
    from alwork.fileio import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, "".join(f"{f.key}\t{f.path}\n" for f in frames))
    return path


_ROUND_OF = re.compile(r"round_(\d+)\.ckpt$")


class ExternalBackend:
    """Scores from files, training and evaluation by the team's commands (module docstring)."""

    def __init__(self, options: Mapping[str, Any], run_dir: Path) -> None:
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise ConfigError(f"backend.options: unknown option {unknown[0]!r} of the external backend "
                              f"(known: {', '.join(OPTIONS)})")
        for key in ("train", "evaluate"):
            if not isinstance(options.get(key), str) or not options[key].strip():
                raise ConfigError(f"backend.options.{key}: the external backend needs a {key} command")
        self.options = dict(options)
        self.run_dir = Path(run_dir)
        self._tables: dict[str, pd.DataFrame] = {}

    def checkpoint_of(self, round_index: int) -> Path:
        return self.run_dir / f"round_{round_index:03d}.ckpt"

    def score_file(self, round_index: int) -> Path:
        """The score file round ``round_index`` selects with."""
        template = self.options.get("scores")
        if not template:
            raise ConfigError("backend.options.scores: the external backend needs a score file "
                              "template (or give alwork round --scores FILE)")
        return Path(str(template).format(round=round_index))

    def table(self, round_index: int) -> pd.DataFrame:
        path = str(self.score_file(round_index))
        if path not in self._tables:
            self._tables[path] = read_score_file(path)
        return self._tables[path]

    def score(self, checkpoint: Path, frames: list[FrameRef]) -> pd.DataFrame:
        m = _ROUND_OF.search(Path(checkpoint).name)
        if m is None:
            raise AlworkError(f"external backend: {checkpoint} is not one of its checkpoints (round_NNN.ckpt)")
        return scores_for(self.table(int(m[1]) + 1), frames)

    def train(self, labeled: list[FrameRef], init_checkpoint: Path | None, round_index: int) -> Path:
        ckpt = self.checkpoint_of(round_index)
        listing = _write_list(self.run_dir / f"round_{round_index:03d}.labeled.txt", labeled)
        ckpt.unlink(missing_ok=True)  # so that a command that writes nothing is caught
        _run(self.options["train"], {"labeled_list": str(listing), "checkpoint": str(ckpt),
                                     "init_checkpoint": "" if init_checkpoint is None else str(init_checkpoint),
                                     "round": str(round_index)}, "train")
        if not ckpt.is_file():
            raise AlworkError(f"train command exited 0 but wrote no checkpoint {ckpt}")
        return ckpt

    def planned_steps(self, labeled: list[FrameRef], round_index: int, from_checkpoint: bool) -> None:
        """None: the team's train command decides its own steps."""
        return None

    def evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> Evaluation:
        m = _ROUND_OF.search(Path(checkpoint).name)
        tag = f"round_{int(m[1]):03d}" if m else Path(checkpoint).stem
        listing = _write_list(self.run_dir / f"{tag}.{split}.txt", frames)
        out = self.run_dir / f"{tag}.{split}.metrics.json"
        out.unlink(missing_ok=True)
        _run(self.options["evaluate"], {"checkpoint": str(checkpoint), "split": split, "frame_list": str(listing),
                                        "metrics": str(out), "round": m[1] if m else ""}, "evaluate")
        return Evaluation(read_metrics(out))


def read_metrics(path: Path) -> dict[str, float]:
    """The JSON object of numbers an evaluate command wrote (NaN allowed: not stored)."""
    if not path.is_file():
        raise AlworkError(f"evaluate command exited 0 but wrote no metrics file {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or not data:
        raise DataError(f"{path}: must be a JSON object of metric name -> number")
    metrics = {}
    for name, value in data.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isinf(value):
            raise DataError(f"{path}: metric {name!r} is {value!r}, not a finite number")
        metrics[str(name)] = float(value)
    return metrics


def make_external_backend(context) -> ExternalBackend:
    """The ``external`` entry point of ``alwork.backends``."""
    return ExternalBackend(context.options, context.run_dir)


def check_next_round(engine, experiment: str, backend: Any) -> None:
    """Before a round opens: refuse a score file that does not cover the pool of the
    round about to score (a new one after a finished round, or one stopped in scoring),
    so that nothing of the round is stored. Other backends: nothing to check."""
    from alwork.pool import status_table, transaction

    if isinstance(backend, FileScores):
        check_pool_covered(engine, experiment, backend.table)
        return
    if not isinstance(backend, ExternalBackend):
        return
    with transaction(engine, read_only=True) as s:
        table = status_table(s, experiment)
    if table.empty:
        return
    last = table.iloc[-1]
    index = int(last["round"]) + 1 if last["status"] == "done" else int(last["round"])
    if last["status"] in ("done", "scoring") and index > 0:
        check_pool_covered(engine, experiment, backend.table(index))
