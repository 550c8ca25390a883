"""The label budget planner as text: the plan and validation tables of ``alwork plan`` and
the "Label budget plan" section of a study's report (:mod:`alwork.study.planner` does
the maths)."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from alwork.errors import AlworkError
from alwork.markdown import markdown_table
from alwork.study import planner

PLAN_TARGETS = (0.9, 0.95)  # the labels-saved table's fractions of the full-pool value


def frames_text(v: float) -> str:
    """Acquired labels (frames or boxes) for a table: one decimal, 'never' where
    unreachable, 'n/a' for NaN."""
    if isinstance(v, float) and math.isnan(v):
        return "n/a"
    return "never" if math.isinf(v) else f"{v:.1f}"


def plateau_text(a: float) -> str:
    """The fitted plateau; 'at bound' where the fit ran to a = 1: the rounds do not
    identify the curve's top, and n* then rests on the curve's shape more than its data."""
    if isinstance(a, float) and math.isnan(a):
        return "n/a"
    return f"{a:.3f}" + (" (at bound)" if a >= 1.0 - 1e-9 else "")


def _count(k: int, noun: str) -> str:
    return f"{k} {noun}" + ("" if k == 1 else "s")


def plan_markdown(plan: pd.DataFrame) -> pd.DataFrame:
    """:func:`planner.plan_table` as shown: labels by :func:`frames_text`, short seeds noted
    (the unit is the caller's heading: the columns keep their names in either unit)."""
    return pd.DataFrame({
        "strategy": plan["strategy"],
        "seeds": [f"{s}" + (f" (+{k} short)" if k else "") for s, k in zip(plan["seeds"], plan["seeds_short"])],
        "reached": plan["seeds_reached"],
        "threshold": plan["threshold"],
        "plateau a": plan["plateau"].map(plateau_text),
        "n* median": plan["n_median"].map(frames_text),
        "n* mean": plan["n_mean"].map(frames_text),
        "n* min-max": [f"{frames_text(lo)} - {frames_text(hi)}" for lo, hi in zip(plan["n_low"], plan["n_high"])],
        "measured to": plan["measured_to"].map(frames_text),
        "status": plan["status"],
    })


def plan_unit(plan: pd.DataFrame) -> str:
    """The unit of a :func:`planner.plan_table`'s n columns (``'frames'`` or ``'boxes'``);
    frames for a plan without a ``unit`` column (written before box budgets)."""
    units = set(plan["unit"]) if "unit" in plan.columns else set()
    if len(units) > 1:
        raise AlworkError(f"a plan mixes units {', '.join(sorted(units))}")
    return units.pop() if units else "frames"


def method_line(anchor: bool, unit: str = "frames") -> str:
    """How the plan is made, in one paragraph; n is acquired pool ``unit``."""
    through = " and the seed's full-pool reference" if anchor else ""
    per = "" if unit == "frames" else f" (n = acquired pool {unit})"
    return (f"Per seed, f(n) = a - b n^-c{per} fitted by least squares to the rounds >= 1 (at least "
            f"{planner.MIN_ROUNDS}){through}; n* = (b / (a - target))^(1/c), never where a <= target. "
            "Across seeds: median, mean, min-max interval; status of the median "
            f"(interpolated: within the measured {unit}).")


def validation_summary(errors: pd.DataFrame) -> str:
    """One line: mean and max absolute and relative error of :func:`planner.validate`."""
    return (f"absolute error: mean {errors['abs_error'].mean():.3f}, max {errors['abs_error'].max():.3f}; "
            f"relative error: mean {errors['rel_error'].mean():.1%}, max {errors['rel_error'].max():.1%} "
            f"({_count(len(errors), 'predicted round')}, {_count(errors['seed'].nunique(), 'seed')})")


def plan_section(table: pd.DataFrame, out: Path, notes: list[str]) -> list[str]:
    """The report's planner section; writes ``plan.csv`` (every target's plan) and
    ``plan_validation.csv``. What cannot be planned (too few rounds, no reference) becomes
    a note instead of a section."""
    try:
        plans = pd.concat([planner.plan_table(table, target=t).assign(target=t) for t in PLAN_TARGETS],
                          ignore_index=True)
    except AlworkError as exc:
        notes.append(f"no label budget plan: {exc}")
        return []
    plans.to_csv(out / "plan.csv", index=False)
    unit = plan_unit(plans)
    lines = ["## Label budget plan", "",
             f"Acquired pool {unit} each strategy needs to reach a share of its seed's full-pool "
             f"`{plans['metric'].iloc[0]}`, read off a learning curve rather than the rounds run "
             f"(`alwork plan STUDY --target 0.95`). {method_line(True, unit)}", ""]
    for t in PLAN_TARGETS:
        lines += [f"**{t:.0%} of the full pool**", "",
                  markdown_table(plan_markdown(plans[plans["target"] == t])), ""]
    try:
        errors = planner.validate(table)
    except AlworkError as exc:
        notes.append(f"planner not validated: {exc}")
        return lines
    errors.to_csv(out / "plan_validation.csv", index=False)
    return lines + ["Validation: each seed of random fitted on the first half of its rounds (and its "
                    f"reference) predicts the rest: {validation_summary(errors)}.", ""]
