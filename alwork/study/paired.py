"""Paired statistics of an active-learning study: AUBC, its paired inference, label needs.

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
  estimate is the mean of the per-seed AUBC differences. Where the A/A control (the
  baseline drawn a second time) ran, a seed's baseline is the mean of its two draws,
  which halves the selection noise of the baseline side; the A/A control itself is
  compared with the baseline alone, and its interval is a check of calibration (it
  should hold zero in 95 % of studies), not a threshold for the others.
- The bootstrap interval is hierarchical: the seeds are resampled, and within each
  drawn seed its test **drives** (multinomial weights on the drives, each frame taking
  its drive's weight: consecutive frames of a drive are not independent), the same
  weights applied to the strategy, the baseline and every round, since they all saw
  those very frames. Frames without a drive count as drives of their own.
- Beside it, the seed-level inference of :mod:`alwork.study.inference`: a paired t
  interval and p-value over the per-seed differences, and the exact sign-flip p-value.
  The pre-registered (primary) comparisons are Holm-corrected on the t p-values, with
  their t interval at the Bonferroni level; every other comparison is exploratory and
  uncorrected. Each row carries the minimum detectable effect at 80 % power
  (:mod:`alwork.study.power`) from its observed seed spread.
- Each strategy's bootstrap starts from ``default_rng(seed)``: its interval does not
  depend on which other strategies are in the table, and strategies with the same seeds
  and drive counts see the same draws (common random numbers).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from alwork.errors import AlworkError
from alwork.study.inference import holm, seed_inference
from alwork.study.roles import COUNT_RULE

__all__ = [
    "versus_count",
    "COLUMNS",
    "f1_of_counts",
    "aubc",
    "curves",
    "common_rounds",
    "with_al_rounds",
    "paired_aubc",
    "paired_table",
    "role_of",
    "labels_needed",
    "AA_CONTROL",
    "PAIRED_COLUMNS",
    "PAIRED_CSV_COLUMNS",
]

COLUMNS = ("strategy", "seed", "round", "budget", "frame_key", "tp", "fp", "fn")
RUN = ["strategy", "seed"]
AA_CONTROL = "random_aa"  # the A/A control's strategy name (alwork.acquire.strategies)
PAIRED_COLUMNS = ["strategy", "n_seeds", "aubc", "aubc_diff", "ci_low", "ci_high", "p_holm", "role", "baseline",
                  "t_low", "t_high", "p_t", "p_signflip", "sd_diff", "mde"]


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


def _run_arrays(run: pd.DataFrame, rounds: list[int], name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(frame_keys [F], counts [F, R*3], budget [R], drives [F])`` of one run over ``rounds``.

    Every round must hold the same test frames: the bootstrap weights a frame once for
    the whole curve. ``drives`` holds each frame's test drive (the ``drive`` column of
    ``counts``); a frame without one (no column, or a missing value) is its own drive.
    """
    run = run[run["round"].isin(rounds)]
    have = set(run["round"].tolist())
    lacking = [r for r in rounds if r not in have]
    if lacking:
        raise AlworkError(f"{name} has no round {lacking[0]}")
    keys, frame = np.unique(run["frame_key"].to_numpy(), return_inverse=True)
    # (frame, round) pairs are unique (checked), so F x R rows are each pair exactly once.
    if len(run) != len(keys) * len(rounds):
        raise AlworkError(f"{name} does not evaluate the same test frames in every round")
    rnd = np.searchsorted(np.asarray(rounds), run["round"].to_numpy())
    c = np.zeros((len(keys), len(rounds), 3))
    c[frame, rnd] = run[["tp", "fp", "fn"]].to_numpy(dtype=np.float64)
    x = np.zeros(len(rounds))
    x[rnd] = run["budget"].to_numpy(dtype=np.float64)
    drives = np.array([f"frame:{k}" for k in keys], dtype=object)
    if "drive" in run.columns:
        given = np.empty(len(keys), dtype=object)
        given[frame] = run["drive"].to_numpy()
        has = pd.notna(given)
        drives[has] = [f"drive:{d}" for d in given[has]]
    return keys, c.reshape(len(keys), len(rounds) * 3), x, drives


