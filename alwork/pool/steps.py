"""The steps of one round, each leaving it one status further (see :mod:`alwork.pool.rounds`).

Each step reads what it needs in a short transaction, does the slow work (the backend's
scoring, training, evaluation) outside any transaction, and stores its result together
with the next status, re-checking the experiment lock in that same transaction.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np
from sqlalchemy import Engine, delete, exists, func, insert, select
from sqlalchemy.orm import Session

from alwork.acquire.cost import round_budget
from alwork.errors import AlworkError
from alwork.fileio import sha256_file
from alwork.acquire.candidates import candidate_count, draw_candidates
from alwork.pool.labelings import IN_CHUNK, chunks, pending_queries, record_labeling, update_label_counts
from alwork.pool.backend import Backend, checked_evaluation, checked_steps, score_rows
from alwork.crash import crash_point
from alwork.pool.db import transaction
from alwork.pool.label_store import verify_label_files
from alwork.pool.lock import ExperimentLock
from alwork.pool.plan import RoundPlan
from alwork.pool.schema import (
    Experiment,
    Feature,
    Frame,
    FrameResult,
    FrameScore,
    Metric,
    Query,
    Round,
    Score,
    pack_frame_scores,
    utcnow,
)
from alwork.pool.selection import load_candidates, pool_mi_mean, select_by_column_sql
from alwork.pool.store import FRAME_REF_COLUMNS, FrameRef, eval_splits, frame_refs, get_round, verify_checkpoint
from alwork.acquire.ranking import SelectContext, drive_cap
from alwork.acquire.strategies import Strategy, get_strategy

# progress(stage, total) -> advance(n=1, info=""), as for the backend; None draws nothing.
Progress = Callable[[str, int], Callable[..., None]]


def _no_progress(n: int = 1, info: str = "") -> None:
    return None


def _merge_timing(rnd: Round, stage: str, seconds: float) -> None:
    # A new dict: JSON columns notice reassignment, not in-place changes.
    timings = dict(rnd.timings or {})
    timings[stage] = round(float(timings.get(stage, 0.0)) + seconds, 6)
    rnd.timings = timings


class RoundSteps:
    """Runs the steps of one round; each method leaves the round one status further."""

    def __init__(
        self,
        engine: Engine,
        lock: ExperimentLock,
        backend: Backend,
        round_id: int,
        plan: RoundPlan,
        progress: Progress | None = None,
        verified: Mapping[int, Path] | None = None,
        strategy: Strategy | None = None,
    ) -> None:
        self.engine = engine
        self.lock = lock
        self.backend = backend
        self.round_id = round_id
        self.plan = plan
        self.progress = progress
        # Checkpoints verified by this call, by round id: a file is hashed once per call
        # (the lock keeps anyone else from replacing it meanwhile).
        self._verified: dict[int, Path] = dict(verified or {})
        # The round's rule as the plan resolved it; None: looked up by the round's stored
        # name (a round resumed without naming its strategy).
        self._strategy = strategy

    def _advance(self, stage: str, total: int) -> Callable[..., None]:
        return self.progress(stage, total) if self.progress is not None else _no_progress

    def _strategy_of(self, rnd: Round) -> Strategy:
        """The round's strategy, the plan's or looked up once by its stored name (the plan is
        settled before any step runs)."""
        if self._strategy is None:
            self._strategy = get_strategy(rnd.strategy)
        return self._strategy

    def _checkpoint(self, rnd: Round) -> Path:
        """``rnd``'s checkpoint, verified against its stored hash once per call."""
        if rnd.id not in self._verified:
            self._verified[rnd.id] = verify_checkpoint(rnd)
        return self._verified[rnd.id]

    def _round(self, s: Session) -> Round:
        return s.get_one(Round, self.round_id, populate_existing=True)

    def _previous(self, s: Session, rnd: Round) -> Round:
        exp = s.get_one(Experiment, rnd.experiment_id)
        return get_round(s, exp, rnd.round_index - 1)

    def status(self) -> str:
        with transaction(self.engine) as s:
            return self._round(s).status

    # scoring ---------------------------------------------------------------------------

    def _missing(self, rnd: Round, split: str, table: type[Score] | type[Feature], page: int,
                 only: np.ndarray | None = None) -> Iterator[list[FrameRef]]:
        """Frames of ``split`` without a row in ``table`` for this round, ``page`` at a
        time by ascending id (keyset pages: a million-frame pool is never held at once);
        with ``only`` (ascending frame ids), just those frames."""
        after = -1
        while True:
            with transaction(self.engine, read_only=True) as s:
                done = exists().where(table.round_id == rnd.id, table.frame_id == Frame.id)
                where = [Frame.experiment_id == rnd.experiment_id, Frame.split == split, Frame.id > after, ~done]
                if only is not None:
                    part = only[only > after][:IN_CHUNK]
                    if not part.size:
                        return
                    where.append(Frame.id.in_([int(f) for f in part]))
                rows = s.execute(
                    select(*FRAME_REF_COLUMNS).where(*where).order_by(Frame.id).limit(page)
                ).all()
            if not rows:
                if only is None:
                    return
                after = int(part[-1])  # every frame of this part is scored already
                continue
            after = rows[-1].id
            yield [FrameRef.from_row(r) for r in rows]

    def _count_missing(self, rnd: Round, split: str, table: type[Score] | type[Feature],
                       only: np.ndarray | None = None) -> int:
        with transaction(self.engine, read_only=True) as s:
            done = exists().where(table.round_id == rnd.id, table.frame_id == Frame.id)
            where = [Frame.experiment_id == rnd.experiment_id, Frame.split == split, ~done]
            if only is None:
                return s.execute(select(func.count()).where(*where)).scalar_one()
            return sum(
                s.execute(select(func.count()).where(*where, Frame.id.in_([int(f) for f in part]))).scalar_one()
                for part in chunks(only, IN_CHUNK)
            )

    def _candidates(self, rnd: Round) -> np.ndarray | None:
        """The pool frames this round scores (ascending ids), None for all of them
        (:mod:`alwork.acquire.candidates`). The pool does not change while a round scores, so a
        resumed round draws the same subset."""
        n = candidate_count(rnd.strategy_options or {})
        if n == 0:
            return None
        with transaction(self.engine, read_only=True) as s:
            seed = s.get_one(Experiment, rnd.experiment_id).seed
            ids = s.execute(select(Frame.id).where(Frame.experiment_id == rnd.experiment_id,
                                                   Frame.split == "pool")).scalars().all()
        return draw_candidates(ids, n, int(seed), rnd.round_index)

    def score(self) -> None:
        crash_point("score:before")
        with transaction(self.engine) as s:
            rnd = self._round(s)
            checkpoint = self._checkpoint(self._previous(s, rnd))
            strategy = self._strategy_of(rnd)
        page = max(1, int(self.plan.score_chunk))
        only = self._candidates(rnd)
        total = self._count_missing(rnd, "pool", Score, only)
        if strategy.needs_features:
            total += self._count_missing(rnd, "labeled", Feature)
        first = True
        advance = self._advance(f"round {rnd.round_index}: scoring", total)
        pages = self._missing(rnd, "pool", Score, page, only)
        # The stage's time includes fetching each page, not only the backend's work.
        while True:
            t0 = time.perf_counter()
            if (chunk := next(pages, None)) is None:
                break
            df = self.backend.score(checkpoint, chunk)
            rows, feats = score_rows(df, chunk, self.round_id)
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
            _, feats = score_rows(df, chunk, self.round_id)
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
            strategy = self._strategy_of(rnd)
            budget = round_budget(rnd.budget_unit, int(rnd.budget), exp.config)  # type: ignore[arg-type]
            options = dict(rnd.strategy_options or {})
            # The SQL top-k knows nothing of drives: a per-drive cap takes the array path
            # (the same ranking, tested equal without the cap).
            if strategy.column is not None and drive_cap(options) is None:
                chosen = select_by_column_sql(s, rnd.id, strategy.column, budget)
                frame_scores = None
            else:
                cands = load_candidates(s, rnd, strategy)
                ctx = SelectContext(int(exp.seed), rnd.round_index, options)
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
                _store_frame_scores(s, rnd.id, *frame_scores)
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
            init = self._init_checkpoint(s, rnd)
            labeled = frame_refs(s, rnd.experiment_id, "labeled")
            verify_label_files(s, rnd.experiment_id)  # people's labels, as imported
        steps = checked_steps(self.backend.planned_steps(labeled, rnd.round_index, init is not None), self.backend)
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
            rnd.train_steps = steps
            rnd.status = "trained"
            self._verified[rnd.id] = path  # hashed just now
            _merge_timing(rnd, "train", seconds)
            s.flush()
            crash_point("train:inside")
        crash_point("train:after")

    def _init_checkpoint(self, s: Session, rnd: Round) -> Path | None:
        """The checkpoint round ``rnd`` trains from (None: from scratch), by ``rnd.init``."""
        init = rnd.init or ("previous" if rnd.finetune else "scratch")  # a migrated row without init
        if rnd.round_index == 0 or init == "scratch":
            return None
        exp = s.get_one(Experiment, rnd.experiment_id)
        start = get_round(s, exp, 0) if init == "round0" else self._previous(s, rnd)
        return self._checkpoint(start)

    # evaluation ------------------------------------------------------------------------

    def evaluate(self) -> None:
        crash_point("evaluate:before")
        with transaction(self.engine) as s:
            rnd = self._round(s)
            checkpoint = self._checkpoint(rnd)
            done = set(
                s.execute(select(Metric.split).where(Metric.round_id == rnd.id).distinct()).scalars()
            )
            wanted = self.plan.eval_splits
            todo = [sp for sp in eval_splits(s, rnd.experiment_id)
                    if sp not in done and (wanted is None or sp in wanted)]
        first = True
        for split in todo:
            with transaction(self.engine) as s:
                frames = frame_refs(s, rnd.experiment_id, split)
            t0 = time.perf_counter()
            result = checked_evaluation(self.backend.evaluate(checkpoint, split, frames), self.backend)
            seconds = time.perf_counter() - t0
            metrics, per_frame = result
            # An undefined metric (NaN, e.g. AP of a split without vehicles) is left out:
            # status shows it as missing, the same as a metric never computed.
            rows = [
                {"round_id": rnd.id, "split": split, "name": str(name), "value": float(value)}
                for name, value in dict(metrics).items()
                if not math.isnan(float(value))
            ]
            counts = _frame_result_rows(per_frame, rnd.id, frames)
            with transaction(self.engine) as s:
                self.lock.assert_held(s)
                s.execute(delete(Metric).where(Metric.round_id == rnd.id, Metric.split == split))
                if rows:
                    s.execute(insert(Metric.__table__), rows)
                if counts:
                    ids = [f.id for f in frames]
                    s.execute(delete(FrameResult).where(FrameResult.round_id == rnd.id,
                                                        FrameResult.frame_id.in_(ids)))
                    s.execute(insert(FrameResult.__table__), counts)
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


