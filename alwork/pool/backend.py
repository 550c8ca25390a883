"""What the round engine needs from a detector: score, train, planned_steps, evaluate.

The engine never imports the model; it talks to any object with these four methods
(the real MC-dropout detector, or the small deterministic backend of the tests).
Frames arrive as :class:`~alwork.pool.store.FrameRef` rows from the database, in
frame-id order.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import pandas as pd

from alwork.errors import PluginError
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.pool.store import FrameRef


class Evaluation(NamedTuple):
    """What ``Backend.evaluate`` returns: the metrics (name -> value) and, optionally,
    each test frame's counts, a table with columns ``frame_id`` (:attr:`FrameRef.id`),
    ``iou`` (3D IoU threshold), ``tp``, ``fp``, ``fn``. A backend with metrics only
    returns ``Evaluation({"f1@0.5": 0.61, ...})``."""

    metrics: Mapping[str, float]
    per_frame: pd.DataFrame | None = None


@runtime_checkable
class Backend(Protocol):
    def score(self, checkpoint: Path, frames: list[FrameRef]) -> pd.DataFrame:
        """Score ``frames`` with the model in ``checkpoint`` (MC-dropout).

        Returns one row per frame with columns ``frame_id`` (:attr:`FrameRef.id`), ``se``,
        ``mi`` (nats), ``tv`` (m^2), ``aleatoric`` (m^2), ``softmax_entropy`` (nats),
        ``n_detections`` (int), and optionally ``feature`` (a 1-D float vector per frame,
        the pooled backbone feature, all of one length). A score the model cannot
        produce (no aleatoric head) may be NaN or the column left out: it is stored as
        NULL, and a strategy that needs it refuses to run. The checkpoint was verified
        against its stored sha256 just before the call.
        """
        ...

    def train(self, labeled: list[FrameRef], init_checkpoint: Path | None, round_index: int) -> Path:
        """Train on ``labeled`` (from ``init_checkpoint``, or from scratch when None).

        Returns the path of the checkpoint written. Must be deterministic for a round
        index (seeds derived from it), since a crashed round trains again.
        """
        ...

    def planned_steps(self, labeled: list[FrameRef], round_index: int, from_checkpoint: bool) -> int | None:
        """Optimiser steps :meth:`train` will take for ``labeled`` in round ``round_index``
        (``from_checkpoint``: it starts from an earlier round's checkpoint).

        Stored with the round (``alwork status``: "trained N steps", the study report's
        steps table). None: the backend cannot know (a training run elsewhere); the round
        stores no step count and the displays leave it out.
        """
        ...

    def evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> Evaluation:
        """Metrics of ``checkpoint`` on test split ``split`` as an :class:`Evaluation`
        (name -> value, and optional per-frame counts stored in ``frame_results``).

        ``alwork status`` shows ``f1@0.5``, ``f1@0.7`` and ``ap``; any other names are
        stored too. A NaN (an undefined metric) is not stored.
        """
        ...


def backend_name(backend: object) -> str:
    """``module.Class`` of ``backend``, to name it in an error."""
    kind = type(backend)
    return f"{kind.__module__}.{kind.__qualname__}"


def checked_evaluation(result: object, backend: object) -> Evaluation:
    """``result`` of ``backend.evaluate`` if it is an :class:`Evaluation`.

    Raises PluginError naming the backend and what to return instead: a bare metrics
    dict is refused rather than converted, so that every backend keeps one contract.
    """
    if isinstance(result, Evaluation):
        return result
    raise PluginError(
        f"backend {backend_name(backend)}.evaluate returned a {type(result).__name__}, not an "
        "alwork.api.Evaluation; return Evaluation(metrics) (or Evaluation(metrics, per_frame)), see docs/backends.md"
    )


def checked_steps(steps: object, backend: object) -> int | None:
    """``backend.planned_steps``'s answer as an int >= 0, or None (it cannot know).

    Raises PluginError for anything else.
    """
    if steps is None:
        return None
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise PluginError(
            f"backend {backend_name(backend)}.planned_steps returned {steps!r}; it must return "
            "an int >= 0, or None when it cannot know"
        )
    return int(steps)


def score_rows(
    df: pd.DataFrame, chunk: Sequence[FrameRef], round_id: int
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Check a ``Backend.score`` table against the frames asked for; returns the rows for
    the ``scores`` and ``features`` tables (the strategy's own frame score is the select
    step's, in ``frame_scores``).

    Raises ValueError / TypeError: a backend breaking the protocol is a bug, not bad input.
    """
    if not isinstance(df, pd.DataFrame):
        raise TypeError(f"backend.score must return a pandas DataFrame, got {type(df).__name__}")
    for col in ("frame_id", "n_detections"):
        if col not in df.columns:
            raise ValueError(f"backend.score returned no {col!r} column")
    want = {f.id for f in chunk}
    got = [int(v) for v in df["frame_id"]]
    if len(got) != len(set(got)) or set(got) != want:
        raise ValueError(
            f"backend.score returned frames {sorted(set(got) ^ want)[:5]} unlike those asked "
            f"for ({len(got)} rows for {len(want)} frames)"
        )
    n = len(got)
    columns: dict[str, list[float | None]] = {}
    for col in SCORE_COLUMNS:
        if col not in df.columns:
            columns[col] = [None] * n
            continue
        values = pd.to_numeric(df[col], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
        if np.isinf(values).any():
            bad = got[int(np.flatnonzero(np.isinf(values))[0])]
            raise ValueError(f"backend.score: {col} of frame {bad} is not finite")
        # NaN (a score the model cannot give) is stored as NULL.
        columns[col] = [None if v != v else v for v in values.tolist()]
    n_det = pd.to_numeric(df["n_detections"], errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    if np.isnan(n_det).any() or (n_det < 0).any() or (n_det != np.round(n_det)).any():
        raise ValueError("backend.score: n_detections must be integers >= 0")
    n_det_list = n_det.astype(np.int64).tolist()
    keys = ("round_id", "frame_id", *SCORE_COLUMNS, "n_detections")
    scores = [
        dict(zip(keys, values))
        for values in zip(
            itertools.repeat(round_id), got, *(columns[c] for c in SCORE_COLUMNS), n_det_list
        )
    ]
    features: list[dict[str, Any]] = []
    if "feature" in df.columns:
        dim = None
        for fid, vec in zip(got, df["feature"].tolist()):
            if vec is None or (np.isscalar(vec) and pd.isna(vec)):
                continue
            arr = np.asarray(vec, dtype="<f4").reshape(-1)
            if dim is None:
                dim = arr.size
            elif arr.size != dim:
                raise ValueError(f"backend.score: feature of frame {fid} has {arr.size} values, not {dim}")
            if not np.isfinite(arr).all():
                raise ValueError(f"backend.score: feature of frame {fid} is not finite")
            features.append({"round_id": round_id, "frame_id": fid, "dim": int(arr.size), "vector": arr.tobytes()})
    return scores, features
