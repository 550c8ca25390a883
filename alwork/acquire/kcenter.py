"""Farthest-first (k-center greedy) selection over pooled features, for ``coreset`` and
``mi_diverse`` (``alwork.acquire.strategies``): pure numpy, deterministic, ties to the lower
position."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from alwork.errors import AlworkError

if TYPE_CHECKING:
    from alwork.acquire.budget import Budget


def box_count_error() -> AlworkError:
    """What a box budget says when a candidate's box count is unknown (-1)."""
    return AlworkError(
        "a box budget needs each frame's box count, and some pool frames have none "
        "(labels from people?); use a frame budget (--batch)"
    )


def _sq_dist_to_rows(x: np.ndarray, rows: np.ndarray, block_bytes: int = 64 << 20) -> np.ndarray:
    """``[N]`` smallest squared Euclidean distance from each ``x`` to any of ``rows``.

    Direct differences rather than ``|x|^2 + |c|^2 - 2 x.c``: that expansion rounds
    differently from run to run of BLAS and breaks exact ties.
    """
    n, d = x.shape
    m = rows.shape[0]
    best = np.full(n, np.inf)
    if m == 0 or n == 0:
        return best
    per_pair = 8 * max(1, d)
    bc = max(1, min(m, block_bytes // (per_pair * min(n, 4096))))
    bx = max(1, block_bytes // (per_pair * bc))
    for xs in range(0, n, bx):
        xb = x[xs : xs + bx]
        for cs in range(0, m, bc):
            diff = xb[:, None, :] - rows[None, cs : cs + bc, :]
            np.minimum(
                best[xs : xs + bx],
                np.einsum("nmd,nmd->nm", diff, diff).min(axis=1),
                out=best[xs : xs + bx],
            )
    return best


def kcenter_greedy(
    features: np.ndarray,
    centres: np.ndarray | None,
    costs: np.ndarray,
    budget: Budget,
    *,
    drives: np.ndarray | None = None,
    max_per_drive: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Farthest-first (k-center greedy) picks within a budget.

    Each step picks the candidate farthest (Euclidean) from every centre so far, the
    labeled set's features being the first centres; ties go to the lower position (the
    lower frame id, candidates being sorted by it). Under a box budget a candidate that
    no longer fits is dropped and the next farthest taken. With no centres at all, the
    first pick is the candidate farthest from the candidates' mean.

    Args:
        features: ``[N, D]`` candidate features.
        centres: ``[M, D]`` initial centres, or None.
        costs: ``[N]`` what each candidate costs the budget (:meth:`Budget.costs`: box
            counts for a box budget, seconds for a budget in seconds).
        budget: frames, boxes or seconds.
        drives, max_per_drive: ``[N]`` drive codes (-1: none) and the cap on picks per
            drive; a drive that has its share drops out of the remaining candidates.

    Returns:
        ``(positions [K], pick_distance [K], initial_distance [N])``; the initial distance
        is each candidate's distance to the nearest initial centre (inf if none).
    """
    x = np.asarray(features, dtype=np.float64)
    n = x.shape[0]
    c = np.zeros((0, x.shape[1])) if centres is None else np.asarray(centres, dtype=np.float64)
    d2 = _sq_dist_to_rows(x, c)
    initial = np.sqrt(d2)
    if c.shape[0] == 0 and n:
        mean = x.mean(axis=0, keepdims=True)
        d2 = _sq_dist_to_rows(x, mean)  # only to choose the first pick
    eligible = np.ones(n, dtype=bool)
    left = int(budget.amount)
    if budget.unit != "frames":
        if n and np.any(costs < 0):
            raise box_count_error()
        eligible &= costs <= left
    picks: list[int] = []
    dists: list[float] = []
    taken: dict[int, int] = {}  # drive code -> picks of it
    first_without_centres = c.shape[0] == 0
    while eligible.any() and left > 0:
        i = int(np.argmax(np.where(eligible, d2, -np.inf)))
        picks.append(i)
        dists.append(float(np.sqrt(d2[i])) if not first_without_centres else float("inf"))
        eligible[i] = False
        if max_per_drive is not None and drives is not None and drives[i] >= 0:
            taken[int(drives[i])] = taken.get(int(drives[i]), 0) + 1
            if taken[int(drives[i])] >= max_per_drive:
                eligible &= drives != drives[i]
        if budget.unit == "frames":
            left -= 1
        else:
            left -= int(costs[i])
            eligible &= costs <= left
        diff = x - x[i]
        step = np.einsum("nd,nd->n", diff, diff)
        d2 = step if first_without_centres else np.minimum(d2, step)
        first_without_centres = False
    return np.asarray(picks, dtype=np.int64), np.asarray(dists), initial


def within_across_distance(features: np.ndarray, groups: np.ndarray) -> tuple[float, float]:
    """Mean pairwise Euclidean distance of ``features [N, D]`` within and across ``groups [N]``.

    Every unordered pair of distinct rows counts once: pairs whose group is the same go into
    the first mean, the others into the second (NaN where there is no such pair). Over the
    frames of a drive pool, ``within / across`` well below 1 says a drive's frames look
    alike to the detector, which is the redundancy a selection rule can exploit.
    """
    x = np.asarray(features, dtype=np.float64)
    g = np.asarray(groups)
    if x.ndim != 2 or g.shape != (x.shape[0],):
        raise ValueError(f"features must be [N, D] and groups [N]; got {x.shape} and {g.shape}")
    iu, ju = np.triu_indices(x.shape[0], k=1)
    diff = x[iu] - x[ju]
    dist = np.sqrt(np.einsum("pd,pd->p", diff, diff))
    same = g[iu] == g[ju]
    within = float(dist[same].mean()) if same.any() else float("nan")
    across = float(dist[~same].mean()) if (~same).any() else float("nan")
    return within, across
