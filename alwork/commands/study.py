"""``alwork study`` and ``alwork report``: label-budget studies and their report."""

from __future__ import annotations

from contextlib import suppress
from pathlib import Path
from typing import Annotated, Optional

import typer

from alwork.commands.pool import BackendOption, DbOption
from alwork.commands.common import DeviceOption, resolve_runtime
from alwork.fileio import read_text_file
from alwork.stopping import say_kept


def study(
    config: Annotated[Path, typer.Argument(help="Study TOML (an experiment config plus a study table).")],
    workers: Annotated[Optional[int], typer.Option(min=1, help="Parallel experiments (default: the config's).")] = None,
    db: DbOption = None,
    device: DeviceOption = None,
    executor: Annotated[str, typer.Option(help="Where the runs execute: local (processes on this machine) or ray (Ray tasks; pip install -e '.[ray]').")] = "local",
    address: Annotated[Optional[str], typer.Option(help="Ray cluster for --executor ray: auto, or ray://HOST:10001 (default: a local Ray on this machine).")] = None,
    backend: BackendOption = None,
) -> None:
    """Run every (strategy, seed) of the study and a full-pool reference, each its own
    experiment in the database; resumable. Writes the report and prints where it is.
    With --executor ray every experiment is a Ray task (the database is all they share)."""
    from alwork.backends.plugins import with_backend
    from alwork.footprint import check_fits
    from alwork.study.report import write_report
    from alwork.errors import AlworkError
    from alwork.study.design import load_study, plan_runs
    from alwork.study.gate_scores import write_gate_scores
    from alwork.study.run import run_study, write_mi_before
    from alwork.pool import open_db
    from alwork.study.tracking import describe, load_tracking, sync_study

    study_cfg, base = load_study(config)
    tracking = load_tracking(config)  # a bad [tracking] section fails before any run
    # Resolved once, before any run starts; every worker then runs on that device.
    dev, _ = resolve_runtime(base.runtime, device, f"{config}: runtime.device")
    check_fits(base, dev.type, str(config))
    say_kept("every finished round step is kept in the database; run the same command to resume")
    try:
        # Each run's summary line is printed (stderr) as the run finishes, so not again.
        study_cfg, _ = run_study(config, db, workers, device=dev.type, executor=executor, address=address,
                                 backend=backend)
    except AlworkError:
        # A run failed: its siblings' finished rounds still go to the tracker (the rerun
        # that resumes the study adds the rest, once). A study refused before it made
        # its database has nothing to mirror, and its own error is the one to show.
        if tracking.backends:
            with suppress(AlworkError):
                sync_study(open_db(db), study_cfg.name, tracking)
        raise
    out = Path(study_cfg.out) / study_cfg.name
    write_mi_before(study_cfg, plan_runs(study_cfg, with_backend(base, backend)), db, out, device=dev.type)
    write_gate_scores(open_db(db), study_cfg.name, out, device=dev.type)
    report = write_report(open_db(db), study_cfg.name, out, config_text=read_text_file(config, "the study config"),
                          primary=study_cfg.primary, html=True)
    if tracking.backends and sync_study(open_db(db), study_cfg.name, tracking, out):
        typer.echo("tracked: " + "; ".join(describe(tracking, study_cfg.name)))
    _echo_verdicts(out)
    _echo_picks(open_db(db), study_cfg.name)
    typer.echo(f"report: {report}")
    typer.echo(f"page: {out / 'report.html'}")
    typer.echo(f"figures and tables: {out}/")


def _echo_verdicts(out: Path) -> None:
    """The report's verdicts on urban F1@0.5, each with its interval and seeds."""
    import pandas as pd

    from alwork.study.budget import MIN_SEEDS
    from alwork.study.gate import read_gates
    from alwork.study.report_sections import gate_words
    from alwork.study.verdicts import verdict_lines

    path = out / "paired.csv"
    paired = pd.read_csv(path) if path.is_file() else pd.DataFrame()
    if len(paired):
        typer.echo("AUBC of urban F1@0.5 against random (paired by seed):")
        gates = gate_words(read_gates(out / "gate.csv"))
        for line in verdict_lines(paired, "f1@0.5", min_seeds=MIN_SEEDS, gates=gates):
            typer.echo(f"  {line}")


def _echo_picks(engine, name: str) -> None:
    """What each rule picked (:func:`alwork.study.picks.pick_summary`), and what a
    one-seed study can and cannot show."""
    from alwork.markdown import markdown_table
    from alwork.study.picks import one_seed_note, pick_summary
    from alwork.pool import transaction
    from alwork.study.tables import acquired_frames

    with transaction(engine, read_only=True) as s:
        summary = pick_summary(acquired_frames(s, name))
    if len(summary):
        typer.echo("What each rule picked (all rounds; full: the whole pool):")
        typer.echo(markdown_table(summary, digits=2))
        for line in one_seed_note(int(summary["seeds"].max())):
            typer.echo(line)


def report(
    name: Annotated[str, typer.Argument(help="Study name (the name in its config's study table).")],
    out: Annotated[Optional[Path], typer.Option(help="Folder (default: reports/NAME).")] = None,
    db: DbOption = None,
    config: Annotated[Optional[Path], typer.Option(help="The study's TOML: its pre-registered [study] primary rules are Holm-corrected (without it every rule is exploratory).")] = None,
    html: Annotated[bool, typer.Option("--html", help="Also write report.html: tables, interactive curves, a viewer of the picks.")] = False,
    detections: Annotated[Optional[int], typer.Option(min=0, help="With --html: picks per queue whose detections are recomputed (0: none; default 4).")] = None,
) -> None:
    """Regenerate a study's CSV tables, figures and Markdown report from the database."""
    from alwork.pool import open_db
    from alwork.study.design import load_study
    from alwork.study.gate_scores import write_gate_scores
    from alwork.study.report import write_report

    primary: tuple[str, ...] = ()
    config_text = None
    if config is not None:
        study_cfg, _ = load_study(config)
        primary, config_text = study_cfg.primary, config.read_text()
    out = out or Path("reports") / name
    engine = open_db(db)
    # The gate's scores: each seed's round-0 model on the urban test frames, scored once
    # (kept in the folder) where the checkpoints are on disk; the report says when not.
    write_gate_scores(engine, name, out)
    path = write_report(engine, name, out, config_text=config_text, primary=primary, html=html,
                        detect_top=detections)
    typer.echo(f"report: {path}")
    if html:
        typer.echo(f"page: {path.parent / 'report.html'}")
