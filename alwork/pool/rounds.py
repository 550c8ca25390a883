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
(``alwork.pool.crash``) kills the process at the step boundaries for tests.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from sqlalchemy import Engine, bindparam, delete, exists, func, insert, select, update
from sqlalchemy.orm import Session

from alwork.errors import AlworkError, ConfigError
from alwork.pool.acquire import pending_queries, record_labeling, update_label_counts
from alwork.pool.backend import Backend, score_rows
from alwork.pool.crash import check_crash_env, crash_point
from alwork.pool.db import transaction
from alwork.pool.lock import DEFAULT_STALE_AFTER_S, ExperimentLock, acquire_lock
from alwork.pool.schema import (
    Acquisition,
    Experiment,
    Feature,
    Frame,
    Metric,
    Query,
    Round,
    Score,
    utcnow,
)
from alwork.pool.selection import load_candidates, pool_mi_mean, select_by_column_sql
from alwork.pool.store import FRAME_REF_COLUMNS, FrameRef, eval_splits, frame_refs, get_experiment
from alwork.pool.strategies import Budget, SelectContext, check_options, get_strategy
from alwork.progress import progress_bar

LabelSource = Literal["oracle", "people"]
INITIAL_STRATEGY = "initial"


@dataclass(frozen=True)
class RoundPlan:
    """How to run the next round. None fields take the stored value when resuming.

    Attributes:
        strategy: a name from ``alwork.pool.strategies.STRATEGIES``.
        budget: frames or boxes to label this round.
        label_source: 'oracle' (the data set's labels) or 'people' (export / import).
        finetune: train from the previous round's checkpoint (else from scratch).
        strategy_options: e.g. ``{"candidate_factor": 3}`` for ``mi_diverse``.
        score_chunk: frames per ``backend.score`` call and per committed transaction.
        stale_after_s: heartbeat age after which the experiment lock may be taken over.
    """

    strategy: str | None = None
    budget: Budget | None = None
    label_source: LabelSource | None = None
    finetune: bool | None = None
    strategy_options: Mapping[str, Any] | None = None
    score_chunk: int = 256
    stale_after_s: float = DEFAULT_STALE_AFTER_S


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


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def verify_checkpoint(rnd: Round) -> Path:
    """The round's checkpoint path, after checking the file is there and unchanged."""
    if not rnd.checkpoint_path or not rnd.checkpoint_sha256:
        raise AlworkError(f"round {rnd.round_index} has no checkpoint stored")
    path = Path(rnd.checkpoint_path)
    if not path.is_file():
        raise AlworkError(f"checkpoint {path} of round {rnd.round_index} is missing")
    digest = sha256_file(path)
    if digest != rnd.checkpoint_sha256:
        raise AlworkError(
            f"checkpoint {path} of round {rnd.round_index} has changed since it was stored "
            f"(sha256 {digest[:12]}... != {rnd.checkpoint_sha256[:12]}...)"
        )
    return path


def latest_round(session: Session, experiment_id: int) -> Round | None:
    return session.execute(
        select(Round)
        .where(Round.experiment_id == experiment_id)
        .order_by(Round.round_index.desc())
        .limit(1)
    ).scalar_one_or_none()


def get_round(session: Session, experiment: Experiment, round_index: int) -> Round:
    rnd = session.execute(
        select(Round).where(Round.experiment_id == experiment.id, Round.round_index == round_index)
    ).scalar_one_or_none()
    if rnd is None:
        last = latest_round(session, experiment.id)
        have = f"rounds 0..{last.round_index}" if last else "no rounds yet"
        raise AlworkError(f"experiment {experiment.name!r} has no round {round_index} ({have})")
    return rnd


def _merge_timing(rnd: Round, stage: str, seconds: float) -> None:
    # A new dict: JSON columns notice reassignment, not in-place changes.
    timings = dict(rnd.timings or {})
    timings[stage] = round(float(timings.get(stage, 0.0)) + seconds, 6)
    rnd.timings = timings


# -- round creation ----------------------------------------------------------------------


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
        raise AlworkError(
            f"a box budget needs each frame's box count, and {unknown} pool frames have none "
            "(labels from people?); use a frame budget (--batch)"
        )
    if budget.amount > boxes:
        raise AlworkError(
            f"a budget of {budget.amount} boxes is larger than the pool ({boxes} boxes in {n} frames)"
        )
    if smallest is not None and smallest > budget.amount:
        raise AlworkError(
            f"a budget of {budget.amount} boxes is smaller than every pool frame (the smallest "
            f"has {smallest} boxes)"
        )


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
        budget_unit=None, budget=None, label_source="oracle", finetune=False,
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


