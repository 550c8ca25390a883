"""Baseline rules a study runs beside the uncertainty rules, with the strategies' signature.

Each is a pure function ``(Candidates, Budget, SelectContext) -> Selection`` registered in
:data:`alwork.acquire.strategies.STRATEGIES`, so a study runs it like any rule:

- ``random_drive``: drive-stratified random. At most one frame per drive until every drive
  has one: a frame's tier is the number of frames its drive already has (labeled, plus
  those ranked before it this round), and the batch is filled tier by tier in a seeded
  random order. A frame without a drive is a drive of its own (tier 0).
- ``count``: the frames with the most detections at or above the scoring floor
  (``n_detections``). A summed uncertainty has to beat it: crowded frames carry both more
  boxes and more summed uncertainty.
- ``typicality``: TypiClust (Hacohen et al., ICML 2022) for the cold start: k-means over
  the backbone features of the candidates and the labeled set with ``M + B`` clusters
  (``M`` labeled frames, ``B`` the batch), then the densest candidate (typicality: the
  inverse mean distance to its ``knn`` nearest neighbours in its cluster) of each
  cluster, clusters holding the fewest labeled frames first, larger ones first among them.
- ``hybrid`` / ``hybrid_kcenter``: a shortlist of the ``candidate_factor`` x batch most
  uncertain candidates by the score column ``score`` (default ``mi``), then a
  drive-diverse pick (one frame per drive first, in uncertainty order) or a k-center pick
  over the shortlist's features.

Ties in a count or a typicality are broken by a key from ``numpy_rng(seed, 'select',
<rule>, round_index)`` over the candidates in frame-id order: counts tie in large blocks,
and breaking them by frame id would take whole drives in id order.
"""

from __future__ import annotations

import numpy as np

from alwork.acquire.budget import Budget
from alwork.acquire.candidates import Candidates
from alwork.acquire.kcenter import _sq_dist_to_rows, kcenter_greedy
from alwork.acquire.ranking import (
    SelectContext,
    Selection,
    drive_cap,
    fill_in_order,
    need_features,
    rank_order,
    select_by_score,
    selection_of,
)
from alwork.errors import ConfigError
from alwork.seeding import numpy_rng
from alwork.uncertainty.score_columns import SCORE_COLUMNS

TYPICALITY_KNN = 20  # TypiClust's neighbours per frame
KMEANS_ITERATIONS = 50
HYBRID_SCORES = SCORE_COLUMNS  # what a hybrid's shortlist may rank by: every stored score


def _tie_keys(cands: Candidates, rule: str, ctx: SelectContext) -> np.ndarray:
    return numpy_rng(ctx.seed, "select", rule, ctx.round_index).random(len(cands))


def drive_tiers(drive: np.ndarray | None, order: np.ndarray, labeled_drive: np.ndarray | None) -> np.ndarray:
    """``[N]`` int64 tier of each candidate: the frames its drive has before it, those
    labeled plus the candidates of its drive earlier in ``order`` (positions, rank order);
    0 for a candidate without a drive (-1)."""
    n = order.size
    tiers = np.zeros(n, dtype=np.int64)
    if drive is None:
        return tiers
    have: dict[int, int] = {}
    if labeled_drive is not None:
        for d in labeled_drive[labeled_drive >= 0]:
            have[int(d)] = have.get(int(d), 0) + 1
    for pos in order:
        d = int(drive[pos])
        if d >= 0:
            tiers[pos] = have.get(d, 0)
            have[d] = tiers[pos] + 1
    return tiers


def _spread(cands: Candidates, order: np.ndarray, labeled_drive: np.ndarray | None) -> np.ndarray:
    """``order`` re-ranked by drive tier first, ``order`` within a tier: ``[N]`` frame
    scores, higher first (``-(tier * N + position in order)``)."""
    n = order.size
    tiers = drive_tiers(cands.drive, order, labeled_drive)
    place = np.empty(n, dtype=np.int64)
    place[order] = np.arange(n)
    return -(tiers * n + place).astype(np.float64)


