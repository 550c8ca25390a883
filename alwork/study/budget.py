"""Budget statistics of a study: the labels each strategy needs, and the verdict.

Pure functions of :func:`alwork.study.tables.rounds_table`. Seeds are aggregated by
round index: a strategy's curve point for round r is the mean over seeds of the labels
and of the metric after round r; the band spans the minimum to the maximum over seeds
(with 2 or 3 seeds a standard deviation says little, the min-max band shows every seed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from alwork.errors import AlworkError
from alwork.study.paired import labels_needed
from alwork.study.roles import FULL
from alwork.study.tables import (
    BASELINE,
    HIGHWAY_SPLIT,
    TARGET_METRIC,
    URBAN_SPLIT,
    metric_columns,
    strategy_key,
    strategies_in,
)

CURVE_METRICS = ("f1@0.5", "f1@0.7", "ap")

LABELS_SAVED_COLUMNS = [
    "strategy", "fraction", "metric", "reference", "threshold", "seeds", "seeds_reached",
    "frames", "boxes", "frames_at_least", "boxes_at_least", "frames_vs_random",
    "boxes_vs_random", "frames_vs_random_below", "boxes_vs_random_below", "hours",
    "hours_saved",
]  # fmt: skip

# Strategies that rank by an uncertainty score: the ones the goal is about.
NOT_UNCERTAINTY = (BASELINE, "random_aa", "coreset", FULL)
GOAL_FRACTION = 0.95
MIN_SEEDS = 3  # fewer seeds than this: a goal verdict is flagged as anecdotal
GOAL_SHARE = 0.5


def require_metric(table: pd.DataFrame, column: str) -> None:
    """Refuse a rounds table without ``column``, naming the metrics it has."""
    if column not in table.columns:
        shown = ", ".join(metric_columns(table)) or "none"
        raise AlworkError(f"the rounds table has no metric {column!r} (it has: {shown})")


def reference_values(table: pd.DataFrame, metric: str = TARGET_METRIC) -> pd.Series:
    """The full-pool reference value of ``metric`` per seed: each full run's value at its
    last round that has the metric (round 1, everything labeled). Empty without one.

    A reference of 0 or less (the model trained on the whole pool found nothing) is
    none: every fraction of it is 0, which round 0 "reaches" with no label at all while
    the planner's curve, whose plateau is 0, never does; so the report and ``plan`` both
    see no target for that seed.
    """
    require_metric(table, metric)
    full = table[(table["strategy"] == FULL) & (table[metric] > 0)]
    last = full.sort_values("round").groupby("seed").tail(1)
    return last.set_index("seed")[metric].sort_index()


def _crossing(curve: pd.DataFrame, metric: str, threshold: float) -> tuple[float, float] | None:
    """Acquired ``(frames, boxes)`` where ``curve`` (one run) first reaches ``threshold``:
    frames by :func:`alwork.study.paired.labels_needed` (monotone, interpolated on log
    frames), boxes read off the run's frames-to-boxes line at those frames; None where no
    round reaches it."""
    curve = curve.sort_values("acquired_frames")
    x = curve["acquired_frames"].to_numpy(dtype=float)
    frames, censored = labels_needed(x, curve[metric].to_numpy(dtype=float), threshold)
    if censored:
        return None
    return frames, float(np.interp(frames, x, curve["acquired_boxes"].to_numpy(dtype=float)))


def _hours_at(curve: pd.DataFrame, frames: float) -> float:
    """A run's acquired hours (``acquired_hours``, by its ``[cost]``) read off its
    frames-to-hours line at ``frames``; NaN for a table without hours."""
    if "acquired_hours" not in curve:
        return math.nan
    curve = curve.sort_values("acquired_frames")
    return float(np.interp(frames, curve["acquired_frames"].to_numpy(dtype=float),
                           curve["acquired_hours"].to_numpy(dtype=float)))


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
    acquired frames where its curve, made monotone by a running maximum, first reaches
    the threshold are interpolated on log frames (:func:`_crossing`; a run already there
    at round 0 needs 0). A
    strategy's ``frames`` / ``boxes`` are the mean over its seeds, and NaN (not reached)
    unless every seed reached the threshold; ``seeds_reached`` says how many did.

    A run that never reached the threshold needs more than the labels of its last
    evaluated round, so ``frames_at_least`` / ``boxes_at_least`` (the mean over seeds of
    the crossing, or of the last round's labels where there is none) bound the need from
    below; they equal ``frames`` / ``boxes`` when every seed reached it.

    ``*_vs_random`` divide by the baseline's numbers at the same fraction (NaN where
    either is not reached or the baseline needed 0); ``hours`` prices ``frames`` and
    ``boxes`` by the study's ``[cost]`` and ``hours_saved`` is the baseline's hours less
    the strategy's (NaN where either is not reached). Where the strategy reached the
    threshold and the baseline did not, ``*_vs_random_below`` is the strategy's need over
    the baseline's lower bound: the true share is smaller than that.

    Returns:
        One row per (strategy, fraction), the reference excluded: ``strategy, fraction,
        metric, reference, threshold, seeds, seeds_reached, frames, boxes,
        frames_at_least, boxes_at_least, frames_vs_random, boxes_vs_random,
        frames_vs_random_below, boxes_vs_random_below``.
    """
    require_metric(table, target_metric)
    refs = reference_values(table, target_metric)
    fallback = float(refs.mean()) if len(refs) else math.nan
    runs = table[(table["strategy"] != FULL) & table[target_metric].notna()]
    rows = []
    for strategy in strategies_in(runs) if len(runs) else []:
        own = runs[runs["strategy"] == strategy]
        for fraction in fractions:
            rows.append(_need_row(own, strategy, fraction, target_metric, refs, fallback))
    out = pd.DataFrame(rows, columns=[*LABELS_SAVED_COLUMNS[:11], "hours"])
    return _against_baseline(out, baseline)[LABELS_SAVED_COLUMNS]


