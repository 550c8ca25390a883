"""Why the strategies of a finished study do or do not beat random (alwork.study.diagnose).

Prints two tables and writes them as CSV next to the study's report:

- **signal**: per seed, Spearman of each heuristic's frame score (round 1, i.e. the
  round-0 highway model on the urban pool) with the frame's errors (FP + misses at 3D
  IoU 0.5), with 1 - F1 and with its vehicle count. An acquisition score is only useful
  if it ranks the frames the model gets wrong above the others.
- **domain** (a pool that mixes domains): per seed, the AUROC of each heuristic's round-1
  frame score for the frame being urban: 0.5 is blind to the new domain.
- **spread**: per strategy, the mean pairwise feature distance of a round's picks over
  the pool's (1 = as spread as random; below 1 = a redundant batch), mean over seeds and
  rounds.

    python scripts/diagnose_study.py highway_to_urban [--db URL] [--out reports/highway_to_urban]
        [--tables signal domain spread]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd
import torch

from alwork.process_setup import set_up_process
from alwork.eval.analysis import markdown_table
from alwork.pool import open_db, transaction
from alwork.study.diagnose import domain_table, redundancy_table, signal_table
from alwork.study.tables import study_experiments


TABLES = ("signal", "domain", "spread")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("study")
    ap.add_argument("--db", default=None, help="SQLAlchemy URL (default: $ALWORK_DB, else db/alwork.sqlite)")
    ap.add_argument("--out", type=Path, default=None, help="folder for the CSVs (default: reports/STUDY)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tables", nargs="+", choices=TABLES, default=list(TABLES),
                    help="which tables (default all; signal runs the round-0 model over each seed's pool)")
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    torch.set_num_threads(args.threads)
    engine = open_db(args.db)
    out = args.out or Path("reports") / args.study
    out.mkdir(parents=True, exist_ok=True)

    # One read-only transaction: every table reads the same snapshot of the study.
    with transaction(engine, read_only=True) as session:
        seeds = sorted(int(s) for s in study_experiments(session, args.study)["seed"].unique())
        written = []
        if "signal" in args.tables:
            signal = pd.concat([signal_table(session, args.study, s) for s in seeds], ignore_index=True)
            signal.to_csv(out / "diagnose_signal.csv", index=False)
            written.append("diagnose_signal.csv")
            mean = signal.drop(columns="seed").groupby("heuristic", sort=False).mean().reset_index()
            print(f"## Signal: Spearman of the round-1 frame score with the round-0 model's errors "
                  f"on the pool (mean over seeds {seeds})\n")
            print(markdown_table(mean))
        if "domain" in args.tables:
            domain = pd.concat([domain_table(session, args.study, s) for s in seeds], ignore_index=True)
            domain.to_csv(out / "diagnose_domain.csv", index=False)
            written.append("diagnose_domain.csv")
            summary = domain.groupby("heuristic", sort=False)["auroc"].agg(["mean", "min", "max"]).reset_index()
            print(f"\n## Domain: AUROC of the round-1 frame score for a scored frame being urban "
                  f"(0.5: blind to it; urban share of those frames {domain['share'].mean():.3f}, "
                  f"seeds {seeds})\n")
            print(markdown_table(summary))
        if "spread" in args.tables:
            spread = redundancy_table(session, args.study)
            spread.to_csv(out / "diagnose_spread.csv", index=False)
            written.append("diagnose_spread.csv")
            summary = spread.groupby("strategy", sort=False)["spread"].agg(["mean", "min", "max", "count"]).reset_index()
            print("\n## Spread: mean pairwise feature distance of a round's picks over the pool's "
                  "(1 = random-like, < 1 = redundant)\n")
            print(markdown_table(summary))
    print("\nCSV: " + ", ".join(f"{out}/{name}" for name in written))


if __name__ == "__main__":
    main()
