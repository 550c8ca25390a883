"""A study read back from the pool database: its experiments, rounds, metrics and picks.

A study is the set of experiments named ``<study>-<strategy>-s<seed>``, with the
full-pool reference ``<study>-full-s<seed>`` (every pool frame labeled in round 1) as the
ceiling. These are the only database reads of the report; each takes the caller's
``Session``, so that a report opens one read-only transaction
(``alwork.pool.db.transaction(engine, read_only=True)``) and every table of it reads the
same snapshot, even while a study is committing rounds. Everything after them
(:mod:`alwork.study.budget`, :mod:`alwork.study.picks`, :mod:`alwork.study.figures`) is
pure functions of the tables returned here.

Counting conventions (the same in every table and figure):

- **Labels are counted as acquired pool frames and their boxes**: frames labeled by
  rounds >= 1. The initial highway set (round 0) is the same for every strategy of a
  seed and costs nothing the strategies compete over, so it is left out of
  ``acquired_frames`` / ``acquired_boxes`` (``labeled_frames`` / ``labeled_boxes``
  keep the whole labeled set, initial set included). Round 0 sits at 0 acquired frames.
- **Boxes** are a frame's ``n_boxes`` (every labeled object but DontCare), falling back
  to the count stored with the acquisition where the frame's is unknown.
- **The budget axis** (:func:`budget_axis`) is the x of the AUBC and of the planner:
  ``acquired_frames`` for a study whose rounds are budgeted in frames,
  ``acquired_boxes`` for one budgeted in boxes (``[al] batch_boxes > 0``, CRB's
  protocol), ``acquired_hours`` for one budgeted in hours of annotation: a strategy is
  judged on the unit its rounds were charged in.
- **Hours** are what labeling the acquired frames from nothing costs by each
  experiment's stored ``[cost]`` (:class:`alwork.acquire.cost.CostSettings`):
  ``(acquired_frames * seconds_per_frame + acquired_boxes * seconds_per_box) / 3600``.
"""

from __future__ import annotations

import re
from typing import Any, Literal, get_args

import numpy as np
import pandas as pd
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from alwork.acquire.cost import stored_cost
from alwork.errors import AlworkError
from alwork.pool.schema import Acquisition, Experiment, Frame, Metric, Round
from alwork.pool.store import json_value
from alwork.study.roles import FULL

BASELINE = "random"
TARGET_METRIC = "test_urban f1@0.5"
URBAN_SPLIT = "test_urban"
HIGHWAY_SPLIT = "test_highway"

# The stored metric names (alwork.eval.run.HEADLINE_METRICS, spelled out so that a report
# never imports the evaluator and torch; a test checks they agree), in the order columns
# and panels show them; any other stored metric follows, sorted.
METRIC_ORDER = ("f1@0.5", "f1@0.7", "ap", "ap@0.7", "f1_bev@0.5", "ap_bev@0.7")

BudgetAxis = Literal["acquired_frames", "acquired_boxes", "acquired_hours"]
# The rounds table's column of each stored budget unit (rounds.budget_unit).
AXIS_OF_UNIT: dict[str, BudgetAxis] = {"frames": "acquired_frames", "boxes": "acquired_boxes",
                                       "seconds": "acquired_hours"}

BASE_COLUMNS = [
    "study", "experiment", "strategy", "seed", "round", "round_strategy", "status",
    "budget_unit", "budget", "labeled_frames", "labeled_boxes", "acquired_frames",
    "acquired_boxes", "acquired_hours", "urban_frames_labeled", "pool_mi_mean", "init", "train_steps",
]  # fmt: skip


def _name_pattern(study: str) -> re.Pattern[str]:
    # The strategy token has no '-' (strategy names use '_'), so study 'a' never picks
    # up the experiments of a study 'a-b' ('a-b-mi-s0' leaves 'b-mi-s0', two tokens).
    return re.compile(rf"^{re.escape(study)}-(?P<strategy>[^-]+)-s(?P<seed>\d+)$")


def stored_config_of(exp: Experiment) -> dict[str, Any]:
    """The resolved config stored with an experiment, as a dict."""
    config = json_value(exp.config)
    return config if isinstance(config, dict) else {}


