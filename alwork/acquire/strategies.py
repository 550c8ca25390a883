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
  budget is spent (a frame with zero boxes costs nothing and is taken when reached); in
  seconds (``--hours``), the same greedy fill with a frame costing
  ``ceil(seconds_per_frame + seconds_per_box * boxes)`` (:meth:`Budget.costs`).

Strategies with a ``column`` rank by one stored score alone; the round engine runs those
as an indexed ``ORDER BY <column> DESC, frame_id LIMIT k`` instead of loading the pool
(same result as the function here, which the tests check).

Every strategy takes the option ``max_per_drive`` (:data:`COMMON_OPTIONS`; absent: no
cap): at most that many frames of one drive per round. The budget fill (and k-center's
picks) skips a frame whose drive has its share already and goes on down the ranking, so
the cap costs no budget while other drives have frames left. A candidate without a drive
(``Candidates.drive`` -1, an i.i.d. frame) is its own drive and never capped.
``<strategy>_cap<K>`` names the strategy with the cap K built in (:func:`get_strategy`),
so that a study can compare ``mi`` with ``mi_cap2``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from alwork.acquire import baselines
from alwork.acquire.budget import Budget
from alwork.acquire.candidates import CANDIDATES_OPTION, Candidates, candidate_count
from alwork.acquire.kcenter import kcenter_greedy
from alwork.acquire.ranking import (
    SelectContext,
    Selection,
    StrategyFn,
    drive_cap,
    fill_in_order,
    need_features,
    rank_order,
    select_by_score,
    selection_of,
)
from alwork.errors import AlworkError, ConfigError, PluginError
from alwork.ranks import average_ranks
from alwork.seeding import numpy_rng
from alwork.uncertainty.score_columns import SCORE_COLUMNS

COMMON_OPTIONS = ("max_per_drive", CANDIDATES_OPTION)
"""Options every strategy accepts (on top of its own ``Strategy.options``); ``candidates``
is read by the round engine (:mod:`alwork.acquire.candidates`), not by the strategies."""


# -- the strategies ----------------------------------------------------------------------


