"""``alwork init / round / run / status / export / import-labels``: acquisition rounds.

The round is the one place where database, model and disk meet: this module builds the
:class:`alwork.backend.DetectorBackend` from the experiment's stored config and hands it
to the round engine of :mod:`alwork.pool`.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer

from alwork.commands.train import DeviceOption, resolve_runtime
from alwork.errors import AlworkError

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
    from alwork.pool import RoundPlan

    al = settings.al
    return RoundPlan(
        strategy=al.strategy, budget=al.budget(), label_source=al.label_source,
        init=al.round_init(), strategy_options=dict(al.strategy_options),
    )


def _plan(strategy: str | None, batch: int | None, boxes: int | None,
          max_per_drive: int | None = None, settings=None):
    """Only what the user typed. ``--max-per-drive`` is added to the config's strategy
    options (``[al] strategy_options``), so it is stored with the round like them."""
    from alwork.pool import Budget, RoundPlan

    if batch is not None and boxes is not None:
        raise AlworkError("give either --batch (frames) or --boxes, not both")
    budget = Budget("boxes", boxes) if boxes is not None else Budget("frames", batch) if batch is not None else None
    options = None
    if max_per_drive is not None:
        base = dict(settings.al.strategy_options) if settings is not None else {}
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


def _backend(engine, name: str, progress, device: str | None, note: bool = True):
    """The experiment's stored settings and a backend on ``device`` (``--device``; None:
    the stored ``[runtime] device``), resolved here, before a round starts."""
    from alwork.backend import DetectorBackend
    from alwork.experiment import experiment_settings, runs_dir

    settings = experiment_settings(engine, name)
    dev, _ = resolve_runtime(settings.runtime, device, f"experiment {name}: runtime.device", note)
    return settings, DetectorBackend(settings, runs_dir(name), progress=progress, device=dev.type)


def init(
    name: Annotated[str, typer.Argument(help="Experiment name (unique in the database).")],
    config: Annotated[Path, typer.Option(help="Experiment TOML, e.g. configs/highway_to_urban.toml.")],
    seed: Annotated[Optional[int], typer.Option(help="Override the config's seed.")] = None,
    db: DbOption = None,
    device: DeviceOption = None,
) -> None:
    """Create an experiment: its data (simulated or KITTI), labeled set, pool and test
    splits; then train and evaluate round 0 on the initial (highway) labeled set."""
    from alwork.experiment import init_experiment
    from alwork.pool import run_round
    from alwork.progress import StageProgress
    from alwork.settings import load_settings

    settings = load_settings(config)
    if seed is not None:
        settings = replace(settings, seed=seed)
    # Checked before the experiment is created; the stored config keeps the file's
    # [runtime], --device is this command's alone.
    dev, _ = resolve_runtime(settings.runtime, device, f"{config}: runtime.device")
    engine = _engine(db, create=True)
    with StageProgress() as progress:
        counts = init_experiment(engine, name, settings, progress)
        typer.echo(f"{name}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        _, backend = _backend(engine, name, progress, dev.type, note=False)
        result = run_round(engine, name, backend, _plan(None, None, None), defaults=_defaults(settings),
                           progress=progress)
    _summary(result)


def round_(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    strategy: Annotated[Optional[str], typer.Option(help="random, entropy, mi, tv, aleatoric, mi_tv, softmax_entropy, coreset, mi_diverse, ens_mi, ens_entropy, mc_mi_fused, miss_mass.")] = None,
    batch: Annotated[Optional[int], typer.Option(min=1, help="Frames to label this round.")] = None,
    boxes: Annotated[Optional[int], typer.Option(min=1, help="Boxes to label this round (instead of --batch).")] = None,
    max_per_drive: Annotated[Optional[int], typer.Option(min=1, help="At most this many frames per drive this round (default: the config's strategy_options, else no cap).")] = None,
    db: DbOption = None,
    device: DeviceOption = None,
    score_workers: Annotated[int, typer.Option(min=1, help="MC-score the pool in this many shards, each a Ray task (1: in this process; more: pip install -e '.[ray]').")] = 1,
    address: Annotated[Optional[str], typer.Option(help="Ray cluster of the --score-workers tasks: auto, or ray://HOST:10001 (default: a local Ray).")] = None,
) -> None:
    """Run exactly one round: MC-score the pool, store every heuristic, select within the
    budget, label, retrain, evaluate every test split. An interrupted round is finished."""
    from functools import partial

    from alwork.backend import DetectorBackend
    from alwork.pool import run_round
    from alwork.pool.shards import require_ray, sharded_scoring
    from alwork.progress import StageProgress

    if score_workers > 1:
        require_ray(f"--score-workers {score_workers}")  # before the round opens anything
    elif address is not None:
        raise AlworkError("--address names a Ray cluster for the scoring shards: use it with --score-workers 2 or more")
    engine = _engine(db)
    with StageProgress() as progress:
        settings, backend = _backend(engine, name, progress, device)
        # Each shard's worker builds this backend itself (no progress bar there: the round
        # shows one per chunk) and loads the checkpoint from the verified path.
        make = partial(DetectorBackend, settings, backend.run_dir, device=backend.runtime.device)
        with sharded_scoring(backend, make, score_workers, align=settings.scoring.batch_size,
                             device=backend.runtime.device, address=address) as scorer:
            result = run_round(engine, name, scorer, _plan(strategy, batch, boxes, max_per_drive, settings),
                               defaults=_defaults(settings),
                               progress=progress)
    _summary(result)


def run(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    rounds: Annotated[int, typer.Option(min=1, help="Rounds to run.")] = 1,
    strategy: Annotated[Optional[str], typer.Option(help="Acquisition strategy (default: the config's).")] = None,
    batch: Annotated[Optional[int], typer.Option(min=1, help="Frames per round.")] = None,
    boxes: Annotated[Optional[int], typer.Option(min=1, help="Boxes per round.")] = None,
    max_per_drive: Annotated[Optional[int], typer.Option(min=1, help="At most this many frames per drive per round.")] = None,
    db: DbOption = None,
    device: DeviceOption = None,
) -> None:
    """Run several rounds in a row (stops early at a round waiting for human labels)."""
    from alwork.pool import run_rounds
    from alwork.progress import StageProgress

    engine = _engine(db)
    with StageProgress() as progress:
        settings, backend = _backend(engine, name, progress, device)
        run_rounds(engine, name, backend, rounds, _plan(strategy, batch, boxes, max_per_drive, settings),
                   defaults=_defaults(settings),
                   progress=progress, on_result=_summary)


def status(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    db: DbOption = None,
) -> None:
    """Table of rounds: labeled frames and boxes, F1 at IoU 0.5 / 0.7 and AP per test
    split, mean MI of the pool."""
    from alwork.pool import split_counts, status_table

    engine = _engine(db)
    table = status_table(engine, name)
    counts = split_counts(engine, name)
    typer.echo(counts.to_string(index=False))
    typer.echo("")
    typer.echo(table.to_string(index=False, float_format=lambda v: f"{v:.3f}") if len(table) else "no rounds yet")


def export(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    round_index: Annotated[Optional[int], typer.Option("--round", help="Round (default: the latest with queries).")] = None,
    out: Annotated[Optional[Path], typer.Option(help="CSV to write (default: stdout).")] = None,
    db: DbOption = None,
) -> None:
    """The round's queries (frames to label) as CSV with frame paths, for human labeling."""
    from alwork.pool import export_queries

    table = export_queries(_engine(db), name, round_index, out)
    if out is None:
        typer.echo(table.to_csv(index=False), nl=False)
    else:
        typer.echo(f"wrote {len(table)} queries to {out}")


def import_labels(
    name: Annotated[str, typer.Argument(help="Experiment name.")],
    label_dir: Annotated[Path, typer.Argument(help="Folder of KITTI label files for the exported frames.")],
    db: DbOption = None,
) -> None:
    """Import people's KITTI labels for the exported frames; the waiting round can then
    be finished with alwork round."""
    from alwork.pool import import_labels as run_import

    result = run_import(_engine(db), name, label_dir)
    typer.echo(_import_summary(name, result, label_dir))


def _import_summary(name: str, result, label_dir: Path) -> str:
    """What an import did, as a sentence (``result``: :class:`alwork.pool.ImportResult`)."""
    def frames(n: int) -> str:
        return f"{n} frame{'' if n == 1 else 's'}"

    head = f"{name} round {result.round_index}: imported the labels of {frames(len(result.imported))}"
    if result.missing:
        return (f"{head}; {frames(len(result.missing))} still without a label file in {label_dir} "
                f"(first: {result.missing[0]}.txt), so the round keeps waiting for them")
    return f"{head}; every query is labeled, finish the round with: alwork round {name}"
