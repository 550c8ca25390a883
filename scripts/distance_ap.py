"""AP (R40) at 3D IoU 0.5 and 0.7 per range bin (0-20, 20-40, 40-60 m) of a finished study.

Evaluates the chosen rounds of every run (strategy, seed) from their checkpoints, each
verified against the sha256 its round stored, on the run's urban test frames by the path
the rounds evaluate with (alwork.study.distance_ap), and writes ``distance_ap.csv`` and
``distance_ap.md`` into the study's report folder. Resumable: the rows already in the CSV
are kept and not evaluated again. Run it with the ``ALWORK_RUNS`` the study ran with (the
checkpoints live there).

    python scripts/distance_ap.py configs/highway_to_urban_v3.toml --db sqlite:///db/v3.sqlite
    python scripts/distance_ap.py CONFIG --rounds 0 2 last --threads 1 --out reports/x
"""

from __future__ import annotations

import argparse
from pathlib import Path

from alwork.process_setup import set_up_process
from alwork.study.design import load_study
from alwork.study.distance_ap import LAST, write_distance_ap


def _round(text: str) -> int | str:
    if text == LAST:
        return LAST
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a round index or {LAST!r}, got {text!r}") from None


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", type=Path, help="the study's TOML")
    ap.add_argument("--db", default=None, help="SQLAlchemy URL (default: $ALWORK_DB, else db/alwork.sqlite)")
    ap.add_argument("--rounds", nargs="+", type=_round, default=[0, LAST],
                    help=f"round indices or {LAST!r} (default: 0 {LAST})")
    ap.add_argument("--out", type=Path, default=None, help="folder (default: the study's report folder)")
    ap.add_argument("--device", default=None, help="cpu, cuda, ... (default: each run's [runtime] device)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1, as a study's workers evaluate, so the floats agree)")
    args = ap.parse_args(argv)
    set_up_process(args.threads)  # this script is a process edge: compute as the CLI does
    from alwork.pool import open_db

    study, _ = load_study(args.config)
    out = args.out or Path(study.out) / study.name
    engine = open_db(args.db)
    try:
        path = write_distance_ap(engine, study.name, out, args.rounds, device=args.device)
    finally:
        engine.dispose()
    print((out / "distance_ap.md").read_text() if (out / "distance_ap.md").is_file() else "no finished round")
    print(f"CSV: {path}")


if __name__ == "__main__":
    main()
