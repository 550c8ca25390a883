"""The acquisition round as a resumable state machine.

A round moves through ``scoring -> selected -> labeled -> trained -> evaluated -> done``
(with ``awaiting_labels`` after ``selected`` when labels come from people). Each step
stores its result and advances the status in one transaction, so the status always says
which step is next, and a step that was interrupted is simply run again:

- scoring stores scores chunk by chunk; a rerun scores only the frames still missing;
- selection is a pure function of the stored scores and the experiment seed, so a redo
  picks the same frames; the queries and the status are written together;
- labeling inserts the acquisitions and marks the frames labeled in one transaction
  (unique constraints make a second labeling of a frame impossible);
- training runs again from the same labeled set and stores path + sha256 with the status;
- evaluation stores metrics split by split and skips splits already stored.

Round 0 trains on the initial labeled set: it is created directly in ``labeled``, its
acquisitions recording that set. Round r >= 1 scores the pool with round r-1's model.

All of it runs under the experiment lock (``alwork.pool.lock``); ``ALWORK_CRASH_AT``
(``alwork.crash``) kills the process at the step boundaries for tests. The plan is
decided in :mod:`alwork.pool.plan`, the steps run in :mod:`alwork.pool.steps`.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from alwork.acquire.cost import round_budget
from alwork.pool.labelings import pending_queries
from alwork.pool.backend import Backend
from alwork.crash import check_crash_env, crash_point
from alwork.pool.db import transaction
from alwork.pool.lock import acquire_lock
from alwork.pool.plan import RoundPlan, open_round, resolve_plan, with_defaults
from alwork.pool.schema import Experiment, Metric, Round, Score
from alwork.pool.steps import Progress, RoundSteps
from alwork.pool.store import get_experiment, verify_checkpoint
from alwork.acquire.budget import Budget

__all__ = ["RoundPlan", "RoundResult", "round_result", "run_round", "run_rounds", "verify_checkpoint"]


@dataclass
class RoundResult:
    """Where a round stands after :func:`run_round` returned."""

    experiment: str
    round_index: int
    strategy: str
    status: str
    resumed_from: str | None  # the status an interrupted round was found in
    budget: Budget | None
    pool_size: int | None
    pool_mi_mean: float | None
    frames_acquired: int
    boxes_acquired: int
    frames_labeled: int
    boxes_labeled: int
    checkpoint: Path | None
    metrics: dict[str, dict[str, float]]  # split -> name -> value
    timings: dict[str, float]  # stage -> seconds
    waiting_for: int = 0  # queries still without labels (label_source 'people')
    notes: list[str] = field(default_factory=list)
    init: str | None = None  # where training started: 'round0', 'previous', 'scratch'
    train_steps: int | None = None  # optimiser steps it trained, when the backend says


def no_detections_note(pool: int, round_index: int) -> str:
    """The warning for a round whose model detected nothing in any of ``pool`` frames."""
    return (f"the model of round {round_index - 1} found no vehicle in any of the {pool} pool frames, "
            "so every uncertainty score is 0 and the selection is arbitrary; check its training "
            "(train.steps, the labeled set) and the model's score_threshold")


def round_result(s: Session, round_id: int, resumed_from: str | None, notes: list[str]) -> RoundResult:
    """The result of round ``round_id`` as stored, with ``notes`` (and a note when its
    model detected nothing in the pool); read in the caller's session."""
    rnd = s.get_one(Round, round_id)
    exp = s.get_one(Experiment, rnd.experiment_id)
    metrics: dict[str, dict[str, float]] = {}
    for split, name, value in s.execute(
        select(Metric.split, Metric.name, Metric.value)
        .where(Metric.round_id == rnd.id)
        .order_by(Metric.split, Metric.name)
    ):
        metrics.setdefault(split, {})[name] = value
    waiting = len(pending_queries(s, rnd.id)) if rnd.status == "awaiting_labels" else 0
    scored, detections = s.execute(
        select(func.count(), func.coalesce(func.sum(Score.n_detections), 0)).where(Score.round_id == rnd.id)
    ).one()
    if scored and not detections:
        notes = [*notes, no_detections_note(int(scored), rnd.round_index)]
    return RoundResult(
        experiment=exp.name,
        round_index=rnd.round_index,
        strategy=rnd.strategy,
        status=rnd.status,
        resumed_from=resumed_from,
        budget=round_budget(rnd.budget_unit, int(rnd.budget), exp.config) if rnd.budget_unit else None,
        pool_size=rnd.pool_size,
        pool_mi_mean=rnd.pool_mi_mean,
        frames_acquired=rnd.frames_acquired,
        boxes_acquired=rnd.boxes_acquired,
        frames_labeled=rnd.frames_labeled,
        boxes_labeled=rnd.boxes_labeled,
        checkpoint=Path(rnd.checkpoint_path) if rnd.checkpoint_path else None,
        metrics=metrics,
        timings=dict(rnd.timings or {}),
        waiting_for=waiting,
        notes=notes,
        init=rnd.init,
        train_steps=rnd.train_steps,
    )


