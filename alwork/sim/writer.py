"""Write a simulated data set to disk in the KITTI object layout, atomically.

::

    OUT/manifest.json
    OUT/training/velodyne/NNNNNN.bin   float32 x, y, z, intensity
    OUT/training/label_2/NNNNNN.txt    KITTI labels (camera frame, default calib)
    OUT/training/calib/NNNNNN.txt      the default KITTI calibration
    OUT/training/sim_gt/NNNNNN.json    [{name, box, num_points, distance, occlusion, in_fov,
                                         track_id}]

Frames are i.i.d. (:func:`write_dataset`, each frame its own scene) or drives
(:func:`write_drives`, sequences from persistent worlds, ``alwork.sim.drive``); both
write the same files, and ``manifest.json``'s ``frame_info`` says which drive, which
index in it, what time (s) and which scenario type each frame is.

Every labeled object of the scene is written, also those with no points or outside the
camera image (KITTI's own labels stop at the image border; sim_gt's ``in_fov`` tells
which). KITTI's ``occluded`` level comes from the simulated occlusion fraction: below
the first threshold 0 (visible), below the second 1 (partly occluded), else 2 (largely
occluded); an object no ray can reach is 3 (unknown). ``truncated`` is the share of the
projected box outside the image.

The whole set is built in a sibling folder ``OUT.tmp-XXXX`` and renamed to ``OUT`` at
the end, so a crash or an exception leaves either no ``OUT`` or the previous one.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

import alwork
from alwork.data import kitti
from alwork.config.load import to_dict
from alwork.errors import AlworkError, ConfigError
from alwork.fileio import remove_stale_temps, replace_folder, temp_dir_prefix, writing
from alwork.sim.classes import VEHICLE_CLASSES
from alwork.sim.drive import simulate_drive
from alwork.sim.scenarios import SCENARIOS, DriveConfig, sample_scenario
from alwork.sim.scene import DomainConfig, domain_config
from alwork.sim.sensor import LidarConfig
from alwork.sim.world import SimFrame, simulate_frame

SPLIT = "training"
MANIFEST = "manifest.json"
# Each frame's files: folder and suffix (what write_frame writes).
FRAME_FILES = (("velodyne", ".bin"), ("label_2", ".txt"), ("calib", ".txt"), ("sim_gt", ".json"))
FOLDERS = tuple(folder for folder, _ in FRAME_FILES)


def frame_id(index: int) -> str:
    """The id (and file stem) of a data set's frame ``index``: ``000000``, ``000001`` .."""
    return f"{index:06d}"


def dataset_files(frames: int) -> list[str]:
    """Every frame file a data set of ``frames`` frames holds, as paths relative to its
    folder (``training/velodyne/000000.bin`` ..), four a frame: with the manifest, all
    that the writer writes."""
    return [f"{SPLIT}/{folder}/{frame_id(i)}{suffix}" for i in range(frames) for folder, suffix in FRAME_FILES]


def occlusion_level(occlusion: np.ndarray, unobstructed_rays: np.ndarray,
                    thresholds: tuple[float, float]) -> np.ndarray:
    """KITTI ``occluded`` [K] int (0, 1, 2; 3 where the sensor cannot see the object)."""
    level = np.digitize(np.asarray(occlusion, dtype=np.float64), thresholds)
    return np.where(np.asarray(unobstructed_rays) > 0, level, 3).astype(np.int64)


def write_frame(split_dir: Path, frame_id: str, frame: SimFrame, calib: kitti.Calib,
                thresholds: tuple[float, float]) -> None:
    """The four files of one frame under ``split_dir``."""
    kitti.write_points(split_dir / "velodyne" / f"{frame_id}.bin", frame.points)
    kitti.write_calib(split_dir / "calib" / f"{frame_id}.txt", calib)
    extras = kitti.derive_extras(frame.boxes, calib)
    extras.occluded = occlusion_level(frame.occlusion, frame.unobstructed_rays, thresholds)
    kitti.write_labels(split_dir / "label_2" / f"{frame_id}.txt", frame.boxes,
                       list(frame.names), calib, extras)
    # One object a line: readable, and diffs line up with objects.
    rows = ",\n".join(" " + json.dumps(obj) for obj in frame.ground_truth())
    (split_dir / "sim_gt" / f"{frame_id}.json").write_text(f"[\n{rows}\n]\n" if rows else "[]\n")


