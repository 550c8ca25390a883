"""Power of study v3, from the seed-to-seed spread of study v2's committed tables.

Reads a finished study's ``rounds.csv`` (default ``docs/results/highway_to_urban/``, the
v2 study: 10 rules x 4 seeds, 2 rounds per rule), takes each run's AUBC of urban F1 over
the rounds every run finished (:func:`alwork.study.paired.common_rounds` on the rounds
table, as ``paired.csv``), and per rule and seed the paired difference to the baseline:
random alone (v2's analysis) and the mean of random and the A/A control (v3's pooled
baseline). Their standard deviation over seeds is what the power of a seed-level paired
t test depends on (:mod:`alwork.study.power`). Prints, as Markdown:

- per rule and metric: seeds, mean difference, SD against random and against the pool;
- the minimum detectable effect at 80 % power with 4 to 16 seeds, uncorrected and with
  Holm over 2 and 3 primaries (alpha / m, Holm's first step), and the power for +0.01;
- the seeds needed for +0.01 AUBC at each of those levels.

    python scripts/power_v3.py [--results docs/results/highway_to_urban] [--metric 'test_urban f1@0.5']

The SDs are from 4 seeds, so they are themselves uncertain: the script also prints the
upper 80 % confidence bound of the pooled SD (chi-square), and the design figures for it.
The output is ``docs/results/highway_to_urban_v3/power.md``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pandas as pd
from scipy import stats

from alwork.markdown import markdown_table
from alwork.study.inference import holm, sign_flip_p_value, t_interval, t_p_value
from alwork.study.paired import AA_CONTROL, aubc
from alwork.study.power import mde, power, seeds_needed

BASELINE = "random"
FULL = "full"
METRICS = ("test_urban f1@0.5", "test_urban f1@0.7")
SEEDS = (4, 6, 8, 10, 12, 16)
EFFECT = 0.01
PRIMARIES = (1, 2, 3)


def run_aubc(rounds: pd.DataFrame, metric: str) -> pd.DataFrame:
    """``strategy, seed, aubc`` of every run but the full pool, over the rounds every run
    with an AL round finished, against acquired frames."""
    runs = rounds[(rounds["strategy"] != FULL) & rounds[metric].notna()]
    per_run = runs.groupby(["strategy", "seed"])["round"].agg(lambda r: set(r.tolist()))
    common = sorted(set.intersection(*[r for r in per_run if max(r) > 0]))
    rows = []
    for (strategy, seed), run in runs[runs["round"].isin(common)].groupby(["strategy", "seed"]):
        rows.append(dict(strategy=strategy, seed=seed, aubc=aubc(run["acquired_frames"], run[metric])))
    return pd.DataFrame(rows), common


def differences(per_run: pd.DataFrame) -> pd.DataFrame:
    """Per rule and seed: its AUBC minus random's and minus the mean of random and the A/A."""
    wide = per_run.pivot(index="seed", columns="strategy", values="aubc")
    pool = wide[[BASELINE, AA_CONTROL]].mean(axis=1) if AA_CONTROL in wide else wide[BASELINE]
    rows = []
    for strategy in wide.columns:
        if strategy == BASELINE:
            continue
        d_random = (wide[strategy] - wide[BASELINE]).dropna()
        # The A/A control is compared with random alone, as in the paired table.
        d_pool = d_random if strategy == AA_CONTROL else (wide[strategy] - pool).dropna()
        lo, hi = t_interval(d_random)
        rows.append(dict(strategy=strategy, n=len(d_random), mean_diff=d_random.mean(), t_low=lo, t_high=hi,
                         p_t=t_p_value(d_random), p_signflip=sign_flip_p_value(d_random),
                         sd_vs_random=d_random.std(ddof=1), sd_vs_pool=d_pool.std(ddof=1)))
    return pd.DataFrame(rows)


def pooled_sd(sd: pd.Series, n: int) -> tuple[float, float, int]:
    """The rules' variances averaged (``sqrt(mean(sd^2))``), its upper 80 % confidence bound
    (chi-square on the pooled degrees of freedom) and those degrees of freedom."""
    pooled = math.sqrt(float((sd**2).mean()))
    df = len(sd) * (n - 1)
    return pooled, pooled * math.sqrt(df / stats.chi2.ppf(0.2, df)), df


