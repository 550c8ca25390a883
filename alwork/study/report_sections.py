"""The study report's Markdown pieces: its tables put into words and columns.

Pure functions of the tables :mod:`alwork.study.report` reads (labels saved, last round,
curves, drives per round, the paired AUBC); no database, no files. The report writer
arranges them into ``report.md``.
"""

from __future__ import annotations

import math

import pandas as pd

from alwork.markdown import markdown_table
from alwork.study.budget import MIN_SEEDS, curve_summary
from alwork.study.paired import common_rounds, verdict_lines
from alwork.study.picks import drives_per_round, scenario_shares
from alwork.study.run import FULL
from alwork.study.tables import BudgetAxis, axis_unit, strategies_in


def saved_markdown(saved: pd.DataFrame) -> pd.DataFrame:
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


def fractions(saved: pd.DataFrame) -> str:
    shown = [f"{f:.0%}" for f in dict.fromkeys(saved["fraction"])]
    return " and ".join([", ".join(shown[:-1]), shown[-1]] if len(shown) > 1 else shown)


def final_markdown(final: pd.DataFrame) -> pd.DataFrame:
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


def curve_markdown(table: pd.DataFrame, metric: str, axis: BudgetAxis = "acquired_frames") -> pd.DataFrame:
    """Rounds down, strategies across: the mean ``metric`` over seeds, with the mean
    acquired labels on ``axis`` (frames or boxes) of the non-reference runs at that round."""
    summary = curve_summary(table, metric, axis)
    runs = summary[summary["strategy"] != FULL]
    if not len(runs):
        return pd.DataFrame()
    wide = runs.pivot(index="round", columns="strategy", values="mean")
    wide = wide.reindex(columns=[s for s in strategies_in(runs)])
    labels = runs.groupby("round")["x"].mean()
    wide.insert(0, axis_unit(axis), labels.map(lambda v: f"{v:.1f}"))
    return wide.reset_index()


def drive_lines(picked: pd.DataFrame) -> list[str]:
    """Scenario shares against the pool's and distinct drives per round (drive pools only)."""
    lines = []
    shares, drives = scenario_shares(picked), drives_per_round(picked)
    if len(shares):
        lines += ["Scenario types of the acquired frames (the `full` row: the pool's):", "",
                  markdown_table(shares), ""]
    if len(drives):
        lines += ["Distinct drives among each round's acquired frames (mean over seeds):", "",
                  markdown_table(drives, digits=1), ""]
    return lines


def aubc_span(counts: pd.DataFrame, unit: str = "frames") -> str:
    """Which rounds (and acquired ``unit``: the ``budget`` of the paired counts, mean over
    runs) the AUBC spans, in words: 'rounds 0 to 2 (0 to 1,700 acquired boxes), ...'."""
    if not len(counts):
        return ""
    rounds = common_rounds(counts)
    budget = counts[counts["round"].isin(rounds)].groupby("round")["budget"].mean()
    if not rounds:
        return ""
    return (f"rounds {rounds[0]} to {rounds[-1]} ({budget.iloc[0]:,.0f} to {budget.iloc[-1]:,.0f} "
            f"acquired {unit}), the rounds every run has finished")


def paired_markdown(paired: pd.DataFrame) -> pd.DataFrame:
    """The paired table as the report shows it: AUBC to 4 decimals, differences signed."""
    shown = paired.copy()
    shown["aubc"] = shown["aubc"].map(lambda v: f"{v:.4f}")
    for col in ("aubc_diff", "ci_low", "ci_high"):  # signed: they are differences
        shown[col] = shown[col].map(lambda v: f"{v:+.4f}" if math.isfinite(v) else "n/a")
    return shown


def paired_section(paired: pd.DataFrame, span: str, unit: str = "frames") -> list[str]:
    shown = paired_markdown(paired)
    lines = [
        "## Which rule saves labels: paired comparison with random", "",
        f"AUBC is the area under a run's urban test F1 curve against acquired {unit} "
        f"(trapezoid, over {span or 'the rounds every run has finished'}), divided by the budget range: the "
        "mean F1 over the budget. Each strategy is compared with random seed by seed (a seed "
        "fixes the data, the round-0 model and the test frames); `aubc_diff` is the mean of "
        "the per-seed differences, and its 95 % interval a hierarchical bootstrap (seeds "
        "resampled, then each drawn seed's test frames, the same resample for both strategies "
        "of a pair). `random_aa` is random run again with another selection seed: its "
        "interval is the noise floor every other difference is read against.", "",
        markdown_table(shown), "",
    ]
    for metric in dict.fromkeys(paired["metric"]):
        lines += [f"Verdicts on urban `{metric}`:", ""]
        lines += [f"- {line}" for line in verdict_lines(paired, metric, min_seeds=MIN_SEEDS)] + [""]
    return lines


def training_section(table: pd.DataFrame) -> list[str]:
    """The steps each round trained for (mean over seeds), by strategy and round."""
    rows = table[table["train_steps"].notna()]
    if not len(rows):
        return []
    steps = rows.pivot_table(index="round", columns="strategy", values="train_steps", aggfunc="mean")
    steps = steps.reindex(columns=strategies_in(rows)).reset_index()
    inits = ", ".join(sorted({str(i) for i in rows.loc[rows["round"] > 0, "init"].dropna()})) or "n/a"
    return ["## Training per round", "",
            f"Rounds >= 1 start from: {inits}. Optimiser steps each round trained for (mean "
            "over seeds); the rule is the config's `[al]` (steps = max(min_steps, ceil(epochs x "
            "acquired frames / acquired frames per batch))).", "",
            markdown_table(steps, digits=0), ""]