def _need_row(own: pd.DataFrame, strategy: str, fraction: float, target_metric: str, refs: pd.Series,
              fallback: float) -> dict[str, Any]:
    """One row of :func:`labels_saved`, before the comparison with the baseline: the
    runs ``own`` of ``strategy`` (one curve per experiment and seed) against ``fraction``
    of each seed's reference in ``refs`` (``fallback`` for a seed without one)."""
    refs_used, frames, boxes, least_frames, least_boxes, hours = [], [], [], [], [], []
    for (_, seed), curve in own.groupby(["experiment", "seed"], sort=True):
        ref = float(refs.get(seed, fallback))
        refs_used.append(ref)
        curve = curve.sort_values("round")
        hit = None if math.isnan(ref) else _crossing(curve, target_metric, fraction * ref)
        if hit is not None:
            frames.append(hit[0])
            boxes.append(hit[1])
            hours.append(_hours_at(curve, hit[0]))
        last = curve.iloc[-1]
        f_least, b_least = hit if hit is not None else (last["acquired_frames"], last["acquired_boxes"])
        least_frames.append(float(f_least))
        least_boxes.append(float(b_least))
    n = len(refs_used)
    reached = len(frames) == n and n > 0
    reference = float(np.mean(refs_used)) if n else math.nan
    return {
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
        "hours": float(np.mean(hours)) if reached else math.nan,
    }


def _against_baseline(out: pd.DataFrame, baseline: str) -> pd.DataFrame:
    """``out`` (rows of :func:`_need_row`) with the ``*_vs_random``, ``*_vs_random_below``
    and ``hours_saved`` columns against ``baseline``'s rows at the same fraction."""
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
    # Hours the baseline needs, less the strategy's: what the rule saves.
    out["hours_saved"] = out["fraction"].map(base["hours"]) - out["hours"] if len(base) else math.nan
    return out


