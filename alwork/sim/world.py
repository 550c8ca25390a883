"""One simulated frame: a sampled scene seen by the LiDAR, with per-object ground truth.

A frame is a pure function of (domain config, LiDAR config, seed, index): the scene
draws from ``numpy_rng(seed, "scene", domain, index)`` and the sensor noise from
``numpy_rng(seed, "sensor", domain, index)``, so any frame can be regenerated alone.

Ground truth per labeled object (Car, Van, Truck, Pedestrian, Cyclist):

- ``num_points``: returns that hit the object (after drop-out).
- ``distance``: BEV range of the box centre from the sensor, metres.
- ``occlusion``: the share of the object's own unobstructed ray hits (the rays of its
  block that would hit it were it alone) whose nearest hit is something else. An object
  no ray reaches even unobstructed (out of the field of view, or slipping between beams
  far away) has occlusion 0 and, necessarily, 0 points.
- ``in_fov``: the centre projects into the front camera image (KITTI default calib).
- ``track_id``: the object's identity within its drive (``alwork.sim.drive``): the same
  object has the same id in every frame of a drive. An i.i.d. frame is a drive of one
  frame, so its ids are simply ``0 .. K-1``.

Objects with 0 points stay labeled, as KITTI labels occluded objects; consumers (the
detector's target builder) filter on ``num_points``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from alwork.data import kitti
from alwork.seeding import numpy_rng
from alwork.sim.objects import Scene
from alwork.sim.scene import DomainConfig, sample_scene
from alwork.sim.sensor import LidarConfig, sample_returns, trace


@dataclass(frozen=True)
class SimFrame:
    """A scan and its labels.

    points: [P, 4] float32 (x, y, z, intensity); point_object: [P] int32 index into
    ``scene`` objects (-1 ground). Per labeled object K: names, boxes [K, 7],
    scene_index [K] (position in ``scene``), num_points [K], distance [K] (m),
    occlusion [K] in [0, 1], in_fov [K] bool, unobstructed_rays [K] (rays that would hit
    the object were it alone; 0 means the sensor cannot see it at all), track_ids [K] int
    (None: ``0 .. K-1``, the ids of a frame that is its own drive).
    """

    scene: Scene
    points: np.ndarray
    point_object: np.ndarray
    names: tuple[str, ...]
    boxes: np.ndarray
    scene_index: np.ndarray
    num_points: np.ndarray
    distance: np.ndarray
    occlusion: np.ndarray
    in_fov: np.ndarray
    unobstructed_rays: np.ndarray
    track_ids: np.ndarray | None = None

    def ground_truth(self) -> list[dict[str, Any]]:
        """Per labeled object ``{name, box, num_points, distance, occlusion, in_fov,
        track_id}`` as plain JSON types (the ``sim_gt`` file of a frame)."""
        ids = np.arange(len(self.names)) if self.track_ids is None else self.track_ids
        return [
            {
                "name": name,
                "box": [float(v) for v in self.boxes[k]],
                "num_points": int(self.num_points[k]),
                "distance": float(self.distance[k]),
                "occlusion": float(self.occlusion[k]),
                "in_fov": bool(self.in_fov[k]),
                "track_id": int(ids[k]),
            }
            for k, name in enumerate(self.names)
        ]


def render(scene: Scene, lidar_cfg: LidarConfig, rng: np.random.Generator,
           track_ids: np.ndarray | None = None) -> SimFrame:
    """Scan ``scene`` with the sensor and derive the ground truth of its labeled objects;
    ``track_ids`` [N] gives every scene object's id (only the labeled ones are kept)."""
    tr = trace(scene, lidar_cfg)
    points, point_object = sample_returns(tr, scene, lidar_cfg, rng)
    labeled = np.flatnonzero(scene.labeled)
    boxes = scene.boxes[labeled]
    hits = np.bincount(point_object[point_object >= 0], minlength=len(scene.names))
    seen = tr.unobstructed[labeled]
    with np.errstate(divide="ignore", invalid="ignore"):
        occlusion = np.where(seen > 0, 1.0 - tr.visible[labeled] / seen, 0.0)
    return SimFrame(
        scene=scene,
        points=points,
        point_object=point_object,
        names=tuple(scene.names[i] for i in labeled),
        boxes=boxes,
        scene_index=labeled,
        num_points=hits[labeled],
        distance=np.hypot(boxes[:, 0], boxes[:, 1]),
        occlusion=np.clip(occlusion, 0.0, 1.0),
        in_fov=kitti.in_camera_fov(boxes, kitti.default_calib()),
        unobstructed_rays=seen,
        track_ids=None if track_ids is None else np.asarray(track_ids, dtype=np.int64)[labeled],
    )


def simulate_frame(domain_cfg: DomainConfig, lidar_cfg: LidarConfig, seed: int,
                   index: int) -> SimFrame:
    """Frame ``index`` of the data set ``(domain_cfg, lidar_cfg, seed)``, bit for bit
    reproducible. The ground sits ``lidar_cfg.mount_height`` below the sensor."""
    domain = domain_cfg.domain
    scene = sample_scene(domain_cfg, numpy_rng(seed, "scene", domain, index),
                         ground_z=-lidar_cfg.mount_height)
    return render(scene, lidar_cfg, numpy_rng(seed, "sensor", domain, index))
