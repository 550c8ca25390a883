"""``alwork sim``: write a simulated KITTI-layout data set, of i.i.d. frames or of drives."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from alwork.errors import AlworkError, ConfigError
from alwork.progress import progress_bar

DEFAULT_FRAMES = 200


def parse_shares(text: str) -> dict[str, float]:
    """``"urban_street=0.6,parking_lot=0.4"`` -> ``{"urban_street": 0.6, "parking_lot": 0.4}``;
    a malformed pair raises :class:`ConfigError` naming it."""
    shares: dict[str, float] = {}
    for pair in text.split(","):
        name, sep, value = pair.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            shares[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--shares: expected name=share pairs separated by commas, "
                              f"got {pair.strip()!r}") from None
    return shares


def _drive_config(domain: str, frames_per_drive: Optional[int], frame_interval: Optional[float],
                  shares: Optional[str]) -> Any:
    """The drive config the flags give (every value checked before anything is written)."""
    from alwork.sim.scenarios import SCENARIOS, drive_config

    if domain not in SCENARIOS:
        raise ConfigError(f"sim.domain: unknown domain {domain!r} (known: {', '.join(SCENARIOS)})")
    table: dict[str, Any] = {}
    if frames_per_drive is not None:
        table["frames_per_drive"] = frames_per_drive
    if frame_interval is not None:
        table["frame_interval"] = frame_interval
    if shares is not None:
        table[f"{domain}_shares"] = parse_shares(shares)
    return drive_config(table)


def sim(
    out: Annotated[Path, typer.Option("--out", help="Folder to create (KITTI object layout).")],
    domain: Annotated[str, typer.Option(help="Scene domain: highway or urban.")] = "urban",
    frames: Annotated[
        Optional[int], typer.Option(min=1, help=f"Number of i.i.d. frames (default {DEFAULT_FRAMES}).")
    ] = None,
    drives: Annotated[
        Optional[int], typer.Option(help="Write drives instead: this many sequences from persistent worlds.")
    ] = None,
    frames_per_drive: Annotated[
        Optional[int], typer.Option(help="Frames per drive (default 20).")
    ] = None,
    frame_interval: Annotated[
        Optional[float], typer.Option(help="Seconds between a drive's frames (default 0.5).")
    ] = None,
    shares: Annotated[
        Optional[str], typer.Option(help="Scenario shares of the drives, e.g. "
                                         "'urban_street=0.6,parking_lot=0.4' (unnamed types get 0).")
    ] = None,
    first_drive: Annotated[
        int, typer.Option(help="Id of the first drive (other ids, other drives, same seed).")
    ] = 0,
    seed: Annotated[int, typer.Option(help="Data set seed; frame i is reproducible from (config, seed, i).")] = 0,
    config: Annotated[
        Optional[Path], typer.Option(help="Experiment TOML; its sim sections are used.")
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing non-empty --out.")] = False,
) -> None:
    """Simulate LiDAR frames with ground truth and write them as a KITTI data set.

    Writes OUT/training/{velodyne,label_2,calib,sim_gt} and OUT/manifest.json, atomically:
    OUT appears only once every frame is written. With --drives, frames come in drives of
    --frames-per-drive frames, --frame-interval seconds apart, each drive one persistent
    world (a scenario type drawn by --shares); manifest.json's frame_info names each
    frame's drive, index, time and scenario, and sim_gt's track_id follows each object.
    """
    _check_drive_flags(frames, drives, frames_per_drive, frame_interval, shares, first_drive)
    from alwork.commands.common import experiment_config

    settings = experiment_config(config)
    domain_cfg = settings.sim.domain(domain)
    t0 = time.perf_counter()
    if drives is None:
        from alwork.sim import write_dataset

        n = DEFAULT_FRAMES if frames is None else frames
        with progress_bar(n, f"sim {domain}") as advance:
            manifest = write_dataset(
                out, domain, n, seed, domain_cfg, settings.sim.lidar,
                progress=lambda _n: advance(), overwrite=overwrite,
            )
        what = f"{n} frames"
    else:
        from alwork.sim import write_drives

        drive_cfg = _drive_config(domain, frames_per_drive, frame_interval, shares)
        n = drives * drive_cfg.frames_per_drive
        with progress_bar(n, f"sim {domain} drives") as advance:
            manifest = write_drives(
                out, domain, drives, seed, domain_cfg, drive_cfg, settings.sim.lidar,
                progress=lambda _n: advance(), first_drive=first_drive, overwrite=overwrite,
            )
        what = f"{drives} drives x {drive_cfg.frames_per_drive} frames"
    _echo_summary(domain, what, time.perf_counter() - t0, out, manifest, drives is not None)


def _check_drive_flags(frames: int | None, drives: int | None, frames_per_drive: int | None,
                       frame_interval: float | None, shares: str | None, first_drive: int) -> None:
    """Refuse the drive flags without --drives, and --frames with it."""
    if drives is None:
        extra = [flag for flag, value in (("--frames-per-drive", frames_per_drive),
                                          ("--frame-interval", frame_interval),
                                          ("--shares", shares)) if value is not None]
        if extra or first_drive:
            raise AlworkError(f"{(extra or ['--first-drive'])[0]}: only with --drives")
    elif frames is not None:
        raise AlworkError("--frames and --drives: give one (i.i.d. frames or drives)")
    elif drives < 1:
        raise ConfigError(f"--drives: must be >= 1, got {drives}")


def _echo_summary(domain: str, what: str, seconds: float, out: Path, manifest: dict, with_drives: bool) -> None:
    """What was written: frames, time, drives per scenario, boxes per class, points."""
    counts = ", ".join(f"{k} {v}" for k, v in manifest["boxes_per_class"].items())
    typer.echo(f"{domain}: {what} in {seconds:.1f} s -> {out}")
    if with_drives:
        kinds = ", ".join(f"{k} {v}" for k, v in manifest["scenario_drives"].items())
        typer.echo(f"  drives per scenario: {kinds}")
    typer.echo(f"  boxes: {counts or 'none'}")
    typer.echo(
        f"  points per frame {manifest['mean_points_per_frame']:.0f}, "
        f"per vehicle {manifest['mean_points_per_vehicle']:.0f}"
    )
