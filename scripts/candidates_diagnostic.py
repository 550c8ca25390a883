"""What candidate subsampling costs: each rule's AUBC with every unlabeled frame scored
beside the same rule and seed of a study that scored ``[al] candidates`` frames a round.

An exploratory diagnostic, not a comparison of rules: one seed gives one difference per
rule and metric, with no interval. Both studies must share round 0 (the same seed and
round-0 settings under the same ALWORK_RUNS; configs/highway_to_urban_v3_candidates.toml
says how that is arranged and checked), so the curves start from the same model and the
difference is the selection's alone. The AUBC is :func:`alwork.study.paired.aubc` of a
round's stored urban metric over the frames acquired, over the rounds both runs finished.
Prints a Markdown table and writes ``candidates_diagnostic.csv`` beside the second
study's report. ``--check-round0``, before the second study runs, checks that it will copy
the first's round-0 checkpoint rather than train its own.

    python scripts/candidates_diagnostic.py configs/highway_to_urban_v3.toml \\
        configs/highway_to_urban_v3_candidates.toml --db URL --check-round0
    python scripts/candidates_diagnostic.py configs/highway_to_urban_v3.toml \\
        configs/highway_to_urban_v3_candidates.toml --db URL
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from alwork.errors import AlworkError
from alwork.fileio import atomic_write
from alwork.markdown import markdown_table
from alwork.study.design import load_study
from alwork.study.paired import aubc
from alwork.study.tables import URBAN_SPLIT, rounds_table

METRICS = ("f1@0.5", "f1@0.7", "ap", "ap@0.7")  # stored names (alwork.eval.run.HEADLINE_METRICS)
COLUMNS = ["strategy", "seed", "metric", "rounds", "acquired_frames", "candidates_subset", "aubc_subset",
           "aubc_all", "aubc_all_minus_subset"]


def _run_rows(table: pd.DataFrame, strategy: str, seed: int) -> pd.DataFrame:
    run = table[(table["strategy"] == strategy) & (table["seed"] == seed) & (table["status"] == "done")]
    return run.set_index("round")


def compare(subset: pd.DataFrame, full: pd.DataFrame, subset_candidates: int) -> pd.DataFrame:
    """Per (strategy, seed) of ``full`` (the all-candidates study's rounds table) and
    metric: the AUBC of that run and of ``subset``'s run of the same strategy and seed
    over the rounds both finished (:func:`alwork.study.tables.rounds_table` tables).

    Raises:
        AlworkError: ``subset`` lacks a run of one of ``full``'s, or the two share fewer
            than two rounds (no area to compare).
    """
    rows = []
    for (strategy, seed), _ in full.groupby(["strategy", "seed"], sort=False):
        a, b = _run_rows(subset, strategy, int(seed)), _run_rows(full, strategy, int(seed))
        rounds = sorted(set(a.index) & set(b.index))
        if len(rounds) < 2:
            raise AlworkError(f"{strategy} seed {seed}: the two studies share {len(rounds)} finished round(s); "
                              "an AUBC needs two")
        for metric in METRICS:
            col = f"{URBAN_SPLIT} {metric}"
            x_a, x_b = a.loc[rounds, "acquired_frames"].to_numpy(), b.loc[rounds, "acquired_frames"].to_numpy()
            rows.append({
                "strategy": strategy, "seed": int(seed), "metric": metric, "rounds": len(rounds),
                "acquired_frames": int(x_b.max()), "candidates_subset": subset_candidates,
                "aubc_subset": aubc(x_a, a.loc[rounds, col].to_numpy()),
                "aubc_all": aubc(x_b, b.loc[rounds, col].to_numpy()),
            })
    out = pd.DataFrame(rows, columns=COLUMNS[:-1])
    out["aubc_all_minus_subset"] = out["aubc_all"] - out["aubc_subset"]
    return out


def round0_check(subset_config: Path, full_config: Path, db: str | None) -> list[str]:
    """Before the all-candidates study runs: for each of its runs, the shared round-0 file
    it will copy (under ``$ALWORK_RUNS``) and that of the subset study's run of the same
    strategy and seed, keyed by the subset run's stored config (what its rounds used).

    Raises:
        AlworkError: the keys differ (a setting that decides round 0 changed: the new
            study would train round 0 again) or the subset study's file is not there.
    """
    from dataclasses import replace

    from alwork.experiment import experiment_settings
    from alwork.names import runs_root
    from alwork.pool import open_db, transaction
    from alwork.study.design import plan_runs
    from alwork.study.run import shared_round0_path

    engine = open_db(db)
    subset = {(r.strategy, r.seed): r for r in plan_runs(*load_study(subset_config))}
    lines = []
    for run in plan_runs(*load_study(full_config)):
        twin = subset.get((run.strategy, run.seed))
        if twin is None:
            raise AlworkError(f"{subset_config}: no run of {run.strategy} on seed {run.seed}")
        with transaction(engine, read_only=True) as s:
            twin = replace(twin, settings=experiment_settings(s, twin.name))
        theirs, ours = shared_round0_path(twin, runs_root()), shared_round0_path(run, runs_root())
        if theirs != ours:
            raise AlworkError(f"{run.name}: its round 0 would be {ours.name}, not {twin.name}'s {theirs.name}: "
                              "a setting that decides round 0 differs, so it would be trained again")
        if not ours.is_file():
            raise AlworkError(f"{ours}: not there (run with {twin.name}'s ALWORK_RUNS)")
        lines.append(f"{run.name}: round 0 copied from {ours} ({twin.name}'s)")
    return lines


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("subset_config", type=Path, help="the study that scored [al] candidates frames (v3)")
    ap.add_argument("full_config", type=Path, help="the diagnostic study, [al] candidates = 0")
    ap.add_argument("--db", default=None, help="SQLAlchemy URL of both (default: $ALWORK_DB, else db/alwork.sqlite)")
    ap.add_argument("--subset-db", default=None, help="the first study's database, if another")
    ap.add_argument("--check-round0", action="store_true",
                    help="before running the second study: check that it will copy the first's round 0")
    args = ap.parse_args(argv)
    from alwork.pool import open_db, transaction

    if args.check_round0:
        print("\n".join(round0_check(args.subset_config, args.full_config, args.subset_db or args.db)))
        return

    subset_study, subset_base = load_study(args.subset_config)
    full_study, full_base = load_study(args.full_config)
    if full_base.al.candidates != 0:
        raise AlworkError(f"{args.full_config}: al.candidates is {full_base.al.candidates}, expected 0 (every frame)")
    engine = open_db(args.db)
    subset_engine = open_db(args.subset_db) if args.subset_db else engine
    with transaction(subset_engine, read_only=True) as s:
        subset_rounds = rounds_table(s, subset_study.name)
    with transaction(engine, read_only=True) as s:
        full_rounds = rounds_table(s, full_study.name)
    table = compare(subset_rounds, full_rounds, subset_base.al.candidates)
    out = Path(full_study.out) / full_study.name
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "candidates_diagnostic.csv", table.to_csv(index=False))
    print(f"# AUBC with every unlabeled frame scored ({full_study.name}) against "
          f"{subset_base.al.candidates} candidates a round ({subset_study.name})\n")
    print("Exploratory, one seed: no interval; read as this seed's effect size.\n")
    print(markdown_table(table, digits=4))
    print(f"\nCSV: {out / 'candidates_diagnostic.csv'}")


if __name__ == "__main__":
    main()