def select_random_drive(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Random, at most one frame per drive until every drive has one (module docstring)."""
    keys = _tie_keys(cands, "random_drive", ctx)
    order = np.lexsort((cands.frame_id, keys))
    return select_by_score(cands, _spread(cands, order, cands.labeled_drive), budget, drive_cap(ctx.options))


def select_count(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Most detections at or above the scoring floor first; ties by a seeded key."""
    count = cands.column("n_detections")
    order = np.lexsort((_tie_keys(cands, "count", ctx), -count))
    chosen = fill_in_order(cands, order, budget, drive_cap(ctx.options))
    return selection_of(cands, chosen, count[chosen], count)


def kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iterations: int = KMEANS_ITERATIONS) -> np.ndarray:
    """``[N]`` cluster labels in ``0..k-1`` of the rows of ``x [N, D]``: k-means++ seeds
    from ``rng``, then Lloyd's iterations until no label changes (at most ``iterations``);
    an emptied cluster keeps its centre. Distances by direct differences (exact ties)."""
    n = x.shape[0]
    k = max(1, min(k, n))
    centres = [int(rng.integers(n))]
    d2 = _sq_dist_to_rows(x, x[centres])
    for _ in range(1, k):
        total = d2.sum()
        nxt = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centres.append(nxt)
        d2 = np.minimum(d2, _sq_dist_to_rows(x, x[[nxt]]))
    c = x[centres].copy()
    labels = np.full(n, -1, dtype=np.int64)
    for _ in range(iterations):
        dist = np.stack([_sq_dist_to_rows(x, c[j : j + 1]) for j in range(k)], axis=1)
        new = dist.argmin(axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        for j in range(k):
            members = labels == j
            if members.any():
                c[j] = x[members].mean(axis=0)
    return labels


def typicality(x: np.ndarray, knn: int = TYPICALITY_KNN) -> np.ndarray:
    """``[N]`` TypiClust typicality of the rows of ``x [N, D]``: the inverse of the mean
    Euclidean distance to the ``min(knn, N - 1)`` nearest other rows (inf for a row with
    a duplicate as every neighbour or with no other row)."""
    n = x.shape[0]
    k = min(knn, n - 1)
    if k < 1:
        return np.full(n, np.inf)
    diff = x[:, None, :] - x[None, :, :]
    dist = np.sqrt(np.einsum("nmd,nmd->nm", diff, diff))
    np.fill_diagonal(dist, np.inf)
    mean = np.sort(dist, axis=1)[:, :k].mean(axis=1)
    with np.errstate(divide="ignore"):
        return 1.0 / mean


def _batch_size(cands: Candidates, budget: Budget, ctx: SelectContext) -> int:
    """Frames a budget takes in frame-id order: the batch ``B`` a box budget stands for."""
    return max(1, len(fill_in_order(cands, np.arange(len(cands)), budget, drive_cap(ctx.options))))


def select_typicality(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """The densest candidate of each k-means cluster, uncovered clusters first (module
    docstring). Stored score: ``-(rank in cluster * K + cluster priority)``."""
    feats, labeled = need_features(cands, "typicality")
    n = len(cands)
    lab = np.zeros((0, feats.shape[1])) if labeled is None else labeled
    x = np.concatenate([feats, lab])
    k = lab.shape[0] + _batch_size(cands, budget, ctx)
    labels = kmeans(x, k, numpy_rng(ctx.seed, "select", "typicality", "kmeans", ctx.round_index))
    cand_labels, lab_labels = labels[:n], labels[n:]
    k = int(labels.max()) + 1
    covered = np.bincount(lab_labels, minlength=k)
    size = np.bincount(labels, minlength=k)
    # Cluster priority: fewest labeled members, then largest, then lowest label.
    priority = np.empty(k, dtype=np.int64)
    priority[np.lexsort((np.arange(k), -size, covered))] = np.arange(k)
    typ = np.zeros(n)
    rank_in = np.zeros(n, dtype=np.int64)
    keys = _tie_keys(cands, "typicality", ctx)
    for j in np.unique(cand_labels):
        members = np.flatnonzero(cand_labels == j)
        typ[members] = typicality(feats[members])
        local = np.lexsort((keys[members], -typ[members]))
        rank_in[members[local]] = np.arange(members.size)
    frame_score = -(rank_in * k + priority[cand_labels]).astype(np.float64)
    return select_by_score(cands, frame_score, budget, drive_cap(ctx.options))


def _hybrid_options(ctx: SelectContext) -> tuple[str, float]:
    score = ctx.options.get("score", "mi")
    if score not in HYBRID_SCORES:
        raise ConfigError(f"hybrid score must be one of {', '.join(HYBRID_SCORES)}, got {score!r}")
    factor = ctx.options.get("candidate_factor", 5)
    if isinstance(factor, bool) or not isinstance(factor, (int, float)) or factor < 1:
        raise ConfigError(f"hybrid candidate_factor must be a number >= 1, got {factor!r}")
    return score, float(factor)


def _shortlist(cands: Candidates, budget: Budget, ctx: SelectContext) -> tuple[np.ndarray, np.ndarray]:
    """``(uncertainty [N], shortlist positions in rank order)``: the ``candidate_factor``
    x batch most uncertain candidates, the batch being what the ranking alone takes."""
    column, factor = _hybrid_options(ctx)
    values = cands.column(column)
    order = rank_order(values, cands.frame_id)
    batch = len(fill_in_order(cands, order, budget, drive_cap(ctx.options)))
    return values, order[: min(len(cands), int(np.ceil(factor * max(batch, 1))))]


def select_hybrid(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Uncertainty shortlist, then one frame per drive first in uncertainty order. Stored
    score: the uncertainty; the shortlist's pick order is the drive spread of its ranking."""
    values, top = _shortlist(cands, budget, ctx)
    sub = Candidates(cands.frame_id[top], cands.n_boxes[top], {},
                     drive=None if cands.drive is None else cands.drive[top])
    spread = _spread(sub, np.arange(top.size), cands.labeled_drive)
    picked = fill_in_order(sub, rank_order(spread, sub.frame_id), budget, drive_cap(ctx.options))
    chosen = top[picked]
    return selection_of(cands, chosen, values[chosen], values)


def select_hybrid_kcenter(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Uncertainty shortlist, then k-center greedy over its features (labeled frames as
    centres). Stored score: the uncertainty; pick score: the k-center distance."""
    values, top = _shortlist(cands, budget, ctx)
    feats, centres = need_features(cands, "hybrid_kcenter")
    top = np.sort(top)
    drives = None if cands.drive is None else cands.drive[top]
    pos, dist, _ = kcenter_greedy(feats[top], centres, cands.n_boxes[top], budget, drives=drives,
                                  max_per_drive=drive_cap(ctx.options))
    return selection_of(cands, top[pos], dist, values)