def _frame_result_rows(per_frame: object, round_id: int, frames: list[FrameRef]) -> list[dict]:
    """``frame_results`` rows from a backend's per-frame table (checked: a backend that
    breaks the protocol is a bug, so ValueError)."""
    if per_frame is None:
        return []
    import pandas as pd

    if not isinstance(per_frame, pd.DataFrame):
        raise TypeError(f"Evaluation.per_frame must be a DataFrame, got {type(per_frame).__name__}")
    missing = {"frame_id", "iou", "tp", "fp", "fn"} - set(per_frame.columns)
    if missing:
        raise ValueError(f"Evaluation.per_frame lacks columns {sorted(missing)}")
    known = {f.id for f in frames}
    rows = []
    for r in per_frame.itertuples(index=False):
        if int(r.frame_id) not in known:
            raise ValueError(f"Evaluation.per_frame names frame {r.frame_id}, not one of the split's")
        counts = (int(r.tp), int(r.fp), int(r.fn))
        if min(counts) < 0:
            raise ValueError(f"Evaluation.per_frame: negative count for frame {r.frame_id}")
        rows.append({"round_id": round_id, "frame_id": int(r.frame_id), "iou": float(r.iou),
                     "tp": counts[0], "fp": counts[1], "fn": counts[2]})
    return rows


