"""The study report's Markdown pieces: its tables put into words and columns.

Pure functions of the tables :mod:`alwork.study.report` reads (labels saved, last round,
curves, drives per round, the paired AUBC); no database, no files. The report writer
arranges them into ``report.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import pandas as pd

from alwork.errors import AlworkError
from alwork.markdown import markdown_table
from alwork.study.budget import MIN_SEEDS, curve_summary
from alwork.study.gate import MIN_SPEARMAN, Gate, gate_frame
from alwork.study.paired import common_rounds
from alwork.study.rounds_aubc import rounds_paired
from alwork.study.verdicts import summary_line, verdict_lines
from alwork.study.picks import drives_per_round, scenario_shares
from alwork.study.roles import FULL
from alwork.study.tables import TARGET_METRIC, URBAN_SPLIT, BudgetAxis, axis_unit, strategies_in


def saved_markdown(saved: pd.DataFrame) -> pd.DataFrame:
    """The labels-saved table as it reads in the report ('not reached', percentages), with
    a ``metric`` column where it holds more than one target metric."""
    def amount(v: float, least: float) -> str:
        if math.isfinite(v):
            return f"{v:.1f}"
        return f"not reached (> {least:.1f})" if math.isfinite(least) else "not reached"

    def share(v: float, below: float) -> str:
        if math.isfinite(v):
            return f"{v:.0%}"
        return f"< {below:.0%}" if math.isfinite(below) else "n/a"

    metric = {"metric": saved["metric"]} if saved["metric"].nunique() > 1 else {}  # the page shows F1 and AP
    return pd.DataFrame({
        "strategy": saved["strategy"],
        **metric,
        "target": [f"{f:.0%} = {t:.3f}" if math.isfinite(t) else f"{f:.0%} (no reference)"
                   for f, t in zip(saved["fraction"], saved["threshold"])],
        "frames": [amount(v, b) for v, b in zip(saved["frames"], saved["frames_at_least"])],
        "boxes": [amount(v, b) for v, b in zip(saved["boxes"], saved["boxes_at_least"])],
        "frames vs random": [share(v, b) for v, b in zip(saved["frames_vs_random"], saved["frames_vs_random_below"])],
        "boxes vs random": [share(v, b) for v, b in zip(saved["boxes_vs_random"], saved["boxes_vs_random_below"])],
        "seeds reached": [f"{r}/{n}" for r, n in zip(saved["seeds_reached"], saved["seeds"])],
        # Priced by the study's [cost] (alwork.acquire.cost): labeling from nothing, per frame and box.
        "hours": [f"{v:.2f}" if math.isfinite(v) else "not reached" for v in saved["hours"]],
        "hours saved vs random": [f"{v:.2f}" if math.isfinite(v) else "n/a" for v in saved["hours_saved"]],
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


PAIRED_SHOWN = ["strategy", "metric", "role", "n_seeds", "aubc", "aubc_diff", "ci_low", "ci_high",
                "t_low", "t_high", "p_t", "p_signflip", "p_holm", "mde"]


def paired_markdown(paired: pd.DataFrame) -> pd.DataFrame:
    """The paired table as the report shows it: the :data:`PAIRED_SHOWN` columns it has,
    AUBC to 4 decimals, differences and bounds signed, p-values and MDE to 3."""
    shown = paired.reindex(columns=[c for c in PAIRED_SHOWN if c in paired.columns]).copy()
    shown["aubc"] = shown["aubc"].map(lambda v: f"{v:.4f}")
    for col in ("aubc_diff", "ci_low", "ci_high", "t_low", "t_high"):  # signed: they are differences
        if col in shown:
            shown[col] = shown[col].map(lambda v: f"{v:+.4f}" if math.isfinite(v) else "n/a")
    for col in ("p_t", "p_signflip", "p_holm", "mde"):
        if col in shown:
            shown[col] = shown[col].map(lambda v: f"{v:.3f}" if math.isfinite(v) else "n/a")
    return shown


def paired_section(paired: pd.DataFrame, span: str, unit: str = "frames", gates: Sequence[Gate] = ()) -> list[str]:
    """The paired table, its verdicts (each with its rule's gate) and the gate table."""
    shown = paired_markdown(paired)
    baselines = ", ".join(f"`{b}`" for b in dict.fromkeys(paired.loc[paired["role"] != "baseline", "baseline"]))
    lines = [
        "## Which rule saves labels: paired comparison with random", "",
        f"AUBC is the area under a run's urban test F1 curve against acquired {unit} "
        f"(trapezoid, over {span or 'the rounds every run has finished'}), divided by the budget range: the "
        "mean F1 over the budget. Each strategy is compared seed by seed (a seed fixes the data, "
        f"the round-0 model and the test frames) with {baselines or 'random'}: where the A/A control "
        "(`random_aa`, random drawn again) ran, a seed's baseline is the mean of the two random "
        "draws, and `random_aa` itself is compared with random alone. `aubc_diff` is the mean "
        "of the per-seed differences. `ci_low`, `ci_high`: a hierarchical bootstrap (seeds "
        "resampled, then each drawn seed's test drives, the same resample for every run of a "
        "seed); `t_low`, `t_high`: the paired t interval over seeds, 95 % for exploratory rules "
        "and at the Bonferroni level for the primaries; `p_t`: its p-value; `p_signflip`: the "
        "exact sign-flip test over seeds (its smallest value is 2 / 2^seeds); `p_holm`: `p_t` "
        "Holm-corrected over the pre-registered primary rules, on the headline metric only. "
        "Every other comparison is **exploratory and uncorrected**. `mde`: the smallest "
        "difference the t test detects with 80 % power from this many seeds and their observed "
        "spread. The A/A row checks the intervals' calibration; it is not a threshold.", "",
        markdown_table(shown), "",
    ]
    return lines + _verdict_lines(paired, gates, "Verdicts", summary=True) + gate_section(gates)


def _verdict_lines(paired: pd.DataFrame, gates: Sequence[Gate], title: str, summary: bool) -> list[str]:
    """Per metric of a paired table: its verdicts as a list, each with its rule's gate,
    and with ``summary`` the paragraph of winners, losers and ties."""
    lines: list[str] = []
    for metric, verdicts in metric_verdicts(paired, gates).items():
        lines += [f"{title} on urban `{metric}`:", ""]
        lines += [f"- {line}" for line in verdicts] + [""]
        if summary:
            lines += [summary_line(paired, metric, min_seeds=MIN_SEEDS), ""]
    return lines


def metric_verdicts(paired: pd.DataFrame, gates: Sequence[Gate] = ()) -> dict[str, list[str]]:
    """The generated verdicts of a paired table by metric, in the table's order, each with
    its rule's gate: what both reports print."""
    if not len(paired):
        return {}
    base = paired.loc[paired["role"] == "baseline", "strategy"]
    baseline = str(base.iloc[0]) if len(base) else "random"
    return {str(metric): verdict_lines(paired, metric, baseline=baseline, min_seeds=MIN_SEEDS,
                                       gates=gate_words(gates))
            for metric in dict.fromkeys(paired["metric"])}


def rounds_paired_table(table: pd.DataFrame, metrics: Sequence[str], axis: str, notes: list[str],
                        what: str) -> pd.DataFrame:
    """:func:`alwork.study.rounds_aubc.rounds_paired` of ``metrics`` (``"f1@0.5"``, ...) on
    ``axis``, those the rounds have; empty, with a note naming ``what``, while there is
    nothing to pair."""
    metrics = [m for m in metrics if f"{URBAN_SPLIT} {m}" in table.columns]
    if TARGET_METRIC not in table.columns or not metrics:
        return pd.DataFrame()
    try:
        return rounds_paired(table, metrics, axis)
    except AlworkError as exc:
        notes.append(f"no {what}: {exc}")
        return pd.DataFrame()


PER_BOX_TEXT = (
    "Annotation is paid per box, and a rule that picks crowded frames buys more boxes per "
    "frame. Here each run's urban curve is read against the boxes its rounds acquired "
    "(linear between rounds) and averaged over the box range every run of its seed reached "
    "by the last round all runs finished ({upto:,.0f} boxes, mean over seeds), then paired "
    "with random (+ the A/A control) seed by seed as above.")
AP_TEXT = (
    "AUBC of the urban AP (R40) at 3D IoU 0.5 (`ap`) and 0.7 (`ap@0.7`) against acquired "
    "{unit}, paired with random (+ the A/A control) seed by seed as above. AP is not a sum over "
    "frames, so it has no drive bootstrap.")


COUNT_TEXT = (
    "The pre-registration compares each primary with random and with the count rule (the "
    "frames with the most detections above the floor): crowded frames carry both more boxes "
    "and more summed uncertainty, so a summed uncertainty must beat plain counting. Paired "
    "seed by seed with `count` as the baseline (no A/A draw pooled with it), over the rounds "
    "every run compared here has finished, with the same intervals and tests as the "
    "comparison with random; `p_holm` "
    "corrects over the primaries on the headline metric, a family of its own beside the "
    "comparison with random, whose correction it leaves as registered.")


def count_section(paired: pd.DataFrame, gates: Sequence[Gate] = ()) -> list[str]:
    """The section of :func:`alwork.study.paired.versus_count`'s table: its text, the
    table and its verdicts; nothing without a primary compared."""
    if not len(paired) or not (paired["role"] == "primary").any():
        return []
    return ["## Against counting (pre-registered)", "", COUNT_TEXT, "",
            markdown_table(extra_paired_markdown(paired)), "",
            *_verdict_lines(paired, gates, "Against counting", summary=True)]


def extra_paired_markdown(paired: pd.DataFrame) -> pd.DataFrame:
    """A paired table beside the main one as both reports show it: :func:`paired_markdown`
    without the bootstrap and Holm columns it leaves empty (a :func:`rounds_paired_table`
    has neither)."""
    empty = [c for c in ("ci_low", "ci_high", "p_holm") if c in paired.columns and paired[c].isna().all()]
    return paired_markdown(paired).drop(columns=empty, errors="ignore")


def rounds_paired_section(paired: pd.DataFrame, title: str, text: str, gates: Sequence[Gate] = (),
                          unit: str = "frames") -> list[str]:
    """A section of a :func:`rounds_paired_table`: ``title``, ``text`` (formatted with the
    mean range ``upto`` and the budget ``unit``), the table and its verdicts, each with its
    rule's gate."""
    if not len(paired):
        return []
    shown = extra_paired_markdown(paired)
    lines = [
        f"## {title} (exploratory)", "",
        text.format(upto=float(paired["upto"].iloc[0]), unit=unit) + " Not pre-registered: every rule is "
        "**exploratory and uncorrected**; seed-level t and sign-flip tests only (the rounds table "
        "holds one value per round).", "",
        markdown_table(shown), "",
    ]
    return lines + _verdict_lines(paired, gates, f"{title} verdicts", summary=False)


def gate_words(gates: Sequence[Gate]) -> dict[str, str]:
    """strategy -> its gate in words, what the verdicts of both reports append."""
    return {g.strategy: g.words() for g in gates}


def gate_markdown(gates: Sequence[Gate]) -> pd.DataFrame:
    """The gate table as both reports show it: the Spearman to 3 decimals, 'not measured'."""
    shown = gate_frame(gates)
    shown["spearman"] = shown["spearman"].map(lambda v: f"{v:.3f}" if math.isfinite(v) else "not measured")
    return shown


def gate_section(gates: Sequence[Gate]) -> list[str]:
    """The gate's paragraph and table (nothing for a study without a gated rule)."""
    if not gates:
        return []
    return ["### The gate: does the score rank the round-0 model's errors?", "",
            f"A rule that ranks by an uncertainty score passes when the frame-level Spearman between "
            f"that score and the round-0 model's errors (FP + FN at 3D IoU 0.5) on the urban test "
            f"frames is at least {MIN_SPEARMAN}; below it, or not measured, its tie with random says "
            "nothing about active learning. `source` says where each number comes from. Random, "
            "its controls, the detection count and the mixed rules are not gated (docs/uncertainty.md).",
            "", markdown_table(gate_markdown(gates)), ""]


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
