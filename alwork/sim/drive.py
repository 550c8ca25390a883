"""Drives: sequences of frames from one persistent world seen by a moving ego.

A drive ``d`` of a data set ``(domain config, drive config, LiDAR config, seed)`` is
reproducible on its own: its scenario type draws from ``numpy_rng(seed, "drive", domain,
d, "scenario")``, its world from ``(..., "world")``, the motion (spawns) from
``(..., "motion")`` and frame ``k``'s sensor noise from ``(..., "sensor", k)``.

Frame ``k`` is the world at time ``k * frame_interval`` s, in the sensor (LiDAR) frame:
the ego drives along the world's +x axis at y = 0, so a world box becomes a sensor box by
subtracting the sensor's x. The world is laid out at time ``-warmup`` with the ego at
the origin and moves ``warmup`` seconds before the first frame, so traffic has settled. A frame holds the vehicles, pedestrians and cyclists whose
centre lies in ``DriveConfig.label_x_range`` x ``label_y_range`` around the sensor (all
labeled, as in an i.i.d. frame) and every structure a ray can reach; objects no ray can
reach are left out of the trace only, which changes no return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from alwork.errors import ConfigError
from alwork.seeding import numpy_rng
from alwork.sim.classes import LABELED_CLASSES
from alwork.sim.drive_world import DriveWorld, build_world
from alwork.sim.objects import Scene
from alwork.sim.scenarios import SCENARIOS, DriveConfig, sample_scenario
from alwork.sim.scene import DomainConfig
from alwork.sim.sensor import LidarConfig
from alwork.sim.traffic import EGO, STATIC
from alwork.sim.world import SimFrame, render


@dataclass(frozen=True)
class DriveFrame:
    """One frame of a drive.

    frame: the scan and labels in the sensor frame (``frame.track_ids`` [K] persistent
    within the drive); drive, index: which drive and which of its frames; time: seconds
    since the drive's first frame; scenario: its type; ego_x: the sensor's x in the world
    frame (m); world_boxes: [K, 7] the labeled objects' boxes in the world frame (the
    sensor frame when the world was laid out, ``warmup`` s before frame 0); speeds: [K] distance each moved along
    its path since the previous frame over the interval (m/s; 0 in frame 0); moving: [K]
    bool, whether the object is a mover (vehicle in traffic, pedestrian, cyclist) rather
    than parked.
    """

    frame: SimFrame
    drive: int
    index: int
    time: float
    scenario: str
    ego_x: float
    world_boxes: np.ndarray
    speeds: np.ndarray
    moving: np.ndarray


def _reachable(boxes: np.ndarray, lidar: LidarConfig) -> np.ndarray:
    """[N] bool: boxes [N, 7] (sensor frame) some ray may hit. Conservative: a box is
    dropped only if all of it lies beyond the range, or (field of view <= 180 degrees
    about +x, whose rays all head to x > 0) all of it lies behind the sensor."""
    radius = np.hypot(boxes[:, 3], boxes[:, 4]) / 2
    near = np.hypot(boxes[:, 0], boxes[:, 1]) - radius <= lidar.max_range
    if lidar.horizontal_fov_deg <= 180.0:
        near &= boxes[:, 0] + radius >= 0.0
    return near


def frame_scene(dw: DriveWorld, drive_cfg: DriveConfig,
                lidar: LidarConfig) -> tuple[Scene, np.ndarray, np.ndarray]:
    """The world seen from the ego now: the scene (sensor frame), each scene object's
    index in the world [N] and its track id [N] (-1 for structure)."""
    w = dw.world
    ego_x = dw.ego_x()
    rel = w.boxes.copy()
    rel[:, 0] -= ego_x
    labeled = np.array([name in LABELED_CLASSES for name in w.names], dtype=bool)
    (x0, x1), (y0, y1) = drive_cfg.label_x_range, drive_cfg.label_y_range
    in_window = (rel[:, 0] >= x0) & (rel[:, 0] <= x1) & (rel[:, 1] >= y0) & (rel[:, 1] <= y1)
    keep = w.alive & (w.kind != EGO) & np.where(labeled, in_window, _reachable(rel, lidar))
    idx = np.flatnonzero(keep)
    scene = Scene(names=tuple(w.names[i] for i in idx), boxes=rel[idx],
                  materials=w.materials[idx], ground_z=w.ground_z)
    return scene, idx, w.track[idx]


def _steps(seconds: float, max_step: float) -> tuple[int, float]:
    """Equal motion steps covering ``seconds``, none longer than ``max_step``."""
    n = max(1, math.ceil(seconds / max_step - 1e-9))
    return n, seconds / n


_WARMUP_STEP = 1.0  # s: settling needs no fine steps, and it is paid once per drive


def settle(dw: DriveWorld, drive_cfg: DriveConfig, rng: np.random.Generator) -> None:
    """Move the world through the warm-up, ending at time 0 (the first frame)."""
    if drive_cfg.warmup <= 0:
        return
    n, dt = _steps(drive_cfg.warmup, max(drive_cfg.max_step, _WARMUP_STEP))
    for j in range(n):
        dw.world.step(-drive_cfg.warmup + j * dt, dt, rng)


def simulate_drive(domain_cfg: DomainConfig, drive_cfg: DriveConfig, lidar_cfg: LidarConfig,
                   seed: int, drive: int, scenario: Optional[str] = None) -> Iterator[DriveFrame]:
    """The ``drive_cfg.frames_per_drive`` frames of drive ``drive``, in order.

    ``scenario`` forces a scenario type (default: drawn by the shares). The ground sits
    ``lidar_cfg.mount_height`` below the sensor.
    """
    domain = domain_cfg.domain
    if scenario is None:
        scenario = sample_scenario(drive_cfg, domain, seed, drive)
    elif scenario not in SCENARIOS[domain]:
        raise ConfigError(f"sim.drives: unknown scenario type {scenario!r} for {domain} "
                          f"(known: {', '.join(SCENARIOS[domain])})")
    dw = build_world(scenario, drive_cfg, domain_cfg, numpy_rng(seed, "drive", domain, drive, "world"),
                     ground_z=-lidar_cfg.mount_height)
    motion = numpy_rng(seed, "drive", domain, drive, "motion")
    settle(dw, drive_cfg, motion)
    interval = drive_cfg.frame_interval
    steps, dt = _steps(interval, drive_cfg.max_step)
    world = dw.world
    before = world.travelled.copy()
    for k in range(drive_cfg.frames_per_drive):
        t = k * interval
        if k > 0:
            before = world.travelled.copy()
            for j in range(steps):
                world.step(t - interval + j * dt, dt, motion)
        scene, idx, track = frame_scene(dw, drive_cfg, lidar_cfg)
        frame = render(scene, lidar_cfg, numpy_rng(seed, "drive", domain, drive, "sensor", k), track)
        objects = idx[frame.scene_index]
        moved = world.travelled[objects] - np.pad(before, (0, len(world.travelled) - len(before)))[objects]
        yield DriveFrame(
            frame=frame, drive=drive, index=k, time=t, scenario=scenario, ego_x=dw.ego_x(),
            world_boxes=world.boxes[objects].copy(),
            speeds=moved / interval if k > 0 else np.zeros(len(objects)),
            moving=world.kind[objects] != STATIC,
        )