def goal_verdict(
    saved: pd.DataFrame,
    paired: pd.DataFrame | None = None,
    fraction: float = GOAL_FRACTION,
    share: float = GOAL_SHARE,
    unit: str = "frames",
) -> str:
    """One sentence on the goal: the best uncertainty strategy reaches ``fraction`` of the
    full-pool value with at most ``share`` of the ``unit`` random needs (``'frames'``, or
    ``'boxes'`` for a study budgeted in boxes: the labels its rounds were charged in).

    "Goal met" needs all of: every seed of that strategy reached the target, at least
    :data:`MIN_SEEDS` seeds, and its paired AUBC interval (``paired``, rows of
    :func:`alwork.study.paired.paired_aubc` with a ``metric`` column; the target's
    metric is used) lying above zero: its seed t interval where the table has one (for a
    primary at the Holm-Bonferroni level). Where the paired table names primary rules
    (``role``), only they compete for the goal; the others are exploratory. Where random
    never got there, a strategy that did is compared with random's lower bound (its labels
    at the last round): the share is then an upper bound. Where no strategy got there, the
    goal is missed only if every one ran to ``share`` of random's measured need; else it
    is censored (not settled)."""
    if unit not in ("frames", "boxes"):
        raise AlworkError(f"goal unit must be 'frames' or 'boxes', got {unit!r}")
    seeds = int(saved["seeds"].min()) if "seeds" in saved and len(saved) else 0
    if seeds < MIN_SEEDS:
        return (f"No verdict is possible: {seeds} seed{'s' if seeds != 1 else ''} per strategy, and a "
                f"verdict needs at least {MIN_SEEDS} (one seed's curve moves by more than "
                "strategies differ).")
    primaries = _primaries(paired)
    if primaries:
        text = _goal(saved[saved["strategy"].isin([BASELINE, *primaries])], paired, fraction, share, unit)
        return text.replace("uncertainty strategy", "primary rule")
    return _goal(saved, paired, fraction, share, unit)


def _primaries(paired: pd.DataFrame | None) -> list[str]:
    """The pre-registered rules of a paired table (its ``role`` column), if any."""
    if paired is None or "role" not in paired.columns:
        return []
    return sorted(set(paired.loc[paired["role"] == "primary", "strategy"]))


def _goal(saved: pd.DataFrame, paired: pd.DataFrame | None, fraction: float, share: float, unit: str) -> str:
    verdict, best = _verdict(saved, fraction, share, unit)
    if not verdict.startswith("Goal met"):
        return verdict
    interval = _interval_of(paired, best, saved)
    if interval is None:
        return verdict.replace("Goal met", "Goal not settled", 1) + " No paired interval to back it."
    lo, hi, name = interval
    if lo > 0:
        return verdict + f" Its AUBC difference to random is above zero ({name} [{lo:+.3f}, {hi:+.3f}])."
    return (verdict.replace("Goal met", "Goal not met", 1)
            + f" But its AUBC difference to random, {name} [{lo:+.3f}, {hi:+.3f}], includes zero:"
            " the saving is not distinguishable from noise.")


def _interval_of(paired: pd.DataFrame | None, strategy: str | None,
                 saved: pd.DataFrame) -> tuple[float, float, str] | None:
    if paired is None or strategy is None or not len(paired):
        return None
    metric = str(saved["metric"].iloc[0]).split(" ")[-1]
    rows = paired[(paired["strategy"] == strategy) & (paired["metric"] == metric)]
    # The seed-level t interval where the table has one (at the Holm-Bonferroni level for
    # a primary), else the bootstrap interval.
    lo, hi = ("t_low", "t_high") if "t_low" in rows.columns else ("ci_low", "ci_high")
    if not len(rows) or not np.isfinite(rows[lo].iloc[0]):
        return None
    name = "95 % CI"
    if lo == "t_low":
        primary = "role" in rows.columns and rows["role"].iloc[0] == "primary"
        name = "seed t interval at the Holm-Bonferroni level" if primary else "95 % seed t interval"
    return float(rows[lo].iloc[0]), float(rows[hi].iloc[0]), name


