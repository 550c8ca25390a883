"""What every acquisition strategy builds on: its inputs besides the scores
(:class:`SelectContext`), its output (:class:`Selection`), the ``max_per_drive`` option,
the rank order (score descending, ties by ascending frame id) and the budget fill.

The registry of strategies (:mod:`alwork.acquire.strategies`) and the baseline rules
(:mod:`alwork.acquire.baselines`) both build on this module, so neither imports the other
for its building blocks. Pure numpy: nothing here reads the database or global random state.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from alwork.acquire.budget import Budget
from alwork.acquire.candidates import Candidates
from alwork.acquire.kcenter import box_count_error
from alwork.errors import AlworkError, ConfigError


@dataclass(frozen=True)
class SelectContext:
    """What a strategy may use besides the scores: the experiment seed and round index."""

    seed: int
    round_index: int
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Selection:
    """A chosen batch, rank order first.

    Attributes:
        positions: ``[K]`` indices into the candidates.
        frame_id: ``[K]`` the chosen frames' ids.
        score: ``[K]`` the score each was chosen with.
        frame_score: ``[N]`` the strategy's score of every candidate (higher = earlier),
            stored in the round's ``frame_scores`` row (the array path; the SQL top-k stores none).
    """

    positions: np.ndarray
    frame_id: np.ndarray
    score: np.ndarray
    frame_score: np.ndarray


def drive_cap(options: Mapping[str, Any]) -> int | None:
    """The ``max_per_drive`` option (frames per drive per round), None when absent;
    anything but an integer >= 1 is a ConfigError."""
    cap = options.get("max_per_drive")
    if cap is None:
        return None
    if isinstance(cap, bool) or not isinstance(cap, (int, np.integer)) or cap < 1:
        raise ConfigError(f"max_per_drive must be an integer >= 1, got {cap!r}")
    return int(cap)


# -- building blocks ---------------------------------------------------------------------


def rank_order(values: np.ndarray, frame_id: np.ndarray) -> np.ndarray:
    """Positions by ``values`` descending, ties by ascending frame id: ``[N]`` int64."""
    return np.lexsort((frame_id, -np.asarray(values, dtype=np.float64)))


def fill_budget(costs: Iterable[int], budget: Budget, *, min_cost: int = 0,
                drives: Iterable[int] | None = None, max_per_drive: int | None = None) -> list[int]:
    """Positions (into ``costs``, taken in rank order) that fill ``budget``.

    Frames: the first ``amount``. Boxes: greedy, skipping a frame whose cost exceeds what
    is left; stops when nothing is left or less is left than ``min_cost`` (the smallest
    cost still to come, if the caller knows it). ``costs`` may be a lazy iterator: it is
    read only as far as needed. With ``max_per_drive``, ``drives`` (drive codes aligned
    with ``costs``, -1: no drive) caps the frames taken per drive: a frame of a full
    drive is skipped as if it were not there.
    """
    chosen: list[int] = []
    capped = max_per_drive is not None and drives is not None
    if budget.unit == "frames" and not capped:
        for pos, _ in zip(range(budget.amount), costs):
            chosen.append(pos)
        return chosen
    taken: dict[int, int] = {}  # drive code -> frames chosen of it
    drive_of = iter(drives) if capped else None
    left = int(budget.amount)
    for pos, cost in enumerate(costs):
        d = int(next(drive_of)) if drive_of is not None else -1
        if d >= 0 and taken.get(d, 0) >= max_per_drive:  # type: ignore[operator]
            continue
        if budget.unit == "frames":
            chosen.append(pos)
            taken[d] = taken.get(d, 0) + 1
            if len(chosen) == budget.amount:
                break
            continue
        cost = int(cost)
        if cost < 0:
            raise box_count_error()
        if cost <= left:
            chosen.append(pos)
            taken[d] = taken.get(d, 0) + 1
            left -= cost
            if left == 0:
                break
        if left < min_cost:
            break
    return chosen


def selection_of(cands: Candidates, positions: Any, score: Any, frame_score: np.ndarray) -> Selection:
    """The :class:`Selection` of ``positions`` (``[K]`` into ``cands``) with their pick
    ``score [K]`` and every candidate's ``frame_score [N]``."""
    pos = np.asarray(positions, dtype=np.int64)
    return Selection(pos, cands.frame_id[pos], np.asarray(score, dtype=np.float64), frame_score)


def fill_in_order(cands: Candidates, order: np.ndarray, budget: Budget,
                  max_per_drive: int | None = None) -> np.ndarray:
    """Positions of ``order`` (candidate positions, rank order) that fill ``budget``,
    at most ``max_per_drive`` per drive when given."""
    drives = None if cands.drive is None or max_per_drive is None else cands.drive[order]
    picked = fill_budget(iter(budget.costs(cands.n_boxes[order])), budget, drives=drives, max_per_drive=max_per_drive)
    return order[np.asarray(picked, dtype=np.int64)]


def select_by_score(cands: Candidates, frame_score: np.ndarray, budget: Budget,
                    max_per_drive: int | None = None) -> Selection:
    """The budget's worth of candidates by ``frame_score`` descending (ties: frame id),
    at most ``max_per_drive`` per drive when given."""
    order = rank_order(frame_score, cands.frame_id)
    chosen = fill_in_order(cands, order, budget, max_per_drive)
    return selection_of(cands, chosen, frame_score[chosen], frame_score)


def need_features(cands: Candidates, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``(features [N, D], labeled_features [L, D] or None)`` of ``cands``; an AlworkError
    naming strategy ``name`` when the round stored no features or some are not finite."""
    if cands.features is None:
        raise AlworkError(
            f"strategy {name!r} needs pooled backbone features, and the model stored none "
            "this round"
        )
    if np.any(~np.isfinite(cands.features)):
        raise AlworkError(f"strategy {name!r}: some pool features are not finite")
    return cands.features, cands.labeled_features


StrategyFn = Callable[[Candidates, Budget, SelectContext], Selection]

