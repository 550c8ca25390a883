"""``alwork init / round / run / status / export / import-labels``: acquisition rounds.

The round is the one place where database, model and disk meet: this module builds the
experiment's backend (``[backend] factory``, :func:`alwork.backends.plugins.make_backend`; alwork's
:class:`alwork.backends.detector.DetectorBackend` by default) from its stored config and hands it
to the round engine of :mod:`alwork.pool`.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer

from alwork.commands.common import DeviceOption, experiment_config, resolve_runtime
from alwork.errors import AlworkError
from alwork.stopping import say_kept
from alwork.acquire.strategies import strategy_names



def strategy_help() -> str:
    """``--strategy``'s help: every rule of the registry and of the installed plug-ins, by
    name. (Typer evaluates this module's string annotations each time it builds the command.)"""
    return (f"Acquisition strategy (default: the config's al.strategy): {', '.join(strategy_names())}; "
            "or <strategy>_cap<K>, at most K frames per drive per round.")


DbOption = Annotated[
    Optional[str],
    typer.Option("--db", help="SQLAlchemy URL (default: $ALWORK_DB, else sqlite db/alwork.sqlite)."),
]


def _engine(db: str | None, create: bool = False):
    from alwork.pool import open_db

    return open_db(db, create=create)


def _defaults(settings):
    """The config's round plan: fills what the command line leaves open, for new rounds
    only (an interrupted round is always finished as it was started)."""
    return settings.al.round_plan(settings.cost)


def _plan(strategy: str | None, batch: int | None, boxes: int | None,
          max_per_drive: int | None = None, settings=None, hours: float | None = None):
    """Only what the user typed. ``--max-per-drive`` is added to the config's strategy
    options (``[al] strategy_options``), so it is stored with the round like them.
    ``--hours`` is priced by the experiment's ``[cost]`` (``settings``)."""
    from alwork.pool import Budget, RoundPlan

    from alwork.config.load import check_int64

    if batch is not None and boxes is not None:
        raise AlworkError("give either --batch (frames) or --boxes, not both")
    if hours is not None and (batch is not None or boxes is not None):
        raise AlworkError(f"give either --hours or {'--batch' if batch is not None else '--boxes'}, not both")
    for flag, value in (("--batch", batch), ("--boxes", boxes), ("--max-per-drive", max_per_drive)):
        check_int64(flag, value)
    budget = Budget("boxes", boxes) if boxes is not None else Budget("frames", batch) if batch is not None else None
    if hours is not None:
        budget = settings.cost.budget(hours)
    options = None
    if max_per_drive is not None:
        base = settings.al.round_options() if settings is not None else {}
        options = {**base, "max_per_drive": max_per_drive}
    return RoundPlan(strategy=strategy, budget=budget, strategy_options=options)


def _summary(result) -> None:
    r = result
    head = f"{r.experiment} round {r.round_index} [{r.strategy}] {r.status}"
    if r.resumed_from:
        head += f" (resumed from {r.resumed_from})"
    typer.echo(head)
    for note in r.notes:
        typer.echo(f"  note: {note}")
    if r.budget is not None:
        typer.echo(f"  budget {r.budget}; acquired {r.frames_acquired} frames / {r.boxes_acquired} boxes"
                   + (f" from a pool of {r.pool_size}" if r.pool_size is not None else "")
                   + (f", pool mean MI {r.pool_mi_mean:.4f}" if r.pool_mi_mean is not None else ""))
    typer.echo(f"  labeled so far: {r.frames_labeled} frames, {r.boxes_labeled} boxes")
    if r.train_steps is not None:
        typer.echo(f"  trained {r.train_steps} steps from {'the seeded initialisation' if r.init == 'scratch' else r.init}")
    for split, metrics in sorted(r.metrics.items()):
        shown = ", ".join(f"{k} {v:.3f}" for k, v in sorted(metrics.items()))
        typer.echo(f"  {split}: {shown}")
    if r.timings:
        typer.echo("  time: " + ", ".join(f"{k} {v:.1f} s" for k, v in r.timings.items()))
    if r.waiting_for:
        typer.echo(f"  waiting for labels of {r.waiting_for} frames: alwork export / alwork import-labels")


BackendOption = Annotated[
    Optional[str],
    typer.Option("--backend", help="Backend that trains, scores and evaluates: a registered name "
                 "(detector, external, or a plug-in's) or package.module:factory (default: the config's backend.factory)."),
]


def _backend(engine, name: str, progress, device: str | None, note: bool = True, spec: str | None = None):
    """The experiment's stored settings (``spec``: ``--backend``, for this call) and its
    backend on ``device`` (``--device``; None: the stored ``[runtime] device``), resolved
    here, before a round starts."""
    from alwork.experiment import experiment_settings
    from alwork.names import runs_dir
    from alwork.fileio import remove_stale_temps
    from alwork.footprint import check_fits
    from alwork.backends.plugins import make_backend, with_backend
    from alwork.pool import transaction

    with transaction(engine, read_only=True) as s:
        settings = with_backend(experiment_settings(s, name), spec)
    remove_stale_temps(runs_dir(name))  # what a killed checkpoint writer left
    dev, _ = resolve_runtime(settings.runtime, device, f"experiment {name}: runtime.device", note)
    check_fits(settings, dev.type, f"experiment {name}")
    return settings, make_backend(settings, runs_dir(name), progress=progress, device=dev.type), dev.type


def _tracking(name: str):
    """The tracker the experiment's ``alwork init`` config named (off without one), read
    before a round runs so that a bad one fails before the round, not after it."""
    from alwork.names import runs_dir
    from alwork.study.tracking import experiment_tracking

    return experiment_tracking(runs_dir(name))


def _track(engine, name: str, cfg, warn=None) -> None:
    """Mirror the experiment to ``cfg``'s tracker (:func:`alwork.study.tracking.sync_experiment`)
    once its round has committed: a tracker that fails is warned about, the round stays done."""
    from alwork.study.tracking import sync_experiment, warn_once

    sync_experiment(engine, name, cfg, warn=warn or warn_once())  # off: it returns at once


def init(
    name: Annotated[str, typer.Argument(help="Experiment name (unique in the database).")],
    config: Annotated[Path, typer.Option(help="Experiment TOML, e.g. configs/demo.toml; of a study config (one with a study table), its experiment part: every table but the study one.")],
    seed: Annotated[Optional[int], typer.Option(help="Override the config's seed.")] = None,
    db: DbOption = None,
    device: DeviceOption = None,
    backend: BackendOption = None,
) -> None:
    """Create an experiment: its data (simulated or KITTI), labeled set, pool and test
    splits; then train and evaluate round 0 on the initial (highway) labeled set.
    ``--backend`` is stored with the experiment, as its backend.factory."""
    from alwork.experiment import init_experiment
    from alwork.names import runs_dir
    from alwork.backends.plugins import make_backend, with_backend
    from alwork.footprint import check_fits
    from alwork.names import check_name
    from alwork.pool import run_round
    from alwork.progress import StageProgress
    from alwork.study.tracking import load_tracking, save_experiment_tracking

    check_name(name)  # before the database file is created
    say_kept(f"the data written so far and every finished step are kept; run the same "
             f"alwork init {name} to continue")
    settings = with_backend(experiment_config(config), backend)
    tracking = load_tracking(config)  # a bad [tracking] section fails before anything is written
    if seed is not None:
        settings = replace(settings, seed=seed)
    # Checked before the experiment is created; the stored config keeps the file's
    # [runtime], --device is this command's alone.
    dev, _ = resolve_runtime(settings.runtime, device, f"{config}: runtime.device")
    check_fits(settings, dev.type, str(config))  # before the database and the data
    engine = _engine(db, create=True)
    with StageProgress() as progress:
        # Built first: a backend that cannot be loaded or built refuses before any data.
        made = make_backend(settings, runs_dir(name), progress=progress, device=dev.type)
        counts = init_experiment(engine, name, settings, progress)
        # Beside the checkpoints, where the rounds after this one (no config) find it.
        save_experiment_tracking(tracking, runs_dir(name))
        typer.echo(f"{name}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        result = run_round(engine, name, made, _plan(None, None, None), defaults=_defaults(settings),
                           progress=progress)
    _summary(result)
    _track(engine, name, tracking)


def round_(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    strategy: Annotated[Optional[str], typer.Option(help=strategy_help())] = None,
    batch: Annotated[Optional[int], typer.Option(min=1, help="Frames to label this round.")] = None,
    boxes: Annotated[Optional[int], typer.Option(min=1, help="Boxes to label this round (instead of --batch).")] = None,
    hours: Annotated[Optional[float], typer.Option(help="Hours of annotation to spend this round, priced by the config's [cost] (instead of --batch).")] = None,
    max_per_drive: Annotated[Optional[int], typer.Option(min=1, help="At most this many frames per drive this round (default: the config's strategy_options, else no cap).")] = None,
    db: DbOption = None,
    device: DeviceOption = None,
    score_workers: Annotated[int, typer.Option(min=1, help="MC-score the pool in this many shards, each a Ray task (1: in this process; more: pip install -e '.[ray]').")] = 1,
    address: Annotated[Optional[str], typer.Option(help="Ray cluster of the --score-workers tasks: auto, or ray://HOST:10001 (default: a local Ray).")] = None,
    backend_spec: BackendOption = None,
    scores: Annotated[Optional[Path], typer.Option("--scores", help="Select from this score file (Parquet or CSV: frame_key or frame_id, score columns) instead of scoring with a model.")] = None,
) -> None:
    """Run exactly one round: MC-score the pool, store every heuristic, select within the
    budget, label, retrain, evaluate every test split. An interrupted round is finished."""
    from functools import partial

    from alwork.names import runs_dir
    from alwork.backends.external import FileScores, check_next_round
    from alwork.backends.plugins import make_backend
    from alwork.pool import run_round
    from alwork.pool.shards import require_ray, sharded_scoring
    from alwork.progress import StageProgress

    if scores is not None and score_workers > 1:
        raise AlworkError("--scores reads the round's scores from a file: drop --score-workers")
    if score_workers > 1:
        require_ray(f"--score-workers {score_workers}")  # before the round opens anything
    elif address is not None:
        raise AlworkError("--address names a Ray cluster for the scoring shards: use it with --score-workers 2 or more")
    tracking = _tracking(name)
    engine = _engine(db)
    say_kept(f"every finished step of the round is kept in the database; run alwork round {name} to finish it")
    with StageProgress() as progress:
        settings, backend, dev = _backend(engine, name, progress, device, spec=backend_spec)
        if scores is not None:
            backend = FileScores(backend, scores)
        check_next_round(engine, name, backend)
        # Each shard's worker builds this backend itself (no progress bar there: the round
        # shows one per chunk) and loads the checkpoint from the verified path.
        make = partial(make_backend, settings, runs_dir(name), device=dev)
        with sharded_scoring(backend, make, score_workers, align=settings.scoring.batch_size,
                             device=dev, address=address) as scorer:
            result = run_round(engine, name, scorer, _plan(strategy, batch, boxes, max_per_drive, settings, hours),
                               defaults=_defaults(settings),
                               progress=progress)
    _summary(result)
    _track(engine, name, tracking)


def run(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    rounds: Annotated[int, typer.Option(min=1, help="Rounds to run.")] = 1,
    strategy: Annotated[Optional[str], typer.Option(help=strategy_help())] = None,
    batch: Annotated[Optional[int], typer.Option(min=1, help="Frames per round.")] = None,
    boxes: Annotated[Optional[int], typer.Option(min=1, help="Boxes per round.")] = None,
    hours: Annotated[Optional[float], typer.Option(help="Hours of annotation per round, priced by the config's [cost].")] = None,
    max_per_drive: Annotated[Optional[int], typer.Option(min=1, help="At most this many frames per drive per round.")] = None,
    db: DbOption = None,
    device: DeviceOption = None,
    backend_spec: BackendOption = None,
) -> None:
    """Run several rounds in a row (stops early at a round waiting for human labels)."""
    from alwork.backends.external import check_next_round
    from alwork.pool import run_rounds
    from alwork.progress import StageProgress
    from alwork.study.tracking import warn_once

    tracking = _tracking(name)
    engine = _engine(db)
    warn = warn_once()  # a tracker that is down is named once, not after every round

    def done(result) -> None:
        _summary(result)
        _track(engine, name, tracking, warn)

    with StageProgress() as progress:
        settings, backend, _ = _backend(engine, name, progress, device, spec=backend_spec)
        check_next_round(engine, name, backend)
        run_rounds(engine, name, backend, rounds, _plan(strategy, batch, boxes, max_per_drive, settings, hours),
                   defaults=_defaults(settings),
                   progress=progress, on_result=done)


def status(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    db: DbOption = None,
    html: Annotated[bool, typer.Option("--html", help="Also write the experiment's page (rounds, curve, each round's picks): OUT/report.html.")] = False,
    out: Annotated[Optional[Path], typer.Option(help="With --html: the page's folder (default: reports/NAME).")] = None,
) -> None:
    """Table of rounds: labeled frames and boxes, F1 at IoU 0.5 / 0.7 and AP per test
    split, mean MI of the pool."""
    from alwork.pool import split_counts, status_table, transaction

    engine = _engine(db)
    # One read-only transaction: the page, the splits and the rounds are one snapshot.
    with transaction(engine, read_only=True) as s:
        if html:
            from alwork.process_setup import set_up_process
            from alwork.study.html_report import experiment_page, write_html

            set_up_process()  # the page recomputes its picks' detections, as every computing command
            typer.echo(f"page: {write_html(experiment_page(s, name), out or Path('reports') / name)}")
        table = status_table(s, name)
        counts = split_counts(s, name)
    typer.echo(counts.to_string(index=False))
    typer.echo("")
    typer.echo(_status_text(table) if len(table) else "no rounds yet")


def _status_text(table) -> str:
    """The rounds (``status_table``'s columns) in two tables that fit 100 columns: the
    labeled counts per round, then one row per round and test split with its metrics
    (one wide row per round grew by 30 columns with every test split)."""
    from alwork.pool.report import BASE_COLUMNS, STATUS_METRICS

    def fmt(v: float) -> str:
        return f"{v:.3f}"

    text = table[BASE_COLUMNS].to_string(index=False, float_format=fmt)
    labels = list(STATUS_METRICS.values())
    metric_columns = [c for c in table.columns if c not in BASE_COLUMNS]
    if not metric_columns:
        return text
    rows = []
    for _, r in table.iterrows():
        for split in dict.fromkeys(c.rsplit(" ", 1)[0] for c in metric_columns):
            values = {m: r.get(f"{split} {m}", float("nan")) for m in labels}
            if any(v == v for v in values.values()):  # skip a split the round did not evaluate
                rows.append({"round": r["round"], "split": split, **values})
    if rows:
        import pandas as pd

        text += "\n\n" + pd.DataFrame(rows).to_string(index=False, float_format=fmt, na_rep="-")
    return text


def export(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    round_index: Annotated[Optional[int], typer.Option("--round", help="Round (default: the latest with queries).")] = None,
    out: Annotated[Optional[Path], typer.Option(help="CSV to write (default: stdout).")] = None,
    bundle: Annotated[Optional[Path], typer.Option(help="Write a labeling job here instead: point clouds, calibration, the model's pre-labels, a manifest and a Supervisely point-cloud project for CVAT (docs/labeling.md).")] = None,
    db: DbOption = None,
    device: DeviceOption = None,
) -> None:
    """The round's queries (frames to label) as CSV with frame paths, for human labeling."""
    from alwork.pool import export_queries

    if bundle is not None:
        _export_bundle(name, round_index, bundle, db, device, out)
        return
    table = export_queries(_engine(db), name, round_index, out)
    if out is None:
        typer.echo(table.to_csv(index=False), nl=False)
    else:
        typer.echo(f"wrote {len(table)} queries to {out}")


def import_labels(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    label_dir: Annotated[Optional[Path], typer.Argument(help="Folder of KITTI label files for the exported frames, each at its label_file path (<frame key>.txt).")] = None,
    correct: Annotated[bool, typer.Option("--correct", help="Also replace the labels of frames already labeled whose file differs (recorded as a correction; the earlier labels stay in the history).")] = False,
    bundle: Annotated[Optional[Path], typer.Option(help="Import the corrected job of an alwork export --bundle folder (its labels/) and count the annotation effort the pre-labels saved.")] = None,
    supervisely: Annotated[Optional[Path], typer.Option(help="With --bundle: the corrected Supervisely point-cloud project (as CVAT exports it), converted into the bundle's labels/ first.")] = None,
    db: DbOption = None,
) -> None:
    """Import people's KITTI labels for the exported frames; the waiting round can then
    be finished with alwork round. Each file is copied into the experiment's store
    (runs/NAME/labels) with its sha256: training reads the copy, checked first."""
    from alwork.pool import import_labels as run_import
    from alwork.pool.labels import import_notes

    if (label_dir is None) == (bundle is None):
        raise AlworkError("give either a label folder or --bundle DIR")
    if supervisely is not None and bundle is None:
        raise AlworkError("--supervisely needs --bundle (the job it corrects)")
    if bundle is not None:
        _import_bundle(name, bundle, supervisely, db)
        return
    result = run_import(_engine(db), name, label_dir, correct=correct)
    typer.echo(_import_summary(name, result, label_dir))
    for note in import_notes(result):
        typer.echo(f"  not imported: {note}")
    if result.empty:
        typer.echo(f"warning: {len(result.empty)} imported label file(s) hold no object (first: "
                   f"{result.empty[0]}.txt); if those frames do show vehicles, fix the files and run: "
                   f"alwork import-labels {name} {label_dir} --correct", err=True)


def _export_bundle(name: str, round_index: int | None, bundle: Path, db: str | None, device: str | None,
                   out: Path | None) -> None:
    """``alwork export --bundle``: pre-labels from the backend's ``detect`` when it has one."""
    from alwork.pool.bundle import export_bundle
    from alwork.progress import StageProgress

    if out is not None:
        raise AlworkError("give either --out (a CSV) or --bundle (a labeling job), not both")
    engine = _engine(db)
    with StageProgress() as progress:
        _, backend, _ = _backend(engine, name, progress, device)
        detect = getattr(backend, "detect", None)
        frames = export_bundle(engine, name, bundle, detect, round_index)
    n = sum(f.prelabels for f in frames)
    typer.echo(f"wrote the labeling job of {len(frames)} frames ({n} pre-labels) to {bundle}: "
               f"correct {bundle}/prelabels into {bundle}/labels (KITTI label_2), or import "
               f"{bundle}/supervisely into CVAT; then alwork import-labels {name} --bundle {bundle}")


def _import_bundle(name: str, bundle: Path, supervisely: Path | None, db: str | None) -> None:
    from alwork.experiment import experiment_settings
    from alwork.names import runs_dir
    from alwork.pool import transaction
    from alwork.pool.bundle import import_bundle

    engine = _engine(db)
    with transaction(engine, read_only=True) as s:
        cost = experiment_settings(s, name).cost
    result, table = import_bundle(engine, name, bundle, runs_dir(name), supervisely, cost)
    typer.echo(_import_summary(name, result, bundle / "labels"))
    total = table.iloc[-1]
    typer.echo(f"  effort on {len(table) - 1} frames: {total.kept} pre-labels kept, {total.moved} moved, "
               f"{total.deleted} deleted, {total.added} boxes added; the pre-labels saved "
               f"{total.hours_saved:.2f} h by the [cost] model (table: {bundle}/effort.csv)")


def _import_summary(name: str, result, label_dir: Path) -> str:
    """What an import did, as a sentence (``result``: :class:`alwork.pool.ImportResult`)."""
    def frames(n: int) -> str:
        return f"{n} frame{'' if n == 1 else 's'}"

    head = f"{name} round {result.round_index}: imported the labels of {frames(len(result.imported))}"
    corrected = getattr(result, "corrected", [])
    if corrected:
        head += f", corrected the labels of {frames(len(corrected))}"
    if result.missing:
        return (f"{head}; {frames(len(result.missing))} still without a label file in {label_dir} "
                f"(first: {result.missing[0]}.txt), so the round keeps waiting for them")
    if result.status != "labeled":
        return f"{head}; the next training reads the corrected labels"
    return f"{head}; every query is labeled, finish the round with: alwork round {name}"
