"""``alwork study`` and ``alwork report``: label-budget studies and their report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from alwork.commands.pool import DbOption


def study(
    config: Annotated[Path, typer.Argument(help="Study TOML (an experiment config plus a study table).")],
    workers: Annotated[Optional[int], typer.Option(min=1, help="Parallel experiments (default: the config's).")] = None,
    db: DbOption = None,
) -> None:
    """Run every (strategy, seed) of the study and a full-pool reference, each its own
    experiment in the database; resumable. Writes the report and prints where it is."""
    from alwork.study.report import write_report
    from alwork.study.run import load_study, plan_runs, run_study, write_mi_before
    from alwork.pool import open_db

    study_cfg, lines = run_study(config, db, workers)
    out = Path(study_cfg.out) / study_cfg.name
    _, base = load_study(config)
    write_mi_before(study_cfg, plan_runs(study_cfg, base), db, out)
    for line in lines:
        typer.echo(line)
    report = write_report(open_db(db), study_cfg.name, out, config_text=Path(config).read_text())
    typer.echo(f"report: {report}")
    typer.echo(f"figures and tables: {out}/")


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