def _column_strategy(column: str) -> StrategyFn:
    def select(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
        return select_by_score(cands, cands.column(column), budget, drive_cap(ctx.options))

    select.__name__ = f"select_{column}"
    select.__doc__ = f"Top of the pool by stored {column!r}, descending."
    return select


def select_random(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Uniformly random: keys from numpy_rng(seed, 'select', round_index), frame-id order."""
    keys = numpy_rng(ctx.seed, "select", ctx.round_index).random(len(cands))
    return select_by_score(cands, keys, budget, drive_cap(ctx.options))


def select_random_aa(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Uniformly random, a second independent draw: keys from numpy_rng(seed, 'select',
    'aa', round_index). Two random runs differ only by chance, so their difference is
    the noise floor every other difference is read against."""
    keys = numpy_rng(ctx.seed, "select", "aa", ctx.round_index).random(len(cands))
    return select_by_score(cands, keys, budget, drive_cap(ctx.options))


def select_mi_tv(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Rank fusion of MI and TV: mean of the two ranks (1 = most uncertain), smallest first.

    Ranks, not values, are averaged because MI is in nats and TV in square metres. The
    stored score is ``(N - mean_rank) / (N - 1)``: 1 for a frame first on both, 0 last.
    """
    n = len(cands)
    fused = (average_ranks(cands.column("mi")) + average_ranks(cands.column("tv"))) / 2.0
    frame_score = (n - fused) / (n - 1) if n > 1 else np.ones(n)
    order = np.lexsort((cands.frame_id, fused))
    chosen = fill_in_order(cands, order, budget, drive_cap(ctx.options))
    return selection_of(cands, chosen, frame_score[chosen], frame_score)


def select_coreset(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Core-set (Sener & Savarese): k-center greedy on features, labeled set as centres.

    Stored score: distance to the nearest labeled frame; pick score: distance to the
    nearest centre when picked. Cost O(K N D) for K picks over N candidates.
    """
    feats, centres = need_features(cands, "coreset")
    pos, dist, initial = kcenter_greedy(feats, centres, budget.costs(cands.n_boxes), budget, drives=cands.drive,
                                        max_per_drive=drive_cap(ctx.options))
    return selection_of(cands, pos, dist, initial)


def select_mi_diverse(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    """Uncertain and diverse: the top ``candidate_factor`` x batch by MI, then k-center.

    The batch size is what an MI ranking alone would take under the budget, so a box
    budget gets as many candidates per expected frame as a frame budget.
    """
    factor = ctx.options.get("candidate_factor", 3)
    if isinstance(factor, bool) or not isinstance(factor, (int, float)) or factor < 1:
        raise ConfigError(f"mi_diverse candidate_factor must be a number >= 1, got {factor!r}")
    mi = cands.column("mi")
    feats, centres = need_features(cands, "mi_diverse")
    cap = drive_cap(ctx.options)
    order = rank_order(mi, cands.frame_id)
    batch = len(fill_in_order(cands, order, budget, cap))
    top = np.sort(order[: min(len(cands), int(np.ceil(factor * max(batch, 1))))])
    drives = None if cands.drive is None else cands.drive[top]
    pos, dist, _ = kcenter_greedy(feats[top], centres, budget.costs(cands.n_boxes[top]), budget, drives=drives,
                                  max_per_drive=cap)
    return selection_of(cands, top[pos], dist, mi)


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


# The baselines (alwork.acquire.baselines): name, summary, needs, needs_features, options.
# A hybrid loads every stored score, since the column it ranks by is an option.
_HYBRID = (baselines.HYBRID_SCORES, ("candidate_factor", "score"))
_BASELINES = (
    ("random_drive", "random, one frame per drive until every drive has one", (), False, ()),
    ("count", "most detections above the scoring floor", ("n_detections",), False, ()),
    ("typicality", "TypiClust: the densest frame of each k-means cluster of the features", (), True, ()),
    ("hybrid", "uncertainty shortlist of 5x the batch, then one frame per drive first",
     _HYBRID[0], False, _HYBRID[1]),
    ("hybrid_kcenter", "uncertainty shortlist of 5x the batch, then k-center on features",
     _HYBRID[0], True, _HYBRID[1]),
)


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
        _col("ens_mi", "ens_mi", "disagreement (MI) of a multi-head or deep ensemble ([uncertainty] estimator)"),
        _col("ens_entropy", "ens_entropy", "entropy of a multi-head or deep ensemble's mean"),
        _col("mc_mi_fused", "mi_fused", "MI of cluster-fused MC passes ([uncertainty] fusion = cluster)"),
        _col("miss_mass", "miss_mass", "probability mass of fused boxes below the floor (likely misses)"),
        Strategy("coreset", select_coreset, "k-center greedy on pooled backbone features",
                 needs_features=True),
        Strategy("mi_diverse", select_mi_diverse, "top candidates by MI, then k-center",
                 needs=("mi",), needs_features=True, options=("candidate_factor",)),
        *(Strategy(name, getattr(baselines, f"select_{name}"), summary, needs=needs, needs_features=feats, options=opts)
          for name, summary, needs, feats, opts in _BASELINES),
    )
}


_CAPPED = re.compile(r"^(?P<base>[a-z][a-z_]*?)_cap(?P<cap>[1-9][0-9]*)$")


def uncapped_name(name: str) -> str:
    """The rule a ``<strategy>_cap<K>`` name caps (``mi_cap2`` -> ``'mi'``); ``name`` itself otherwise."""
    m = _CAPPED.match(name)
    return m["base"] if m else name


def _capped(base: Strategy, name: str, cap: int) -> Strategy:
    """``base`` with ``max_per_drive = cap`` built in, under its own ``name``.

    A study compares it with ``base`` as one more strategy (its own experiments, curves
    and paired interval), which an option shared by every strategy of a config cannot do.
    It never takes the SQL ORDER BY path: that path does not apply a per-drive cap.
    """

    def select_capped(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
        given = ctx.options.get("max_per_drive", cap)
        if given != cap:
            raise ConfigError(f"strategy {name!r} caps drives at {cap}; drop max_per_drive={given!r}")
        return base.select(cands, budget, SelectContext(ctx.seed, ctx.round_index,
                                                        {**ctx.options, "max_per_drive": cap}))

    needs = base.needs + ((base.column,) if base.column and base.column not in base.needs else ())
    return Strategy(name, select_capped, f"{base.summary}, at most {cap} per drive per round",
                    needs=needs, needs_features=base.needs_features, options=base.options)


def as_strategy(obj: Any, name: str) -> Strategy:
    """A :class:`Strategy` named ``name`` from what a plug-in's entry point holds: a
    ``Strategy`` (its ``column`` a stored score) or a selection function."""
    if isinstance(obj, Strategy):
        if obj.column is not None and obj.column not in SCORE_COLUMNS:
            raise PluginError(f"strategy {name!r}: column {obj.column!r} is not a stored score "
                              f"({', '.join(SCORE_COLUMNS)})")
        return replace(obj, name=name)
    if callable(obj):
        doc = (getattr(obj, "__doc__", None) or "").strip().splitlines()
        return Strategy(name, obj, doc[0] if doc else "a plug-in rule")
    raise PluginError(f"strategy {name!r} is a {type(obj).__name__}, not a Strategy or a selection function")


def get_strategy(name: str) -> Strategy:
    """The strategy called ``name``; an unknown name lists the known ones.

    ``<strategy>_cap<K>`` (for example ``mi_cap2``) is ``<strategy>`` with at most K frames
    per drive per round (the ``max_per_drive`` option, built into the name).

    A name alwork does not ship is looked up among the plug-ins (the entry point group
    ``alwork.acquire.strategies``, :mod:`alwork.acquire.plugins`); a built-in name always wins.
    """
    from alwork.acquire.plugins import plugin_strategy, plugin_strategy_names

    if name in STRATEGIES:
        return STRATEGIES[name]
    m = _CAPPED.match(name)
    if m and m["base"] in STRATEGIES:
        return _capped(STRATEGIES[m["base"]], name, int(m["cap"]))
    plugin = plugin_strategy(name)
    if plugin is not None:
        return as_strategy(plugin, name)
    if m and (base := plugin_strategy(m["base"])) is not None:
        return _capped(as_strategy(base, m["base"]), name, int(m["cap"]))
    plugins = plugin_strategy_names()
    raise AlworkError(
        f"unknown strategy {name!r} (known: {', '.join([*STRATEGIES, *plugins])}; "
        "<strategy>_cap<K> caps it at K frames per drive per round)"
    )


def strategy_names() -> list[str]:
    """The built-in strategies, then the plug-ins' (what ``--strategy`` takes)."""
    from alwork.acquire.plugins import plugin_strategy_names

    return [*STRATEGIES, *(n for n in plugin_strategy_names() if n not in STRATEGIES)]


def check_options(strategy: Strategy, options: Mapping[str, Any]) -> None:
    """Refuse an option ``strategy`` does not take, and a bad ``max_per_drive`` or ``candidates``."""
    known_options = strategy.options + COMMON_OPTIONS
    unknown = sorted(set(options) - set(known_options))
    if unknown:
        known = ", ".join(known_options)
        raise ConfigError(f"strategy {strategy.name!r}: unknown option {unknown[0]!r} (known: {known})")
    try:
        drive_cap(options)
        candidate_count(options)
    except ConfigError as exc:
        raise ConfigError(f"strategy {strategy.name!r}: {exc}") from None


def select(
    name: str, cands: Candidates, budget: Budget, *, seed: int, round_index: int,
    options: Mapping[str, Any] | None = None,
) -> Selection:
    """Run strategy ``name`` on ``cands`` (the pure entry point the engine and tests use)."""
    strategy = get_strategy(name)
    check_options(strategy, options or {})
    return strategy.select(cands, budget, SelectContext(int(seed), int(round_index), dict(options or {})))