def _aubc_rows(w: np.ndarray, c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """AUBC ``[B]`` of a run whose frames get weights ``w [B, F]``; ``c [F, R*3]``."""
    s = (w @ c).reshape(len(w), len(x), 3)
    f1 = f1_of_counts(s[..., 0], s[..., 1], s[..., 2])
    order = np.argsort(x, kind="stable")
    if (np.diff(x[order]) == 0).any():
        raise AlworkError("a run has two rounds with the same budget")
    return _trapezoid_mean(x[order], f1[:, order])


Runs = dict[tuple[str, int], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


def _seed_diff(runs: Runs, strategy: str, members: Sequence[str], s: int, w: np.ndarray) -> np.ndarray:
    """``[B]`` AUBC of ``strategy`` minus the mean AUBC of the baseline ``members`` that ran
    seed ``s``, all under the frame weights ``w [B, F]`` (the same test frames)."""
    _, c, x, _ = runs[strategy, s]
    base = [_aubc_rows(w, runs[m, s][1], runs[m, s][2]) for m in members if (m, s) in runs]
    return _aubc_rows(w, c, x) - np.mean(base, axis=0)


def _drive_bootstrap(runs: Runs, strategy: str, members: Sequence[str], paired: list[int],
                     rng: np.random.Generator, n_boot: int) -> np.ndarray:
    """``[n_boot]`` bootstrap means of the per-seed differences: seeds resampled, and in each
    drawn seed its test drives (multinomial weights on the drives, each frame carrying its
    drive's weight), the same weights for the strategy, the baseline and every round."""
    n = len(paired)
    drawn = rng.integers(0, n, size=(n_boot, n))
    d = np.empty((n_boot, n))
    for k, s in enumerate(paired):
        # Only the draws that picked this seed need weights: n_boot x n_seeds x frames in all.
        mask = drawn == k
        _, group = np.unique(runs[members[0], s][3], return_inverse=True)
        n_drives = int(group.max()) + 1
        wd = rng.multinomial(n_drives, np.full(n_drives, 1.0 / n_drives), size=int(mask.sum()))
        d[mask] = _seed_diff(runs, strategy, members, s, wd.astype(np.float64)[:, group])
    return d.mean(axis=1)


def _compare(runs: Runs, strategy: str, members: Sequence[str], n_boot: int, seed: int,
             level: float, n_primary: int, role: str) -> dict:
    """One strategy against the (pooled) baseline ``members``: the paired row's numbers."""
    own = sorted(s for st, s in runs if st == strategy)
    base_seeds = {s for st, s in runs if st == members[0]}
    paired = [s for s in own if s in base_seeds]
    row = dict(strategy=strategy, baseline=" + ".join(members), role=role, n_seeds=len(paired),
               aubc=float(np.mean([_point(runs, strategy, s) for s in own])))
    if not paired:
        return row
    for s in paired:
        for m in members:
            if (m, s) in runs and not np.array_equal(runs[strategy, s][0], runs[m, s][0]):
                raise AlworkError(f"{strategy} and {m} were evaluated on different test frames for seed {s}")
    d = np.array([float(_seed_diff(runs, strategy, members, s, np.ones((1, len(runs[strategy, s][0]))))[0])
                  for s in paired])
    boot = _drive_bootstrap(runs, strategy, members, paired, np.random.default_rng(seed), n_boot)
    alpha = 1.0 - level
    lo, hi = np.quantile(boot, [alpha / 2, 1.0 - alpha / 2])
    row.update(ci_low=float(lo), ci_high=float(hi),
               **seed_inference(d, level, n_primary if role == "primary" else 1, seed))
    return row


def _point(runs: Runs, strategy: str, s: int) -> float:
    _, c, x, _ = runs[strategy, s]
    return float(_aubc_rows(np.ones((1, len(c))), c, x)[0])


def role_of(strategy: str, baseline: str, primary: Sequence[str] = (), control: str | None = AA_CONTROL) -> str:
    """``baseline``, ``control`` (the A/A control), ``primary`` (pre-registered) or ``exploratory``."""
    if strategy == baseline:
        return "baseline"
    if control is not None and strategy == control:
        return "control"
    return "primary" if strategy in set(primary) else "exploratory"


def paired_aubc(
    counts: pd.DataFrame,
    baseline: str = "random",
    rounds: Sequence[int] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
    primary: Sequence[str] = (),
    control: str | None = AA_CONTROL,
) -> pd.DataFrame:
    """AUBC of each strategy and its seed-paired difference to the baseline, with inference.

    Args:
        counts: per-frame counts (module docstring), with an optional ``drive`` column
            (the test frame's drive; frames without one are their own drive).
        baseline: the strategy every other one is compared with.
        rounds: rounds the AUBC spans; default :func:`common_rounds` of all strategies.
        n_boot: bootstrap replicates.
        seed: seed of each strategy's ``np.random.default_rng`` (bootstrap and sign flips).
        level: coverage of the intervals (before the correction of the primaries).
        primary: the pre-registered strategies; Holm corrects their comparisons.
        control: the A/A control (a second draw of the baseline). Where it ran, each seed's
            baseline AUBC is the mean of the two draws; the control itself is compared
            with the baseline alone, a check of the intervals' calibration.

    Returns:
        One row per strategy, baseline first then by name, with :data:`PAIRED_COLUMNS`.
        ``aubc`` is the mean AUBC over the strategy's seeds; ``n_seeds`` the seeds it
        shares with the baseline, over which ``aubc_diff`` is the mean of the per-seed
        differences (``sd_diff`` their standard deviation). ``ci_low, ci_high``: the
        hierarchical drive bootstrap; ``t_low, t_high``: the seed-level paired t interval,
        at ``1 - (1 - level) / m`` for the m primaries (Bonferroni, Holm's first step);
        ``p_t`` and ``p_signflip``: the paired t and exact sign-flip p-values; ``p_holm``:
        ``p_t`` Holm-adjusted over the primaries (nan for the others, uncorrected); ``mde``:
        the smallest difference the t test detects with 80 % power at that level from this
        ``sd_diff`` and ``n_seeds`` (:func:`alwork.study.power.mde`). The baseline reads
        diff 0 and intervals [0, 0]; a strategy sharing no seed, nan.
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
    runs: Runs = {}
    for (strategy, s), run in counts.groupby(RUN, sort=True):
        runs[strategy, s] = _run_arrays(run, rounds, f"{strategy} seed {s}")
    names = {st for st, _ in runs}
    pooled = [baseline, control] if control is not None and control in names and control != baseline else [baseline]
    n_primary = len(set(primary) & (names - {baseline, control}))
    base_seeds = sorted(s for st, s in runs if st == baseline)
    rows = [dict(strategy=baseline, baseline=baseline, role="baseline", n_seeds=len(base_seeds),
                 aubc=float(np.mean([_point(runs, baseline, s) for s in base_seeds])),
                 aubc_diff=0.0, ci_low=0.0, ci_high=0.0, t_low=0.0, t_high=0.0)]
    for strategy in sorted(names - {baseline}):
        role = role_of(strategy, baseline, primary, control)
        members = [baseline] if role == "control" else pooled
        rows.append(_compare(runs, strategy, members, n_boot, seed, level, n_primary, role))
    out = pd.DataFrame(rows).reindex(columns=PAIRED_COLUMNS)
    is_primary = (out["role"] == "primary").to_numpy()
    out.loc[is_primary, "p_holm"] = holm(out.loc[is_primary, "p_t"].to_numpy(dtype=np.float64))
    return out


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


PAIRED_CSV_COLUMNS = ["strategy", "metric", *PAIRED_COLUMNS[1:]]


def paired_table(
    counts_by_metric: dict[str, pd.DataFrame],
    primary: Sequence[str] = (),
    headline: str | None = None,
    **kwargs,
) -> pd.DataFrame:
    """:func:`paired_aubc` of each metric's counts (``{"f1@0.5": counts, ...}``), stacked
    with a ``metric`` column: the study's ``paired.csv``. Metrics without counts are left out.

    The primaries are pre-registered on one metric, ``headline`` (default: the first of
    ``counts_by_metric``): only there are they ``primary`` and Holm-corrected; on every
    other metric their rows are exploratory, as every other rule's.
    """
    headline = headline if headline is not None else next(iter(counts_by_metric), None)
    if counts_by_metric and headline not in counts_by_metric:
        raise AlworkError(f"the headline metric {headline!r} is not among {', '.join(counts_by_metric)}")
    parts = []
    for metric, counts in counts_by_metric.items():
        if not len(counts):
            continue
        table = paired_aubc(counts, primary=primary if metric == headline else (), **kwargs)
        table.insert(1, "metric", metric)
        parts.append(table)
    if not parts:
        return pd.DataFrame(columns=PAIRED_CSV_COLUMNS)
    return pd.concat(parts, ignore_index=True)[PAIRED_CSV_COLUMNS]


def versus_count(
    counts_by_metric: dict[str, pd.DataFrame],
    primary: Sequence[str],
    count: str = COUNT_RULE,
    **kwargs,
) -> pd.DataFrame:
    """Each primary against the count rule (``count``), as :func:`paired_table` pairs
    against random: a summed uncertainty must beat plain counting, since crowded frames
    carry both more boxes and more summed uncertainty. The count rule is the baseline
    (no A/A control pooled with it); Holm corrects over the primaries on the headline
    metric, a family of its own beside the comparison with random. Empty when the counts
    have no count run or no primary.
    """
    keep = {count, *primary}
    kept = {metric: c[c["strategy"].isin(keep)] for metric, c in counts_by_metric.items()}
    if not any((c["strategy"] == count).any() and c["strategy"].isin(set(primary)).any() for c in kept.values()):
        return pd.DataFrame(columns=PAIRED_CSV_COLUMNS)
    return paired_table(kept, primary=primary, baseline=count, control=None, **kwargs)