def study_experiments(s: Session, study: str) -> pd.DataFrame:
    """The study's experiments: ``experiment_id, experiment, strategy, seed``.

    Strategy and seed come from the stored config (``config['al']['strategy']``,
    ``config['seed']``), falling back to the name; the reference is strategy ``'full'``
    whether its config or its name says so.

    Raises:
        AlworkError: no experiment is named ``<study>-<strategy>-s<seed>``; the message
            lists the studies the database does hold.
    """
    pattern = _name_pattern(study)
    experiments = s.execute(select(Experiment).order_by(Experiment.id)).scalars().all()
    rows = []
    for exp in experiments:
        m = pattern.match(exp.name)
        if m is None:
            continue
        config = stored_config_of(exp)
        al = config.get("al") if isinstance(config.get("al"), dict) else {}
        strategy = str(al.get("strategy") or m["strategy"])
        if strategy == FULL or m["strategy"] == FULL:
            strategy = FULL
        seed = config.get("seed", exp.seed)
        rows.append((exp.id, exp.name, strategy, int(seed)))
    names = [e.name for e in experiments]
    if not rows:
        studies = sorted({m[1] for n in names if (m := re.match(r"^(.+)-[^-]+-s\d+$", n))})
        known = ", ".join(studies) if studies else "none"
        raise AlworkError(
            f"no experiments of study {study!r} (named {study}-<strategy>-s<seed>) in the "
            f"database (studies there: {known})"
        )
    return pd.DataFrame(rows, columns=["experiment_id", "experiment", "strategy", "seed"])


def strategy_key(name: str) -> tuple[int, str]:
    # Random first (everything is compared with it), the reference last.
    return (0 if name == BASELINE else 2 if name == FULL else 1, name)


def strategies_in(table: pd.DataFrame) -> list[str]:
    """The table's strategies in display order: random, the others by name, full."""
    return sorted(table["strategy"].unique(), key=strategy_key)


def _metric_key(column: str) -> tuple[str, int, str]:
    split, _, name = column.partition(" ")
    rank = METRIC_ORDER.index(name) if name in METRIC_ORDER else len(METRIC_ORDER)
    return (split, rank, name)


def metric_columns(table: pd.DataFrame) -> list[str]:
    """The ``'<split> <metric>'`` columns of a rounds table."""
    return [c for c in table.columns if c not in BASE_COLUMNS]


def rounds_table(s: Session, study: str, exps: pd.DataFrame | None = None) -> pd.DataFrame:
    """Every round of every experiment of ``study``, one row each.

    ``exps`` (rows of :func:`study_experiments`) takes those experiments instead of the
    study's: one experiment's page reads its rounds through the same table.

    Columns: :data:`BASE_COLUMNS` (``labeled_*`` the whole labeled set after the round,
    ``acquired_*`` the pool frames labeled by rounds 1..r and their boxes,
    ``urban_frames_labeled`` the labeled frames of domain 'urban', ``round_strategy``
    'initial' for round 0) and then every stored metric as ``'<split> <metric>'``
    (NaN where a round has not been evaluated yet). Rows are ordered by strategy
    (random first, full last), seed and round.
    """
    exps = study_experiments(s, study) if exps is None else exps
    rounds, acquired, costs, metrics = _round_rows(s, [int(i) for i in exps["experiment_id"]])
    table = pd.DataFrame(
        rounds,
        columns=["round_id", "experiment_id", "round", "round_strategy", "status",
                 "budget_unit", "budget", "pool_mi_mean", "init", "train_steps"],
    )
    table = exps.merge(table, on="experiment_id", how="inner")
    table["study"] = study
    table = _with_labels(table, acquired, costs)
    table, metric_cols = _with_metrics(table, metrics)
    table["_order"] = table["strategy"].map(strategy_key)
    table = table.sort_values(["_order", "seed", "experiment", "round"]).reset_index(drop=True)
    table["budget"] = table["budget"].astype("Int64")
    table["train_steps"] = table["train_steps"].astype("Int64")
    return table[BASE_COLUMNS + metric_cols]


