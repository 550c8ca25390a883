"""Paired AUBCs read off the rounds table: per acquired box, and on AP.

The paired table (:mod:`alwork.study.paired`) pairs frame-budget AUBCs of F1 from the
per-frame counts, so it can resample test drives. Two readings the issue asks for have no
per-frame counts behind them, and are made here from the rounds table's one value per
round, on the seeds alone (:func:`alwork.study.seed_paired.seed_paired`):

- **Per acquired box.** A study that buys frames compares rules at equal frames;
  annotation is paid per box, and a rule that picks crowded frames buys more boxes with
  each frame (in study v3 mi's 40 frames held 24 % more boxes than random's). On the box
  axis each run's learning curve (linear between rounds, as the trapezoid AUBC) is
  averaged over ``[0, B]``, where ``B`` is the fewest boxes any run of that seed had
  acquired by the last round every run of the study finished: every run of a seed is held
  to the same box range, so its per-box AUBCs pair as the frame AUBCs do.
- **On AP.** AP (R40) is not a sum over frames, so the drive bootstrap cannot re-weight
  it; on the frame axis ``B`` is the budget every run reached and the value is the plain
  AUBC of the round APs.

Neither reading was pre-registered, so every rule is exploratory here, uncorrected. A rule
that bought fewer boxes than random per frame is judged per box on a range that random's
last rounds exceed, and the other way round: ``B`` is the seed's minimum.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from alwork.errors import AlworkError
from alwork.study.paired import AA_CONTROL
from alwork.study.roles import FULL
from alwork.study.seed_paired import seed_paired
from alwork.study.tables import URBAN_SPLIT

__all__ = ["truncated_mean", "last_common_round", "run_aubcs", "rounds_paired", "BOX_AXIS", "FRAME_AXIS"]

BOX_AXIS = "acquired_boxes"
FRAME_AXIS = "acquired_frames"
_UNIT = {BOX_AXIS: "box", FRAME_AXIS: "frame"}


def truncated_mean(x, y, upto: float) -> float:
    """Mean of the piecewise-linear curve through ``(x [R], y [R])`` over ``[x[0], upto]``.

    ``x`` ascending (a repeat, a round that bought no box, adds no area); ``upto`` in
    ``(x[0], x[-1]]``. The curve is cut at
    ``upto`` (its value there interpolated), so this is the trapezoid AUBC of the part of
    the curve up to ``upto``, divided by ``upto - x[0]``.
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if len(x) != len(y) or len(x) < 2 or (np.diff(x) < 0).any():
        raise AlworkError("truncated_mean needs two or more points with ascending x")
    if not x[0] < upto <= x[-1]:
        raise AlworkError(f"upto {upto:g} must lie in ({x[0]:g}, {x[-1]:g}]")
    keep = x < upto
    xs = np.append(x[keep], upto)
    ys = np.append(y[keep], np.interp(upto, x, y))
    return float(((ys[1:] + ys[:-1]) * 0.5 * np.diff(xs)).sum() / (upto - x[0]))


def last_common_round(runs: pd.DataFrame) -> int:
    """The last round every run (strategy, seed) of ``runs`` reached: the smallest of the
    runs' largest ``round``. ``runs`` must hold at least one row."""
    return int(runs.groupby(["strategy", "seed"])["round"].max().min())


def _curves(table: pd.DataFrame, metric: str) -> pd.DataFrame:
    """The evaluated rounds of the non-reference runs, up to the last round all finished."""
    if metric not in table.columns:
        raise AlworkError(f"the rounds table has no column {metric!r}")
    runs = table[(table["strategy"] != FULL) & table[metric].notna()]
    if not len(runs):
        raise AlworkError(f"no run has evaluated {metric!r}")
    last = last_common_round(runs)
    if last < 1:
        raise AlworkError("an AUBC needs round 0 and an AL round evaluated by every run")
    return runs[runs["round"] <= last]


def run_aubcs(table: pd.DataFrame, metric: str, axis: str = BOX_AXIS) -> pd.DataFrame:
    """One AUBC per run on ``axis`` (:data:`BOX_AXIS` or :data:`FRAME_AXIS`): columns
    ``strategy, seed, value, upto``.

    ``table``: a rounds table (:func:`alwork.study.tables.rounds_table`). ``upto`` is the
    seed's range ``B`` on ``axis`` (module docstring), the same for every run of the seed.
    """
    if axis not in (BOX_AXIS, FRAME_AXIS):
        raise AlworkError(f"axis must be {BOX_AXIS!r} or {FRAME_AXIS!r}, got {axis!r}")
    runs = _curves(table, metric)
    upto = runs.groupby(["strategy", "seed"])[axis].max().groupby(level="seed").min()
    rows = []
    for (strategy, s), run in runs.groupby(["strategy", "seed"], sort=True):
        run = run.sort_values("round")
        b = float(upto.loc[s])
        if b <= 0:
            raise AlworkError(f"a run of seed {s} acquired no {_UNIT[axis]}: no range to average over")
        rows.append(dict(strategy=strategy, seed=int(s), upto=b, value=truncated_mean(run[axis], run[metric], b)))
    return pd.DataFrame(rows, columns=["strategy", "seed", "value", "upto"])


def rounds_paired(table: pd.DataFrame, metrics: Sequence[str], axis: str = BOX_AXIS, split: str = URBAN_SPLIT,
                  baseline: str = "random", control: str | None = AA_CONTROL) -> pd.DataFrame:
    """:func:`seed_paired` of :func:`run_aubcs` on ``split`` for each of ``metrics``
    (``"f1@0.5"``: the rounds table's ``"<split> f1@0.5"``), stacked with a ``metric``
    column and ``upto``, the mean over seeds of the range ``B``. Every rule but the
    baseline and the control is exploratory (neither reading was pre-registered)."""
    parts = []
    for metric in metrics:
        values = run_aubcs(table, f"{split} {metric}", axis)
        paired = seed_paired(values[["strategy", "seed", "value"]], baseline, control)
        paired.insert(1, "metric", metric)
        paired.insert(2, "upto", float(values.groupby("seed")["upto"].first().mean()))
        parts.append(paired)
    return pd.concat(parts, ignore_index=True)
