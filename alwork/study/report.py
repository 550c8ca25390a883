"""A study's outputs, read back from the pool database: tables, figures, the report.

A study is the set of experiments named ``<study>-<strategy>-s<seed>``, with the
full-pool reference ``<study>-full-s<seed>`` (every pool frame labeled in round 1) as the
ceiling. Everything here is computed from the database (and, for the what-was-picked
figure, the simulator's ``sim_gt`` files the frames point at), so ``alwork report STUDY``
regenerates the same files a finished ``alwork study`` wrote.

The pipeline is one database read and pure functions after it:

- :func:`rounds_table`: one row per (experiment, round), every metric on every test split
  as a ``'<split> <metric>'`` column (``'test_urban f1@0.5'``), written as ``rounds.csv``;
- :func:`labels_saved`: the labels each strategy needs to reach 90 % / 95 % of the
  full-pool urban F1 at IoU 0.5, and that as a share of random's (``labels_saved.csv``);
- :func:`curve_summary`, :func:`plot_learning_curves`, :func:`plot_forgetting`,
  :func:`plot_mi_before`, :func:`plot_picks`: the figures;
- :func:`acquired_frames`, :func:`sim_objects`, :func:`picks_table`: what each strategy
  picked (class mix, distance and occlusion of the boxes in its acquired frames);
- :func:`write_report`: all of it, plus ``report.md`` with the config and the versions.

Counting conventions (the same in every table and figure):

- **Labels are counted as acquired pool frames and their boxes**: frames labeled by
  rounds >= 1. The initial highway set (round 0) is the same for every strategy of a
  seed and costs nothing the strategies compete over, so it is left out of
  ``acquired_frames`` / ``acquired_boxes`` (``labeled_frames`` / ``labeled_boxes``
  keep the whole labeled set, initial set included). Round 0 sits at 0 acquired frames.
- **Boxes** are a frame's ``n_boxes`` (every labeled object but DontCare), falling back
  to the count stored with the acquisition where the frame's is unknown.
- **Seeds are aggregated by round index**: a strategy's curve point for round r is the
  mean over seeds of the labels and of the metric after round r; the band spans the
  minimum to the maximum over seeds (with 2 or 3 seeds a standard deviation says little,
  the min-max band shows every seed).
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from sqlalchemy import Engine, func, select

import alwork
from alwork.errors import AlworkError
from alwork.pool.db import transaction
from alwork.pool.schema import Acquisition, Experiment, Frame, Metric, Round
from alwork.study.run import FULL

__all__ = [
    "FULL",
    "TARGET_METRIC",
    "BASE_COLUMNS",
    "LABELS_SAVED_COLUMNS",
    "study_experiments",
    "rounds_table",
    "metric_columns",
    "reference_values",
    "labels_saved",
    "curve_summary",
    "final_table",
    "goal_verdict",
    "acquired_frames",
    "sim_objects",
    "picks_table",
    "plot_learning_curves",
    "plot_forgetting",
    "plot_mi_before",
    "plot_picks",
    "markdown_table",
    "versions",
    "write_report",
]

BASELINE = "random"
TARGET_METRIC = "test_urban f1@0.5"
URBAN_SPLIT = "test_urban"
HIGHWAY_SPLIT = "test_highway"

# Metric names as the backend stores them, in the order columns and panels show them;
# any other stored metric follows, sorted.
METRIC_ORDER = ("f1@0.5", "f1@0.7", "ap", "ap@0.7", "f1_bev@0.5", "ap_bev@0.7")
METRIC_LABELS = {
    "f1@0.5": "F1 @ IoU 0.5",
    "f1@0.7": "F1 @ IoU 0.7",
    "ap": "3D AP (R40) @ IoU 0.5",
    "ap@0.7": "3D AP (R40) @ IoU 0.7",
    "f1_bev@0.5": "BEV F1 @ IoU 0.5",
    "ap_bev@0.7": "BEV AP @ IoU 0.7",
}
CURVE_METRICS = ("f1@0.5", "f1@0.7", "ap")

BASE_COLUMNS = [
    "study", "experiment", "strategy", "seed", "round", "round_strategy", "status",
    "budget_unit", "budget", "labeled_frames", "labeled_boxes", "acquired_frames",
    "acquired_boxes", "urban_frames_labeled", "pool_mi_mean",
]  # fmt: skip

LABELS_SAVED_COLUMNS = [
    "strategy", "fraction", "metric", "reference", "threshold", "seeds", "seeds_reached",
    "frames", "boxes", "frames_at_least", "boxes_at_least", "frames_vs_random",
    "boxes_vs_random", "frames_vs_random_below", "boxes_vs_random_below",
]  # fmt: skip


# The simulator's classes (alwork.sim.classes), spelled out so that a report never
# imports the simulator package (which pulls in torch); a test checks they agree.
LABELED_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
VEHICLE_CLASSES = ("Car", "Van", "Truck")

# Strategies that rank by an uncertainty score: the ones the goal is about.
NOT_UNCERTAINTY = (BASELINE, "coreset", FULL)
GOAL_FRACTION = 0.95
MIN_SEEDS = 3  # fewer seeds than this: a goal verdict is flagged as anecdotal
GOAL_SHARE = 0.5

FIGURE_DPI = 120


# --- reading the study -------------------------------------------------------------------------


def _name_pattern(study: str) -> re.Pattern[str]:
    # The strategy token has no '-' (strategy names use '_'), so study 'a' never picks
    # up the experiments of a study 'a-b' ('a-b-mi-s0' leaves 'b-mi-s0', two tokens).
    return re.compile(rf"^{re.escape(study)}-(?P<strategy>[^-]+)-s(?P<seed>\d+)$")


def _config(exp: Experiment) -> dict[str, Any]:
    config = exp.config
    if isinstance(config, str):  # a backend without a JSON type hands back text
        config = json.loads(config)
    return config if isinstance(config, dict) else {}


def study_experiments(engine: Engine, study: str) -> pd.DataFrame:
    """The study's experiments: ``experiment_id, experiment, strategy, seed``.

    Strategy and seed come from the stored config (``config['al']['strategy']``,
    ``config['seed']``), falling back to the name; the reference is strategy ``'full'``
    whether its config or its name says so.

    Raises:
        AlworkError: no experiment is named ``<study>-<strategy>-s<seed>``; the message
            lists the studies the database does hold.
    """
    pattern = _name_pattern(study)
    with transaction(engine, read_only=True) as s:
        experiments = s.execute(select(Experiment).order_by(Experiment.id)).scalars().all()
        rows = []
        for exp in experiments:
            m = pattern.match(exp.name)
            if m is None:
                continue
            config = _config(exp)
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


def _strategy_key(name: str) -> tuple[int, str]:
    # Random first (everything is compared with it), the reference last.
    return (0 if name == BASELINE else 2 if name == FULL else 1, name)


def strategies_in(table: pd.DataFrame) -> list[str]:
    """The table's strategies in display order: random, the others by name, full."""
    return sorted(table["strategy"].unique(), key=_strategy_key)