def design_table(sds: dict[str, float]) -> pd.DataFrame:
    """MDE (m = 1, 2, 3), power for +0.01 and seeds needed for it, per SD and seed count."""
    rows = []
    for label, sd in sds.items():
        for n in SEEDS:
            row = {"sd": label, "seeds": n}
            row.update({f"MDE m={m}": mde(sd, n, m=m) for m in PRIMARIES})
            row.update({f"power +{EFFECT} m={m}": power(EFFECT, sd, n, m=m) for m in (1, 3)})
            rows.append(row)
    return pd.DataFrame(rows)


def metric_section(diffs: pd.DataFrame, common: list[int], rounds: pd.DataFrame, metric: str) -> list[str]:
    rules = diffs[diffs["strategy"] != AA_CONTROL]
    n = int(rules["n"].min())
    by_random = pooled_sd(rules["sd_vs_random"], n)
    by_pool = pooled_sd(rules["sd_vs_pool"], n)
    sds = {f"vs random, pooled {by_random[0]:.4f}": by_random[0],
           f"vs random + A/A, pooled {by_pool[0]:.4f}": by_pool[0],
           f"upper 80 % bound of the larger, {max(by_random[1], by_pool[1]):.4f}": max(by_random[1], by_pool[1])}
    need = pd.DataFrame([{"sd": label, **{f"seeds for +{EFFECT} m={m}": seeds_needed(EFFECT, sd, m=m)
                                          for m in PRIMARIES}} for label, sd in sds.items()])
    return [
        f"## `{metric}`: AUBC over rounds {common[0]} to {common[-1]} (acquired frames "
        f"{rounds.loc[rounds['round'] == common[-1], 'acquired_frames'].min():.0f} at the last)", "",
        "Per rule: seeds, mean paired difference to random with its 95 % t interval over seeds, "
        "the t and exact sign-flip p-values, `p_holm` (the t p-value Holm-corrected over every "
        "rule and metric here: the study pre-registered none), and the SD over seeds of the "
        "paired difference to random alone and to the mean of random and the A/A control "
        "(random_aa's row: the A/A difference, the calibration check; not in the rules' SD).", "",
        markdown_table(diffs.round(4), digits=4), "",
        f"The rules' SD, pooled over the {len(rules)} rules ({by_random[2]} degrees of freedom): "
        f"{by_random[0]:.4f} against random (range {rules['sd_vs_random'].min():.4f} to "
        f"{rules['sd_vs_random'].max():.4f}), {by_pool[0]:.4f} against random + A/A (range "
        f"{rules['sd_vs_pool'].min():.4f} to {rules['sd_vs_pool'].max():.4f}); each rule's SD is from "
        f"{n} seeds, so only the pooled figures are worth designing on.", "",
        markdown_table(design_table(sds), digits=4), "",
        markdown_table(need), "",
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", type=Path, default=Path("docs/results/highway_to_urban"))
    ap.add_argument("--metric", action="append", help="rounds.csv metric column(s); default both F1s")
    args = ap.parse_args()
    rounds = pd.read_csv(args.results / "rounds.csv")
    lines = [f"# Power of study v3 from `{args.results}/rounds.csv`", "",
             "Generated by `python scripts/power_v3.py --results " + str(args.results) + "`. The test: "
             "the paired t test over seeds, two-sided, alpha 0.05, divided by m for Holm over m "
             "primaries (Holm's first step); 80 % power; `MDE m=k`: the smallest AUBC difference "
             "detected with 80 % power; `power +0.01 m=k`: the power for +0.01 AUBC.", ""]
    sections = []
    for metric in args.metric or METRICS:
        per_run, common = run_aubc(rounds, metric)
        sections.append((metric, common, differences(per_run).assign(metric=metric)))
    every = pd.concat([d for _, _, d in sections], ignore_index=True)
    rule = (every["strategy"] != AA_CONTROL).to_numpy()
    every["p_holm"] = float("nan")
    every.loc[rule, "p_holm"] = holm(every.loc[rule, "p_t"].to_numpy())
    for metric, common, _ in sections:
        diffs = every[every["metric"] == metric].drop(columns="metric")
        lines += metric_section(diffs[[c for c in diffs.columns if c not in ("sd_vs_random", "sd_vs_pool")]
                                      + ["sd_vs_random", "sd_vs_pool"]], common, rounds, metric)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