def _verdict(saved: pd.DataFrame, fraction: float, share: float, unit: str = "frames") -> tuple[str, str | None]:
    at = saved[np.isclose(saved["fraction"], fraction)]
    if not len(at):
        return f"The goal ({fraction:.0%} of the full-pool value) was not evaluated.", None
    target = f"{fraction:.0%} of the full-pool {at['metric'].iloc[0]}"
    if at["reference"].isna().all():
        return "Goal not measurable: the study has no evaluated full-pool reference run.", None
    rnd = at[at["strategy"] == BASELINE]
    if not len(rnd):
        return f"Goal not measurable: no {BASELINE!r} runs to compare with.", None
    random_reached = not rnd[unit].isna().all()
    cands = at[~at["strategy"].isin(NOT_UNCERTAINTY) & at[unit].notna()]
    if not len(cands):
        return _none_reached(at, rnd, target, share, unit, random_reached), None
    column = f"{unit}_vs_random" if random_reached else f"{unit}_vs_random_below"
    cands = cands[cands[column].notna()]
    if not len(cands):
        return f"Goal not measurable: random needed no pool labels to reach {target}.", None
    best = cands.loc[cands[column].idxmin()]
    ratio = float(best[column])
    head = f"the best uncertainty strategy, {best['strategy']}, reaches {target} with {best[unit]:.1f} acquired {unit}"
    if random_reached:
        verdict = "met" if ratio <= share else "missed"
        return (f"Goal {verdict}: {head}, {ratio:.0%} of random's "
                f"{float(rnd[unit].iloc[0]):.1f} (goal: at most {share:.0%}).", best["strategy"])
    bound = float(rnd[f"{unit}_at_least"].iloc[0])
    if ratio <= share:
        return (f"Goal met: {head}; random did not get there within its rounds (it needs more "
                f"than {bound:.1f}), so that is under {ratio:.0%} of random's need "
                f"(goal: at most {share:.0%}).", best["strategy"])
    return (f"Goal undecided: {head}; random did not get there within its rounds (it needs "
            f"more than {bound:.1f}), so the share is under {ratio:.0%}, which does not settle "
            f"the goal of at most {share:.0%} (run more rounds).", best["strategy"])


def _none_reached(at: pd.DataFrame, rnd: pd.DataFrame, target: str, share: float, unit: str,
                  random_reached: bool) -> str:
    """The goal when no uncertainty strategy reached the target: missed only where every one
    of them ran to at least ``share`` of random's (measured) need; otherwise censored, since
    the labels the goal allows were never acquired."""
    unc = at[~at["strategy"].isin(NOT_UNCERTAINTY)]
    ran = unc[f"{unit}_at_least"].dropna()
    if not len(ran):
        return f"Goal not measurable: no uncertainty strategy ran against {target}."
    lo, hi = float(ran.min()), float(ran.max())
    span = f"{lo:.1f}" if np.isclose(lo, hi) else f"{lo:.1f} to {hi:.1f}"
    head = f"no uncertainty strategy reached {target} within the rounds run (to {span} acquired {unit})"
    if random_reached:
        need = float(rnd[unit].iloc[0])
        if lo >= share * need:
            return (f"Goal missed: {head}, though every one ran past {share:.0%} of random's "
                    f"{need:.1f} ({share * need:.1f}).")
        return (f"Goal not settled (censored): {head}, short of {share:.0%} of random's {need:.1f} "
                f"({share * need:.1f}): the {unit} the goal allows were never acquired.")
    bound = float(rnd[f"{unit}_at_least"].iloc[0])
    if lo < share * bound:
        return (f"Goal not settled (censored): {head}, short of {share:.0%} of random's need, which is "
                f"itself censored (more than {bound:.1f}, so {share:.0%} of it is more than "
                f"{share * bound:.1f}): the {unit} the goal allows were never acquired.")
    return (f"Goal not settled (censored): {head}; random's own need is censored too (more than "
            f"{bound:.1f}: not every seed reached the target), so {share:.0%} of it is unknown and may "
            "lie beyond the rounds run.")


def curve_summary(table: pd.DataFrame, metric: str, x: str = "acquired_frames") -> pd.DataFrame:
    """Mean curve and band of ``metric`` over seeds, per strategy and round.

    Returns ``strategy, round, x, mean, std, min, max, seeds``: ``x`` the mean over
    seeds of column ``x`` after that round, ``std`` with ddof 1 (0 for one seed). Rounds
    without the metric (not evaluated yet) are left out.
    """
    require_metric(table, metric)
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
    out["_order"] = out["strategy"].map(strategy_key)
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
