"""``alwork train`` and ``alwork eval``: the detector on a KITTI-layout directory."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from alwork.commands.common import DeviceOption, experiment_config, resolve_runtime
from alwork.progress import progress_bar



def _samples(data: Path, grid, rules, limit: int | None, what: str):
    from alwork.data.dataset import KittiDataset
    from alwork.data.samples import load_samples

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
    device: DeviceOption = None,
) -> None:
    """Train the detector; shows running losses, checkpoints every train.checkpoint_every steps.

    Running it again with the same OUT resumes; a checkpoint trained with another config
    is refused. A non-finite loss stops training and keeps the last good checkpoint.
    """
    from alwork.footprint import check_fits
    from alwork.model.train import train as run_train

    s = experiment_config(config)
    dev, autocast = resolve_runtime(s.runtime, device, f"{config}: runtime.device" if config else "runtime.device")
    check_fits(s, dev.type, str(config) if config else "config")
    samples = _samples(data, s.grid, s.labels, frames, "train frames")
    with progress_bar(s.train.steps, f"train {s.model.variant}") as advance:
        payload = run_train(
            samples, s.grid, s.model, s.train, s.labels, s.seed, out, init_from, progress=advance,
            device=dev, autocast=autocast,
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
    uncertainty: Annotated[bool, typer.Option(
        "--uncertainty",
        help="Also report uncertainty quality: ECE before / after temperature scaling (deterministic pass and "
             "MC-dropout fused), AUROC of SE / MI / TV / aleatoric variance for false vs true positives at 3D "
             "IoU 0.5, sparsification areas; figures and CSVs go to --report-dir.")] = False,
    val_data: Annotated[Optional[Path], typer.Option(
        help="With --uncertainty: KITTI-layout set whose detections fit the temperature (all of its frames); "
             "then every --data frame is a test frame. Without it, --data is split by --val-frames.")] = None,
    val_frames: Annotated[Optional[int], typer.Option(
        min=1, help="With --uncertainty and no --val-data: the first N frames of --data fit the temperature, "
                    "the rest are the test frames (default: the first half). Contiguous, not interleaved, so at "
                    "most one drive sequence is cut in two.")] = None,
    mc_samples: Annotated[int, typer.Option(min=1, help="With --uncertainty: MC-dropout passes (the paper: 40).")] = 40,
    seed: Annotated[int, typer.Option(help="With --uncertainty: seed of the MC-dropout masks.")] = 0,
    score_floor: Annotated[Optional[float], typer.Option(
        min=0.0, max=1.0, help="With --uncertainty: lowest vehicle probability a detection may have "
                               "(default: the model's score threshold, 0.5).")] = None,
    report_dir: Annotated[Path, typer.Option(
        help="With --uncertainty: folder for the uncertainty_*.csv tables and the reliability and "
             "sparsification figures (PNG).")] = Path("reports/paper"),
    device: DeviceOption = None,
) -> None:
    """Print precision, recall and F1 at 3D and BEV IoU 0.1..0.8 and AP_R40 at 0.5 / 0.7.

    With --uncertainty, also the uncertainty quality of the detections: calibration and
    error detection (alwork/eval/quality.py describes every number and file).
    """
    from dataclasses import replace

    from alwork.config.load import from_dict
    from alwork.eval.run import evaluate_detections, predict
    from alwork.data.samples import LabelRules
    from alwork.config.settings import RuntimeSettings
    from alwork.model.train import load_detector

    dev, _ = resolve_runtime(RuntimeSettings(), device)
    model, payload = load_detector(checkpoint, dev)
    rules = replace(from_dict(LabelRules, payload["config"]["labels"], "labels"), camera_fov_only=camera_fov)
    samples = _samples(data, model.grid, rules, frames, "test frames")
    # The split is checked before anything is computed or written, so a refused one leaves nothing.
    split = _uncertainty_split(samples, model.grid, rules, val_data, val_frames) if uncertainty else None
    with progress_bar(len(samples), "detect") as advance:
        dets = predict(model, samples, score_floor=0.05, progress=advance)
    table = evaluate_detections(samples, dets, model.config.score_threshold)
    typer.echo(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    if out is not None:
        from alwork.eval.metrics import save_table

        save_table(table, out)
        typer.echo(f"wrote {out}")
    if split is not None:
        _uncertainty_report(model, *split, mc_samples, seed, score_floor, report_dir)


def _uncertainty_split(samples, grid, rules, val_data, val_frames):
    """``(val samples, test samples, note)``: ``--val-data`` whole against every --data
    frame, else the first ``--val-frames`` (half by default) of --data against the rest."""
    from alwork.errors import ConfigError

    if val_data is not None:
        val = _samples(val_data, grid, rules, None, "val frames")
        return val, list(samples), f"{val_data} ({len(val)} frames)"
    n_val = len(samples) // 2 if val_frames is None else val_frames
    if not 1 <= n_val < len(samples):
        raise ConfigError(
            f"--uncertainty: {len(samples)} frames cannot give {n_val} validation frames and at least one "
            "test frame; give --val-data or a smaller --val-frames")
    note = f"the first {n_val} of {len(samples)} frames, {len(samples) - n_val} test frames"
    return list(samples[:n_val]), list(samples[n_val:]), note


def _uncertainty_report(model, val_samples, test_samples, note, mc_samples, seed, score_floor, report_dir) -> None:
    """``alwork eval --uncertainty``: gather the records of both splits, print and write the report."""
    from alwork.eval.quality import summary_text, write_report
    from alwork.eval.records import n_valid_gt, uncertainty_records

    def records(part, what):
        with progress_bar(len(part), f"MC{mc_samples} {what}") as advance:
            return uncertainty_records(model, part, mc_samples, seed, score_floor=score_floor, progress=advance)

    val, test = records(val_samples, "val"), records(test_samples, "test")
    tables, paths = write_report(report_dir, val, test, n_valid_gt(test_samples))
    typer.echo("")
    typer.echo(summary_text(tables["calibration"], tables["error_detection"], note))
    typer.echo(f"wrote {len(paths)} files to {report_dir}: " + ", ".join(p.name for p in paths))