def _metric_key(column: str) -> tuple[str, int, str]:
    split, _, name = column.partition(" ")
    rank = METRIC_ORDER.index(name) if name in METRIC_ORDER else len(METRIC_ORDER)
    return (split, rank, name)


def metric_columns(table: pd.DataFrame) -> list[str]:
    """The ``'<split> <metric>'`` columns of a rounds table."""
    return [c for c in table.columns if c not in BASE_COLUMNS]


def rounds_table(engine: Engine, study: str) -> pd.DataFrame:
    """Every round of every experiment of ``study``, one row each.

    Columns: :data:`BASE_COLUMNS` (``labeled_*`` the whole labeled set after the round,
    ``acquired_*`` the pool frames labeled by rounds 1..r and their boxes,
    ``urban_frames_labeled`` the labeled frames of domain 'urban', ``round_strategy``
    'initial' for round 0) and then every stored metric as ``'<split> <metric>'``
    (NaN where a round has not been evaluated yet). Rows are ordered by strategy
    (random first, full last), seed and round.
    """
    exps = study_experiments(engine, study)
    ids = [int(i) for i in exps["experiment_id"]]
    with transaction(engine, read_only=True) as s:
        rounds = s.execute(
            select(
                Round.id, Round.experiment_id, Round.round_index, Round.strategy, Round.status,
                Round.budget_unit, Round.budget, Round.pool_mi_mean,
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
        metrics = s.execute(
            select(Metric.round_id, Metric.split, Metric.name, Metric.value)
            .join(Round, Round.id == Metric.round_id)
            .where(Round.experiment_id.in_(ids))
        ).all()

    table = pd.DataFrame(
        rounds,
        columns=["round_id", "experiment_id", "round", "round_strategy", "status",
                 "budget_unit", "budget", "pool_mi_mean"],
    )
    table = exps.merge(table, on="experiment_id", how="inner")
    table["study"] = study

    # Labels per round, then running sums over the experiment's rounds.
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

    m = pd.DataFrame(metrics, columns=["round_id", "split", "name", "value"])
    metric_cols: list[str] = []
    if len(m):
        m["column"] = m["split"] + " " + m["name"]
        wide = m.pivot_table(index="round_id", columns="column", values="value", aggfunc="first")
        wide = wide.reindex(columns=sorted(wide.columns, key=_metric_key))
        table = table.merge(wide, left_on="round_id", right_index=True, how="left")
        metric_cols = list(wide.columns)

    table["_order"] = table["strategy"].map(_strategy_key)
    table = table.sort_values(["_order", "seed", "experiment", "round"]).reset_index(drop=True)
    table["budget"] = table["budget"].astype("Int64")
    return table[BASE_COLUMNS + metric_cols]


# --- labels saved -----------------------------------------------------------------------------


def _require(table: pd.DataFrame, column: str) -> None:
    if column not in table.columns:
        shown = ", ".join(metric_columns(table)) or "none"
        raise AlworkError(f"the rounds table has no metric {column!r} (it has: {shown})")


def reference_values(table: pd.DataFrame, metric: str = TARGET_METRIC) -> pd.Series:
    """The full-pool reference value of ``metric`` per seed: each full run's value at its
    last round that has the metric (round 1, everything labeled). Empty without one."""
    _require(table, metric)
    full = table[(table["strategy"] == FULL) & table[metric].notna()]
    last = full.sort_values("round").groupby("seed").tail(1)
    return last.set_index("seed")[metric].sort_index()


def _crossing(curve: pd.DataFrame, metric: str, threshold: float) -> tuple[float, float] | None:
    """Acquired ``(frames, boxes)`` where ``curve`` (one run, rounds in order) first reaches
    ``threshold``, linearly interpolated between the round below it and the round at or
    above it; None where no round reaches it."""
    y = curve[metric].to_numpy(dtype=float)
    x = curve["acquired_frames"].to_numpy(dtype=float)
    b = curve["acquired_boxes"].to_numpy(dtype=float)
    hits = np.flatnonzero(y >= threshold)
    if not len(hits):
        return None
    i = int(hits[0])
    if i == 0:
        return float(x[0]), float(b[0])
    # y[i - 1] < threshold <= y[i], so the step is positive and t lies in (0, 1].
    t = (threshold - y[i - 1]) / (y[i] - y[i - 1])
    return float(x[i - 1] + t * (x[i] - x[i - 1])), float(b[i - 1] + t * (b[i] - b[i - 1]))


def labels_saved(
    table: pd.DataFrame,
    target_metric: str = TARGET_METRIC,
    fractions: Sequence[float] = (0.9, 0.95),
    baseline: str = BASELINE,
) -> pd.DataFrame:
    """Labels each strategy needs to reach ``fraction`` x the full-pool ``target_metric``.

    For each run (strategy, seed) the threshold is ``fraction`` times the full-pool
    reference of the same seed (seeds simulate different data, so each run is held to its
    own ceiling; a seed without a full run uses the mean of the others). The run's
    acquired frames and boxes at its first round reaching the threshold are interpolated
    linearly from the round before it (a run already there at round 0 needs 0). A
    strategy's ``frames`` / ``boxes`` are the mean over its seeds, and NaN (not reached)
    unless every seed reached the threshold; ``seeds_reached`` says how many did.

    A run that never reached the threshold needs more than the labels of its last
    evaluated round, so ``frames_at_least`` / ``boxes_at_least`` (the mean over seeds of
    the crossing, or of the last round's labels where there is none) bound the need from
    below; they equal ``frames`` / ``boxes`` when every seed reached it.

    ``*_vs_random`` divide by the baseline's numbers at the same fraction (NaN where
    either is not reached or the baseline needed 0). Where the strategy reached the
    threshold and the baseline did not, ``*_vs_random_below`` is the strategy's need over
    the baseline's lower bound: the true share is smaller than that.

    Returns:
        One row per (strategy, fraction), the reference excluded: ``strategy, fraction,
        metric, reference, threshold, seeds, seeds_reached, frames, boxes,
        frames_at_least, boxes_at_least, frames_vs_random, boxes_vs_random,
        frames_vs_random_below, boxes_vs_random_below``.
    """
    _require(table, target_metric)
    refs = reference_values(table, target_metric)
    fallback = float(refs.mean()) if len(refs) else math.nan
    runs = table[(table["strategy"] != FULL) & table[target_metric].notna()]
    rows = []
    for strategy in strategies_in(runs) if len(runs) else []:
        own = runs[runs["strategy"] == strategy]
        for fraction in fractions:
            refs_used, frames, boxes, least_frames, least_boxes = [], [], [], [], []
            for (_, seed), curve in own.groupby(["experiment", "seed"], sort=True):
                ref = float(refs.get(seed, fallback))
                refs_used.append(ref)
                curve = curve.sort_values("round")
                hit = None if math.isnan(ref) else _crossing(curve, target_metric, fraction * ref)
                if hit is not None:
                    frames.append(hit[0])
                    boxes.append(hit[1])
                last = curve.iloc[-1]
                f_least, b_least = hit if hit is not None else (last["acquired_frames"], last["acquired_boxes"])
                least_frames.append(float(f_least))
                least_boxes.append(float(b_least))
            n = len(refs_used)
            reached = len(frames) == n and n > 0
            reference = float(np.mean(refs_used)) if n else math.nan
            rows.append({
                "strategy": strategy,
                "fraction": float(fraction),
                "metric": target_metric,
                "reference": reference,
                "threshold": fraction * reference,
                "seeds": n,
                "seeds_reached": len(frames),
                "frames": float(np.mean(frames)) if reached else math.nan,
                "boxes": float(np.mean(boxes)) if reached else math.nan,
                # No reference, no threshold: nothing to bound.
                "frames_at_least": float(np.mean(least_frames)) if n and not math.isnan(reference) else math.nan,
                "boxes_at_least": float(np.mean(least_boxes)) if n and not math.isnan(reference) else math.nan,
            })
    out = pd.DataFrame(rows, columns=LABELS_SAVED_COLUMNS[:11])
    base = out[out["strategy"] == baseline].set_index("fraction")

    def baseline_values(column: str) -> pd.Series:
        """The baseline's ``column`` at each row's fraction; NaN where it is 0 or absent."""
        if not len(base):
            return pd.Series(math.nan, index=out.index)
        values = out["fraction"].map(base[column])
        return values.where(values > 0)

    for col in ("frames", "boxes"):
        out[f"{col}_vs_random"] = out[col] / baseline_values(col)
        # Only where the baseline fell short: otherwise the exact share above applies.
        short = baseline_values(col).isna() & out[col].notna()
        out[f"{col}_vs_random_below"] = (out[col] / baseline_values(f"{col}_at_least")).where(short)
    return out[LABELS_SAVED_COLUMNS]


def goal_verdict(saved: pd.DataFrame, fraction: float = GOAL_FRACTION, share: float = GOAL_SHARE) -> str:
    """One sentence on the issue's goal: the best uncertainty strategy reaches ``fraction``
    of the full-pool value with at most ``share`` of the frames random needs.

    Where random never got there, a strategy that did is compared with random's lower
    bound (its labels at the last round): the share is then an upper bound, enough to
    call the goal met when it is at most ``share``, and undecided otherwise. A verdict
    from fewer than :data:`MIN_SEEDS` seeds says that it is not evidence."""
    verdict = _verdict(saved, fraction, share)
    seeds = int(saved["seeds"].min()) if "seeds" in saved and len(saved) else 0
    if verdict.startswith(("Goal met", "Goal missed")) and seeds < MIN_SEEDS:
        verdict += (f" Only {seeds} seed{'s' if seeds != 1 else ''} per strategy: one seed's curve moves by"
                    f" more than strategies differ, so run {MIN_SEEDS} or more before reading this as evidence.")
    return verdict


def _verdict(saved: pd.DataFrame, fraction: float, share: float) -> str:
    at = saved[np.isclose(saved["fraction"], fraction)]
    if not len(at):
        return f"The goal ({fraction:.0%} of the full-pool value) was not evaluated."
    target = f"{fraction:.0%} of the full-pool {at['metric'].iloc[0]}"
    if at["reference"].isna().all():
        return "Goal not measurable: the study has no evaluated full-pool reference run."
    rnd = at[at["strategy"] == BASELINE]
    if not len(rnd):
        return f"Goal not measurable: no {BASELINE!r} runs to compare with."
    random_reached = not rnd["frames"].isna().all()
    cands = at[~at["strategy"].isin(NOT_UNCERTAINTY) & at["frames"].notna()]
    if not len(cands):
        return f"Goal missed: no uncertainty strategy reached {target} within the rounds run."
    column = "frames_vs_random" if random_reached else "frames_vs_random_below"
    cands = cands[cands[column].notna()]
    if not len(cands):
        return f"Goal not measurable: random needed no pool labels to reach {target}."
    best = cands.loc[cands[column].idxmin()]
    ratio = float(best[column])
    head = f"the best uncertainty strategy, {best['strategy']}, reaches {target} with {best['frames']:.1f} acquired frames"
    if random_reached:
        verdict = "met" if ratio <= share else "missed"
        return (f"Goal {verdict}: {head}, {ratio:.0%} of random's "
                f"{float(rnd['frames'].iloc[0]):.1f} (goal: at most {share:.0%}).")
    bound = float(rnd["frames_at_least"].iloc[0])
    if ratio <= share:
        return (f"Goal met: {head}; random did not get there within its rounds (it needs more "
                f"than {bound:.1f}), so that is under {ratio:.0%} of random's need "
                f"(goal: at most {share:.0%}).")
    return (f"Goal undecided: {head}; random did not get there within its rounds (it needs "
            f"more than {bound:.1f}), so the share is under {ratio:.0%}, which does not settle "
            f"the goal of at most {share:.0%} (run more rounds).")


# --- curves -------------------------------------------------------------------------------------


def curve_summary(table: pd.DataFrame, metric: str, x: str = "acquired_frames") -> pd.DataFrame:
    """Mean curve and band of ``metric`` over seeds, per strategy and round.

    Returns ``strategy, round, x, mean, std, min, max, seeds``: ``x`` the mean over
    seeds of column ``x`` after that round, ``std`` with ddof 1 (0 for one seed). Rounds
    without the metric (not evaluated yet) are left out.
    """
    _require(table, metric)
    rows = table[table[metric].notna()]
    if not len(rows):
        return pd.DataFrame(columns=["strategy", "round", "x", "mean", "std", "min", "max", "seeds"])
    g = rows.groupby(["strategy", "round"])
    out = pd.DataFrame({
        "x": g[x].mean(),
        "mean": g[metric].mean(),
        "std": g[metric].std(ddof=1).fillna(0.0),
        "min": g[metric].min(),
        "max": g[metric].max(),
        "seeds": g[metric].count(),
    }).reset_index()
    out["_order"] = out["strategy"].map(_strategy_key)
    return out.sort_values(["_order", "round"]).drop(columns="_order").reset_index(drop=True)


def final_table(table: pd.DataFrame, metrics: Sequence[str] | None = None) -> pd.DataFrame:
    """Per strategy, the last round every one of its seeds has evaluated: that round,
    its mean acquired frames and boxes, and mean and std over seeds of ``metrics``
    (default: the urban and highway F1@0.5, F1@0.7 and AP that exist)."""
    if metrics is None:
        metrics = [f"{split} {m}" for split in (URBAN_SPLIT, HIGHWAY_SPLIT) for m in CURVE_METRICS]
    metrics = [m for m in metrics if m in table.columns]
    evaluated = table[table[metrics].notna().any(axis=1)] if metrics else table.iloc[:0]
    rows = []
    for strategy in strategies_in(evaluated) if len(evaluated) else []:
        own = evaluated[evaluated["strategy"] == strategy]
        last = int(own.groupby("experiment")["round"].max().min())
        at = own[own["round"] == last]
        row: dict[str, Any] = {
            "strategy": strategy, "seeds": at["experiment"].nunique(), "round": last,
            "acquired_frames": float(at["acquired_frames"].mean()),
            "acquired_boxes": float(at["acquired_boxes"].mean()),
        }
        for m in metrics:
            row[m] = float(at[m].mean())
            row[f"{m} std"] = float(at[m].std(ddof=1)) if at[m].count() > 1 else 0.0
        rows.append(row)
    return pd.DataFrame(rows)


# --- what each strategy picked ---------------------------------------------------------------


def acquired_frames(engine: Engine, study: str, include_initial: bool = False) -> pd.DataFrame:
    """One row per frame a study's rounds acquired: ``experiment, strategy, seed, round,
    frame_key, path, domain, n_boxes`` (round 0's initial set only with
    ``include_initial``)."""
    exps = study_experiments(engine, study)
    ids = [int(i) for i in exps["experiment_id"]]
    with transaction(engine, read_only=True) as s:
        q = (
            select(Acquisition.experiment_id, Round.round_index, Frame.key, Frame.path, Frame.domain,
                   func.coalesce(Frame.n_boxes, Acquisition.n_boxes))
            .join(Round, Round.id == Acquisition.round_id)
            .join(Frame, Frame.id == Acquisition.frame_id)
            .where(Acquisition.experiment_id.in_(ids))
        )
        if not include_initial:
            q = q.where(Round.round_index >= 1)
        rows = s.execute(q.order_by(Acquisition.experiment_id, Round.round_index, Acquisition.rank)).all()
    frames = pd.DataFrame(rows, columns=["experiment_id", "round", "frame_key", "path", "domain", "n_boxes"])
    frames = exps.merge(frames, on="experiment_id", how="inner").drop(columns="experiment_id")
    return frames[["experiment", "strategy", "seed", "round", "frame_key", "path", "domain", "n_boxes"]]


def _sim_gt_path(path: str, frame_key: str) -> Path:
    """Where a frame's ``sim_gt`` JSON is: ``path`` is its KITTI split folder (or, in
    older rows, the point cloud ``<split>/velodyne/<id>.bin`` itself)."""
    fid = frame_key.rsplit("/", 1)[-1]
    p = Path(path)
    if p.suffix == ".bin":
        fid, p = p.stem, p.parent.parent
    return p / "sim_gt" / f"{fid}.json"


def sim_objects(frames: pd.DataFrame) -> pd.DataFrame:
    """The simulator's objects of ``frames`` (rows of :func:`acquired_frames`), one row per
    object: the frame's columns but ``path``, then ``name, distance, occlusion,
    num_points, in_fov``. Frames without a readable ``sim_gt`` file (real KITTI data)
    contribute no rows; each file is read once however many runs picked the frame."""
    cache: dict[Path, list[dict[str, Any]] | None] = {}
    keep = [c for c in frames.columns if c != "path"]
    rows: list[dict[str, Any]] = []
    for frame in frames.itertuples(index=False):
        path = _sim_gt_path(frame.path, frame.frame_key)
        if path not in cache:
            try:
                data = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                data = None
            cache[path] = data if isinstance(data, list) else None
        base = {c: getattr(frame, c) for c in keep}
        for obj in cache[path] or ():
            if not isinstance(obj, dict):
                continue
            rows.append({
                **base,
                "name": str(obj.get("name", "")),
                "distance": float(obj.get("distance", math.nan)),
                "occlusion": float(obj.get("occlusion", math.nan)),
                "num_points": obj.get("num_points"),
                "in_fov": obj.get("in_fov"),
            })
    columns = [*keep, "name", "distance", "occlusion", "num_points", "in_fov"]
    return pd.DataFrame(rows, columns=columns)


def _class_order(names: Iterable[str]) -> list[str]:
    present = set(names)
    return [c for c in LABELED_CLASSES if c in present] + sorted(present - set(LABELED_CLASSES))


def picks_table(frames: pd.DataFrame, objects: pd.DataFrame) -> pd.DataFrame:
    """What each strategy acquired, pooled over its seeds.

    Columns: ``strategy, frames, boxes, boxes_per_frame, urban_share`` (from ``frames``,
    the :func:`acquired_frames` rows) and, from the ``sim_gt`` ``objects``: the share of
    each class among the objects, and over vehicle objects the mean distance (m), mean
    occlusion fraction and the share occluded at least half. The 'full' row is the
    whole pool, the mix the strategies choose from.
    """
    classes = _class_order(objects["name"]) if len(objects) else []
    rows = []
    for strategy in strategies_in(frames) if len(frames) else []:
        f = frames[frames["strategy"] == strategy]
        o = objects[objects["strategy"] == strategy] if len(objects) else objects
        n_boxes = pd.to_numeric(f["n_boxes"], errors="coerce")
        row: dict[str, Any] = {
            "strategy": strategy,
            "frames": len(f),
            "boxes": int(n_boxes.sum()),
            "boxes_per_frame": float(n_boxes.mean()) if len(f) else math.nan,
            "urban_share": float((f["domain"] == "urban").mean()) if len(f) else math.nan,
        }
        for c in classes:
            row[f"{c} share"] = float((o["name"] == c).mean()) if len(o) else math.nan
        v = o[o["name"].isin(VEHICLE_CLASSES)] if len(o) else o
        row["vehicle distance mean"] = float(v["distance"].mean()) if len(v) else math.nan
        row["vehicle occlusion mean"] = float(v["occlusion"].mean()) if len(v) else math.nan
        row["vehicles occluded >= 0.5"] = float((v["occlusion"] >= 0.5).mean()) if len(v) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


# --- figures ------------------------------------------------------------------------------------


def _figure(ncols: int, width: float = 4.6, height: float = 3.6) -> tuple[Figure, list[Any]]:
    # A bare Figure on an Agg canvas: no pyplot, so no global figure list to leak into and
    # no display backend to pick.
    fig = Figure(figsize=(width * ncols, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _colors(strategies: Sequence[str]) -> dict[str, Any]:
    """One color per strategy; the reference is black. A registered strategy always gets
    the color of its place in the registry, so it looks the same in every figure and
    every study whichever strategies a figure shows."""
    from matplotlib import colormaps

    from alwork.pool.strategies import STRATEGIES

    cmap = colormaps["tab10"]
    known = list(STRATEGIES)
    unknown = sorted(s for s in strategies if s not in known and s != FULL)
    colors: dict[str, Any] = {
        s: cmap((known.index(s) if s in known else len(known) + unknown.index(s)) % 10)
        for s in strategies if s != FULL
    }
    colors[FULL] = "black"
    return colors


def _label(metric_column: str) -> str:
    split, _, name = metric_column.partition(" ")
    return f"{split.replace('test_', '')} test {METRIC_LABELS.get(name, name)}"


def _ceiling(ax: Any, table: pd.DataFrame, metric: str, x_max_col: str | None = None) -> None:
    refs = reference_values(table, metric)
    if not len(refs):
        return
    label = f"full pool ({len(refs)} seed{'s' if len(refs) != 1 else ''})"
    if x_max_col is not None:
        full = table[(table["strategy"] == FULL) & table[metric].notna()]
        pool = full.groupby("seed")[x_max_col].max().mean()
        label = f"full pool, {pool:.0f} {'frames' if 'frames' in x_max_col else 'boxes'}"
    ax.axhline(float(refs.mean()), color="black", linestyle="--", linewidth=1.2, label=label)


def _plot_mean_band(ax: Any, summary: pd.DataFrame, colors: Mapping[str, Any]) -> None:
    for strategy, s in summary.groupby("strategy", sort=False):
        if strategy == FULL:
            continue
        ax.plot(s["x"], s["mean"], marker="o", markersize=3, color=colors[strategy],
                label=f"{strategy} (n={int(s['seeds'].max())})")
        if (s["seeds"] > 1).any():
            ax.fill_between(s["x"], s["min"], s["max"], color=colors[strategy], alpha=0.18, linewidth=0)


def plot_learning_curves(
    table: pd.DataFrame, x: str = "acquired_frames", metrics: Sequence[str] | None = None,
) -> Figure:
    """One panel per metric (default: urban F1@0.5, F1@0.7, AP), the mean over seeds of each
    strategy against ``x`` with a min-max band, the full-pool value dashed."""
    if metrics is None:
        metrics = [f"{URBAN_SPLIT} {m}" for m in CURVE_METRICS]
    metrics = [m for m in metrics if m in table.columns]
    if not metrics:
        raise AlworkError("no metric columns to plot (no round has been evaluated yet)")
    colors = _colors(strategies_in(table))
    fig, axes = _figure(len(metrics), width=4.6 if len(metrics) > 1 else 6.4)
    unit = "frames" if "frames" in x else "boxes"
    for ax, metric in zip(axes, metrics):
        _plot_mean_band(ax, curve_summary(table, metric, x), colors)
        _ceiling(ax, table, metric, x)
        ax.set_xlabel(f"pool {unit} labeled (initial highway set excluded)")
        ax.set_ylabel(_label(metric))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small", loc="lower right")
    fig.suptitle("Urban learning curves: mean over seeds, band = min-max" if metrics[0].startswith(URBAN_SPLIT)
                 else "Learning curves: mean over seeds, band = min-max")
    return fig


def plot_forgetting(table: pd.DataFrame, metric: str = f"{HIGHWAY_SPLIT} f1@0.5") -> Figure:
    """``metric`` (default the highway test F1@0.5) over rounds per strategy, mean with a
    min-max band; the highway-only model of round 0 dotted, the full-pool run dashed."""
    _require(table, metric)
    colors = _colors(strategies_in(table))
    fig, (ax,) = _figure(1, width=6.0)
    summary = curve_summary(table, metric, x="round")
    _plot_mean_band(ax, summary, colors)
    initial = table[(table["round"] == 0) & table[metric].notna()][metric]
    if len(initial):
        ax.axhline(float(initial.mean()), color="grey", linestyle=":", linewidth=1.2,
                   label="round 0 (highway only)")
    _ceiling(ax, table, metric)
    ax.set_xlabel("round")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel(_label(metric))
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title("Does adapting to urban forget the highway?")
    return fig


def plot_mi_before(mi: pd.DataFrame) -> Figure:
    """Histograms (density, shared bins) of the round-0 model's frame MI per split of
    ``mi`` (``split, mi`` and optionally ``tv``): the highway test set against the urban
    pool, the domain shift the epistemic score should see."""
    scores = [c for c in ("mi", "tv") if c in mi.columns and mi[c].notna().any()]
    if not scores:
        raise AlworkError("mi_before has no mi values")
    fig, axes = _figure(len(scores))
    splits = sorted(mi["split"].unique(), key=lambda s: (not str(s).startswith("test"), str(s)))
    for ax, score in zip(axes, scores):
        values = mi[score].dropna()
        bins = np.linspace(float(values.min()), float(values.max()) or 1.0, 31)
        if bins[0] == bins[-1]:
            bins = np.linspace(bins[0] - 0.5, bins[0] + 0.5, 31)
        for i, split in enumerate(splits):
            v = mi.loc[mi["split"] == split, score].dropna()
            if len(v):
                color = f"C{i}"
                ax.hist(v, bins=bins, density=True, histtype="stepfilled", alpha=0.35, color=color,
                        label=f"{split} (n={len(v)}, median {v.median():.3g})")
                ax.axvline(float(v.median()), color=color, linestyle="--", linewidth=1)
        ax.set_xlabel(f"frame {score.upper()} under the round-0 (highway) model")
        ax.set_ylabel("density")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    fig.suptitle("Before adaptation: highway test vs urban pool")
    return fig


def plot_picks(objects: pd.DataFrame) -> Figure:
    """What each strategy picked: the class mix of the objects in its acquired frames, and
    the distance and occlusion of the vehicles among them (densities; the full-pool row,
    the whole pool, is the dashed black reference)."""
    if not len(objects):
        raise AlworkError("no sim_gt objects to plot")
    strategies = strategies_in(objects)
    colors = _colors(strategies)
    fig, (ax_c, ax_d, ax_o) = _figure(3)
    classes = _class_order(objects["name"])
    width = 0.8 / len(strategies)
    for i, strategy in enumerate(strategies):
        o = objects[objects["strategy"] == strategy]
        shares = [(o["name"] == c).mean() for c in classes]
        label = "whole pool (full)" if strategy == FULL else strategy
        ax_c.bar(np.arange(len(classes)) + (i - (len(strategies) - 1) / 2) * width, shares, width,
                 color=colors[strategy], label=label,
                 **({"fill": False, "hatch": "//"} if strategy == FULL else {}))
    ax_c.set_xticks(np.arange(len(classes)), classes)
    ax_c.set_ylabel("share of the acquired objects")
    ax_c.legend(fontsize="x-small")
    vehicles = objects[objects["name"].isin(VEHICLE_CLASSES)]
    for ax, col, xlabel in ((ax_d, "distance", "vehicle distance from the sensor (m)"),
                            (ax_o, "occlusion", "vehicle occluded fraction")):
        values = vehicles[col].dropna()
        if not len(values):
            ax.set_axis_off()
            continue
        lo, hi = (0.0, 1.0) if col == "occlusion" else (0.0, float(values.max()) or 1.0)
        bins = np.linspace(lo, hi, 21)
        for strategy in strategies:
            v = vehicles.loc[vehicles["strategy"] == strategy, col].dropna()
            if len(v):
                ax.hist(v, bins=bins, density=True, histtype="step", linewidth=1.5,
                        color=colors[strategy], linestyle="--" if strategy == FULL else "-",
                        label="whole pool (full)" if strategy == FULL else strategy)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("density")
        ax.grid(alpha=0.3)
    fig.suptitle("What each strategy picked (all seeds pooled)")
    return fig


def _save(fig: Figure, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=FIGURE_DPI, format="png")
    os.replace(tmp, path)


# --- the report ---------------------------------------------------------------------------------


def _cell(v: Any, digits: int) -> str:
    if v is None or v is pd.NA:
        return "n/a"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "n/a" if not math.isfinite(v) else f"{v:.{digits}f}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def markdown_table(df: pd.DataFrame, digits: int = 3) -> str:
    """A GitHub Markdown table of ``df`` (floats to ``digits`` places, NaN as 'n/a')."""
    header = [str(c).replace("|", "\\|") for c in df.columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_cell(v, digits) for v in row) + " |")
    return "\n".join(lines)


def _saved_markdown(saved: pd.DataFrame) -> pd.DataFrame:
    """The labels-saved table as it reads in the report ('not reached', percentages)."""
    def amount(v: float, least: float) -> str:
        if math.isfinite(v):
            return f"{v:.1f}"
        return f"not reached (> {least:.1f})" if math.isfinite(least) else "not reached"

    def share(v: float, below: float) -> str:
        if math.isfinite(v):
            return f"{v:.0%}"
        return f"< {below:.0%}" if math.isfinite(below) else "n/a"

    return pd.DataFrame({
        "strategy": saved["strategy"],
        "target": [f"{f:.0%} = {t:.3f}" if math.isfinite(t) else f"{f:.0%} (no reference)"
                   for f, t in zip(saved["fraction"], saved["threshold"])],
        "frames": [amount(v, b) for v, b in zip(saved["frames"], saved["frames_at_least"])],
        "boxes": [amount(v, b) for v, b in zip(saved["boxes"], saved["boxes_at_least"])],
        "frames vs random": [share(v, b) for v, b in zip(saved["frames_vs_random"], saved["frames_vs_random_below"])],
        "boxes vs random": [share(v, b) for v, b in zip(saved["boxes_vs_random"], saved["boxes_vs_random_below"])],
        "seeds reached": [f"{r}/{n}" for r, n in zip(saved["seeds_reached"], saved["seeds"])],
    })


def _fractions(saved: pd.DataFrame) -> str:
    shown = [f"{f:.0%}" for f in dict.fromkeys(saved["fraction"])]
    return " and ".join([", ".join(shown[:-1]), shown[-1]] if len(shown) > 1 else shown)


def _final_markdown(final: pd.DataFrame) -> pd.DataFrame:
    out = final[["strategy", "seeds", "round", "acquired_frames", "acquired_boxes"]].copy()
    out.columns = ["strategy", "seeds", "round", "frames", "boxes"]
    out["frames"] = out["frames"].map(lambda v: f"{v:.1f}")
    out["boxes"] = out["boxes"].map(lambda v: f"{v:.1f}")
    for col in final.columns:
        if col.endswith(" std") or col in out.columns or " " not in col:
            continue
        out[_short(col)] = [
            f"{m:.3f} ± {s:.3f}" if math.isfinite(m) else "n/a"
            for m, s in zip(final[col], final[f"{col} std"])
        ]
    return out


def _short(column: str) -> str:
    split, _, name = column.partition(" ")
    return f"{split.replace('test_', '')} {name}"


def _curve_markdown(table: pd.DataFrame, metric: str) -> pd.DataFrame:
    """Rounds down, strategies across: the mean ``metric`` over seeds, with the mean
    acquired frames of the non-reference runs at that round."""
    summary = curve_summary(table, metric)
    runs = summary[summary["strategy"] != FULL]
    if not len(runs):
        return pd.DataFrame()
    wide = runs.pivot(index="round", columns="strategy", values="mean")
    wide = wide.reindex(columns=[s for s in strategies_in(runs)])
    frames = runs.groupby("round")["x"].mean()
    wide.insert(0, "frames", frames.map(lambda v: f"{v:.1f}"))
    return wide.reset_index()


def versions() -> dict[str, str]:
    """Versions of alwork, python and the libraries the results depend on. Read from the
    installed package metadata, so torch is not imported just to name its version."""
    out = {"alwork": alwork.__version__, "python": platform.python_version()}
    for dist in ("torch", "numpy", "pandas", "matplotlib", "sqlalchemy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def _fence(text: str, lang: str) -> str:
    # A config holding ``` would end a ``` fence early; a longer fence always fits.
    ticks = "`" * max(3, max((len(m) for m in re.findall(r"`+", text)), default=0) + 1)
    return f"{ticks}{lang}\n{text.rstrip()}\n{ticks}"


def _write_text(path: Path, text: str) -> None:
    # Written beside the target and renamed over it, so a reader never sees half a file.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _write_csv(path: Path, df: pd.DataFrame) -> None:
    _write_text(path, df.to_csv(index=False))


def _stored_config(engine: Engine, experiment: str) -> dict[str, Any]:
    with transaction(engine, read_only=True) as s:
        exp = s.execute(select(Experiment).where(Experiment.name == experiment)).scalar_one()
        return _config(exp)


def write_report(
    engine: Engine,
    study: str,
    out_dir: str | Path,
    config_text: str | None = None,
    mi_before_csv: str | Path | None = None,
) -> Path:
    """Write a study's tables, figures and ``report.md`` to ``out_dir``; return the report.

    Files: ``rounds.csv`` (:func:`rounds_table`), ``labels_saved.csv``
    (:func:`labels_saved`), ``picks.csv`` (:func:`picks_table`, simulated data only),
    ``curves_frames.png`` / ``curves_boxes.png`` (urban F1@0.5, F1@0.7, AP against
    acquired frames / boxes), ``urban_f1.png`` (urban F1@0.5 alone, for the README),
    ``forgetting.png`` (highway test F1@0.5 over rounds), ``mi_before.png`` (from
    ``mi_before_csv``, default ``out_dir/mi_before.csv``; skipped with a note when absent),
    ``picks.png``; then ``report.md`` linking them by relative path.

    ``config_text`` (the study TOML) is embedded as given; without it the report embeds
    the resolved config stored with the study's first experiment.
    """
    out = Path(out_dir)
    exps = study_experiments(engine, study)  # an unknown study fails before any file is written
    out.mkdir(parents=True, exist_ok=True)
    table = rounds_table(engine, study)
    _write_csv(out / "rounds.csv", table)
    notes: list[str] = []
    if not len(table):
        notes.append("no experiment of the study has started a round yet")
    figures: dict[str, str] = {}  # file -> caption

    def figure(name: str, caption: str, make: Any) -> None:
        try:
            fig = make()
        except AlworkError as exc:
            notes.append(f"`{name}` not drawn: {exc}")
            return
        _save(fig, out / name)
        figures[name] = caption

    has_target = TARGET_METRIC in table.columns
    if has_target:
        saved = labels_saved(table)
        if not len(reference_values(table, TARGET_METRIC)):
            notes.append("no evaluated full-pool reference run: no ceiling, so no target to reach")
    else:
        saved = pd.DataFrame(columns=LABELS_SAVED_COLUMNS)
        notes.append(f"no round has {TARGET_METRIC!r} yet: no labels-saved table, no urban curves")
    _write_csv(out / "labels_saved.csv", saved)
    if has_target:
        figure("curves_frames.png", "Urban test F1 @ 0.5, F1 @ 0.7 and AP against the pool frames labeled",
               lambda: plot_learning_curves(table, "acquired_frames"))
        figure("curves_boxes.png", "The same against the boxes labeled",
               lambda: plot_learning_curves(table, "acquired_boxes"))
        figure("urban_f1.png", "Urban test F1 @ IoU 0.5 against the pool frames labeled",
               lambda: plot_learning_curves(table, "acquired_frames", [TARGET_METRIC]))
    highway = f"{HIGHWAY_SPLIT} f1@0.5"
    if highway in table.columns:
        figure("forgetting.png", "Highway test F1 @ IoU 0.5 over rounds", lambda: plot_forgetting(table, highway))
    else:
        notes.append(f"no round has {highway!r}: no forgetting figure")

    mi_path = Path(mi_before_csv) if mi_before_csv is not None else out / "mi_before.csv"
    mi_summary = None
    if mi_path.is_file():
        mi = pd.read_csv(mi_path)
        if {"split", "mi"} <= set(mi.columns):
            figure("mi_before.png", "Frame MI under the round-0 model: highway test vs urban pool",
                   lambda: plot_mi_before(mi))
            stats = [c for c in ("mi", "tv") if c in mi.columns]
            mi_summary = mi.groupby("split")[stats].agg(["count", "mean", "median"])
            mi_summary.columns = [f"{a} {b}" for a, b in mi_summary.columns]
            mi_summary = mi_summary.reset_index()
        else:
            notes.append(f"{mi_path} lacks the columns split and mi: no MI figure")
    else:
        notes.append(f"no {mi_path.name} beside the report (the study run writes it): "
                     "no before-adaptation MI figure")

    picked = acquired_frames(engine, study)
    objects = sim_objects(picked)
    picks = picks_table(picked, objects)
    if len(picks):
        _write_csv(out / "picks.csv", picks)
    if len(objects):
        figure("picks.png", "Class mix, distance and occlusion of the objects in the acquired frames",
               lambda: plot_picks(objects))
    elif len(picked):
        notes.append("the acquired frames have no sim_gt files (not simulated data): no picks figure")

    report = _render(study, exps, table, saved, figures, picks, mi_summary, notes, config_text, engine)
    path = out / "report.md"
    _write_text(path, report)
    return path


def _render(
    study: str,
    exps: pd.DataFrame,
    table: pd.DataFrame,
    saved: pd.DataFrame,
    figures: Mapping[str, str],
    picks: pd.DataFrame,
    mi_summary: pd.DataFrame | None,
    notes: Sequence[str],
    config_text: str | None,
    engine: Engine,
) -> str:
    seeds = sorted(exps["seed"].unique())
    strategies = strategies_in(exps)
    initial = table[table["round"] == 0]["labeled_frames"]
    lines = [
        f"# Study `{study}`",
        "",
        f"Generated {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC from "
        f"`{engine.url.render_as_string(hide_password=True)}` by alwork {alwork.__version__}.",
        "",
        f"{len(exps)} experiment{'s' if len(exps) != 1 else ''}: strategies {', '.join(strategies)}; seeds "
        f"{', '.join(str(s) for s in seeds)}."
        + (f" Initial labeled (highway) set: {initial.mean():.0f} frames." if len(initial) else ""),
        "",
        "Labels are counted as **pool frames (and their boxes) acquired by rounds >= 1**; the "
        "initial highway set, the same for every strategy, is not counted. Curves are the mean "
        "over seeds at each round; bands span the min to the max over seeds; the dashed line "
        "is the full-pool reference (every pool frame labeled), the mean over seeds.",
        "",
    ]
    if len(saved):
        lines += [
            "## Labels saved",
            "",
            f"Pool labels needed to reach {_fractions(saved)} of the full-pool "
            f"`{saved['metric'].iloc[0]}`. "
            "Each run is held to its own seed's full-pool value; its frames and boxes at the first "
            "round reaching the threshold are interpolated linearly from the round before. A "
            "strategy's number is the mean over its seeds, and 'not reached' unless every seed got "
            "there within the rounds run; '(> n)' is then the lower bound (a seed short of it "
            "counts its last round's labels), and '< p%' the share of random's need it bounds.",
            "",
            markdown_table(_saved_markdown(saved)),
            "",
            goal_verdict(saved),
            "",
        ]
    final = final_table(table)
    if len(final):
        lines += ["## Last round", "", "Mean ± std over seeds at the last round every seed of the "
                  "strategy has evaluated.", "", markdown_table(_final_markdown(final)), ""]
    if TARGET_METRIC in table.columns:
        curve = _curve_markdown(table, TARGET_METRIC)
        if len(curve):
            lines += [f"### `{TARGET_METRIC}` by round (mean over seeds)", "",
                      markdown_table(curve), ""]
    sections = [
        ("Learning curves", ("urban_f1.png", "curves_frames.png", "curves_boxes.png")),
        ("Highway forgetting", ("forgetting.png",)),
        ("Domain shift before adaptation", ("mi_before.png",)),
        ("What each strategy picked", ("picks.png",)),
    ]
    for title, names in sections:
        present = [n for n in names if n in figures]
        if not present and not (title.startswith("Domain") and mi_summary is not None) and not (
            title.startswith("What") and len(picks)
        ):
            continue
        lines += [f"## {title}", ""]
        for name in present:
            lines += [f"![{figures[name]}]({name})", "", f"*{figures[name]}.*", ""]
        if title.startswith("Domain") and mi_summary is not None:
            lines += [markdown_table(mi_summary), ""]
        if title.startswith("What") and len(picks):
            lines += ["Pooled over seeds; the `full` row is the whole pool. Shares of the "
                      "objects in the acquired frames; distance and occlusion over vehicles.", "",
                      markdown_table(picks), ""]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    lines += [
        "## Files", "",
        "- `rounds.csv`: every round of every experiment (labels, every metric on every test split)",
        "- `labels_saved.csv`: the labels-saved table, unrounded",
    ]
    if len(picks):
        lines.append("- `picks.csv`: what each strategy picked")
    lines += ["", "## Config", ""]
    if config_text is not None:
        lines += [_fence(config_text, "toml"), ""]
    else:
        first = str(exps["experiment"].iloc[0])
        lines += [f"The resolved config stored with `{first}` (strategy and seed differ per experiment):",
                  "", _fence(json.dumps(_stored_config(engine, first), indent=2, sort_keys=True), "json"), ""]
    lines += ["## Versions", "", markdown_table(pd.DataFrame(list(versions().items()),
                                                            columns=["package", "version"])), ""]
    return "\n".join(lines)
