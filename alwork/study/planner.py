"""Label budget planner: a learning curve fitted per seed, and the labels a target needs.

Pure functions of :func:`alwork.study.tables.rounds_table` (any DataFrame with the
columns ``strategy, seed, round``, the budget axis' column and the metric will do).

Model and conventions:

- **The curve** is an inverse power law ``f(n) = a - b * n**(-c)`` with ``a`` the plateau
  (in [0, 1], the metric's range), ``b >= 0`` and ``c > 0``.
- **n is the labels on the study's budget axis**
  (:func:`alwork.study.tables.budget_axis`): acquired pool frames (labeled by rounds
  >= 1), or their boxes for a study budgeted in boxes, the x of the paired AUBC, so the
  planner's numbers read in the unit the rounds were charged in (``unit`` in the plan).
  Round 0 sits at n = 0, where ``n**(-c)`` diverges, so it is measured but not fitted;
  a run needs :data:`MIN_ROUNDS` evaluated rounds >= 1 (three parameters).
- **The fit** is least squares per (strategy, seed): for each ``c`` on a log grid the
  best ``(a, b)`` is a linear least-squares problem solved in closed form within the
  bounds (the optimum of a convex quadratic is the unconstrained one, or lies on an edge
  of the feasible set), then ``c`` is refined by golden-section search on log c between
  the best grid point's neighbours.
- **The anchor** (default on): a seed's full-pool reference is one more point of every
  strategy's curve of that seed, at n = the whole pool (every strategy ends there, and
  the reference is trained by the same rule). Without it three or four early rounds
  leave the plateau free and a target beyond the last round is a guess (the fit runs to
  the bound a = 1); with it a target below the reference is interpolated.
- **Labels needed**: ``n* = (b / (a - target)) ** (1 / c)`` when ``a > target``;
  otherwise the fitted plateau is below the target and the need is infinite
  ("unreachable"): the curve is never extrapolated past its own plateau.
- **Reached at round 0**: a run whose round 0 (n = 0) already measures the target
  needs n* = 0 ("interpolated"), whatever its fit, as the report's labels-saved table
  reads it.
- **Marks**: a seed's n* is "interpolated" when it is at most the seed's last fitted
  n, the anchor's where it was used (the curve was measured from round 0 at n = 0 up to
  there) and "extrapolated" beyond.
- **Across seeds**: the median and mean of the seeds' n* (an unreachable seed counts as
  infinite, so the mean is infinite unless every seed reaches the target) and, as the
  interval, the **min-max over seeds**: with 2 to 5 seeds a t interval rests on a spread
  estimated from too few values, and the min-max shows every seed (as the study's bands).
  A strategy's status is that of its median: unreachable where it is infinite,
  extrapolated where it lies beyond the median last measured n. Runs with fewer than
  :data:`MIN_ROUNDS` fitted rounds (a study in progress) are left out and counted.
- **Validation** (:func:`validate`): each seed of random is fitted on the first half of
  its rounds and predicts the rest, the error in metric units and relative to the
  measured value: how far the curve can be trusted beyond its last round.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from alwork.errors import AlworkError
from alwork.study.budget import reference_values, require_metric
from alwork.study.roles import FULL
from alwork.study.tables import (
    BASELINE,
    TARGET_METRIC,
    URBAN_SPLIT,
    BudgetAxis,
    axis_unit,
    budget_axis,
    check_axis,
    strategy_key,
)

__all__ = [
    "MIN_ROUNDS",
    "PLAN_COLUMNS",
    "VALIDATE_COLUMNS",
    "INTERPOLATED",
    "EXTRAPOLATED",
    "UNREACHABLE",
    "TOO_SHORT",
    "PowerLaw",
    "fit",
    "predict",
    "labels_for_target",
    "check_target",
    "resolve_metric",
    "resolve_axis",
    "seed_plan",
    "plan_table",
    "validate",
]

MIN_ROUNDS = 3  # fitted rounds (n > 0) a run needs: the curve has three parameters
C_BOUNDS = (1e-2, 5.0)  # exponents outside describe no learning curve seen in practice
C_GRID = np.geomspace(*C_BOUNDS, 241)
INTERPOLATED, EXTRAPOLATED, UNREACHABLE = "interpolated", "extrapolated", "unreachable"
TOO_SHORT = "too few rounds"  # a run (or strategy) with fewer than MIN_ROUNDS fitted rounds

PLAN_COLUMNS = [
    "strategy", "metric", "threshold", "seeds", "seeds_short", "seeds_reached", "seeds_extrapolated",
    "plateau", "n_median", "n_mean", "n_low", "n_high", "measured_to", "status", "unit",
]  # fmt: skip
# Of a frame study; validate() names the fifth column after the study's budget axis.
VALIDATE_COLUMNS = [
    "strategy", "seed", "fitted_rounds", "round", "acquired_frames", "measured", "predicted",
    "error", "abs_error", "rel_error",
]  # fmt: skip


@dataclass(frozen=True)
class PowerLaw:
    """A fitted ``f(n) = a - b * n**(-c)``; ``rmse`` of the fit in metric units over its
    ``points`` rounds, ``n_last`` the largest fitted n (acquired frames or boxes)."""

    a: float
    b: float
    c: float
    rmse: float
    points: int
    n_last: float


def _ab(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Least-squares ``(a, b, sse)`` of ``y ~ a - b x`` with a in [0, 1], b >= 0.

    The objective is a convex quadratic in (a, b): if the unconstrained optimum is
    feasible it is the answer, else the optimum lies on an edge (b = 0, a = 0 or a = 1),
    each a one-dimensional problem whose minimiser is its stationary point clipped.
    """
    xx = float(x @ x)
    design = np.stack([np.ones_like(x), -x], axis=1)
    (a, b), *_ = np.linalg.lstsq(design, y, rcond=None)
    candidates = [(float(a), float(b))] if 0.0 <= a <= 1.0 and b >= 0.0 else []
    if not candidates:
        candidates = [
            (float(np.clip(y.mean(), 0.0, 1.0)), 0.0),
            (0.0, max(0.0, -float(x @ y) / xx)),
            (1.0, max(0.0, float(x @ (1.0 - y)) / xx)),
        ]
    best = min(candidates, key=lambda ab: float(((ab[0] - ab[1] * x - y) ** 2).sum()))
    return best[0], best[1], float(((best[0] - best[1] * x - y) ** 2).sum())


