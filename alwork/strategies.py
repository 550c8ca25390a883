"""Acquisition strategies: pure functions from stored scores to a batch of frames.

Each strategy takes the unlabeled candidates of a round (:class:`Candidates`: frame ids,
box counts, every heuristic's score, optionally pooled backbone features), a
:class:`Budget` and a :class:`SelectContext` (seed, round index, options), and returns a
:class:`Selection`: the chosen candidates in rank order. Nothing here reads the database
or global random state, so a selection is a function of its inputs alone, bit for bit:

- ranking is by score descending, ties broken by ascending frame id;
- ``random`` draws its keys from ``numpy_rng(seed, 'select', round_index)`` over the
  candidates in frame-id order, so the input's row order never matters; ``random_aa``
  (the A/A control of a study) is the same rule with keys from
  ``numpy_rng(seed, 'select', 'aa', round_index)``: another draw, nothing else changed;
- a budget is never exceeded. In frames, the first ``amount`` in rank order; in boxes,
  greedy in rank order, skipping a frame whose boxes would exceed what is left, until the
  budget is spent (a frame with zero boxes costs nothing and is taken when reached).

Strategies with a ``column`` rank by one stored score alone; the round engine runs those
as an indexed ``ORDER BY <column> DESC, frame_id LIMIT k`` instead of loading the pool
(same result as the function here, which the tests check).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from alwork.errors import AlworkError, ConfigError
from alwork.seeding import numpy_rng

BudgetUnit = Literal["frames", "boxes"]


@dataclass(frozen=True)
class Budget:
    """How much one round may label: ``amount`` frames or ``amount`` boxes."""

    unit: BudgetUnit
    amount: int

    def __post_init__(self) -> None:
        if self.unit not in ("frames", "boxes"):
            raise ConfigError(f"budget unit must be 'frames' or 'boxes', got {self.unit!r}")
        if isinstance(self.amount, bool) or not isinstance(self.amount, (int, np.integer)) or self.amount < 1:
            raise ConfigError(f"budget must be a positive number of {self.unit}, got {self.amount!r}")

    def __str__(self) -> str:
        return f"{self.amount} {self.unit}"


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
    """

    frame_id: np.ndarray
    n_boxes: np.ndarray
    scores: Mapping[str, np.ndarray] = field(default_factory=dict)
    features: np.ndarray | None = None
    labeled_features: np.ndarray | None = None

    @classmethod
    def build(
        cls,
        frame_id: Any,
        n_boxes: Any = None,
        scores: Mapping[str, Any] | None = None,
        features: Any = None,
        labeled_features: Any = None,
    ) -> Candidates:
        """Validate shapes and sort everything by frame id (``n_boxes`` None: all unknown)."""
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
        return cls(fid, boxes, cols, feats, lab)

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
            stored in ``scores.score``.
    """

    positions: np.ndarray
    frame_id: np.ndarray
    score: np.ndarray
    frame_score: np.ndarray


# -- building blocks ---------------------------------------------------------------------


def rank_order(values: np.ndarray, frame_id: np.ndarray) -> np.ndarray:
    """Positions by ``values`` descending, ties by ascending frame id: ``[N]`` int64."""
    return np.lexsort((frame_id, -np.asarray(values, dtype=np.float64)))


def fill_budget(costs: Iterable[int], budget: Budget, *, min_cost: int = 0) -> list[int]:
    """Positions (into ``costs``, taken in rank order) that fill ``budget``.

    Frames: the first ``amount``. Boxes: greedy, skipping a frame whose cost exceeds what
    is left; stops when nothing is left or less is left than ``min_cost`` (the smallest
    cost still to come, if the caller knows it). ``costs`` may be a lazy iterator: it is
    read only as far as needed.
    """
    chosen: list[int] = []
    if budget.unit == "frames":
        for pos, _ in zip(range(budget.amount), costs):
            chosen.append(pos)
        return chosen
    left = int(budget.amount)
    for pos, cost in enumerate(costs):
        cost = int(cost)
        if cost < 0:
            raise AlworkError(
                "a box budget needs each frame's box count, and some pool frames have none "
                "(labels from people?); use a frame budget (--batch)"
            )
        if cost <= left:
            chosen.append(pos)
            left -= cost
            if left == 0:
                break
        if left < min_cost:
            break
    return chosen


def average_ranks(values: np.ndarray) -> np.ndarray:
    """Rank 1 for the largest value, ties sharing the mean of their ranks: ``[N]`` float64."""
    values = np.asarray(values, dtype=np.float64)
    _, inverse, counts = np.unique(-values, return_inverse=True, return_counts=True)
    last = np.cumsum(counts).astype(np.float64)  # rank of each group's last member
    return (last - (counts - 1) / 2.0)[inverse]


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
        costs: ``[N]`` box counts (used for a box budget).
        budget: frames or boxes.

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
    if budget.unit == "boxes":
        if n and np.any(costs < 0):
            fill_budget(iter(costs), budget)  # raises the box-count message
        eligible &= costs <= left
    picks: list[int] = []
    dists: list[float] = []
    first_without_centres = c.shape[0] == 0
    while eligible.any() and left > 0:
        i = int(np.argmax(np.where(eligible, d2, -np.inf)))
        picks.append(i)
        dists.append(float(np.sqrt(d2[i])) if not first_without_centres else float("inf"))
        eligible[i] = False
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


def _selection(cands: Candidates, positions: Any, score: Any, frame_score: np.ndarray) -> Selection:
    pos = np.asarray(positions, dtype=np.int64)
    return Selection(pos, cands.frame_id[pos], np.asarray(score, dtype=np.float64), frame_score)


def select_by_score(cands: Candidates, frame_score: np.ndarray, budget: Budget) -> Selection:
    """The budget's worth of candidates by ``frame_score`` descending (ties: frame id)."""
    order = rank_order(frame_score, cands.frame_id)
    chosen = order[fill_budget(iter(cands.n_boxes[order]), budget)]
    return _selection(cands, chosen, frame_score[chosen], frame_score)


