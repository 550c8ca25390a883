"""The pilot that chooses ``[al] epochs`` before any strategy is compared.

Runs the study config with ``random`` only (no A/A control, no full-pool reference,
random for the study's ``rounds``), once per candidate ``epochs``, and applies the rule
fixed before the pilot ran: the chosen value is the smallest ``epochs`` whose urban
F1@0.5 after the last round, mean over the pilot seeds, is within ``--tolerance``
(1 point) of the run with twice as many epochs. Candidates are tried in increasing
order and the pilot stops once the rule is met. Round 0 is trained once per seed and
shared by every candidate (it does not depend on ``[al]``).

    python scripts/pilot_epochs.py configs/highway_to_urban_iid.toml --epochs 2 4 8 16 --seeds 0 1

Prints the table and writes ``docs/results/pilot_epochs.{csv,md}`` (with the config and
commit they came from).
"""

from __future__ import annotations

import argparse
import subprocess
from dataclasses import replace
from pathlib import Path

import pandas as pd

from alwork.process_setup import set_up_process
from alwork.markdown import markdown_table
from alwork.pool import open_db, transaction
from alwork.study.paired import aubc, curves
from alwork.study.design import load_study
from alwork.study.run import run_study_config
from alwork.study.tables import budget_axis, frame_counts, rounds_table


def pilot_run(config: Path, epochs: float, seeds: list[int], db: str | None, workers: int | None) -> pd.DataFrame:
    study, base = load_study(config)
    name = f"{study.name}-pilot-e{epochs:g}".replace(".", "_")
    study = replace(study, name=name, strategies=("random",), seeds=tuple(seeds), aa_control=False,
                    full_reference=False, random_rounds=study.rounds)
    base = replace(base, al=replace(base.al, epochs=float(epochs)))
    run_study_config(study, base, db, workers)
    engine = open_db(db)
    try:
        with transaction(engine, read_only=True) as s:
            axis = budget_axis(rounds_table(s, name))
            # pilot_epochs.csv names the x column by its unit, as rounds.csv does.
            c = curves(frame_counts(s, name, axis=axis)).rename(columns={"budget": axis})
    finally:
        engine.dispose()
    c["epochs"] = epochs
    return c


def _axis_of(c: pd.DataFrame) -> str:
    """The x column of a :func:`pilot_run` table: acquired_frames, or acquired_boxes for a
    config budgeted in boxes."""
    return "acquired_boxes" if "acquired_boxes" in c.columns else "acquired_frames"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config", type=Path)
    p.add_argument("--epochs", type=float, nargs="+", default=[2, 4, 8, 16])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--tolerance", type=float, default=0.01)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--db", default=None)
    p.add_argument("--out", type=Path, default=Path("docs/results"))
    args = p.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does

    candidates = sorted(args.epochs)
    runs: dict[float, pd.DataFrame] = {}
    chosen = None
    for e in candidates:
        runs[e] = pilot_run(args.config, e, args.seeds, args.db, args.workers)
        half = e / 2
        if half in runs and chosen is None:
            if abs(_final(runs[e]) - _final(runs[half])) <= args.tolerance:
                chosen = half
                break
    table = pd.concat(runs.values())
    summary = []
    for e, c in runs.items():
        x = _axis_of(c)
        per_seed = pd.Series({seed: aubc(r[x], r["f1"]) for seed, r in c.groupby("seed")})
        summary.append({"epochs": e, "seeds": c["seed"].nunique(), "final_f1": _final(c),
                        "final_f1_per_seed": " ".join(f"{v:.3f}" for v in _final_per_seed(c)),
                        "aubc": float(per_seed.mean())})
    summary = pd.DataFrame(summary)
    print(table.pivot_table(index=["epochs", "seed"], columns="round", values="f1").round(3).to_string())
    print()
    print(summary.round(4).to_string(index=False))
    verdict = (f"chosen: epochs = {chosen:g} (F1 within {args.tolerance} of epochs = {2 * chosen:g})"
               if chosen is not None else "no candidate met the rule; the largest pair differs by more")
    print(verdict)
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "pilot_epochs.csv", index=False)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    (args.out / "pilot_epochs.md").write_text(
        f"# Pilot: [al] epochs (random only)\n\n`python scripts/pilot_epochs.py {args.config} "
        f"--epochs {' '.join(f'{e:g}' for e in candidates)} --seeds {' '.join(map(str, args.seeds))}` "
        f"at commit {commit}; rule: the smallest epochs whose final urban F1@0.5 (mean over "
        f"seeds) is within {args.tolerance} of twice as many.\n\n"
        + markdown_table(summary.round(4)) + f"\n\n{verdict}\n\nConfig:\n\n```toml\n"
        + args.config.read_text() + "```\n"
    )


def _final_per_seed(c: pd.DataFrame) -> list[float]:
    last = c[c["round"] == c["round"].max()]
    return last.sort_values("seed")["f1"].tolist()


def _final(c: pd.DataFrame) -> float:
    return float(pd.Series(_final_per_seed(c)).mean())


if __name__ == "__main__":
    main()
