"""The paired table of one number per run, on seeds alone.

:func:`alwork.study.paired.paired_aubc` pairs AUBCs it can recompute under any weighting
of the test drives, so it gives a drive bootstrap beside the seed-level inference. Some
figures of a run are a single number with no per-frame counts behind them: the AUBC on
the box axis read off the rounds table (:mod:`alwork.study.per_box`), an AP per distance
bin at one round (:mod:`alwork.study.distance_ap`). :func:`seed_paired` compares those
with the baseline on the seeds, as the seed-level half of the paired table: the same
pairing (a seed's baseline is the mean of random and its A/A control where both ran; the
control is compared with random alone), the same t interval, sign-flip test, Holm
correction of the primaries and minimum detectable effect
(:func:`alwork.study.inference.seed_inference`). The drive-bootstrap columns are nan.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from alwork.errors import AlworkError
from alwork.study.inference import holm, seed_inference
from alwork.study.paired import AA_CONTROL, PAIRED_COLUMNS, role_of

__all__ = ["seed_paired"]


def _by_seed(values: pd.DataFrame, strategy: str) -> dict[int, float]:
    rows = values[values["strategy"] == strategy]
    if rows["seed"].duplicated().any():
        raise AlworkError(f"{strategy} has two values for one seed")
    return {int(s): float(v) for s, v in zip(rows["seed"], rows["value"], strict=True)}


def seed_paired(
    values: pd.DataFrame,
    baseline: str = "random",
    control: str | None = AA_CONTROL,
    primary: Sequence[str] = (),
    level: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """Each strategy's mean value and its seed-paired difference to the baseline.

    Args:
        values: one row per run, columns ``strategy, seed, value`` (finite values).
        baseline: the strategy every other one is compared with.
        control: the A/A control; where it ran, a seed's baseline value is the mean of the
            baseline's and the control's, and the control is compared with the baseline alone.
        primary: the pre-registered strategies, Holm-corrected among themselves; every
            other strategy is exploratory and uncorrected.
        level: the intervals' coverage before the correction of the primaries.
        seed: the sign-flip test's seed (used beyond its exact range only).

    Returns:
        :data:`~alwork.study.paired.PAIRED_COLUMNS`, baseline first then by name:
        ``aubc`` holds the strategy's mean value over its seeds (whatever the value is),
        ``n_seeds`` the seeds it shares with the baseline, the seed-level columns as in
        :func:`alwork.study.paired.paired_aubc`, ``ci_low, ci_high`` nan (no bootstrap).
    """
    if not {"strategy", "seed", "value"} <= set(values.columns):
        raise AlworkError("values needs the columns strategy, seed and value")
    if not np.isfinite(values["value"].to_numpy(dtype=np.float64)).all():
        raise AlworkError("values must be finite")
    names = set(values["strategy"])
    if baseline not in names:
        raise AlworkError(f"values has no rows for the baseline strategy {baseline!r}")
    base = _by_seed(values, baseline)
    aa = _by_seed(values, control) if control is not None and control in names and control != baseline else {}
    pooled = {s: (v + aa[s]) / 2 if s in aa else v for s, v in base.items()}
    n_primary = len(set(primary) & (names - {baseline, control}))
    rows = [dict(strategy=baseline, baseline=baseline, role="baseline", n_seeds=len(base),
                 aubc=float(np.mean(list(base.values()))), aubc_diff=0.0, t_low=0.0, t_high=0.0)]
    for strategy in sorted(names - {baseline}):
        role = role_of(strategy, baseline, primary, control)
        own = _by_seed(values, strategy)
        against = base if role == "control" else pooled
        paired = sorted(s for s in own if s in against)
        row = dict(strategy=strategy, role=role, n_seeds=len(paired), aubc=float(np.mean(list(own.values()))),
                   baseline=baseline if role == "control" or not aa else f"{baseline} + {control}")
        if paired:
            d = np.array([own[s] - against[s] for s in paired])
            row.update(seed_inference(d, level, n_primary if role == "primary" else 1, seed))
        rows.append(row)
    out = pd.DataFrame(rows).reindex(columns=PAIRED_COLUMNS)
    is_primary = (out["role"] == "primary").to_numpy()
    out.loc[is_primary, "p_holm"] = holm(out.loc[is_primary, "p_t"].to_numpy(dtype=np.float64))
    return out