def _round_rows(s: Session, ids: list[int]) -> tuple[list, list, dict[int, Any], list]:
    """What :func:`rounds_table` reads of experiments ``ids``: their rounds, the frames
    (and boxes) each round acquired per domain, each experiment's labelling cost and every
    stored metric."""
    rounds = s.execute(
        select(
            Round.id, Round.experiment_id, Round.round_index, Round.strategy, Round.status,
            Round.budget_unit, Round.budget, Round.pool_mi_mean, Round.init, Round.train_steps,
        ).where(Round.experiment_id.in_(ids))
    ).all()
    boxes = func.coalesce(Frame.n_boxes, Acquisition.n_boxes, 0)
    acquired = s.execute(
        select(
            Acquisition.experiment_id, Round.round_index, Frame.domain,
            func.count(), func.sum(boxes),
        )
        .join(Round, Round.id == Acquisition.round_id)
        .join(Frame, Frame.id == Acquisition.frame_id)
        .where(Acquisition.experiment_id.in_(ids))
        .group_by(Acquisition.experiment_id, Round.round_index, Frame.domain)
    ).all()
    costs = {i: stored_cost(c) for i, c in s.execute(
        select(Experiment.id, Experiment.config).where(Experiment.id.in_(ids)))}
    metrics = s.execute(
        select(Metric.round_id, Metric.split, Metric.name, Metric.value)
        .join(Round, Round.id == Metric.round_id)
        .where(Round.experiment_id.in_(ids))
    ).all()
    return rounds, acquired, costs, metrics


def _with_labels(table: pd.DataFrame, acquired: list, costs: dict[int, Any]) -> pd.DataFrame:
    """``table`` (one row per round) with the labels per round, then their running sums
    over the experiment's rounds (``labeled_*``, ``acquired_*``, ``urban_frames_labeled``)
    and the acquired labels priced in hours by each experiment's cost."""
    acq = pd.DataFrame(acquired, columns=["experiment_id", "round", "domain", "frames", "boxes"])
    acq["urban"] = np.where(acq["domain"] == "urban", acq["frames"], 0)
    per_round = acq.groupby(["experiment_id", "round"], as_index=False)[["frames", "boxes", "urban"]].sum()
    table = table.merge(per_round, on=["experiment_id", "round"], how="left")
    for col in ("frames", "boxes", "urban"):
        table[col] = table[col].fillna(0).astype(np.int64)
    table = table.sort_values(["experiment_id", "round"]).reset_index(drop=True)
    later = table["round"] >= 1
    grouped = table.assign(
        acq_frames=np.where(later, table["frames"], 0), acq_boxes=np.where(later, table["boxes"], 0)
    ).groupby("experiment_id")
    table["labeled_frames"] = grouped["frames"].cumsum()
    table["labeled_boxes"] = grouped["boxes"].cumsum()
    table["acquired_frames"] = grouped["acq_frames"].cumsum()
    table["acquired_boxes"] = grouped["acq_boxes"].cumsum()
    table["urban_frames_labeled"] = grouped["urban"].cumsum()
    per_frame = table["experiment_id"].map(lambda i: costs[i].seconds_per_frame)
    per_box = table["experiment_id"].map(lambda i: costs[i].seconds_per_box)
    table["acquired_hours"] = (table["acquired_frames"] * per_frame + table["acquired_boxes"] * per_box) / 3600.0
    return table


def _with_metrics(table: pd.DataFrame, metrics: list) -> tuple[pd.DataFrame, list[str]]:
    """``table`` with every stored metric as a ``'<split> <metric>'`` column (NaN where a
    round has none), and those columns in :func:`_metric_key` order."""
    m = pd.DataFrame(metrics, columns=["round_id", "split", "name", "value"])
    if not len(m):
        return table, []
    m["column"] = m["split"] + " " + m["name"]
    wide = m.pivot_table(index="round_id", columns="column", values="value", aggfunc="first")
    wide = wide.reindex(columns=sorted(wide.columns, key=_metric_key))
    table = table.merge(wide, left_on="round_id", right_index=True, how="left")
    return table, list(wide.columns)


