"""A round's candidates: which unlabeled frames it scores, and what a strategy sees of them.

:class:`Candidates` holds the scored pool frames a strategy chooses from (frame ids, box
counts, scores, features, drives).

Candidate subsampling (baal's ``max_sample``): scoring costs an MC-dropout pass per frame, so on a large pool a round may score a seeded
random subset of ``candidates`` unlabeled frames instead of all of them (``[al]
candidates``, stored with the round in its strategy options; 0 or absent: every frame).
The subset is drawn from ``numpy_rng(seed, 'candidates', round_index)`` over the pool's
frame ids in ascending order, so it depends on nothing but the seed, the round and the
pool, and a round resumed while scoring draws it again unchanged. The round's scores are
its candidates: selection reads only scored frames, so it never picks outside them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from alwork.errors import AlworkError, ConfigError
from alwork.seeding import numpy_rng

CANDIDATES_OPTION = "candidates"


def candidate_count(options: Mapping[str, Any]) -> int:
    """The ``candidates`` option (frames scored per round), 0 when absent (every frame);
    anything but an integer >= 0 is a ConfigError."""
    n = options.get(CANDIDATES_OPTION, 0)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ConfigError(f"candidates must be an integer >= 0 (0: score every pool frame), got {n!r}")
    return int(n)


def draw_candidates(frame_ids: Any, n: int, seed: int, round_index: int) -> np.ndarray:
    """``[min(n, F)]`` int64: a seeded random subset of the ``[F]`` pool ``frame_ids``,
    ascending; every frame when ``n`` is 0 or at least ``F``."""
    ids = np.unique(np.asarray(frame_ids, dtype=np.int64))
    if n == 0 or n >= ids.size:
        return ids
    picked = numpy_rng(seed, "candidates", round_index).choice(ids.size, size=n, replace=False)
    return ids[np.sort(picked)]


@dataclass(frozen=True)
class Candidates:
    """The unlabeled pool frames a round chooses from, sorted by frame id.

    Attributes:
        frame_id: ``[N]`` int64, strictly increasing.
        n_boxes: ``[N]`` int64 boxes per frame, -1 where unknown.
        scores: column name -> ``[N]`` float64 (``se``, ``mi``, ``tv``, ...).
        features: ``[N, D]`` pooled backbone features, or None.
        labeled_features: ``[M, D]`` features of the labeled set (initial k-center
            centres), or None.
        drive: ``[N]`` int64 drive codes (equal code, same drive), -1 where a frame has
            no drive (each such frame its own); None: no frame has one.
        labeled_drive: ``[M']`` int64 codes of the labeled frames' drives (the codes of
            ``drive``; -1: no drive, or a drive without candidates), or None.
    """

    frame_id: np.ndarray
    n_boxes: np.ndarray
    scores: Mapping[str, np.ndarray] = field(default_factory=dict)
    features: np.ndarray | None = None
    labeled_features: np.ndarray | None = None
    drive: np.ndarray | None = None
    labeled_drive: np.ndarray | None = None

    @classmethod
    def build(
        cls,
        frame_id: Any,
        n_boxes: Any = None,
        scores: Mapping[str, Any] | None = None,
        features: Any = None,
        labeled_features: Any = None,
        drive: Any = None,
        labeled_drive: Any = None,
    ) -> Candidates:
        """Validate shapes and sort everything by frame id (``n_boxes`` None: all unknown;
        ``drive``: ``[N]`` drive ids, any hashable, None for a frame without a drive;
        ``labeled_drive``: the labeled frames' drive ids, the same kind)."""
        fid = np.asarray(frame_id, dtype=np.int64).reshape(-1)
        order = np.argsort(fid, kind="stable")
        fid = fid[order]
        if fid.size and np.any(np.diff(fid) == 0):
            raise ValueError("candidate frame ids repeat")
        n = fid.size
        boxes = (
            np.full(n, -1, dtype=np.int64)
            if n_boxes is None
            else np.asarray(n_boxes, dtype=np.int64).reshape(-1)[order]
        )
        cols = {}
        for name, values in (scores or {}).items():
            arr = np.asarray(values, dtype=np.float64).reshape(-1)
            if arr.size != n:
                raise ValueError(f"score column {name!r} has {arr.size} values for {n} frames")
            cols[name] = arr[order]
        feats = None
        if features is not None:
            feats = np.asarray(features, dtype=np.float64)
            if feats.ndim != 2 or feats.shape[0] != n:
                raise ValueError(f"features must be [{n}, D], got {feats.shape}")
            feats = feats[order]
        lab = None
        if labeled_features is not None:
            lab = np.asarray(labeled_features, dtype=np.float64)
            if lab.ndim != 2 or (feats is not None and lab.shape[0] and lab.shape[1] != feats.shape[1]):
                raise ValueError(f"labeled features must be [M, D], got {lab.shape}")
        codes: dict[Any, int] = {}
        drives = _drive_codes(drive, order, codes)
        lab_codes = None if labeled_drive is None else np.array(
            [codes.get(d, -1) for d in labeled_drive], dtype=np.int64)  # None: no key, -1
        return cls(fid, boxes, cols, feats, lab, drives, lab_codes)

    def __len__(self) -> int:
        return int(self.frame_id.size)

    def column(self, name: str) -> np.ndarray:
        """A score column, refusing missing or non-finite values (ranking needs every one)."""
        if name not in self.scores:
            raise AlworkError(f"no {name!r} scores for this round's pool")
        values = self.scores[name]
        bad = ~np.isfinite(values)
        if bad.any():
            raise AlworkError(
                f"{int(bad.sum())} pool frames have no {name!r} score (e.g. frame id "
                f"{int(self.frame_id[bad][0])}); the model may not produce it"
            )
        return values


def _drive_codes(drive: Any, order: np.ndarray, codes: dict[Any, int]) -> np.ndarray | None:
    """``[N]`` int64 codes of ``drive`` (ids in input order) after ``order``: codes by
    first appearance in frame-id order, so they do not depend on the input's row order;
    None -> -1. ``codes`` (empty) receives drive id -> code."""
    if drive is None:
        return None
    ids = list(drive)
    if len(ids) != order.size:
        raise ValueError(f"drive has {len(ids)} values for {order.size} frames")
    out = np.full(order.size, -1, dtype=np.int64)
    for j, i in enumerate(order):
        d = ids[int(i)]
        if d is not None:
            out[j] = codes.setdefault(d, len(codes))
    return out
