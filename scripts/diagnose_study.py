"""Why the strategies of a finished study do or do not beat random (alwork.study.diagnose).

Prints two tables and writes them as CSV next to the study's report:

- **signal**: per seed, Spearman of each heuristic's frame score (round 1, i.e. the
  round-0 highway model on the urban pool) with the frame's errors (FP + misses at 3D
  IoU 0.5), with 1 - F1 and with its vehicle count. An acquisition score is only useful
  if it ranks the frames the model gets wrong above the others.
- **spread**: per strategy, the mean pairwise feature distance of a round's picks over
  the pool's (1 = as spread as random; below 1 = a redundant batch), mean over seeds and
  rounds.

    python scripts/diagnose_study.py highway_to_urban [--db URL] [--out reports/highway_to_urban]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd
import torch

from alwork.process_setup import set_up_process
from alwork.eval.analysis import markdown_table
from alwork.pool import open_db, transaction
from alwork.study.diagnose import redundancy_table, signal_table
from alwork.study.tables import study_experiments


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("study")
    ap.add_argument("--db", default=None, help="SQLAlchemy URL (default: $ALWORK_DB, else db/alwork.sqlite)")
    ap.add_argument("--out", type=Path, default=None, help="folder for the CSVs (default: reports/STUDY)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    torch.set_num_threads(args.threads)
    engine = open_db(args.db)
    out = args.out or Path("reports") / args.study
    out.mkdir(parents=True, exist_ok=True)

    # One read-only transaction: both tables read the same snapshot of the study.
    with transaction(engine, read_only=True) as session:
        seeds = sorted(int(s) for s in study_experiments(session, args.study)["seed"].unique())
        signal = pd.concat([signal_table(session, args.study, s) for s in seeds], ignore_index=True)
        spread = redundancy_table(session, args.study)
    signal.to_csv(out / "diagnose_signal.csv", index=False)
    mean = signal.drop(columns="seed").groupby("heuristic", sort=False).mean().reset_index()
    print(f"## Signal: Spearman of the round-1 frame score with the round-0 model's errors "
          f"on the pool (mean over seeds {seeds})\n")
    print(markdown_table(mean))

    spread.to_csv(out / "diagnose_spread.csv", index=False)
    summary = spread.groupby("strategy", sort=False)["spread"].agg(["mean", "min", "max", "count"]).reset_index()
    print("\n## Spread: mean pairwise feature distance of a round's picks over the pool's "
          "(1 = random-like, < 1 = redundant)\n")
    print(markdown_table(summary))
    print(f"\nCSV: {out}/diagnose_signal.csv, {out}/diagnose_spread.csv")


if __name__ == "__main__":
    main()