def _checked_points(n, y, what: str) -> tuple[np.ndarray, np.ndarray]:
    n = np.asarray(n, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if len(n) != len(y):
        raise AlworkError(f"{what}: n and values differ in length ({len(n)} and {len(y)})")
    if not (np.isfinite(n).all() and np.isfinite(y).all()):
        raise AlworkError(f"{what}: n and values must be finite")
    if (n <= 0).any():
        raise AlworkError(f"{what}: n must be > 0 (round 0, at 0 acquired labels, is not fitted)")
    if len(np.unique(n)) != len(n):
        raise AlworkError(f"{what}: repeated n (two rounds at the same acquired labels)")
    if len(n) < MIN_ROUNDS:
        raise AlworkError(f"{what}: {len(n)} measured round(s) >= 1, the fit needs at least {MIN_ROUNDS}")
    return n, y


def fit(n, y, what: str = "fit") -> PowerLaw:
    """Least-squares inverse power law through the points ``(n [R], y [R])``.

    Args:
        n: acquired frames (or boxes) of each round, > 0, distinct, at least
            :data:`MIN_ROUNDS`.
        y: the metric at each, in [0, 1].
        what: names the curve in an error.

    Returns:
        The :class:`PowerLaw` minimising the sum of squared residuals with a in [0, 1],
        b >= 0 and c in :data:`C_BOUNDS`. Where the best is flat (b = 0), c is
        unidentified and reported as the grid's choice.
    """
    n, y = _checked_points(n, y, what)
    # Work in u = n / n_max: x = u^-c is 1 at the last round whatever c, so the scaled b
    # stays of the order of the metric's range instead of n_max^c; rescaled back after.
    scale = float(n.max())
    u = n / scale

    def sse(log_c: float) -> float:
        return _ab(u ** -math.exp(log_c), y)[2]

    logs = np.log(C_GRID)
    values = np.array([sse(t) for t in logs])
    k = int(np.argmin(values))
    lo, hi = logs[max(k - 1, 0)], logs[min(k + 1, len(logs) - 1)]
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    p, q = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    fp, fq = sse(p), sse(q)
    for _ in range(60):  # brackets shrink by 0.618 each step: 60 reach 1e-12 of the grid step
        if fp <= fq:
            hi, q, fq = q, p, fp
            p = hi - ratio * (hi - lo)
            fp = sse(p)
        else:
            lo, p, fp = p, q, fq
            q = lo + ratio * (hi - lo)
            fq = sse(q)
    best_t = min((logs[k], values[k]), (p, fp), (q, fq), key=lambda tv: tv[1])[0]
    c = math.exp(best_t)
    a, b_scaled, s = _ab(u**-c, y)
    # a - b' (n / scale)^-c = a - (b' scale^c) n^-c
    return PowerLaw(a=a, b=b_scaled * scale**c, c=c, rmse=math.sqrt(s / len(n)), points=len(n),
                    n_last=scale)


def predict(law: PowerLaw, n) -> np.ndarray:
    """``f(n) = a - b n^-c`` at acquired labels ``n [...]`` (> 0, the fit's unit), same shape."""
    n = np.asarray(n, dtype=np.float64)
    return law.a - law.b * n ** (-law.c)


def labels_for_target(law: PowerLaw, target: float) -> float:
    """Acquired labels n* (the fit's unit) where the fitted curve reaches ``target``:
    ``(b / (a - target)) ** (1 / c)``; 0 when the curve is flat at or above it (b = 0);
    ``inf`` when the plateau a is not above ``target`` (unreachable, never extrapolated)."""
    if not law.a > target:
        return math.inf
    if law.b == 0:
        return 0.0
    with np.errstate(over="ignore"):
        return float(np.float64(law.b / (law.a - target)) ** (1.0 / law.c))


def check_target(target: float | None, target_f1: float | None) -> None:
    """Refuse anything but exactly one of ``target`` (a fraction of the full-pool
    reference, in (0, 1]) and ``target_f1`` (an absolute metric value, in (0, 1])."""
    if (target is None) == (target_f1 is None):
        raise AlworkError("give exactly one of --target (fraction of the full-pool reference) and --target-f1")
    if target is not None and not 0.0 < target <= 1.0:
        raise AlworkError(f"--target is a fraction of the full-pool reference in (0, 1], got {target:g}")
    if target_f1 is not None and not 0.0 < target_f1 <= 1.0:
        raise AlworkError(f"--target-f1 is a metric value in (0, 1], got {target_f1:g}")


def resolve_metric(table: pd.DataFrame, metric: str) -> str:
    """The column of ``metric``: itself, or a bare metric name (``f1@0.7``) on the urban
    test split, as the report's; refuses a metric the table lacks."""
    if metric not in table.columns and f"{URBAN_SPLIT} {metric}" in table.columns:
        metric = f"{URBAN_SPLIT} {metric}"
    require_metric(table, metric)
    return metric


def resolve_axis(table: pd.DataFrame, axis: str | None = None) -> BudgetAxis:
    """The budget axis to fit on: ``axis`` if given, else the study's
    (:func:`alwork.study.tables.budget_axis`, which refuses a study mixing units)."""
    return budget_axis(table) if axis is None else check_axis(axis)


def _runs(table: pd.DataFrame, metric: str, axis: BudgetAxis, strategies: Sequence[str] | None = None):
    """``(strategy, seed, rounds [R], n [R], y [R])`` of each run's evaluated rounds >= 1
    sorted by round, ``n`` the column ``axis``, the full-pool reference left out, runs in
    display order."""
    missing = [c for c in ("strategy", "seed", "round", axis) if c not in table.columns]
    if missing:
        raise AlworkError(f"the rounds table lacks column(s) {', '.join(missing)}")
    rows = table[(table["strategy"] != FULL) & table[metric].notna() & (table["round"] >= 1)]
    if strategies is not None:
        rows = rows[rows["strategy"].isin(list(strategies))]
    keys = sorted({(str(s), int(k)) for s, k in zip(rows["strategy"], rows["seed"])},
                  key=lambda sk: (strategy_key(sk[0]), sk[1]))
    for strategy, seed in keys:
        run = rows[(rows["strategy"] == strategy) & (rows["seed"] == seed)].sort_values("round")
        yield (strategy, seed, run["round"].to_numpy(int), run[axis].to_numpy(float),
               run[metric].to_numpy(float))


def _round0_values(table: pd.DataFrame, metric: str) -> dict[tuple[str, int], float]:
    """``(strategy, seed) -> metric`` at round 0 of each run (the reference left out)."""
    if "round" not in table.columns:
        return {}
    rows = table[(table["strategy"] != FULL) & (table["round"] == 0) & table[metric].notna()]
    return {(str(s), int(k)): float(v) for s, k, v in zip(rows["strategy"], rows["seed"], rows[metric])}


def _thresholds(table: pd.DataFrame, metric: str, target: float | None, target_f1: float | None):
    """A function seed -> the metric value to reach: ``target_f1``, or ``target`` times
    the seed's full-pool reference (the mean of the others' for a seed without one, as
    :func:`alwork.study.budget.labels_saved`)."""
    check_target(target, target_f1)
    if target_f1 is not None:
        return lambda seed: float(target_f1)
    refs = reference_values(table, metric)
    if not len(refs):
        raise AlworkError(f"the study has no evaluated full-pool reference of {metric!r} above 0: "
                          "give an absolute --target-f1 instead of --target")
    fallback = float(refs.mean())
    return lambda seed: float(target) * float(refs.get(seed, fallback))


def _anchors(table: pd.DataFrame, metric: str, axis: BudgetAxis) -> dict[int, tuple[float, float]]:
    """Per seed, ``(acquired labels on axis, metric)`` of its full-pool reference: the point of
    every strategy's curve at which the whole pool is labeled (every strategy ends there,
    trained by the same rule), so a fit through it interpolates instead of guessing the
    plateau from a few early rounds."""
    full = table[(table["strategy"] == FULL) & table[metric].notna() & (table["round"] >= 1)]
    out = {}
    for seed, rows in full.groupby("seed"):
        last = rows.sort_values("round").iloc[-1]
        out[int(seed)] = (float(last[axis]), float(last[metric]))
    return out


def _with_anchor(n: np.ndarray, y: np.ndarray, point: tuple[float, float] | None):
    """``(n, y)`` with the reference point appended when it lies beyond the run's rounds."""
    if point is None or point[0] <= n.max():
        return n, y
    return np.append(n, point[0]), np.append(y, point[1])


def seed_plan(
    table: pd.DataFrame,
    target: float | None = None,
    target_f1: float | None = None,
    metric: str = TARGET_METRIC,
    anchor: bool = True,
    axis: BudgetAxis | None = None,
) -> pd.DataFrame:
    """One fit per (strategy, seed) and the labels it needs (module docstring).

    With ``anchor`` (the default), each run's fit also goes through its seed's full-pool
    reference (:func:`_anchors`), where the study has one. ``axis``: the rounds-table
    column n is read from (default the study's, :func:`resolve_axis`).

    Returns:
        ``strategy, seed, rounds, n_last, threshold, a, b, c, rmse, n_star, status,
        anchored``: ``rounds`` the fitted rounds (the anchor not counted), ``n_last`` the
        last fitted n (the anchor's where it was used),
        ``n_star`` acquired labels on ``axis`` (inf: unreachable), ``status`` interpolated /
        extrapolated / unreachable, or :data:`TOO_SHORT` (fit and n_star NaN) for a run
        with fewer than :data:`MIN_ROUNDS` evaluated rounds >= 1 (a study in progress:
        such runs are left out of the plan, not refused one by one).

    Raises:
        AlworkError: bad target (:func:`check_target`), unknown metric, no reference
            for a fractional target, a study mixing budget units, or no run with
            :data:`MIN_ROUNDS` rounds.
    """
    metric = resolve_metric(table, metric)
    axis = resolve_axis(table, axis)
    threshold_of = _thresholds(table, metric, target, target_f1)
    anchors = _anchors(table, metric, axis) if anchor else {}
    start = _round0_values(table, metric)
    rows, most = [], 0
    for strategy, seed, _, n, y in _runs(table, metric, axis):
        threshold = threshold_of(seed)
        most = max(most, len(n))
        if len(n) < MIN_ROUNDS:
            rows.append([strategy, seed, len(n), float(n.max()), threshold, *[math.nan] * 5, TOO_SHORT,
                         False])
            continue
        fn, fy = _with_anchor(n, y, anchors.get(seed))
        law = fit(fn, fy, f"{strategy} seed {seed}")
        n_star = labels_for_target(law, threshold)
        status = UNREACHABLE if math.isinf(n_star) else INTERPOLATED if n_star <= law.n_last else EXTRAPOLATED
        if start.get((strategy, seed), -math.inf) >= threshold:
            n_star, status = 0.0, INTERPOLATED
        rows.append([strategy, seed, len(n), law.n_last, threshold, law.a, law.b, law.c, law.rmse,
                     n_star, status, len(fn) > len(n)])
    if most < MIN_ROUNDS:
        raise AlworkError(f"no run of the study has {MIN_ROUNDS} evaluated rounds >= 1 of {metric!r} "
                          f"(the most any has: {most}); the curve has three parameters")
    return pd.DataFrame(rows, columns=["strategy", "seed", "rounds", "n_last", "threshold", "a", "b", "c",
                                       "rmse", "n_star", "status", "anchored"])


def plan_table(
    table: pd.DataFrame,
    target: float | None = None,
    target_f1: float | None = None,
    metric: str = TARGET_METRIC,
    anchor: bool = True,
    axis: BudgetAxis | None = None,
) -> pd.DataFrame:
    """Per strategy, the labels needed to reach the target, on the study's budget axis
    (module docstring).

    Args:
        table: the study's rounds table.
        target: fraction of each seed's full-pool reference value of ``metric``, (0, 1].
        target_f1: or an absolute value of ``metric``, (0, 1]; exactly one of the two.
        metric: a rounds-table column (default the report's urban F1@0.5), or a bare
            metric name on the urban test split.
        anchor: fit through each seed's full-pool reference (:func:`seed_plan`).
        axis: the budget axis (default the study's, :func:`resolve_axis`).

    Returns:
        One row per strategy in display order, the reference excluded: ``strategy,
        metric, threshold`` (mean over seeds), ``seeds`` (fitted), ``seeds_short`` (left
        out, :data:`TOO_SHORT`), ``seeds_reached, seeds_extrapolated, plateau`` (median
        fitted a), ``n_median, n_mean, n_low,
        n_high`` (acquired labels in ``unit``; the interval is the min-max over seeds; inf
        where unreachable), ``measured_to`` (median last measured n), ``status``
        (of the median: interpolated / extrapolated / unreachable; :data:`TOO_SHORT`
        where no seed could be fitted, its numbers NaN), ``unit`` (``'frames'`` or
        ``'boxes'``: the axis the n columns are on).
    """
    metric = resolve_metric(table, metric)
    axis = resolve_axis(table, axis)
    unit = axis_unit(axis)
    seeds = seed_plan(table, target, target_f1, metric, anchor, axis)
    rows = []
    for strategy, runs in seeds.groupby("strategy", sort=False):
        own = runs[runs["status"] != TOO_SHORT]
        head = [strategy, metric, float(runs["threshold"].mean()), len(own), len(runs) - len(own)]
        if not len(own):
            rows.append([*head, 0, 0, *[math.nan] * 6, TOO_SHORT, unit])
            continue
        n = own["n_star"].to_numpy(float)
        median = float(np.median(n))
        measured = float(np.median(own["n_last"]))
        status = UNREACHABLE if math.isinf(median) else EXTRAPOLATED if median > measured else INTERPOLATED
        rows.append([*head, int(np.isfinite(n).sum()), int((own["status"] == EXTRAPOLATED).sum()),
                     float(np.median(own["a"])), median, float(np.mean(n)), float(n.min()), float(n.max()),
                     measured, status, unit])
    return pd.DataFrame(rows, columns=PLAN_COLUMNS)


def validate(table: pd.DataFrame, metric: str = TARGET_METRIC, strategy: str = BASELINE,
             anchor: bool = True, axis: BudgetAxis | None = None) -> pd.DataFrame:
    """Hold-out check of the curve: each seed of ``strategy`` is fitted on the first half
    of its evaluated rounds >= 1 (``ceil(R / 2)``, at least :data:`MIN_ROUNDS`), and with
    ``anchor`` its full-pool reference as :func:`seed_plan` does, and predicts each later
    round; n on ``axis`` (default the study's, :func:`resolve_axis`).

    Returns:
        One row per predicted round: ``strategy, seed, fitted_rounds, round,`` n (the
        column named by the axis: ``acquired_frames`` or ``acquired_boxes``), ``measured,
        predicted, error`` (predicted - measured, metric units), ``abs_error``,
        ``rel_error`` (abs_error / measured; NaN where measured is 0).

    Raises:
        AlworkError: no seed of ``strategy`` has a round left after the fitted ones
            (it needs at least :data:`MIN_ROUNDS` + 1 evaluated rounds >= 1).
    """
    metric = resolve_metric(table, metric)
    axis = resolve_axis(table, axis)
    anchors = _anchors(table, metric, axis) if anchor else {}
    rows, most = [], 0
    for _, seed, rnd, n, y in _runs(table, metric, axis, [strategy]):
        most = max(most, len(n))
        k = max(MIN_ROUNDS, math.ceil(len(n) / 2))
        if len(n) - k < 1:
            continue
        law = fit(*_with_anchor(n[:k], y[:k], anchors.get(seed)), f"{strategy} seed {seed}")
        pred = predict(law, n[k:])
        for r, x, m, p in zip(rnd[k:], n[k:], y[k:], pred):
            err = float(p - m)
            rows.append([strategy, seed, k, int(r), float(x), float(m), float(p), err, abs(err),
                         abs(err) / m if m != 0 else math.nan])
    if not rows:
        raise AlworkError(f"validation needs a seed of {strategy!r} with at least {MIN_ROUNDS + 1} evaluated "
                          f"rounds >= 1 of {metric!r} (the most any has: {most})")
    # The n column says its unit by name, as in the rounds table.
    return pd.DataFrame(rows, columns=[axis if c == "acquired_frames" else c for c in VALIDATE_COLUMNS])