def budget_axis(table: pd.DataFrame) -> BudgetAxis:
    """The study's budget axis: the rounds-table column its AUBC and plan are taken over.

    Decided by the ``budget_unit`` of its AL rounds (round >= 1 of every strategy but the
    full-pool reference, whose one round labels the whole pool and is stored as a frame
    budget whatever the study's unit; round 0 has no budget). Rounds without a stored
    unit say nothing and are skipped.

    Args:
        table: a :func:`rounds_table` (``strategy, round, budget_unit`` are read). A table
            without ``budget_unit`` (built by hand, only the columns a caller reads) is
            on frames, the axis of every study before box budgets.

    Returns:
        ``'acquired_boxes'`` when every AL round is budgeted in boxes,
        ``'acquired_frames'`` when every one is in frames or none has run yet.

    Raises:
        AlworkError: the AL rounds mix frame and box budgets (or store an unknown unit):
            an area over a mixed axis compares nothing, so no axis is guessed.
    """
    if "budget_unit" not in table.columns:
        return "acquired_frames"
    al = table[(table["round"] >= 1) & (table["strategy"] != FULL) & table["budget_unit"].notna()]
    units = sorted(set(al["budget_unit"].astype(str)))
    unknown = [u for u in units if u not in AXIS_OF_UNIT]
    if unknown:
        raise AlworkError(f"AL rounds with budget unit {', '.join(map(repr, unknown))}: "
                          f"expected one of {', '.join(map(repr, AXIS_OF_UNIT))}")
    if len(units) > 1:
        parts = []
        for unit in units:
            own = al[al["budget_unit"] == unit]
            strategies = ", ".join(sorted(own["strategy"].unique(), key=strategy_key))
            parts.append(f"{len(own)} in {unit} ({strategies})")
        raise AlworkError(
            f"the study's AL rounds mix budget units: {' and '.join(parts)}; AUBC and the "
            "label plan need one budget axis (run the frame and the box budgets as separate studies)"
        )
    return AXIS_OF_UNIT[units[0]] if units else "acquired_frames"


def axis_unit(axis: BudgetAxis) -> str:
    """The unit of a budget axis in words: ``'frames'``, ``'boxes'`` or ``'hours'``."""
    return check_axis(axis).removeprefix("acquired_")


def check_axis(axis: str) -> BudgetAxis:
    """``axis`` itself, refused unless it is a :data:`BudgetAxis`."""
    if axis not in get_args(BudgetAxis):
        raise AlworkError(f"budget axis must be one of {', '.join(get_args(BudgetAxis))}, got {axis!r}")
    return axis  # type: ignore[return-value]


def frame_counts(
    s: Session, study: str, split: str = URBAN_SPLIT, iou: float = 0.5, axis: BudgetAxis | None = None
) -> pd.DataFrame:
    """Per-frame test counts of every evaluated round (``frame_results``): columns
    ``strategy, seed, round, budget, frame_key, tp, fp, fn, drive`` at 3D IoU ``iou`` on
    ``split`` (``drive``: the test frame's drive id, None for a frame without one), the input of :mod:`alwork.study.paired` (empty where rounds stored none:
    rounds migrated without per-frame results).

    ``budget`` is the round's acquired frames or acquired boxes, the column ``axis`` of
    the rounds table (default :func:`budget_axis` of the study, which refuses a study
    mixing the two)."""
    from alwork.pool.schema import FrameResult

    exps = study_experiments(s, study)
    ids = [int(i) for i in exps["experiment_id"]]
    rows = s.execute(
        select(Round.experiment_id, Round.round_index, Frame.key, FrameResult.tp, FrameResult.fp,
               FrameResult.fn, Frame.drive_id)
        .join(Round, Round.id == FrameResult.round_id)
        .join(Frame, Frame.id == FrameResult.frame_id)
        .where(Round.experiment_id.in_(ids), Frame.split == split, FrameResult.iou == iou)
    ).all()
    counts = pd.DataFrame(rows, columns=["experiment_id", "round", "frame_key", "tp", "fp", "fn", "drive"])
    counts = exps.merge(counts, on="experiment_id", how="inner")
    table = rounds_table(s, study)
    axis = budget_axis(table) if axis is None else check_axis(axis)
    acquired = table[["experiment", "round", axis]].rename(columns={axis: "budget"})
    counts = counts.merge(acquired, on=["experiment", "round"], how="left")
    columns = ["strategy", "seed", "round", "budget", "frame_key", "tp", "fp", "fn", "drive"]
    return counts[columns].sort_values(columns[:5], key=None).reset_index(drop=True)