def run_round(
    engine: Engine,
    experiment: str,
    backend: Backend,
    plan: RoundPlan = RoundPlan(),
    *,
    defaults: RoundPlan | None = None,
    progress: Progress | None = None,
) -> RoundResult:
    """Move ``experiment`` forward by one round: finish an interrupted one, or run the next.

    With no rounds yet this is round 0 (train and evaluate on the initial labeled set).
    A round whose labels come from people stops in ``awaiting_labels``; once
    :func:`alwork.pool.labels.import_labels` has all its labels, the next call trains,
    evaluates and finishes it.

    Args:
        plan: what the user asked for explicitly (None fields: not asked). An interrupted
            round is finished with its stored settings, checked against these. A strategy
            given by name is looked up here, once; the steps get the rule itself.
        defaults: the config's settings, filling the None fields of ``plan`` for a new
            round only; so a rerun after a crash, with no flags, finishes the round as it
            was started even if the config's defaults differ.
        progress: ``progress(stage, total) -> advance(n=1, info="")`` for the round's own
            long stage (scoring), as the backend gets one; None shows nothing.

    Raises:
        AlworkError: unknown experiment or strategy, a budget the pool cannot meet, an
            exhausted pool, a missing or altered checkpoint, a busy experiment. Errors
            found before a step's transaction leave the database as it was.
    """
    check_crash_env()
    new_plan = resolve_plan(with_defaults(plan, defaults))
    if plan.strategy is not None:
        plan = replace(plan, strategy=new_plan.strategy)  # the same name, not looked up twice
    with transaction(engine) as s:
        get_experiment(s, experiment)  # an unknown name fails before the lock is taken
    with acquire_lock(engine, experiment, stale_after_s=plan.stale_after_s) as lock:
        crash_point("lock:after")
        opened = open_round(engine, experiment, lock, plan, new_plan)
        notes = list(opened.notes)
        if lock.taken_over:
            notes.insert(0, lock.taken_over)
        runner = RoundSteps(engine, lock, backend, opened.round_id, plan, progress, opened.verified,
                            opened.strategy)
        steps = {
            "scoring": lambda: (runner.score(), runner.select()),
            "selected": runner.label,
            "labeled": runner.train,
            "trained": runner.evaluate,
            "evaluated": runner.finish,
        }
        while (status := runner.status()) in steps:
            steps[status]()
        with transaction(engine, read_only=True) as s:
            return round_result(s, opened.round_id, opened.resumed_from, notes)


def run_rounds(
    engine: Engine,
    experiment: str,
    backend: Backend,
    rounds: int,
    plan: RoundPlan = RoundPlan(),
    *,
    defaults: RoundPlan | None = None,
    progress: Progress | None = None,
    on_result: Callable[[RoundResult], None] | None = None,
) -> list[RoundResult]:
    """Up to ``rounds`` calls of :func:`run_round`; stops early at a round not done
    (waiting for labels). ``on_result`` sees each round's result as soon as it is done."""
    results = []
    for _ in range(rounds):
        result = run_round(engine, experiment, backend, plan, defaults=defaults, progress=progress)
        results.append(result)
        if on_result is not None:
            on_result(result)
        if result.status != "done":
            break
    return results
