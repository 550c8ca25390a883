"""``alwork sim``: write a simulated KITTI-layout data set."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from alwork.progress import progress_bar
from alwork.settings import load_settings


def sim(
    out: Annotated[Path, typer.Option("--out", help="Folder to create (KITTI object layout).")],
    domain: Annotated[str, typer.Option(help="Scene domain: highway or urban.")] = "urban",
    frames: Annotated[int, typer.Option(min=1, help="Number of frames.")] = 200,
    seed: Annotated[int, typer.Option(help="Data set seed; frame i is reproducible from (config, seed, i).")] = 0,
    config: Annotated[
        Optional[Path], typer.Option(help="Experiment TOML; its sim sections are used.")
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing non-empty --out.")] = False,
) -> None:
    """Simulate LiDAR frames with ground truth and write them as a KITTI data set.

    Writes OUT/training/{velodyne,label_2,calib,sim_gt} and OUT/manifest.json, atomically:
    OUT appears only once every frame is written.
    """
    from alwork.sim import write_dataset

    settings = load_settings(config)
    domain_cfg = settings.sim.domain(domain)
    t0 = time.perf_counter()
    with progress_bar(frames, f"sim {domain}") as advance:
        manifest = write_dataset(
            out, domain, frames, seed, domain_cfg, settings.sim.lidar,
            progress=lambda _n: advance(), overwrite=overwrite,
        )
    seconds = time.perf_counter() - t0
    counts = ", ".join(f"{k} {v}" for k, v in manifest["boxes_per_class"].items())
    typer.echo(f"{domain}: {frames} frames in {seconds:.1f} s -> {out}")
    typer.echo(f"  boxes: {counts or 'none'}")
    typer.echo(
        f"  points per frame {manifest['mean_points_per_frame']:.0f}, "
        f"per vehicle {manifest['mean_points_per_vehicle']:.0f}"
    )
