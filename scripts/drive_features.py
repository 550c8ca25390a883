"""Redundancy as the detector sees it: backbone-feature distance within drives over across.

    alwork sim --domain urban --drives 20 --frames-per-drive 12 --seed 7 --out /tmp/drives
    python scripts/drive_features.py CHECKPOINT /tmp/drives [--iid /tmp/iid]

For every frame of the data set, the frame's average-pooled backbone features (the
features ``coreset`` and ``mi_diverse`` select on, ``McFrame.pooled``) under the
checkpoint's weights; then the mean pairwise Euclidean distance of frames of the same
drive and of frames of different drives (``alwork.acquire.kcenter.within_across_distance``), and
their ratio. ``--iid`` adds the mean pairwise distance over an i.i.d. data set as the
reference a pool without redundancy gives.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from alwork.process_setup import set_up_process
from alwork.data.dataset import KittiDataset
from alwork.acquire.kcenter import within_across_distance
from alwork.data.samples import LabelRules, load_sample
from alwork.model.train import load_detector


@torch.no_grad()
def pooled_features(checkpoint: Path, root: Path) -> tuple[list[str], np.ndarray]:
    """``(frame ids, features [N, Cf])`` of every frame of ``root``, one frame at a time."""
    model, _ = load_detector(checkpoint)
    dataset = KittiDataset(root, require_labels=False)
    rows = []
    for fid in dataset.frame_ids:
        bev = torch.from_numpy(load_sample(dataset, fid, model.grid, LabelRules()).bev)[None]
        rows.append(model.features(bev).feature_map.mean(dim=(2, 3))[0].numpy())
    return dataset.frame_ids, np.stack(rows)


def drive_of(root: Path, frame_ids: list[str]) -> np.ndarray:
    """``[N]`` drive id of each frame, from the manifest's ``frame_info``."""
    info = json.loads((root / "manifest.json").read_text()).get("frame_info")
    if not info:
        raise SystemExit(f"{root}: manifest.json has no frame_info; write it with alwork sim --drives")
    by_id = {str(e["frame_id"]): int(e["drive_id"]) for e in info}
    return np.array([by_id[f] for f in frame_ids])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("drives", type=Path, help="a data set of drives (alwork sim --drives)")
    parser.add_argument("--iid", type=Path, help="an i.i.d. data set of the same domain")
    args = parser.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    torch.set_num_threads(1)
    ids, feats = pooled_features(args.checkpoint, args.drives)
    drives = drive_of(args.drives, ids)
    within, across = within_across_distance(feats, drives)
    print(f"{args.drives}: {len(ids)} frames in {len(set(drives.tolist()))} drives, "
          f"features [{feats.shape[1]}] from {args.checkpoint.name}")
    print("| pairs | mean feature distance |\n| --- | --- |")
    print(f"| same drive | {within:.4f} |\n| different drives | {across:.4f} |")
    if args.iid is not None:
        _, iid = pooled_features(args.checkpoint, args.iid)
        _, iid_mean = within_across_distance(iid, np.arange(len(iid)))
        print(f"| i.i.d. frames ({len(iid)}) | {iid_mean:.4f} |")
    print(f"\nwithin / across: {within / across:.3f}")


if __name__ == "__main__":
    main()