def acquired_frames(
    s: Session, study: str, include_initial: bool = False, exps: pd.DataFrame | None = None
) -> pd.DataFrame:
    """One row per frame a study's rounds acquired: ``experiment, strategy, seed, round,
    frame_key, path, domain, n_boxes, drive_id, scenario`` (round 0's initial set only
    with ``include_initial``). ``drive_id`` is None for a frame without a drive (i.i.d.:
    its own), ``scenario`` None where unknown (KITTI, frames migrated without one).
    ``exps`` as in :func:`rounds_table`."""
    exps = study_experiments(s, study) if exps is None else exps
    ids = [int(i) for i in exps["experiment_id"]]
    q = (
        select(Acquisition.experiment_id, Round.round_index, Frame.key, Frame.path, Frame.domain,
               func.coalesce(Frame.n_boxes, Acquisition.n_boxes), Frame.drive_id, Frame.scenario)
        .join(Round, Round.id == Acquisition.round_id)
        .join(Frame, Frame.id == Acquisition.frame_id)
        .where(Acquisition.experiment_id.in_(ids))
    )
    if not include_initial:
        q = q.where(Round.round_index >= 1)
    rows = s.execute(q.order_by(Acquisition.experiment_id, Round.round_index, Acquisition.rank)).all()
    columns = ["frame_key", "path", "domain", "n_boxes", "drive_id", "scenario"]
    frames = pd.DataFrame(rows, columns=["experiment_id", "round", *columns])
    frames = exps.merge(frames, on="experiment_id", how="inner").drop(columns="experiment_id")
    return frames[["experiment", "strategy", "seed", "round", *columns]]


def stored_config(s: Session, experiment: str) -> dict[str, Any]:
    """The resolved config stored with ``experiment``."""
    exp = s.execute(select(Experiment).where(Experiment.name == experiment)).scalar_one()
    return stored_config_of(exp)


STAGES = ("score", "select", "label", "train", "evaluate")


def stage_seconds(s: Session, study: str) -> pd.DataFrame:
    """Wall time of every round of the study by stage, from ``rounds.timings``.

    One row per (experiment, round): ``experiment, strategy, seed, round`` and one column
    per stage of :data:`STAGES` in seconds (0.0 where the stage did not run, e.g. scoring
    in round 0); stages a backend adds beyond these are summed into ``other``.
    """
    exps = study_experiments(s, study)
    ids = [int(i) for i in exps["experiment_id"]]
    rows = s.execute(
        select(Round.experiment_id, Round.round_index, Round.timings).where(Round.experiment_id.in_(ids))
    ).all()
    records = []
    for experiment_id, index, timings in rows:
        timings = json_value(timings)
        timings = timings if isinstance(timings, dict) else {}
        record: dict[str, Any] = {"experiment_id": experiment_id, "round": index}
        for stage in STAGES:
            record[stage] = float(timings.get(stage, 0.0))
        record["other"] = float(sum(v for k, v in timings.items() if k not in STAGES))
        records.append(record)
    table = pd.DataFrame(records, columns=["experiment_id", "round", *STAGES, "other"])
    table = exps.merge(table, on="experiment_id", how="inner").drop(columns="experiment_id")
    return table.sort_values(["experiment", "round"]).reset_index(drop=True)


def time_summary(seconds: pd.DataFrame) -> pd.DataFrame:
    """Where a study's wall time went: per strategy (display order) the minutes of each
    stage summed over its seeds and rounds, their total, and the total's share of the
    whole study; a last ``all`` row sums the strategies."""
    stages = [*STAGES, "other"]
    rows = []
    for strategy in strategies_in(seconds) if len(seconds) else []:
        own = seconds[seconds["strategy"] == strategy]
        rows.append({"strategy": strategy, **{s: float(own[s].sum()) / 60 for s in stages}})
    out = pd.DataFrame(rows, columns=["strategy", *stages])
    out.loc[len(out)] = {"strategy": "all", **{s: float(out[s].sum()) for s in stages}}
    out["total"] = out[stages].sum(axis=1)
    whole = float(out["total"].iloc[-1])
    out["share"] = out["total"] / whole if whole > 0 else float("nan")
    return out


def experiment_row(s: Session, experiment: str) -> pd.DataFrame:
    """One experiment as a one-row :func:`study_experiments` table (``experiment_id,
    experiment, strategy, seed``), whatever its name: a lone experiment's page and
    tracking read its rounds through :func:`rounds_table` with it.

    Raises:
        AlworkError: no experiment of that name.
    """
    exp = s.execute(select(Experiment).where(Experiment.name == experiment)).scalar_one_or_none()
    if exp is None:
        raise AlworkError(f"no experiment {experiment!r} in the database (alwork init creates one)")
    config, row = stored_config_of(exp), (exp.id, exp.name, exp.seed)
    al = config.get("al") if isinstance(config.get("al"), dict) else {}
    return pd.DataFrame([(row[0], row[1], str(al.get("strategy") or "?"), int(config.get("seed", row[2])))],
                        columns=["experiment_id", "experiment", "strategy", "seed"])