def _with_defaults(plan: RoundPlan, defaults: RoundPlan | None) -> RoundPlan:
    """``plan`` with its None fields taken from ``defaults``."""
    if defaults is None:
        return plan
    filled = {
        f: getattr(defaults, f)
        for f in ("strategy", "budget", "label_source", "finetune", "strategy_options")
        if getattr(plan, f) is None
    }
    return replace(plan, **filled)


def _open_round(
    engine: Engine, experiment: str, lock: ExperimentLock, plan: RoundPlan, new_plan: RoundPlan
) -> tuple[int, str | None, list[str]]:
    """The round to work on (an unfinished one, checked against the explicit ``plan``, or
    a new one made from ``new_plan``): its id, the status an unfinished one was found in
    (None for a new round), and notes for the user."""
    with transaction(engine) as s:
        exp = get_experiment(s, experiment)
        last = latest_round(s, exp.id)
        if last is None:
            rnd = _create_initial_round(s, exp, lock)
            return rnd.id, None, []
        if last.status != "done":
            notes = _reconcile_plan(s, experiment, last, plan)
            lock.set_round(s, last.round_index)
            return last.id, last.status, notes

        if new_plan.strategy is None:
            raise ConfigError("no strategy given for the next round (--strategy)")
        if new_plan.budget is None:
            raise ConfigError("no budget given for the next round (--batch N or --boxes N)")
        strategy = get_strategy(new_plan.strategy)
        options = dict(new_plan.strategy_options or {})
        check_options(strategy, options)
        label_source = new_plan.label_source or "oracle"
        if label_source not in ("oracle", "people"):
            raise ConfigError(f"label source must be 'oracle' or 'people', got {label_source!r}")
        verify_checkpoint(last)
        stats = _pool_stats(s, exp.id)
        _check_budget(experiment, new_plan.budget, stats)
        rnd = Round(
            experiment_id=exp.id, round_index=last.round_index + 1, strategy=strategy.name,
            status="scoring", budget_unit=new_plan.budget.unit, budget=int(new_plan.budget.amount),
            label_source=label_source, finetune=True if new_plan.finetune is None else bool(new_plan.finetune),
            strategy_options=options, pool_size=stats[0], timings={}, started=utcnow(),
            frames_labeled=last.frames_labeled, boxes_labeled=last.boxes_labeled,
        )
        s.add(rnd)
        lock.set_round(s, rnd.round_index)
        s.flush()
        return rnd.id, None, []


def _reconcile_plan(s: Session, experiment: str, rnd: Round, plan: RoundPlan) -> list[str]:
    """Resuming ``rnd`` under ``plan``; returns notes on what changed.

    The strategy and budget must match the stored ones, except while scoring, when nothing
    depends on them yet and the round switches to the plan's (the way out of a round
    whose strategy needs a score the model cannot give). The label source may change
    until frames are labeled, fine-tuning until the round is trained; later they are
    kept as stored, with a note. (A round awaiting people's labels that switches to the
    oracle goes back to 'selected': the oracle labels the queries still pending.)
    """
    if rnd.round_index == 0:
        return []  # round 0 has no strategy; the plan is for the round after it
    notes: list[str] = []
    stored_budget = Budget(rnd.budget_unit, int(rnd.budget or 0))  # type: ignore[arg-type]
    strategy_changes = plan.strategy is not None and plan.strategy != rnd.strategy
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
        strategy = get_strategy(plan.strategy or rnd.strategy)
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
        score_col = Score.__table__.c[strategy.column] if strategy.column else None
        s.execute(update(Score.__table__).where(Score.round_id == rnd.id).values(score=score_col))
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
    if plan.finetune is not None and bool(plan.finetune) != rnd.finetune:
        if rnd.status in ("scoring", "selected", "awaiting_labels", "labeled"):
            rnd.finetune = bool(plan.finetune)
        else:
            notes.append(f"round {rnd.round_index} is already trained; the fine-tune setting is kept")
    return notes


# -- the steps ---------------------------------------------------------------------------


