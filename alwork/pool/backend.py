"""What the round engine needs from a detector: score, train, evaluate.

The engine never imports the model; it talks to any object with these three methods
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

from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.pool.store import FrameRef


class Evaluation(NamedTuple):
    """What ``Backend.evaluate`` may return instead of a bare metrics dict: the metrics
    and each test frame's counts, a table with columns ``frame_id`` (:attr:`FrameRef.id`),
    ``iou`` (3D IoU threshold), ``tp``, ``fp``, ``fn``."""

    metrics: Mapping[str, float]
    per_frame: pd.DataFrame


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

    def evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> Mapping[str, float] | Evaluation:
        """Metrics of ``checkpoint`` on test split ``split``: name -> value, or an
        :class:`Evaluation` that adds per-frame counts (stored in ``frame_results``).

        ``alwork status`` shows ``f1@0.5``, ``f1@0.7`` and ``ap``; any other names are
        stored too. A NaN (an undefined metric) is not stored.
        """
        ...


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
