"""``alwork train`` and ``alwork eval``: the detector on a KITTI-layout directory."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from alwork.progress import progress_bar


def _samples(data: Path, grid, rules, limit: int | None, what: str):
    from alwork.dataset import KittiDataset
    from alwork.samples import load_samples

    dataset = KittiDataset(data, require_labels=True)
    ids = dataset.frame_ids[:limit] if limit else dataset.frame_ids
    with progress_bar(len(ids), f"read {what}") as advance:
        return load_samples(dataset, grid, rules, ids, progress=advance)


def train(
    data: Annotated[Path, typer.Option(help="KITTI-layout data set (simulated or real).")],
    out: Annotated[Path, typer.Option(help="Checkpoint to write; resumed if it exists.")],
    config: Annotated[Optional[Path], typer.Option(help="Experiment TOML (grid, model, train).")] = None,
    frames: Annotated[Optional[int], typer.Option(min=1, help="Use only the first N frames.")] = None,
    init_from: Annotated[
        Optional[Path], typer.Option(help="Start from these weights (fine-tuning) instead of scratch.")
    ] = None,
) -> None:
    """Train the detector; shows running losses, checkpoints every train.checkpoint_every steps.

    Running it again with the same OUT resumes; a checkpoint trained with another config
    is refused. A non-finite loss stops training and keeps the last good checkpoint.
    """
    from alwork.settings import load_settings
    from alwork.train import train as run_train

    s = load_settings(config)
    samples = _samples(data, s.grid, s.labels, frames, "train frames")
    with progress_bar(s.train.steps, f"train {s.model.variant}") as advance:
        payload = run_train(
            samples, s.grid, s.model, s.train, s.labels, s.seed, out, init_from, progress=advance
        )
    last = payload["history"][-1] if payload["history"] else {}
    typer.echo(
        f"trained {s.model.variant} for {payload['step']} steps on {len(samples)} frames -> {out}"
        + (f" (final loss {last.get('total', float('nan')):.4f})" if last else "")
    )


def evaluate(
    checkpoint: Annotated[Path, typer.Option(help="Checkpoint written by alwork train.")],
    data: Annotated[Path, typer.Option(help="KITTI-layout test set.")],
    out: Annotated[Optional[Path], typer.Option(help="Write the table here (.csv or .json).")] = None,
    frames: Annotated[Optional[int], typer.Option(min=1, help="Use only the first N frames.")] = None,
    camera_fov: Annotated[bool, typer.Option(help="Score only vehicles in the front camera view (as the paper).")] = False,
) -> None:
    """Print precision, recall and F1 at 3D and BEV IoU 0.1..0.8 and AP_R40 at 0.5 / 0.7."""
    from dataclasses import replace

    from alwork.config import from_dict
    from alwork.eval.run import evaluate_detections, predict
    from alwork.samples import LabelRules
    from alwork.train import load_detector

    model, payload = load_detector(checkpoint)
    rules = replace(from_dict(LabelRules, payload["config"]["labels"], "labels"), camera_fov_only=camera_fov)
    samples = _samples(data, model.grid, rules, frames, "test frames")
    with progress_bar(len(samples), "detect") as advance:
        dets = predict(model, samples, score_floor=0.05, progress=advance)
    table = evaluate_detections(samples, dets, model.config.score_threshold)
    typer.echo(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    if out is not None:
        from alwork.eval.metrics import save_table

        save_table(table, out)
        typer.echo(f"wrote {out}")
