"""An experiment's data and database rows: what ``alwork init`` sets up.

Simulated experiments write their splits under ``data.root/<name>/<split>`` (KITTI
layout), each split seeded from ``(seed, "data", split)``, so the same config and seed
give the same frames; a split already on disk with a matching manifest is reused, and
one that another experiment under the same root holds whole (a study's runs of one seed)
is hard-linked from there instead of simulated again (:mod:`alwork.sim.share`).

With ``data.pool_drives`` > 0 the urban pool and the urban test set are drives
(``alwork.sim.write_drives``), both from one seed ``(seed, "data", "urban_drives")``:
the pool is drives ``0 .. pool_drives - 1`` and the test set the drives after them, so no
test frame comes from a pool drive. Each frame's ``drive_id`` (the drive number, as text)
and ``scenario`` go into the database from the manifest's ``frame_info``; an i.i.d. frame
gets ``drive_id`` NULL (it is its own drive) and its domain's base scenario.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import Engine
from sqlalchemy.orm import Session

from alwork.config.load import to_dict
from alwork.data.dataset import KittiDataset
from alwork.errors import AlworkError, ConfigError, DataError
from alwork.fileio import read_json, remove_stale_temps
from alwork.names import check_name, path_under
from alwork.pool import (
    add_frames,
    count_kitti_boxes,
    create_experiment,
    get_experiment,
    split_counts,
    transaction,
)
from alwork.crash import crash_point
from alwork.pool.store import json_value
from alwork.seeding import derive_seed
from alwork.config.settings import Settings, stored_settings


@dataclass(frozen=True)
class SplitSpec:
    """One simulated split: its folder name, pool split, domain and size (frames); for
    a split of drives, ``drives`` (> 0) drives from ``first_drive`` on."""

    name: str
    split: str
    domain: str
    frames: int
    drives: int = 0
    first_drive: int = 0


DRIVE_SEED = "urban_drives"  # the seed purpose shared by the pool's and the test drives


def sim_splits(settings: Settings) -> list[SplitSpec]:
    d = settings.data
    specs = [
        SplitSpec("labeled_highway", "labeled", "highway", d.labeled_highway),
        SplitSpec("pool_urban", "pool", "urban", d.pool_urban),
        SplitSpec("pool_highway", "pool", "highway", d.pool_highway),
        SplitSpec("test_highway", "test_highway", "highway", d.test_highway),
        SplitSpec("test_urban", "test_urban", "urban", d.test_urban),
    ]
    if d.pool_drives:
        n_test = d.test_urban_drives()
        specs[1] = SplitSpec("pool_urban", "pool", "urban", d.urban_pool_frames(), d.pool_drives, 0)
        specs[4] = SplitSpec("test_urban", "test_urban", "urban", n_test * d.frames_per_drive,
                             n_test, d.pool_drives)
    return [s for s in specs if s.frames > 0]


def _split_seed(settings: Settings, spec: SplitSpec) -> int:
    return derive_seed(settings.seed, "data", DRIVE_SEED if spec.drives else spec.name)


def _as_stored(config: Any) -> dict[str, Any]:
    """A config dataclass as a manifest holds it (JSON: lists, not tuples)."""
    return json.loads(json.dumps(to_dict(config)))


def _same_config(stored: Any, current: Any) -> bool:
    """Whether a manifest's ``stored`` config dict is the ``current`` config dataclass; a
    key the manifest lacks (written before the setting existed) counts at its default,
    which is what the older code simulated. No stored dict at all: nothing to compare."""
    if not isinstance(stored, dict):
        return True
    return {**_as_stored(type(current)()), **stored} == _as_stored(current)


def _matches(m: dict[str, Any], spec: SplitSpec, seed: int, drive_cfg: dict[str, Any],
             lidar: Any = None, domain_cfg: Any = None) -> bool:
    """Whether manifest ``m`` is the split ``spec`` asks for: same seed, frames and domain,
    the same sensor and scene configs (``lidar``, ``domain_cfg``; None: not compared), and
    drives with the same numbers and config, or i.i.d. frames for an i.i.d. split."""
    if (m.get("seed"), m.get("frames"), m.get("domain")) != (seed, spec.frames, spec.domain):
        return False
    if lidar is not None and not _same_config(m.get("lidar_config"), lidar):
        return False
    if domain_cfg is not None and not _same_config(m.get("domain_config"), domain_cfg):
        return False
    if not spec.drives:
        return "drives" not in m
    return (m.get("drives"), m.get("first_drive"), m.get("drive_config")) == (
        spec.drives, spec.first_drive, drive_cfg)


def _simulate(settings: Settings, name: str, progress=None) -> list[tuple[SplitSpec, Path]]:
    """The experiment's simulated splits, each reused where its folder already holds it,
    else linked from a sibling experiment's identical copy under the same data root
    (:mod:`alwork.sim.share`), else simulated."""
    from alwork.sim.share import readable_manifest

    base = Path(settings.data.root)
    root = path_under(base, base / check_name(name), "data.root")
    drive_dict = _as_stored(settings.drive_config())
    remove_stale_temps(root)  # what a killed init left
    out = []
    for spec in sim_splits(settings):
        folder = root / spec.name
        seed = _split_seed(settings, spec)

        def fits(m: dict[str, Any], spec: SplitSpec = spec, seed: int = seed) -> bool:
            return _matches(m, spec, seed, drive_dict, settings.sim.lidar, settings.sim.domain(spec.domain))

        # A damaged manifest (a crash of an older version, a hand edit) is simulated anew.
        stored = readable_manifest(folder / "manifest.json")
        if (stored is None or not fits(stored)) and not _link_split(base, folder, spec, fits, progress):
            _simulate_split(settings, spec, folder, seed, progress)
        out.append((spec, folder))
    return out


def _link_split(base: Path, folder: Path, spec: SplitSpec, fits: Callable[[dict[str, Any]], bool],
                progress=None) -> bool:
    """Make ``folder`` from a sibling experiment's copy of ``spec`` (hard links, or copies
    where the file system refuses them) and say so in one progress line instead of a
    simulation bar; False where no sibling holds it whole."""
    from alwork.sim.share import link_from_sibling

    shared = link_from_sibling(base, folder, fits)
    if shared is None:
        return False
    if progress:
        how = "linked" if not shared.copied else "copied" if not shared.linked else "linked and copied"
        progress(f"{how} {spec.name} from {shared.source.parent.name}", spec.frames)(spec.frames)
    return True


def _simulate_split(settings: Settings, spec: SplitSpec, folder: Path, seed: int, progress=None) -> None:
    """Simulate ``spec`` into ``folder`` (replacing what is there), one progress tick a frame."""
    from alwork.sim import write_dataset, write_drives

    adv = progress(f"sim {spec.name}", spec.frames) if progress else None
    tick = (lambda _n, adv=adv: adv()) if adv else None
    domain_cfg = settings.sim.domain(spec.domain)
    if spec.drives:
        write_drives(folder, spec.domain, spec.drives, seed, domain_cfg, settings.drive_config(),
                     settings.sim.lidar, progress=tick, first_drive=spec.first_drive, overwrite=True)
    else:
        write_dataset(folder, spec.domain, spec.frames, seed, domain_cfg, settings.sim.lidar,
                      progress=tick, overwrite=True)


def _kitti_splits(settings: Settings) -> list[tuple[SplitSpec, Path]]:
    d = settings.data  # DataSettings has checked that both folders are named
    named = [("labeled", "labeled", d.kitti_labeled), ("pool", "pool", d.kitti_pool)]
    named += [(f"test_{k}", f"test_{k}", v) for k, v in d.kitti_tests.items()]
    return [(SplitSpec(n, split, "kitti", 0), Path(p)) for n, split, p in named]


def frame_tags(folder: Path) -> dict[str, tuple[str | None, str | None]]:
    """Frame id -> ``(drive_id, scenario)`` from ``folder/manifest.json``'s
    ``frame_info``: the drive as text for a data set of drives, None for i.i.d. frames
    (each its own drive); empty without a manifest or ``frame_info`` (KITTI data)."""
    manifest = folder / "manifest.json"
    if not manifest.is_file():
        return {}
    m = read_json(manifest, "a data set's manifest")
    if not isinstance(m, dict):
        raise DataError(f"{manifest}: a data set's manifest must be a JSON object")
    drives = "drives" in m
    return {e["frame_id"]: (str(e["drive_id"]) if drives else None, e.get("scenario"))
            for e in m.get("frame_info", [])}


def frame_rows(spec: SplitSpec, folder: Path, source: str) -> list[dict[str, Any]]:
    ds = KittiDataset(folder, require_labels=True)
    tags = frame_tags(folder)
    rows = []
    for fid in ds.frame_ids:
        label = ds.split_dir / "label_2" / f"{fid}.txt"
        drive_id, scenario = tags.get(fid, (None, None))
        rows.append({
            "key": f"{spec.name}/{fid}", "path": str(ds.split_dir), "source": source,
            "domain": spec.domain, "split": spec.split, "n_boxes": count_kitti_boxes(label),
            "label_path": str(label), "drive_id": drive_id, "scenario": scenario,
        })
    return rows


def apply_drive_ids(rows: list[dict[str, Any]], path: str | Path) -> int:
    """Set ``drive_id`` of ``rows`` from the CSV ``path`` (``frame_key`` or ``frame_id``,
    and ``drive_id``); returns how many frames got one. A row naming a frame the
    experiment does not have, a ``frame_id`` held by several splits, an empty drive id or
    a frame given two drives is a one-line ConfigError; ``rows`` are then unchanged."""
    where = f"data.kitti_drive_ids: {path}"
    try:
        with open(path, newline="") as fh:
            table = list(csv.DictReader(fh))
            header = set(table[0]) if table else set()
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read it ({exc.strerror})") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ConfigError(f"{where}: not a UTF-8 CSV file ({exc})") from None
    by = "frame_key" if "frame_key" in header else "frame_id"
    if by not in header or "drive_id" not in header:
        raise ConfigError(f"{where}: needs the columns frame_key (or frame_id) and drive_id")
    index: dict[str, list[int]] = {}
    for i, r in enumerate(rows):
        index.setdefault(r["key"] if by == "frame_key" else r["key"].rsplit("/", 1)[-1], []).append(i)
    drive_of: dict[int, str] = {}
    unknown = []
    for line, entry in enumerate(table, start=2):
        name, drive = (entry.get(by) or "").strip(), (entry.get("drive_id") or "").strip()
        if name not in index:
            unknown.append(name)
            continue
        if not drive or len(drive) > 64:
            raise ConfigError(f"{where}: line {line}: drive_id must be 1 to 64 characters, got {drive!r}")
        if len(index[name]) > 1:
            raise ConfigError(f"{where}: line {line}: frame_id {name!r} is in several splits; "
                              "name frames by frame_key (<split>/<frame id>)")
        i = index[name][0]
        if drive_of.setdefault(i, drive) != drive:
            raise ConfigError(f"{where}: line {line}: frame {name!r} given two drives "
                              f"({drive_of[i]!r} and {drive!r})")
    if unknown:
        known = next(iter(index), "none")
        raise ConfigError(f"{where}: {len(unknown)} rows name frames the experiment does not "
                          f"have (first: {unknown[0]!r}; a {by} it has: {known!r})")
    for i, drive in drive_of.items():
        rows[i]["drive_id"] = drive
    return len(drive_of)


def init_experiment(engine: Engine, name: str, settings: Settings, progress=None) -> dict[str, int]:
    """Create experiment ``name``: its data, frames and splits. Returns frames per split.

    Resumable: an experiment whose creation was interrupted (before its frames were
    added: they go in one transaction, all or none; or before its round 0 was done) is
    continued when the config is the same, and refused naming the first difference
    when it is not. One whose round 0 is done is refused as existing.
    """
    check_name(name)
    state = _init_state(engine, name, settings)
    if state == "frames":
        with transaction(engine, read_only=True) as s:
            return {r.split: int(r.frames) for r in split_counts(s, name).itertuples()}
    if settings.data.source == "sim":
        splits, source = _simulate(settings, name, progress), "sim"
    else:
        splits, source = _kitti_splits(settings), "kitti"
    rows = [r for spec, folder in splits for r in frame_rows(spec, folder, source)]
    if settings.data.kitti_drive_ids:
        apply_drive_ids(rows, settings.data.kitti_drive_ids)  # refused here: nothing written
    # Two transactions: an experiment created without its frames is continued by the
    # next init (state "created"); the frames go in all together or not at all.
    if state == "new":
        with transaction(engine) as s:
            create_experiment(s, name, settings.seed, to_dict(settings))
        crash_point("init:created")
    with transaction(engine) as s:
        add_frames(s, name, rows)
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["split"]] = counts.get(r["split"], 0) + 1
    return counts


def _init_state(engine: Engine, name: str, settings: Settings) -> str:
    """How far ``init`` got: ``new``, ``created`` (no frames yet) or ``frames`` (round 0
    not done); a different config or a done round 0 is refused."""
    from sqlalchemy import select

    from alwork.model.checkpoint import first_difference
    from alwork.pool.schema import Round

    with transaction(engine, read_only=True) as s:
        try:
            exp = get_experiment(s, name)
        except AlworkError:
            return "new"
        stored = json_value(exp.config)
        round0 = s.execute(select(Round.status).where(Round.experiment_id == exp.id,
                                                      Round.round_index == 0)).scalar_one_or_none()
        n_frames = int(split_counts(s, name)["frames"].sum())
    if round0 == "done":
        raise AlworkError(f"experiment {name!r} already exists (alwork status {name})")
    given = _as_stored(settings)
    diff = first_difference(stored, given)
    if diff is not None:
        raise AlworkError(
            f"experiment {name!r} was begun with another config ({diff}: "
            f"{_at(stored, diff)!r} there, {_at(given, diff)!r} now); rerun init with that "
            "config to finish it, or choose another name")
    return "frames" if n_frames > 0 else "created"


def _at(config: Any, dotted: str) -> Any:
    """The value at ``a.b.c`` of a nested dict (None where a key is missing)."""
    for key in dotted.split("."):
        config = config.get(key) if isinstance(config, dict) else None
    return config


def experiment_settings(s: Session, name: str) -> Settings:
    """The resolved config stored with the experiment (the source of truth for its rounds)."""
    return stored_settings(json_value(get_experiment(s, name).config), f"experiment {name}")
