"""Paired statistics of an active-learning study: AUBC, its paired bootstrap, label needs.

Input is one long table ``counts`` with a row per (strategy, seed, round, test frame):
``strategy, seed, round, budget, frame_key, tp, fp, fn`` at one IoU threshold. ``budget``
is the labels acquired by the round on the study's budget axis
(:func:`alwork.study.tables.budget_axis`): acquired frames, or acquired boxes for a study
budgeted in boxes; every number here that is "labels" is in that unit. Round 0 of every
run of a seed is the same highway-trained model; the runs of one seed are evaluated on
the same urban test frames, other seeds on other frames.

Method:

- F1 of a run at a round comes from the counts summed over its test frames (micro F1,
  as :func:`alwork.eval.metrics.precision_recall_f1`: 0 where tp = 0).
- AUBC (area under the budget curve) is the trapezoid area of F1 against the budget
  (acquired frames or boxes) divided by the budget range, so it reads as the mean F1
  over that range and stays comparable between studies with different budgets. It is taken over the rounds
  every run completed (:func:`common_rounds`): a baseline that ran longer must not get
  credit for its extra rounds. A run that has finished no AL round (round 0 alone: just
  started, or a seed dropped half way) is left out: its one point is the same model
  every run of its seed starts from, and counting it would shrink every run's span to
  round 0, an "area" of one point that reads as a difference of exactly zero.
- A strategy is compared with the baseline seed by seed (the seed fixes the test frames
  and the starting model, so the paired difference cancels most of their noise); the
  estimate is the mean of the per-seed AUBC differences.
- Its interval is a hierarchical percentile bootstrap with both sources of noise: the
  seeds are resampled, and within each drawn seed its test frames are resampled
  (multinomial weights), the same weights applied to the strategy, the baseline and
  every round, since they all saw those very frames.
- Each strategy's bootstrap starts from ``default_rng(seed)``: its interval does not
  depend on which other strategies are in the table, and strategies with the same seeds
  and frame counts see the same draws (common random numbers), so the A/A control's
  interval is a fair noise floor for the others.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from alwork.errors import AlworkError

__all__ = [
    "COLUMNS",
    "f1_of_counts",
    "aubc",
    "curves",
    "common_rounds",
    "with_al_rounds",
    "paired_aubc",
    "labels_needed",
    "verdict",
]

COLUMNS = ("strategy", "seed", "round", "budget", "frame_key", "tp", "fp", "fn")
RUN = ["strategy", "seed"]
PAIRED_COLUMNS = ["strategy", "n_seeds", "aubc", "aubc_diff", "ci_low", "ci_high"]


def f1_of_counts(tp, fp, fn) -> np.ndarray:
    """Elementwise F1 = 2tp / (2tp + fp + fn) of (summed) counts, broadcast together.

    Equal to ``precision_recall_f1``'s F1, with 0 where the denominator is 0 (tp = 0
    gives 0 in every case).
    """
    tp, fp, fn = (np.asarray(a, dtype=np.float64) for a in (tp, fp, fn))
    num = 2.0 * tp
    den = num + fp + fn
    num, den = np.broadcast_arrays(num, den)
    return np.divide(num, den, out=np.zeros(den.shape), where=den > 0)


def _sorted_curve(budget, f1, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)`` sorted by x, refusing empty, mismatched, non-finite or repeated x."""
    x = np.asarray(budget, dtype=np.float64).reshape(-1)
    y = np.asarray(f1, dtype=np.float64).reshape(-1)
    if len(x) != len(y) or not len(x):
        raise AlworkError(f"{what}: budget and f1 must be non-empty and of one length, got {len(x)} and {len(y)}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise AlworkError(f"{what}: budget and f1 must be finite")
    order = np.argsort(x, kind="stable")
    x, y = x[order], y[order]
    if (np.diff(x) == 0).any():
        raise AlworkError(f"{what}: repeated budget value {x[1:][np.diff(x) == 0][0]:g}")
    return x, y


def _trapezoid_mean(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Trapezoid area of ``y [..., R]`` over sorted ``x [R]`` divided by the x range."""
    if len(x) == 1:
        return y[..., 0]
    area = ((y[..., 1:] + y[..., :-1]) * 0.5 * np.diff(x)).sum(axis=-1)
    return area / (x[-1] - x[0])


def aubc(budget, f1) -> float:
    """Area under the budget curve, normalised by the budget range.

    Args:
        budget: ``[R]`` labels acquired at each point, acquired frames or boxes (any
            order, no repeats).
        f1: ``[R]`` F1 at each point.

    Returns:
        Trapezoid area over the points sorted by budget, divided by
        ``max(budget) - min(budget)``: the mean F1 over the budget range, in [0, 1].
        A single point returns its F1.
    """
    x, y = _sorted_curve(budget, f1, "aubc")
    return float(_trapezoid_mean(x, y))


def _checked(counts: pd.DataFrame) -> pd.DataFrame:
    missing = [c for c in COLUMNS if c not in counts.columns]
    if missing:
        raise AlworkError(f"counts lacks column(s) {', '.join(missing)} (needs {', '.join(COLUMNS)})")
    if not len(counts):
        raise AlworkError("counts has no rows")
    if (counts[["tp", "fp", "fn"]] < 0).to_numpy().any() or counts[["tp", "fp", "fn"]].isna().to_numpy().any():
        raise AlworkError("counts has negative or missing tp / fp / fn")
    dup = counts.duplicated(["strategy", "seed", "round", "frame_key"])
    if dup.any():
        row = counts[dup].iloc[0]
        raise AlworkError(
            f"counts repeats frame {row['frame_key']!r} in {row['strategy']} seed {row['seed']} round {row['round']}"
        )
    per_round = counts.groupby(["strategy", "seed", "round"])["budget"].nunique()
    if (per_round > 1).any():
        strategy, seed, rnd = per_round[per_round > 1].index[0]
        raise AlworkError(f"{strategy} seed {seed} round {rnd} has more than one budget value")
    return counts


def curves(counts: pd.DataFrame) -> pd.DataFrame:
    """Learning curves: counts summed over test frames per run and round, with their F1.

    Returns:
        ``strategy, seed, round, budget, tp, fp, fn, f1``, one row per
        (strategy, seed, round), sorted by those (``budget`` as in ``counts``).
    """
    counts = _checked(counts)
    keys = ["strategy", "seed", "round", "budget"]
    out = counts.groupby(keys, sort=True, as_index=False)[["tp", "fp", "fn"]].sum()
    out["f1"] = f1_of_counts(out["tp"], out["fp"], out["fn"])
    return out.reset_index(drop=True)


def with_al_rounds(counts: pd.DataFrame) -> pd.DataFrame:
    """``counts`` without the runs that have finished no AL round (round 0 alone)."""
    return counts[counts.groupby(RUN)["round"].transform("max") > 0]


def common_rounds(counts: pd.DataFrame, strategies: Sequence[str] | None = None) -> list[int]:
    """Rounds run by every run that has finished an AL round (every seed of every strategy
    in ``strategies``, default all), sorted; empty when there are none."""
    counts = _checked(counts)
    if strategies is not None:
        unknown = sorted(set(strategies) - set(counts["strategy"]))
        if unknown:
            raise AlworkError(f"counts has no rows for strategy {', '.join(map(str, unknown))}")
        counts = counts[counts["strategy"].isin(list(strategies))]
    per_run = with_al_rounds(counts).groupby(RUN)["round"].agg(lambda r: set(r.tolist()))
    if per_run.empty:
        return []
    return sorted(int(r) for r in set.intersection(*per_run.tolist()))


def _run_arrays(run: pd.DataFrame, rounds: list[int], name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(frame_keys [F], counts [F, R*3], budget [R])`` of one run over ``rounds``.

    Every round must hold the same test frames: the bootstrap weights a frame once for
    the whole curve.
    """
    run = run[run["round"].isin(rounds)]
    have = set(run["round"].tolist())
    lacking = [r for r in rounds if r not in have]
    if lacking:
        raise AlworkError(f"{name} has no round {lacking[0]}")
    keys = np.sort(run["frame_key"].unique())
    per_round = run.groupby("round")["frame_key"].nunique()
    if len(run) != len(keys) * len(rounds) or (per_round != len(keys)).any():
        raise AlworkError(f"{name} does not evaluate the same test frames in every round")
    run = run.sort_values(["frame_key", "round"])
    c = run[["tp", "fp", "fn"]].to_numpy(dtype=np.float64).reshape(len(keys), len(rounds) * 3)
    x = run.drop_duplicates("round").set_index("round").loc[rounds, "budget"]
    return keys, c, x.to_numpy(dtype=np.float64)


def _aubc_rows(w: np.ndarray, c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """AUBC ``[B]`` of a run whose frames get weights ``w [B, F]``; ``c [F, R*3]``."""
    s = (w @ c).reshape(len(w), len(x), 3)
    f1 = f1_of_counts(s[..., 0], s[..., 1], s[..., 2])
    order = np.argsort(x, kind="stable")
    if (np.diff(x[order]) == 0).any():
        raise AlworkError("a run has two rounds with the same budget")
    return _trapezoid_mean(x[order], f1[:, order])


def paired_aubc(
    counts: pd.DataFrame,
    baseline: str = "random",
    rounds: Sequence[int] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> pd.DataFrame:
    """AUBC of each strategy and its seed-paired difference to ``baseline``, with a CI.

    Args:
        counts: per-frame counts (module docstring).
        baseline: the strategy every other one is compared with.
        rounds: rounds the AUBC spans; default :func:`common_rounds` of all strategies.
        n_boot: bootstrap replicates.
        seed: seed of each strategy's ``np.random.default_rng``.
        level: coverage of the percentile interval.

    Returns:
        One row per strategy, baseline first then by name: ``strategy, n_seeds, aubc,
        aubc_diff, ci_low, ci_high``. ``aubc`` is the mean over all the strategy's seeds
        of its AUBC; ``n_seeds`` counts the seeds it shares with the baseline (the
        baseline: its own), over which ``aubc_diff`` is the mean of per-seed differences.
        The baseline reads diff 0 and interval [0, 0]; a strategy sharing no seed, NaN.
    """
    counts = _checked(counts)
    if not (0 < level < 1) or n_boot < 1:
        raise AlworkError(f"need 0 < level < 1 and n_boot >= 1, got level {level} and n_boot {n_boot}")
    if not (counts["strategy"] == baseline).any():
        raise AlworkError(f"counts has no rows for the baseline strategy {baseline!r}")
    rounds = sorted(int(r) for r in (common_rounds(counts) if rounds is None else rounds))
    if len(rounds) < 2:
        raise AlworkError("AUBC needs round 0 and at least one AL round common to every run that "
                          f"has finished an AL round; common rounds: {rounds or 'none'}")
    counts = with_al_rounds(counts)
    if not (counts["strategy"] == baseline).any():
        raise AlworkError(f"the baseline strategy {baseline!r} has finished no AL round")
    runs = {}
    for (strategy, s), run in counts.groupby(RUN, sort=True):
        runs[strategy, s] = _run_arrays(run, rounds, f"{strategy} seed {s}")
    ones = {k: np.ones((1, len(v[0]))) for k, v in runs.items()}
    point = {k: float(_aubc_rows(ones[k], c, x)[0]) for k, (_, c, x) in runs.items()}
    base_seeds = sorted(s for st, s in runs if st == baseline)
    others = sorted({st for st, _ in runs} - {baseline})
    alpha = (1.0 - level) / 2.0
    rows = [[baseline, len(base_seeds), float(np.mean([point[baseline, s] for s in base_seeds])), 0.0, 0.0, 0.0]]
    for strategy in others:
        own = sorted(s for st, s in runs if st == strategy)
        paired = [s for s in own if s in set(base_seeds)]
        mean_aubc = float(np.mean([point[strategy, s] for s in own]))
        if not paired:
            rows.append([strategy, 0, mean_aubc, np.nan, np.nan, np.nan])
            continue
        for s in paired:
            if not np.array_equal(runs[strategy, s][0], runs[baseline, s][0]):
                raise AlworkError(f"{strategy} and {baseline} were evaluated on different test frames for seed {s}")
        diff = float(np.mean([point[strategy, s] - point[baseline, s] for s in paired]))
        rng = np.random.default_rng(seed)
        n = len(paired)
        drawn = rng.integers(0, n, size=(n_boot, n))
        d = np.empty((n_boot, n))
        for k, s in enumerate(paired):
            # Each draw of a seed gets its own frame resample; only the draws that picked
            # this seed need weights, so the work is n_boot x n_seeds x frames in all.
            mask = drawn == k
            n_frames = len(runs[baseline, s][0])
            w = rng.multinomial(n_frames, np.full(n_frames, 1.0 / n_frames), size=int(mask.sum()))
            w = w.astype(np.float64)
            _, cs, xs = runs[strategy, s]
            _, cb, xb = runs[baseline, s]
            d[mask] = _aubc_rows(w, cs, xs) - _aubc_rows(w, cb, xb)
        lo, hi = np.quantile(d.mean(axis=1), [alpha, 1.0 - alpha])
        rows.append([strategy, n, mean_aubc, diff, float(lo), float(hi)])
    return pd.DataFrame(rows, columns=PAIRED_COLUMNS)


def labels_needed(labels, f1, target: float) -> tuple[float, bool]:
    """Labels (acquired frames, or boxes) at which a learning curve first reaches ``target`` F1.

    The curve (points sorted by labels) is replaced by its running maximum, so a dip
    after an earlier high cannot make the need look larger or ambiguous. On the first
    segment whose right end reaches ``target`` the labels are interpolated linearly in
    log(labels), since learning curves are roughly linear in log labels; a segment
    starting at 0 labels is interpolated linearly in labels (log 0 is undefined).

    Returns:
        ``(labels, censored)`` in the unit of ``labels``: ``(labels[0], False)`` when the
        first point already reaches ``target``; ``(labels[-1], True)`` when no point
        does, read as "more than labels[-1]".
    """
    x, y = _sorted_curve(labels, f1, "labels_needed")
    if (x < 0).any():
        raise AlworkError("labels_needed: labels must be >= 0")
    best = np.maximum.accumulate(y)
    hits = np.flatnonzero(best >= target)
    if not len(hits):
        return float(x[-1]), True
    i = int(hits[0])
    if i == 0:
        return float(x[0]), False
    # best[i - 1] < target <= best[i], so t lies in (0, 1].
    t = (target - best[i - 1]) / (best[i] - best[i - 1])
    x0, x1 = x[i - 1], x[i]
    if x0 == 0:
        return float(x0 + t * (x1 - x0)), False
    return float(x0 * (x1 / x0) ** t), False


def verdict(
    strategy: str,
    diff: float,
    ci_low: float,
    ci_high: float,
    n_seeds: int,
    aa: tuple[float, float] | None = None,
    min_seeds: int = 3,
    baseline: str = "random",
    level: float = 0.95,
) -> str:
    """One sentence on ``strategy``'s AUBC difference to the baseline.

    Better / worse only when the interval excludes 0, and no verdict at all from fewer
    than ``min_seeds`` seeds (the seed bootstrap cannot see seed-to-seed spread from so
    few). ``aa``: the A/A control's interval, appended as the noise floor.
    """
    seeds = f"{n_seeds} seed" + ("" if n_seeds == 1 else "s")
    head = (
        f"{strategy} vs {baseline}: AUBC {diff:+.3f} [{level * 100:g} % CI {ci_low:+.3f}, {ci_high:+.3f}] from {seeds}"
    )
    if n_seeds < min_seeds:
        text = f"{head}; fewer than {min_seeds} seeds, no verdict is possible"
    elif ci_low > 0:
        text = f"{head}, better than {baseline}"
    elif ci_high < 0:
        text = f"{head}, worse than {baseline}"
    else:
        text = f"{head}, not distinguishable from {baseline}"
    if aa is not None:
        text += f" (A/A noise floor [{aa[0]:+.3f}, {aa[1]:+.3f}])"
    return text


AA_CONTROL = "random_aa"  # the A/A control's strategy name (alwork.strategies)
PAIRED_CSV_COLUMNS = ["strategy", "metric", "n_seeds", "aubc", "aubc_diff", "ci_low", "ci_high"]


def paired_table(counts_by_metric: dict[str, pd.DataFrame], **kwargs) -> pd.DataFrame:
    """:func:`paired_aubc` of each metric's counts (``{"f1@0.5": counts, ...}``), stacked
    with a ``metric`` column: the study's ``paired.csv``. Metrics without counts are left out."""
    parts = []
    for metric, counts in counts_by_metric.items():
        if not len(counts):
            continue
        table = paired_aubc(counts, **kwargs)
        table.insert(1, "metric", metric)
        parts.append(table)
    if not parts:
        return pd.DataFrame(columns=PAIRED_CSV_COLUMNS)
    return pd.concat(parts, ignore_index=True)[PAIRED_CSV_COLUMNS]


def verdict_lines(paired: pd.DataFrame, metric: str, baseline: str = "random", min_seeds: int = 3) -> list[str]:
    """One :func:`verdict` per strategy but the baseline on ``metric``, the A/A control's
    first, each carrying the A/A interval as the noise floor when the study has one."""
    rows = paired[(paired["metric"] == metric) & (paired["strategy"] != baseline)]
    aa_row = rows[rows["strategy"] == AA_CONTROL]
    aa = (float(aa_row["ci_low"].iloc[0]), float(aa_row["ci_high"].iloc[0])) if len(aa_row) else None
    ordered = pd.concat([aa_row, rows[rows["strategy"] != AA_CONTROL]])
    lines = []
    for r in ordered.itertuples(index=False):
        if not r.n_seeds:
            lines.append(f"{r.strategy}: no seed shared with {baseline}, no comparison")
            continue
        floor = None if r.strategy == AA_CONTROL else aa
        lines.append(verdict(r.strategy, r.aubc_diff, r.ci_low, r.ci_high, int(r.n_seeds), floor,
                             min_seeds=min_seeds, baseline=baseline))
    return lines
