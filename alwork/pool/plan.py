"""What the next round will do: the plan a user asks for, checked against the database.

:func:`open_round` decides which round a call of :func:`alwork.pool.rounds.run_round`
works on: round 0 for a new experiment, an interrupted round (finished as it was started,
with the changes :func:`_reconcile_plan` allows), or a new round made from the plan. Every
check that can refuse the plan runs here, before any step writes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from sqlalchemy import Engine, delete, func, insert, select
from sqlalchemy.orm import Session

from alwork.acquire.cost import round_budget
from alwork.errors import AlworkError, ConfigError
from alwork.pool.labelings import update_label_counts
from alwork.pool.db import transaction
from alwork.pool.lock import DEFAULT_STALE_AFTER_S, ExperimentLock
from alwork.pool.schema import INIT_POLICIES, Acquisition, Experiment, Frame, FrameScore, Round, utcnow
from alwork.pool.store import get_experiment, latest_round, verify_checkpoint
from alwork.acquire.strategies import Strategy, check_options, get_strategy
from alwork.acquire.budget import Budget

LabelSource = Literal["oracle", "people"]
INITIAL_STRATEGY = "initial"


@dataclass(frozen=True)
class RoundPlan:
    """How to run the next round. None fields take the stored value when resuming.

    Attributes:
        strategy: the selection rule, or its name (``alwork.acquire.strategies.STRATEGIES``,
            a ``_cap<K>`` name or a plug-in's), which :func:`resolve_plan` looks up once.
        budget: frames or boxes to label this round.
        label_source: 'oracle' (the data set's labels) or 'people' (export / import).
        init: where training starts: 'round0' (round 0's weights), 'previous' (the
            previous round's) or 'scratch' (the seeded initialisation).
        strategy_options: e.g. ``{"candidate_factor": 3}`` for ``mi_diverse``.
        eval_splits: the test splits this call evaluates (None: all of them). Not stored:
            a split left out has no metrics for the round (the curves skip it there).
        score_chunk: frames per ``backend.score`` call and per committed transaction.
        stale_after_s: heartbeat age after which the experiment lock may be taken over.
    """

    strategy: Strategy | str | None = None
    budget: Budget | None = None
    label_source: LabelSource | None = None
    init: str | None = None
    strategy_options: Mapping[str, Any] | None = None
    eval_splits: tuple[str, ...] | None = None
    score_chunk: int = 256
    stale_after_s: float = DEFAULT_STALE_AFTER_S


def with_defaults(plan: RoundPlan, defaults: RoundPlan | None) -> RoundPlan:
    """``plan`` with its None fields taken from ``defaults``."""
    if defaults is None:
        return plan
    filled = {
        f: getattr(defaults, f)
        for f in ("strategy", "budget", "label_source", "init", "strategy_options")
        if getattr(plan, f) is None
    }
    return replace(plan, **filled)


def resolve_plan(plan: RoundPlan) -> RoundPlan:
    """``plan`` with its strategy looked up by name (done once: the round's steps get the
    object) and its options checked against it; AlworkError for an unknown name, an
    option the rule does not take."""
    if plan.strategy is None:
        return plan
    strategy = get_strategy(plan.strategy) if isinstance(plan.strategy, str) else plan.strategy
    check_options(strategy, dict(plan.strategy_options or {}))
    return replace(plan, strategy=strategy)


def whole_pool_plan(pool: int, init: str) -> RoundPlan:
    """One round that labels all ``pool`` unlabeled frames (the full-pool reference's).
    Every frame is taken, so the rule only orders the acquisitions: random, stored as such."""
    return RoundPlan(strategy=get_strategy("random"), budget=Budget("frames", pool), init=init)


def _pool_stats(session: Session, experiment_id: int) -> tuple[int, int, int | None, int]:
    """(frames, known boxes, smallest box count, frames without a box count) of the pool."""
    n, boxes, smallest, unknown = session.execute(
        select(
            func.count(),
            func.coalesce(func.sum(Frame.n_boxes), 0),
            func.min(Frame.n_boxes),
            func.count() - func.count(Frame.n_boxes),
        ).where(Frame.experiment_id == experiment_id, Frame.split == "pool")
    ).one()
    return int(n), int(boxes), None if smallest is None else int(smallest), int(unknown)


def _check_budget(name: str, budget: Budget, stats: tuple[int, int, int | None, int]) -> None:
    n, boxes, smallest, unknown = stats
    if n == 0:
        raise AlworkError(f"the pool of experiment {name!r} is exhausted (no unlabeled frames left)")
    if budget.unit == "frames":
        if budget.amount > n:
            raise AlworkError(
                f"a batch of {budget.amount} frames is larger than the pool ({n} unlabeled frames)"
            )
        return
    if unknown:
        kind = "a budget in hours" if budget.unit == "seconds" else "a box budget"
        raise AlworkError(
            f"{kind} needs each frame's box count, and {unknown} pool frames have none "
            "(labels from people?); use a frame budget (--batch)"
        )
    if budget.unit == "seconds":
        _check_seconds(budget, n, boxes, smallest)
        return
    if budget.amount > boxes:
        raise AlworkError(
            f"a budget of {budget.amount} boxes is larger than the pool ({boxes} boxes in {n} frames)"
        )
    if smallest is not None and smallest > budget.amount:
        raise AlworkError(
            f"a budget of {budget.amount} boxes is smaller than every pool frame (the smallest "
            f"has {smallest} boxes)"
        )


def _check_seconds(budget: Budget, n: int, boxes: int, smallest: int | None) -> None:
    """A budget in seconds must fit the pool's cheapest frame and not exceed the pool."""
    total = n * budget.seconds_per_frame + boxes * budget.seconds_per_box
    if budget.amount > total:
        raise AlworkError(f"a budget of {budget} is more than labeling the whole pool costs "
                          f"({total / 3600:.2f} hours for {n} frames, {boxes} boxes by [cost])")
    cheapest = int(budget.costs([smallest or 0])[0])
    if cheapest > budget.amount:
        raise AlworkError(f"a budget of {budget} is less than the cheapest pool frame costs "
                          f"({cheapest} s by [cost])")


def _create_initial_round(session: Session, exp: Experiment, lock: ExperimentLock) -> Round:
    rows = session.execute(
        select(Frame.id, Frame.n_boxes)
        .where(Frame.experiment_id == exp.id, Frame.split == "labeled")
        .order_by(Frame.id)
    ).all()
    if not rows:
        raise AlworkError(f"experiment {exp.name!r} has no labeled frames to train round 0 on")
    rnd = Round(
        experiment_id=exp.id, round_index=0, strategy=INITIAL_STRATEGY, status="labeled",
        budget_unit=None, budget=None, label_source="oracle", finetune=False, init="scratch",
        strategy_options={}, pool_size=_pool_stats(session, exp.id)[0], timings={},
        started=utcnow(),
    )
    session.add(rnd)
    lock.set_round(session, 0)
    session.flush()
    # Frames added as 'labeled' never were in the pool; record them as round 0's
    # acquisitions, so that every labeled frame has exactly one acquisition.
    now = utcnow()
    session.execute(
        insert(Acquisition.__table__),
        [
            dict(experiment_id=exp.id, round_id=rnd.id, frame_id=fid, rank=i + 1, score=None,
                 n_boxes=nb, labeled_at=now)
            for i, (fid, nb) in enumerate(rows)
        ],
    )
    update_label_counts(session, rnd)
    return rnd


@dataclass(frozen=True)
class OpenedRound:
    """The round a call works on: its id, the status an interrupted one was found in (None
    for a new round), notes for the user, and the checkpoints this call has already
    verified, by round id (the previous round's, for a new round r >= 1)."""

    round_id: int
    resumed_from: str | None
    notes: list[str]
    verified: Mapping[int, Path] = field(default_factory=dict)
    strategy: Strategy | None = None  # the round's rule when the plan gave it (None: by its stored name)


def open_round(
    engine: Engine, experiment: str, lock: ExperimentLock, plan: RoundPlan, new_plan: RoundPlan
) -> OpenedRound:
    """The round to work on: an unfinished one, checked against the explicit ``plan``, or
    a new one made from ``new_plan``; both resolved (:func:`resolve_plan`)."""
    with transaction(engine) as s:
        exp = get_experiment(s, experiment)
        last = latest_round(s, exp.id)
        if last is None:
            rnd = _create_initial_round(s, exp, lock)
            return OpenedRound(rnd.id, None, [])
        if last.status != "done":
            notes, strategy = _reconcile_plan(s, experiment, last, plan)
            lock.set_round(s, last.round_index)
            return OpenedRound(last.id, last.status, notes, strategy=strategy)

        if new_plan.strategy is None:
            raise ConfigError("no strategy given for the next round (--strategy)")
        if new_plan.budget is None:
            raise ConfigError("no budget given for the next round (--batch N or --boxes N)")
        strategy = _resolved(new_plan)
        options = dict(new_plan.strategy_options or {})
        label_source = new_plan.label_source or "oracle"
        if label_source not in ("oracle", "people"):
            raise ConfigError(f"label source must be 'oracle' or 'people', got {label_source!r}")
        init = _check_init(new_plan.init or "round0")
        previous = verify_checkpoint(last)
        stats = _pool_stats(s, exp.id)
        _check_budget(experiment, new_plan.budget, stats)
        rnd = Round(
            experiment_id=exp.id, round_index=last.round_index + 1, strategy=strategy.name,
            status="scoring", budget_unit=new_plan.budget.unit, budget=int(new_plan.budget.amount),
            label_source=label_source, finetune=init != "scratch", init=init,
            strategy_options=options, pool_size=stats[0], timings={}, started=utcnow(),
            frames_labeled=last.frames_labeled, boxes_labeled=last.boxes_labeled,
        )
        s.add(rnd)
        lock.set_round(s, rnd.round_index)
        s.flush()
        return OpenedRound(rnd.id, None, [], verified={last.id: previous}, strategy=strategy)


def _resolved(plan: RoundPlan) -> Strategy:
    if not isinstance(plan.strategy, Strategy):
        raise TypeError("open_round takes plans resolved by resolve_plan")
    return plan.strategy


def _reconcile_plan(s: Session, experiment: str, rnd: Round, plan: RoundPlan) -> tuple[list[str], Strategy | None]:
    """Resuming ``rnd`` under ``plan``; returns notes on what changed and the round's rule
    when ``plan`` gives it (None: it is looked up by the stored name when a step needs it).

    The strategy and budget must match the stored ones, except while scoring, when nothing
    depends on them yet and the round switches to the plan's (the way out of a round
    whose strategy needs a score the model cannot give). The label source may change
    until frames are labeled, fine-tuning until the round is trained; later they are
    kept as stored, with a note. (A round awaiting people's labels that switches to the
    oracle goes back to 'selected': the oracle labels the queries still pending.)
    """
    if rnd.round_index == 0:
        return [], None  # round 0 has no strategy; the plan is for the round after it
    notes: list[str] = []
    planned = None if plan.strategy is None else _resolved(plan)
    stored_budget = round_budget(rnd.budget_unit, int(rnd.budget or 0),  # type: ignore[arg-type]
                                 s.get_one(Experiment, rnd.experiment_id).config)
    strategy_changes = planned is not None and planned.name != rnd.strategy
    options_change = plan.strategy_options is not None and dict(plan.strategy_options) != dict(
        rnd.strategy_options or {}
    )
    budget_changes = plan.budget is not None and plan.budget != stored_budget
    if strategy_changes or options_change or budget_changes:
        if rnd.status != "scoring":
            raise AlworkError(
                f"round {rnd.round_index} of {experiment!r} was interrupted in '{rnd.status}' "
                f"after selecting with strategy {rnd.strategy} and a budget of {stored_budget}; "
                "run it again with those (or without --strategy / --batch / --boxes) to finish it"
            )
        strategy = planned or get_strategy(rnd.strategy)
        options = dict(plan.strategy_options if plan.strategy_options is not None else rnd.strategy_options or {})
        check_options(strategy, options)
        budget = plan.budget or stored_budget
        _check_budget(experiment, budget, _pool_stats(s, rnd.experiment_id))
        notes.append(
            f"round {rnd.round_index}: switched from {rnd.strategy} ({stored_budget}) to "
            f"{strategy.name} ({budget}) before selection; scores already stored are kept"
        )
        rnd.strategy, rnd.strategy_options = strategy.name, options
        rnd.budget_unit, rnd.budget = budget.unit, int(budget.amount)
        # Frame scores are the select step's, so a round still scoring has none, unless its
        # rows were migrated with scores: those are the old strategy's, not the new one's.
        s.execute(delete(FrameScore).where(FrameScore.round_id == rnd.id))
        planned = strategy
    if plan.label_source is not None and plan.label_source != rnd.label_source:
        if rnd.status in ("scoring", "selected", "awaiting_labels"):
            rnd.label_source = plan.label_source
            if rnd.status == "awaiting_labels":
                rnd.status = "selected"  # the oracle labels the queries people have not
            notes.append(f"round {rnd.round_index}: labels now come from {plan.label_source}")
        else:
            notes.append(
                f"round {rnd.round_index} keeps labels from {rnd.label_source} (it is '{rnd.status}')"
            )
    if plan.init is not None and plan.init != rnd.init:
        if rnd.status in ("scoring", "selected", "awaiting_labels", "labeled"):
            rnd.init = _check_init(plan.init)
            rnd.finetune = rnd.init != "scratch"
        else:
            notes.append(f"round {rnd.round_index} is already trained; it started from {rnd.init}")
    return notes, planned


def _check_init(init: str) -> str:
    if init not in INIT_POLICIES:
        raise ConfigError(f"init must be one of {', '.join(INIT_POLICIES)}, got {init!r}")
    return init