# -- the strategies ----------------------------------------------------------------------

StrategyFn = Callable[[Candidates, Budget, SelectContext], Selection]


def _column_strategy(column: str) -> StrategyFn:
    def select(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
        return select_by_score(cands, cands.column(column), budget)

    select.__name__ = f"select_{column}"
    select.__doc__ = f"Top of the pool by stored {column!r}, descending."
    return select


def select_random(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Uniformly random: keys from numpy_rng(seed, 'select', round_index), frame-id order."""
    keys = numpy_rng(ctx.seed, "select", ctx.round_index).random(len(cands))
    return select_by_score(cands, keys, budget)


def select_random_aa(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Uniformly random, a second independent draw: keys from numpy_rng(seed, 'select',
    'aa', round_index). Two random runs differ only by chance, so their difference is
    the noise floor every other difference is read against."""
    keys = numpy_rng(ctx.seed, "select", "aa", ctx.round_index).random(len(cands))
    return select_by_score(cands, keys, budget)


def select_mi_tv(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Rank fusion of MI and TV: mean of the two ranks (1 = most uncertain), smallest first.

    Ranks, not values, are averaged because MI is in nats and TV in square metres. The
    stored score is ``(N - mean_rank) / (N - 1)``: 1 for a frame first on both, 0 last.
    """
    n = len(cands)
    fused = (average_ranks(cands.column("mi")) + average_ranks(cands.column("tv"))) / 2.0
    frame_score = (n - fused) / (n - 1) if n > 1 else np.ones(n)
    order = np.lexsort((cands.frame_id, fused))
    chosen = order[fill_budget(iter(cands.n_boxes[order]), budget)]
    return _selection(cands, chosen, frame_score[chosen], frame_score)


def _need_features(cands: Candidates, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    if cands.features is None:
        raise AlworkError(
            f"strategy {name!r} needs pooled backbone features, and the model stored none "
            "this round"
        )
    if np.any(~np.isfinite(cands.features)):
        raise AlworkError(f"strategy {name!r}: some pool features are not finite")
    return cands.features, cands.labeled_features


def select_coreset(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Core-set (Sener & Savarese): k-center greedy on features, labeled set as centres.

    Stored score: distance to the nearest labeled frame; pick score: distance to the
    nearest centre when picked. Cost O(K N D) for K picks over N candidates.
    """
    feats, centres = _need_features(cands, "coreset")
    pos, dist, initial = kcenter_greedy(feats, centres, cands.n_boxes, budget)
    return _selection(cands, pos, dist, initial)


def select_mi_diverse(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Uncertain and diverse: the top ``candidate_factor`` x batch by MI, then k-center.

    The batch size is what an MI ranking alone would take under the budget, so a box
    budget gets as many candidates per expected frame as a frame budget.
    """
    factor = ctx.options.get("candidate_factor", 3)
    if isinstance(factor, bool) or not isinstance(factor, (int, float)) or factor < 1:
        raise ConfigError(f"mi_diverse candidate_factor must be a number >= 1, got {factor!r}")
    mi = cands.column("mi")
    feats, centres = _need_features(cands, "mi_diverse")
    order = rank_order(mi, cands.frame_id)
    batch = len(fill_budget(iter(cands.n_boxes[order]), budget))
    top = np.sort(order[: min(len(cands), int(np.ceil(factor * max(batch, 1))))])
    pos, dist, _ = kcenter_greedy(feats[top], centres, cands.n_boxes[top], budget)
    return _selection(cands, top[pos], dist, mi)


@dataclass(frozen=True)
class Strategy:
    """A registered strategy.

    Attributes:
        name: what ``--strategy`` takes.
        select: the pure selection function.
        column: the stored score it ranks by alone (descending), if any; the engine then
            selects with an indexed SQL ORDER BY ... LIMIT instead of calling ``select``.
        needs: score columns ``select`` reads.
        needs_features: whether it reads pooled backbone features (the engine then also
            stores the labeled set's features).
        options: option names it accepts.
    """

    name: str
    select: StrategyFn
    summary: str
    column: str | None = None
    needs: tuple[str, ...] = ()
    needs_features: bool = False
    options: tuple[str, ...] = ()


def _col(name: str, column: str, summary: str) -> Strategy:
    return Strategy(name, _column_strategy(column), summary, column=column, needs=(column,))


STRATEGIES: dict[str, Strategy] = {
    s.name: s
    for s in (
        Strategy("random", select_random, "uniformly random (seeded per round)"),
        Strategy("random_aa", select_random_aa, "random with another draw (the A/A control)"),
        _col("entropy", "se", "Shannon entropy of the MC-mean softmax (SE)"),
        _col("mi", "mi", "mutual information (epistemic, BALD)"),
        _col("tv", "tv", "total variance of the MC corner samples"),
        _col("aleatoric", "aleatoric", "aleatoric spatial variance (lambda head)"),
        Strategy("mi_tv", select_mi_tv, "rank fusion of MI and TV", needs=("mi", "tv")),
        _col("softmax_entropy", "softmax_entropy", "entropy of one deterministic pass (non-Bayesian)"),
        Strategy("coreset", select_coreset, "k-center greedy on pooled backbone features",
                 needs_features=True),
        Strategy("mi_diverse", select_mi_diverse, "top candidates by MI, then k-center",
                 needs=("mi",), needs_features=True, options=("candidate_factor",)),
    )
}


def get_strategy(name: str) -> Strategy:
    """The strategy called ``name``; an unknown name lists the known ones."""
    try:
        return STRATEGIES[name]
    except KeyError:
        raise AlworkError(
            f"unknown strategy {name!r} (known: {', '.join(STRATEGIES)})"
        ) from None


def check_options(strategy: Strategy, options: Mapping[str, Any]) -> None:
    unknown = sorted(set(options) - set(strategy.options))
    if unknown:
        known = ", ".join(strategy.options) or "none"
        raise ConfigError(f"strategy {strategy.name!r}: unknown option {unknown[0]!r} (known: {known})")


def select(
    name: str, cands: Candidates, budget: Budget, *, seed: int, round_index: int,
    options: Mapping[str, Any] | None = None,
) -> Selection:
    """Run strategy ``name`` on ``cands`` (the pure entry point the engine and tests use)."""
    strategy = get_strategy(name)
    check_options(strategy, options or {})
    return strategy.select(cands, budget, SelectContext(int(seed), int(round_index), dict(options or {})))