def _check_target(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise AlworkError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise AlworkError(f"{out}: folder exists and is not empty (use overwrite to replace it)")


def _manifest_text(manifest: dict[str, Any]) -> str:
    """The manifest as indented JSON, with ``frame_info`` one entry a line (a data set of
    thousands of frames stays readable and diffs line up with frames)."""
    head = {k: v for k, v in manifest.items() if k != "frame_info"}
    text = json.dumps(head, indent=2)
    if "frame_info" not in manifest:
        return text + "\n"
    rows = ",\n".join("    " + json.dumps(e) for e in manifest["frame_info"])
    body = f"[\n{rows}\n  ]" if rows else "[]"
    return text[:-2] + f',\n  "frame_info": {body}\n}}\n'


def _write(out: Path, overwrite: bool, head: dict[str, Any],
           frames: Iterable[tuple[SimFrame, dict[str, Any]]], n_frames: int,
           thresholds: tuple[float, float], progress: Callable[[int], None] | None,
           tail: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``frames`` (each a frame and its ``frame_info`` entry without ``frame_id``)
    as ``000000 ..`` under ``out`` atomically; the manifest is ``head``, the counts,
    ``tail`` and ``frame_info``."""
    _check_target(out, overwrite)
    with writing(f"the data set {out}", out):
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out.parent, out.name)
        tmp = Path(tempfile.mkdtemp(prefix=temp_dir_prefix(out.name), dir=out.parent))
        return _write_into(tmp, out, overwrite, head, frames, n_frames, thresholds, progress, tail)


def _write_into(tmp: Path, out: Path, overwrite: bool, head: dict[str, Any],
                frames: Iterable[tuple[SimFrame, dict[str, Any]]], n_frames: int,
                thresholds: tuple[float, float], progress: Callable[[int], None] | None,
                tail: dict[str, Any] | None) -> dict[str, Any]:
    """:func:`_write`'s work in the temporary folder ``tmp``, published to ``out`` at the end."""
    try:
        split_dir = tmp / SPLIT
        for folder in FOLDERS:
            (split_dir / folder).mkdir(parents=True)
        calib = kitti.default_calib()
        per_class: Counter[str] = Counter()
        vehicle_points: list[int] = []
        total_points = 0
        frame_info = []
        for i, (frame, info) in enumerate(frames):
            fid = frame_id(i)
            write_frame(split_dir, fid, frame, calib, thresholds)
            frame_info.append({"frame_id": fid, **info})
            if i == 0:
                from alwork.crash import crash_point  # tests only: not loaded up front

                crash_point("sim:frame")
            per_class.update(frame.names)
            vehicle_points += [int(n) for name, n in zip(frame.names, frame.num_points)
                               if name in VEHICLE_CLASSES]
            total_points += len(frame.points)
            if progress is not None:
                progress(i + 1)
        manifest = {
            **head,
            "boxes_per_class": dict(sorted(per_class.items())),
            "mean_points_per_vehicle": float(np.mean(vehicle_points)) if vehicle_points else 0.0,
            "mean_points_per_frame": total_points / n_frames if n_frames else 0.0,
            **(tail or {}),
            "frame_info": frame_info,
        }
        text = _manifest_text(manifest)
        manifest = json.loads(text)  # return exactly what the file says (lists, not tuples)
        (tmp / MANIFEST).write_text(text)
        _check_target(out, overwrite)  # someone may have filled it meanwhile
        replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _common(domain: str, domain_cfg: DomainConfig | None, lidar_cfg: LidarConfig | None,
            occlusion_thresholds: tuple[float, float]) -> tuple[DomainConfig, LidarConfig]:
    """The domain and sensor configs, checked (before anything is written)."""
    cfg = domain_config(domain, {}) if domain_cfg is None else domain_cfg
    if cfg.domain != domain:
        raise ConfigError(f"sim.domain: {domain!r} but the config is for {cfg.domain!r}")
    lo, hi = occlusion_thresholds
    if not 0 <= lo <= hi <= 1:
        raise ConfigError(f"sim.occlusion_thresholds: ({lo}, {hi}) must rise within [0, 1]")
    return cfg, LidarConfig() if lidar_cfg is None else lidar_cfg


def _head(domain: str, seed: int, frames: int) -> dict[str, Any]:
    return {
        "alwork_version": alwork.__version__,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "layout": "kitti_object",
        "split": SPLIT,
        "domain": domain,
        "seed": seed,
        "frames": frames,
    }


def write_dataset(
    out: str | Path,
    domain: str,
    frames: int,
    seed: int,
    domain_cfg: DomainConfig | None = None,
    lidar_cfg: LidarConfig | None = None,
    progress: Callable[[int], None] | None = None,
    *,
    overwrite: bool = False,
    occlusion_thresholds: tuple[float, float] = (0.25, 0.6),
) -> dict[str, Any]:
    """Simulate i.i.d. frames ``0 .. frames-1`` of ``domain`` and write them to ``out``.

    ``domain_cfg`` defaults to the domain's defaults and must belong to ``domain``;
    ``progress(n)`` is called after each frame with the number of frames written.
    A non-empty ``out`` raises :class:`AlworkError` unless ``overwrite``. Returns the
    manifest (also written to ``out/manifest.json``); its ``frame_info`` makes each frame
    its own drive (``drive_id`` = frame number, index 0, time 0, the domain's base scenario).
    """
    out = Path(out)
    cfg, lidar = _common(domain, domain_cfg, lidar_cfg, occlusion_thresholds)
    if frames < 0:
        raise ConfigError(f"sim.frames: must be non-negative, got {frames}")
    scenario = SCENARIOS[domain][0]
    head = {**_head(domain, seed, frames), "domain_config": to_dict(cfg),
            "lidar_config": to_dict(lidar), "occlusion_thresholds": list(occlusion_thresholds)}
    stream = ((simulate_frame(cfg, lidar, seed, i),
               {"drive_id": i, "index_in_drive": 0, "time": 0.0, "scenario": scenario})
              for i in range(frames))
    return _write(out, overwrite, head, stream, frames, occlusion_thresholds, progress)


def write_drives(
    out: str | Path,
    domain: str,
    drives: int,
    seed: int,
    domain_cfg: DomainConfig | None = None,
    drive_cfg: DriveConfig | None = None,
    lidar_cfg: LidarConfig | None = None,
    progress: Callable[[int], None] | None = None,
    *,
    first_drive: int = 0,
    overwrite: bool = False,
    occlusion_thresholds: tuple[float, float] = (0.25, 0.6),
) -> dict[str, Any]:
    """Simulate drives ``first_drive .. first_drive + drives - 1`` and write their frames,
    drive by drive, as frames ``000000 ..`` of ``out`` (same layout as
    :func:`write_dataset`). Another ``first_drive`` with the same seed gives other drives
    (test drives disjoint from a pool's). ``progress(n)`` is called after each frame.

    The manifest adds ``drives``, ``first_drive``, ``frames_per_drive``,
    ``frame_interval``, ``drive_config``, ``scenario_drives`` (drives per scenario type)
    and ``frame_info`` (``frame_id``, ``drive_id``, ``index_in_drive``, ``time`` in
    seconds, ``scenario``).
    """
    out = Path(out)
    cfg, lidar = _common(domain, domain_cfg, lidar_cfg, occlusion_thresholds)
    dcfg = DriveConfig() if drive_cfg is None else drive_cfg
    if drives < 0 or first_drive < 0:
        raise ConfigError(f"sim.drives: the number of drives and the first drive must be "
                          f"non-negative, got {drives} and {first_drive}")
    ids = range(first_drive, first_drive + drives)
    scenarios = {d: sample_scenario(dcfg, domain, seed, d) for d in ids}
    n_frames = drives * dcfg.frames_per_drive
    head = {**_head(domain, seed, n_frames), "drives": drives, "first_drive": first_drive,
            "frames_per_drive": dcfg.frames_per_drive, "frame_interval": dcfg.frame_interval,
            "domain_config": to_dict(cfg), "drive_config": to_dict(dcfg),
            "lidar_config": to_dict(lidar), "occlusion_thresholds": list(occlusion_thresholds)}
    tail = {"scenario_drives": dict(sorted(Counter(scenarios.values()).items()))}

    def stream() -> Iterator[tuple[SimFrame, dict[str, Any]]]:
        for d in ids:
            for df in simulate_drive(cfg, dcfg, lidar, seed, d, scenarios[d]):
                yield df.frame, {"drive_id": d, "index_in_drive": df.index,
                                 "time": round(df.time, 9), "scenario": df.scenario}

    return _write(out, overwrite, head, stream(), n_frames, occlusion_thresholds, progress, tail)
