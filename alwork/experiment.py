"""An experiment's data and database rows: what ``alwork init`` sets up.

Simulated experiments write their splits under ``data.root/<name>/<split>`` (KITTI
layout), each split seeded from ``(seed, "data", split)``, so the same config and seed
give the same frames; a split already on disk with a matching manifest is reused.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import Engine

from alwork.config import to_dict
from alwork.dataset import KittiDataset
from alwork.errors import AlworkError
from alwork.pool import (
    add_frames,
    count_kitti_boxes,
    create_experiment,
    get_experiment,
    split_counts,
    transaction,
)
from alwork.pool.store import json_value
from alwork.seeding import derive_seed
from alwork.settings import Settings, stored_settings


@dataclass(frozen=True)
class SplitSpec:
    """One simulated split: its folder name, pool split, domain and size."""

    name: str
    split: str
    domain: str
    frames: int


def sim_splits(settings: Settings) -> list[SplitSpec]:
    d = settings.data
    specs = [
        SplitSpec("labeled_highway", "labeled", "highway", d.labeled_highway),
        SplitSpec("pool_urban", "pool", "urban", d.pool_urban),
        SplitSpec("pool_highway", "pool", "highway", d.pool_highway),
        SplitSpec("test_highway", "test_highway", "highway", d.test_highway),
        SplitSpec("test_urban", "test_urban", "urban", d.test_urban),
    ]
    return [s for s in specs if s.frames > 0]


def runs_root() -> Path:
    """Where checkpoints go: ``$ALWORK_RUNS`` or ``runs/`` under the working directory."""
    return Path(os.environ.get("ALWORK_RUNS", "runs")).resolve()


def runs_dir(name: str) -> Path:
    """One experiment's checkpoint folder."""
    return runs_root() / name


def _simulate(settings: Settings, name: str, progress=None) -> list[tuple[SplitSpec, Path]]:
    from alwork.sim import write_dataset

    root = Path(settings.data.root).resolve() / name
    out = []
    for spec in sim_splits(settings):
        folder = root / spec.name
        seed = derive_seed(settings.seed, "data", spec.name)
        manifest = folder / "manifest.json"
        reuse = False
        if manifest.exists():
            m = json.loads(manifest.read_text())
            reuse = m.get("seed") == seed and m.get("frames") == spec.frames and m.get("domain") == spec.domain
        if not reuse:
            adv = progress(f"sim {spec.name}", spec.frames) if progress else None
            write_dataset(folder, spec.domain, spec.frames, seed, settings.sim.domain(spec.domain),
                          settings.sim.lidar, progress=(lambda _n, adv=adv: adv()) if adv else None, overwrite=True)
        out.append((spec, folder))
    return out


def _kitti_splits(settings: Settings) -> list[tuple[SplitSpec, Path]]:
    d = settings.data  # DataSettings has checked that both folders are named
    named = [("labeled", "labeled", d.kitti_labeled), ("pool", "pool", d.kitti_pool)]
    named += [(f"test_{k}", f"test_{k}", v) for k, v in d.kitti_tests.items()]
    return [(SplitSpec(n, split, "kitti", 0), Path(p)) for n, split, p in named]


def frame_rows(spec: SplitSpec, folder: Path, source: str) -> list[dict[str, Any]]:
    ds = KittiDataset(folder, require_labels=True)
    rows = []
    for fid in ds.frame_ids:
        label = ds.split_dir / "label_2" / f"{fid}.txt"
        rows.append({
            "key": f"{spec.name}/{fid}", "path": str(ds.split_dir), "source": source,
            "domain": spec.domain, "split": spec.split, "n_boxes": count_kitti_boxes(label),
            "label_path": str(label),
        })
    return rows


def init_experiment(engine: Engine, name: str, settings: Settings, progress=None) -> dict[str, int]:
    """Create experiment ``name``: its data, frames and splits. Returns frames per split.

    An experiment whose creation was interrupted before its frames were added (they go
    in one transaction, all or none) is completed rather than refused.
    """
    exists = False
    with transaction(engine, read_only=True) as s:
        try:
            get_experiment(s, name)
            exists = True
        except AlworkError:
            pass
    if exists and split_counts(engine, name)["frames"].sum() > 0:
        raise AlworkError(f"experiment {name!r} already exists (alwork status {name})")
    if settings.data.source == "sim":
        splits, source = _simulate(settings, name, progress), "sim"
    else:
        splits, source = _kitti_splits(settings), "kitti"
    rows = [r for spec, folder in splits for r in frame_rows(spec, folder, source)]
    if not exists:
        create_experiment(engine, name, settings.seed, to_dict(settings))
    add_frames(engine, name, rows)
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["split"]] = counts.get(r["split"], 0) + 1
    return counts


def experiment_settings(engine: Engine, name: str) -> Settings:
    """The resolved config stored with the experiment (the source of truth for its rounds)."""
    with transaction(engine, read_only=True) as s:
        exp = get_experiment(s, name)
        config = json_value(exp.config)
    return stored_settings(config, f"experiment {name}")