class _Runner:
    """Runs the steps of one round; each method leaves the round one status further."""

    def __init__(self, engine: Engine, lock: ExperimentLock, backend: Backend, round_id: int, plan: RoundPlan):
        self.engine = engine
        self.lock = lock
        self.backend = backend
        self.round_id = round_id
        self.plan = plan

    def _round(self, s: Session) -> Round:
        return s.get_one(Round, self.round_id, populate_existing=True)

    def _previous(self, s: Session, rnd: Round) -> Round:
        exp = s.get_one(Experiment, rnd.experiment_id)
        return get_round(s, exp, rnd.round_index - 1)

    def status(self) -> str:
        with transaction(self.engine) as s:
            return self._round(s).status

    # scoring ---------------------------------------------------------------------------

    def _missing(self, rnd: Round, split: str, table: type[Score] | type[Feature], page: int) -> Iterator[list[FrameRef]]:
        """Frames of ``split`` without a row in ``table`` for this round, ``page`` at a
        time by ascending id (keyset pages: a million-frame pool is never held at once)."""
        after = -1
        while True:
            with transaction(self.engine, read_only=True) as s:
                done = exists().where(table.round_id == rnd.id, table.frame_id == Frame.id)
                rows = s.execute(
                    select(*FRAME_REF_COLUMNS)
                    .where(Frame.experiment_id == rnd.experiment_id, Frame.split == split,
                           Frame.id > after, ~done)
                    .order_by(Frame.id)
                    .limit(page)
                ).all()
            if not rows:
                return
            after = rows[-1].id
            yield [FrameRef.from_row(r) for r in rows]

    def _count_missing(self, rnd: Round, split: str, table: type[Score] | type[Feature]) -> int:
        with transaction(self.engine, read_only=True) as s:
            done = exists().where(table.round_id == rnd.id, table.frame_id == Frame.id)
            return s.execute(
                select(func.count()).where(
                    Frame.experiment_id == rnd.experiment_id, Frame.split == split, ~done
                )
            ).scalar_one()

    def score(self) -> None:
        crash_point("score:before")
        with transaction(self.engine) as s:
            rnd = self._round(s)
            checkpoint = verify_checkpoint(self._previous(s, rnd))
            strategy = get_strategy(rnd.strategy)
        page = max(1, int(self.plan.score_chunk))
        total = self._count_missing(rnd, "pool", Score)
        if strategy.needs_features:
            total += self._count_missing(rnd, "labeled", Feature)
        first = True
        with progress_bar(total, f"round {rnd.round_index}: scoring") as advance:
            pages = self._missing(rnd, "pool", Score, page)
            # The stage's time includes fetching each page, not only the backend's work.
            while True:
                t0 = time.perf_counter()
                if (chunk := next(pages, None)) is None:
                    break
                df = self.backend.score(checkpoint, chunk)
                rows, feats = score_rows(df, chunk, self.round_id, strategy.column)
                with transaction(self.engine) as s:
                    self.lock.assert_held(s)
                    s.execute(insert(Score.__table__), rows)
                    if feats:
                        s.execute(insert(Feature.__table__), feats)
                    _merge_timing(self._round(s), "score", time.perf_counter() - t0)
                    s.flush()
                    if first:
                        crash_point("score:inside")
                if first:
                    crash_point("score:chunk")
                    first = False
                advance(len(chunk))
            if not strategy.needs_features:
                return
            # Of labeled frames only the features are kept: they are the k-center's
            # initial centres; their uncertainty scores are of no use.
            pages = self._missing(rnd, "labeled", Feature, page)
            while True:
                t0 = time.perf_counter()
                if (chunk := next(pages, None)) is None:
                    break
                df = self.backend.score(checkpoint, chunk)
                _, feats = score_rows(df, chunk, self.round_id, None)
                if len(feats) != len(chunk):
                    raise AlworkError(
                        f"strategy {strategy.name!r} needs features of every labeled frame, "
                        "and the model returned none for some"
                    )
                with transaction(self.engine) as s:
                    self.lock.assert_held(s)
                    s.execute(insert(Feature.__table__), feats)
                    _merge_timing(self._round(s), "score", time.perf_counter() - t0)
                advance(len(chunk))

    # selection -------------------------------------------------------------------------

    def select(self) -> None:
        crash_point("select:before")
        t0 = time.perf_counter()
        with transaction(self.engine) as s:
            rnd = self._round(s)
            exp = s.get_one(Experiment, rnd.experiment_id)
            strategy = get_strategy(rnd.strategy)
            budget = Budget(rnd.budget_unit, int(rnd.budget))  # type: ignore[arg-type]
            if strategy.column is not None:
                chosen = select_by_column_sql(s, rnd.id, strategy.column, budget)
                frame_scores = None
            else:
                cands = load_candidates(s, rnd, strategy)
                ctx = SelectContext(int(exp.seed), rnd.round_index, dict(rnd.strategy_options or {}))
                sel = strategy.select(cands, budget, ctx)
                chosen = [(int(f), float(v)) for f, v in zip(sel.frame_id, sel.score)]
                frame_scores = (cands.frame_id, sel.frame_score)
        if not chosen:
            raise AlworkError(
                f"round {rnd.round_index}: strategy {strategy.name!r} found no frame within a "
                f"budget of {budget}"
            )
        with transaction(self.engine) as s:
            self.lock.assert_held(s)
            rnd = self._round(s)
            if frame_scores is not None:
                s.execute(
                    update(Score.__table__)
                    .where(Score.round_id == bindparam("b_round"), Score.frame_id == bindparam("b_frame"))
                    .values(score=bindparam("b_score")),
                    [
                        {"b_round": rnd.id, "b_frame": int(f), "b_score": _finite_or_none(v)}
                        for f, v in zip(*frame_scores)
                    ],
                )
            s.execute(
                insert(Query.__table__),
                [
                    {"round_id": rnd.id, "frame_id": f, "rank": i + 1, "score": _finite_or_none(v)}
                    for i, (f, v) in enumerate(chosen)
                ],
            )
            rnd.pool_mi_mean = pool_mi_mean(s, rnd.id)
            rnd.status = "selected"
            _merge_timing(rnd, "select", time.perf_counter() - t0)
            s.flush()
            crash_point("select:inside")
        crash_point("select:after")

    # labeling --------------------------------------------------------------------------

    def label(self) -> None:
        crash_point("label:before")
        t0 = time.perf_counter()
        with transaction(self.engine) as s:
            self.lock.assert_held(s)
            rnd = self._round(s)
            if rnd.label_source == "people":
                rnd.status = "awaiting_labels"
            else:
                pending = pending_queries(s, rnd.id)
                if pending:
                    record_labeling(s, rnd, pending)
                update_label_counts(s, rnd)
                rnd.status = "labeled"
            _merge_timing(rnd, "label", time.perf_counter() - t0)
            s.flush()
            crash_point("label:inside")
        crash_point("label:after")

    # training --------------------------------------------------------------------------

    def train(self) -> None:
        crash_point("train:before")
        with transaction(self.engine) as s:
            rnd = self._round(s)
            init = None
            if rnd.round_index > 0 and rnd.finetune:
                init = verify_checkpoint(self._previous(s, rnd))
            labeled = frame_refs(s, rnd.experiment_id, "labeled")
        t0 = time.perf_counter()
        path = self.backend.train(labeled, init, rnd.round_index)
        seconds = time.perf_counter() - t0
        path = Path(path).absolute()
        if not path.is_file():
            raise AlworkError(f"training round {rnd.round_index} returned {path}, which is not a file")
        digest = sha256_file(path)
        with transaction(self.engine) as s:
            self.lock.assert_held(s)
            rnd = self._round(s)
            rnd.checkpoint_path = str(path)
            rnd.checkpoint_sha256 = digest
            rnd.status = "trained"
            _merge_timing(rnd, "train", seconds)
            s.flush()
            crash_point("train:inside")
        crash_point("train:after")

    # evaluation ------------------------------------------------------------------------

    def evaluate(self) -> None:
        crash_point("evaluate:before")
        with transaction(self.engine) as s:
            rnd = self._round(s)
            checkpoint = verify_checkpoint(rnd)
            done = set(
                s.execute(select(Metric.split).where(Metric.round_id == rnd.id).distinct()).scalars()
            )
            todo = [sp for sp in eval_splits(s, rnd.experiment_id) if sp not in done]
        first = True
        for split in todo:
            with transaction(self.engine) as s:
                frames = frame_refs(s, rnd.experiment_id, split)
            t0 = time.perf_counter()
            metrics = self.backend.evaluate(checkpoint, split, frames)
            seconds = time.perf_counter() - t0
            # An undefined metric (NaN, e.g. AP of a split without vehicles) is left out:
            # status shows it as missing, the same as a metric never computed.
            rows = [
                {"round_id": rnd.id, "split": split, "name": str(name), "value": float(value)}
                for name, value in dict(metrics).items()
                if not math.isnan(float(value))
            ]
            with transaction(self.engine) as s:
                self.lock.assert_held(s)
                s.execute(delete(Metric).where(Metric.round_id == rnd.id, Metric.split == split))
                if rows:
                    s.execute(insert(Metric.__table__), rows)
                _merge_timing(self._round(s), "evaluate", seconds)
                s.flush()
                if first:
                    crash_point("evaluate:inside")
            if first:
                crash_point("evaluate:split")
                first = False
        with transaction(self.engine) as s:
            self.lock.assert_held(s)
            self._round(s).status = "evaluated"
        crash_point("evaluate:after")

    def finish(self) -> None:
        crash_point("done:before")
        with transaction(self.engine) as s:
            self.lock.assert_held(s)
            rnd = self._round(s)
            rnd.finished = utcnow()
            rnd.status = "done"
            s.flush()
            crash_point("done:inside")
        crash_point("done:after")


