"""Candidate subsampling: which unlabeled frames a round scores (baal's ``max_sample``).

Scoring costs an MC-dropout pass per frame, so on a large pool a round may score a seeded
random subset of ``candidates`` unlabeled frames instead of all of them (``[al]
candidates``, stored with the round in its strategy options; 0 or absent: every frame).
The subset is drawn from ``numpy_rng(seed, 'candidates', round_index)`` over the pool's
frame ids in ascending order, so it depends on nothing but the seed, the round and the
pool, and a round resumed while scoring draws it again unchanged. The round's scores are
its candidates: selection reads only scored frames, so it never picks outside them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from alwork.errors import ConfigError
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
