"""``alwork study`` and ``alwork report``: label-budget studies and their report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from alwork.commands.pool import DbOption
from alwork.commands.train import DeviceOption, resolve_runtime
from alwork.fileio import read_text_file
from alwork.stopping import say_kept


def study(
    config: Annotated[Path, typer.Argument(help="Study TOML (an experiment config plus a study table).")],
    workers: Annotated[Optional[int], typer.Option(min=1, help="Parallel experiments (default: the config's).")] = None,
    db: DbOption = None,
    device: DeviceOption = None,
    executor: Annotated[str, typer.Option(help="Where the runs execute: local (processes on this machine) or ray (Ray tasks; pip install -e '.[ray]').")] = "local",
    address: Annotated[Optional[str], typer.Option(help="Ray cluster for --executor ray: auto, or ray://HOST:10001 (default: a local Ray on this machine).")] = None,
) -> None:
    """Run every (strategy, seed) of the study and a full-pool reference, each its own
    experiment in the database; resumable. Writes the report and prints where it is.
    With --executor ray every experiment is a Ray task (the database is all they share)."""
    from alwork.footprint import check_fits
    from alwork.study.report import write_report
    from alwork.study.run import load_study, plan_runs, run_study, write_mi_before
    from alwork.pool import open_db

    _, base = load_study(config)
    # Resolved once, before any run starts; every worker then runs on that device.
    dev, _ = resolve_runtime(base.runtime, device, f"{config}: runtime.device")
    check_fits(base, dev.type, str(config))
    say_kept("every finished round step is kept in the database; run the same command to resume")
    study_cfg, lines = run_study(config, db, workers, device=dev.type, executor=executor, address=address)
    out = Path(study_cfg.out) / study_cfg.name
    write_mi_before(study_cfg, plan_runs(study_cfg, base), db, out, device=dev.type)
    for line in lines:
        typer.echo(line)
    report = write_report(open_db(db), study_cfg.name, out, config_text=read_text_file(config, "the study config"))
    _echo_verdicts(out)
    typer.echo(f"report: {report}")
    typer.echo(f"figures and tables: {out}/")


def _echo_verdicts(out: Path) -> None:
    """The report's verdicts on urban F1@0.5, each with its interval and seeds."""
    import pandas as pd

    from alwork.study.budget import MIN_SEEDS
    from alwork.study.paired import verdict_lines

    path = out / "paired.csv"
    paired = pd.read_csv(path) if path.is_file() else pd.DataFrame()
    if len(paired):
        typer.echo("AUBC of urban F1@0.5 against random (paired by seed):")
        for line in verdict_lines(paired, "f1@0.5", min_seeds=MIN_SEEDS):
            typer.echo(f"  {line}")


def report(
    name: Annotated[str, typer.Argument(help="Study name (the name in its config's study table).")],
    out: Annotated[Optional[Path], typer.Option(help="Folder (default: reports/NAME).")] = None,
    db: DbOption = None,
) -> None:
    """Regenerate a study's CSV tables, figures and Markdown report from the database."""
    from alwork.pool import open_db
    from alwork.study.report import write_report

    out = out or Path("reports") / name
    path = write_report(open_db(db), name, out)
    typer.echo(f"report: {path}")