def _store_frame_scores(s: Session, round_id: int, frame_ids: np.ndarray, values: np.ndarray) -> None:
    """Store ``values [F]`` (float64, NaN kept), the strategy's score of each of the
    round's candidates ``frame_ids [F]``, as the round's one ``frame_scores`` row (two
    little-endian blobs, frame ids ascending: :func:`~alwork.pool.schema.pack_frame_scores`).

    One single-row INSERT on both backends. Every frame score of an array-path selection
    is a function of what the database already stores (heuristic columns, features, seed,
    round) and nobody reads it row by row, while a row per candidate paid an index entry
    and two foreign-key checks per candidate: 1.5 s for 99,000 candidates on PostgreSQL,
    two thirds of it those checks (0.5 s without them; a loaded 2-core machine), in a
    select of 2.0-2.4 s against a goal of well under a second; this one row of
    2 x 784 KB takes about 0.1 s there for 98,000 (most of it PostgreSQL trying to
    compress the blobs), the whole select 0.5 s. The select step calls this in the
    transaction that stores its queries, so a crashed select stored none and its rerun
    stores them once. A row already there is replaced: a schema-3 round migrated while
    still scoring carries the ``scores.score`` its scoring wrote.
    """
    frame_ids_blob, scores_blob = pack_frame_scores(frame_ids, values)
    s.execute(delete(FrameScore).where(FrameScore.round_id == round_id))
    s.execute(insert(FrameScore.__table__).values(round_id=round_id, frame_ids=frame_ids_blob, scores=scores_blob))


def _finite_or_none(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None
