"""The report's sentences on winners, losers and ties, generated from the paired table.

Every sentence is a function of one row (or one metric's rows) of
:func:`alwork.study.paired.paired_table`, so the words cannot say more than the numbers:

- a **primary** (pre-registered) rule is better or worse than the baseline only where its
  Holm-adjusted t p-value is below alpha; an **exploratory** one where its uncorrected
  p-value is, and its sentence says it is uncorrected;
- a **tie** states what it rules out: the gains above the t interval's upper bound (and
  losses below its lower one), and the effect the design detects with 80 % power;
- the sign-flip test, which assumes no distribution, is quoted beside, and a verdict it
  does not confirm says so;
- the A/A **control** is a check of the intervals' calibration (a calibrated interval
  holds its zero in 95 % of studies), never a threshold for the others.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import pandas as pd

__all__ = ["verdict", "verdict_lines", "summary_line"]


def _num(v, fmt: str = "+.3f") -> str:
    return format(float(v), fmt) if v is not None and math.isfinite(float(v)) else "n/a"


def _finite(v) -> bool:
    return v is not None and math.isfinite(float(v))


def _p(v) -> str:
    if v is None or not math.isfinite(float(v)):
        return "n/a"
    return "< 0.001" if float(v) < 0.001 else f"= {float(v):.3f}"


def _decision(row, alpha: float) -> str:
    """'better', 'worse' or 'tie' from the row's (Holm-adjusted for primaries) p-value."""
    p = row["p_holm"] if row["role"] == "primary" else row["p_t"]
    if p is None or not math.isfinite(float(p)) or float(p) >= alpha:
        return "tie"
    return "better" if float(row["aubc_diff"]) > 0 else "worse"


def verdict(row, min_seeds: int = 3, level: float = 0.95, m: int = 1) -> str:
    """One sentence on a paired row (a mapping with the columns of ``paired.csv``).

    No verdict from fewer than ``min_seeds`` seeds, nor for a strategy sharing no seed
    with the baseline. ``m``: the number of primaries, the level of the sign-flip check
    of a primary's verdict (``alpha / m``, as Holm's first step). A row without a drive
    bootstrap (nan ``ci_low``, ``ci_high``: :mod:`alwork.study.seed_paired`) is read on its
    seed-level numbers alone.
    """
    alpha = 1.0 - level
    n = int(row["n_seeds"])
    base = str(row["baseline"])
    if not n:
        return f"{row['strategy']}: no seed shared with {base}, no comparison"
    role = str(row["role"])
    t_level = f"{level * 100:g} %" if role != "primary" else "Holm-Bonferroni"
    boot = (f", drive bootstrap [{_num(row['ci_low'])}, {_num(row['ci_high'])}]"
            if _finite(row.get("ci_low")) and _finite(row.get("ci_high")) else "")
    head = (f"{row['strategy']} vs {base} ({role}): AUBC {_num(row['aubc_diff'])}, "
            f"t interval ({t_level}) [{_num(row['t_low'])}, {_num(row['t_high'])}]{boot}, "
            f"from {n} seed{'s' if n != 1 else ''}")
    pvals = f"t p {_p(row['p_t'])}"
    if role == "primary":
        pvals += f", Holm p {_p(row['p_holm'])}"
    pvals += f", sign-flip p {_p(row['p_signflip'])}"
    if n < min_seeds:
        return f"{head}; fewer than {min_seeds} seeds, no verdict is possible"
    if role == "control":
        inside = float(row["t_low"]) <= 0 <= float(row["t_high"])
        check = ("holds zero, as a calibrated interval does in 95 % of studies" if inside else
                 "excludes zero: a 1-in-20 draw, or intervals too narrow for this design")
        return f"{head} ({pvals}): the A/A calibration check, its t interval {check}"
    decision = _decision(row, alpha)
    if decision == "tie":
        text = (f"{head} ({pvals}): a tie with {base}; it rules out a gain above {_num(row['t_high'])} and a "
                f"loss below {_num(row['t_low'])} AUBC, and this design detects {_num(row['mde'], '.3f')} "
                "with 80 % power")
    else:
        text = f"{head} ({pvals}): {decision} than {base}"
        if role == "exploratory":
            text += " (exploratory, uncorrected for multiple comparisons)"
        sign = row["p_signflip"]
        check = alpha / m if role == "primary" else alpha
        if 2.0 / 2**n >= check:
            text += (f"; the sign-flip test cannot confirm it from {n} seeds (its smallest p is "
                     f"{2.0 / 2**n:.3g}, the level {check:.3g})")
        elif sign is None or not math.isfinite(float(sign)) or float(sign) >= check:
            text += f"; the sign-flip test does not confirm it (p {_p(sign)}, the level {check:.3g})"
    return text


def verdict_lines(paired: pd.DataFrame, metric: str, baseline: str = "random", min_seeds: int = 3,
                  level: float = 0.95, gates: Mapping[str, str] | None = None) -> list[str]:
    """One :func:`verdict` per strategy but the baseline on ``metric``: the A/A control
    first, then the primaries, then the exploratory rules, each group by name.

    ``gates``: strategy -> its gate in words (:meth:`alwork.study.gate.Gate.words`),
    appended to that strategy's verdict, so that a tie of a score that ranks nothing is
    not read as a verdict on active learning."""
    rows = paired[(paired["metric"] == metric) & (paired["strategy"] != baseline)]
    order = {"control": 0, "primary": 1, "exploratory": 2}
    rows = rows.assign(_o=rows["role"].map(order).fillna(3)).sort_values(["_o", "strategy"], kind="stable")
    m = max(1, int((rows["role"] == "primary").sum()))
    gates = gates or {}
    return [verdict(r, min_seeds=min_seeds, level=level, m=m)
            + (f"; {gates[r['strategy']]}" if r["strategy"] in gates else "") for _, r in rows.iterrows()]


def summary_line(paired: pd.DataFrame, metric: str, baseline: str = "random", min_seeds: int = 3,
                 level: float = 0.95) -> str:
    """The winners, losers and ties on ``metric`` in one paragraph, primaries first."""
    alpha = 1.0 - level
    rows = paired[(paired["metric"] == metric) & paired["role"].isin(["primary", "exploratory"])
                  & (paired["n_seeds"] >= min_seeds)]
    if not len(rows):
        return (f"On `{metric}` no rule has {min_seeds} or more seeds shared with {baseline}: "
                "no verdict is possible.")
    baseline = str(rows["baseline"].iloc[0])
    parts = []
    for role, label in (("primary", "Primary rules (Holm-corrected)"),
                        ("exploratory", "Exploratory rules (uncorrected)")):
        group = rows[rows["role"] == role]
        if not len(group):
            continue
        decided = {d: [] for d in ("better", "worse", "tie")}
        for _, r in group.sort_values("strategy").iterrows():
            decided[_decision(r, alpha)].append(r)
        words = [f"better than {baseline}: " + ", ".join(f"{r['strategy']} ({_num(r['aubc_diff'])})"
                                                      for r in decided["better"])] if decided["better"] else []
        if decided["worse"]:
            words.append("worse: " + ", ".join(f"{r['strategy']} ({_num(r['aubc_diff'])})"
                                                for r in decided["worse"]))
        if decided["tie"]:
            words.append("tied: " + ", ".join(
                f"{r['strategy']} (gains above {_num(r['t_high'])} ruled out; detectable {_num(r['mde'], '.3f')})"
                for r in decided["tie"]))
        parts.append(f"{label}: " + "; ".join(words) + ".")
    return f"On `{metric}`: " + " ".join(parts)
