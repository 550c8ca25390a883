"""Round 0 at its plateau: highway F1@0.5 of the round-0 detector against its training steps.

Trains the round-0 highway detector of a study config (its labeled highway frames, its
seed) for each of ``--steps`` optimiser steps, each a schedule of its own (the learning
rate drops at ``train.lr_drop_at`` of the steps, so a longer run is not a continued
shorter one), and evaluates it on the config's highway test frames. Only the highway
splits are simulated (and one urban pool frame, which a config cannot leave out), with
the seeds the study uses, so the frames are the study's.

    python scripts/round0_plateau.py configs/highway_to_urban.toml --steps 800 1600 3200
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from alwork.process_setup import set_up_process
from alwork.backends.detector import DetectorBackend
from alwork.experiment import _simulate, frame_rows
from alwork.pool.store import FrameRef
from alwork.study.design import load_study


def highway_frames(settings, root: Path) -> dict[str, list[FrameRef]]:
    """The labeled and test highway frames of ``settings`` as frame refs, by split."""
    data = replace(settings.data, root=str(root), pool_drives=0, pool_urban=1, pool_highway=0,
                   test_urban=0)
    splits = _simulate(replace(settings, data=data), "round0_plateau")
    out: dict[str, list[FrameRef]] = {}
    next_id = 1
    for spec, folder in splits:
        refs = []
        for r in frame_rows(spec, folder, "sim"):
            refs.append(FrameRef(next_id, r["key"], r["path"], "sim", r["domain"], r["split"],
                                 r["n_boxes"], r["label_path"], 0 if r["split"] == "labeled" else None))
            next_id += 1
        out[spec.split] = refs
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("--steps", type=int, nargs="+", required=True)
    ap.add_argument("--work", type=Path, default=Path("runs/round0_plateau"))
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    _, base = load_study(args.config)
    frames = highway_frames(base, args.work / "data")
    print(f"{len(frames['labeled'])} labeled highway frames, {len(frames['test_highway'])} test frames")
    print("| steps | highway F1@0.5 | highway F1@0.7 | highway AP@0.5 | train s |")
    print("| --- | --- | --- | --- | --- |")
    for steps in args.steps:
        settings = replace(base, train=replace(base.train, steps=steps))
        backend = DetectorBackend(settings, args.work / f"steps_{steps}", device="cpu")
        t0 = time.perf_counter()
        ckpt = backend.train(frames["labeled"], None, 0)
        seconds = time.perf_counter() - t0
        metrics = backend.evaluate(ckpt, "test_highway", frames["test_highway"]).metrics
        print(f"| {steps} | {metrics['f1@0.5']:.3f} | {metrics['f1@0.7']:.3f} | {metrics['ap']:.3f} | {seconds:.0f} |",
              flush=True)


if __name__ == "__main__":
    main()