def _finite_or_none(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


# -- entry points ------------------------------------------------------------------------


def round_result(engine: Engine, round_id: int, resumed_from: str | None, notes: list[str]) -> RoundResult:
    with transaction(engine) as s:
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
        return RoundResult(
            experiment=exp.name,
            round_index=rnd.round_index,
            strategy=rnd.strategy,
            status=rnd.status,
            resumed_from=resumed_from,
            budget=Budget(rnd.budget_unit, int(rnd.budget)) if rnd.budget_unit else None,  # type: ignore[arg-type]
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
        )


def run_round(
    engine: Engine,
    experiment: str,
    backend: Backend,
    plan: RoundPlan = RoundPlan(),
    *,
    defaults: RoundPlan | None = None,
) -> RoundResult:
    """Move ``experiment`` forward by one round: finish an interrupted one, or run the next.

    With no rounds yet this is round 0 (train and evaluate on the initial labeled set).
    A round whose labels come from people stops in ``awaiting_labels``; once
    :func:`alwork.pool.labels.import_labels` has all its labels, the next call trains,
    evaluates and finishes it.

    Args:
        plan: what the user asked for explicitly (None fields: not asked). An interrupted
            round is finished with its stored settings, checked against these.
        defaults: the config's settings, filling the None fields of ``plan`` for a new
            round only; so a rerun after a crash, with no flags, finishes the round as it
            was started even if the config's defaults differ.

    Raises:
        AlworkError: unknown experiment or strategy, a budget the pool cannot meet, an
            exhausted pool, a missing or altered checkpoint, a busy experiment. Errors
            found before a step's transaction leave the database as it was.
    """
    check_crash_env()
    new_plan = _with_defaults(plan, defaults)
    if new_plan.strategy is not None:
        check_options(get_strategy(new_plan.strategy), dict(new_plan.strategy_options or {}))
    with transaction(engine) as s:
        get_experiment(s, experiment)  # an unknown name fails before the lock is taken
    with acquire_lock(engine, experiment, stale_after_s=plan.stale_after_s) as lock:
        crash_point("lock:after")
        round_id, resumed_from, notes = _open_round(engine, experiment, lock, plan, new_plan)
        if lock.taken_over:
            notes.insert(0, lock.taken_over)
        runner = _Runner(engine, lock, backend, round_id, plan)
        steps = {
            "scoring": lambda: (runner.score(), runner.select()),
            "selected": runner.label,
            "labeled": runner.train,
            "trained": runner.evaluate,
            "evaluated": runner.finish,
        }
        while (status := runner.status()) in steps:
            steps[status]()
        return round_result(engine, round_id, resumed_from, notes)


def run_rounds(
    engine: Engine,
    experiment: str,
    backend: Backend,
    rounds: int,
    plan: RoundPlan = RoundPlan(),
    *,
    defaults: RoundPlan | None = None,
) -> list[RoundResult]:
    """Up to ``rounds`` calls of :func:`run_round`; stops early at a round not done
    (waiting for labels)."""
    results = []
    for _ in range(rounds):
        result = run_round(engine, experiment, backend, plan, defaults=defaults)
        results.append(result)
        if result.status != "done":
            break
    return results
