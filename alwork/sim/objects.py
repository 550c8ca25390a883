"""The scene a sampler produces: boxes on a flat ground, each with a class and material.

Everything the sensor can hit except the ground is a box ``[x, y, z, l, w, h, yaw]``
(LiDAR frame, metres, radians; docs/conventions.md section 1): vehicles, pedestrians and cyclists
(labeled) as well as walls, rails, poles and bushes (unlabeled structure).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from alwork.errors import ConfigError
from alwork.sim.classes import LABELED_CLASSES, MATERIAL_ID, sample_material, sample_size
from alwork.sim.layout import Placer


@dataclass(frozen=True)
class Scene:
    """A static world at one instant.

    names: [N] class names; boxes: [N, 7] float64; materials: [N] int material ids
    (``alwork.sim.classes.MATERIALS``); ground_z: height of the flat ground in the sensor
    frame (m, -1.73 for the KITTI mount); ground_material: material id of the ground.
    """

    names: tuple[str, ...]
    boxes: np.ndarray
    materials: np.ndarray
    ground_z: float
    ground_material: int = MATERIAL_ID["asphalt"]

    def __post_init__(self) -> None:
        n = len(self.names)
        if self.boxes.shape != (n, 7) or self.materials.shape != (n,):
            raise ValueError(
                f"Scene: {n} names but boxes {self.boxes.shape}, materials {self.materials.shape}"
            )

    @property
    def labeled(self) -> np.ndarray:
        """[N] bool, objects of a class written to the label files."""
        return np.array([name in LABELED_CLASSES for name in self.names], dtype=bool)

    @classmethod
    def from_placer(cls, placer: Placer, ground_z: float) -> "Scene":
        boxes = np.array(placer.boxes, dtype=np.float64).reshape(-1, 7)
        return cls(
            names=tuple(placer.names),
            boxes=boxes,
            materials=np.array(placer.materials, dtype=np.int64),
            ground_z=float(ground_z),
        )


@dataclass(frozen=True)
class Motion:
    """What a placed object does in a drive (the tag a sampler gives it).

    kind: ``"vehicle"`` (drives along lane ``lane`` of its layout), ``"pedestrian"`` or
    ``"cyclist"``. Objects without a tag (structure, parked vehicles) never move.
    """

    kind: str
    lane: int = -1


def box_on_ground(x: float, y: float, lwh: np.ndarray, yaw: float, ground_z: float) -> np.ndarray:
    """A box [7] standing on the ground (its z is the geometric centre, h/2 above ground)."""
    l, w, h = (float(v) for v in lwh)
    yaw = float((yaw + np.pi) % (2 * np.pi) - np.pi)
    return np.array([x, y, ground_z + h / 2, l, w, h, yaw], dtype=np.float64)


def draw_class(mix: dict[str, float], rng: np.random.Generator) -> str:
    """A class name drawn with probability proportional to its weight in ``mix``."""
    names = sorted(mix)
    weights = np.array([mix[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=weights / weights.sum()))]


def place_object(
    placer: Placer,
    name: str,
    rng: np.random.Generator,
    propose,
    ground_z: float,
    tries: int,
    tag: object = None,
) -> bool:
    """Draw a size and material for class ``name`` and try ``tries`` poses from
    ``propose(lwh) -> (x, y, yaw)`` until one fits; returns whether one was placed.
    ``tag`` goes to :attr:`Placer.tags` with the box (what the object does in a drive)."""
    lwh = sample_size(name, rng)
    material = sample_material(name, rng)
    for _ in range(tries):
        x, y, yaw = propose(lwh)
        if placer.try_add(name, box_on_ground(x, y, lwh, yaw, ground_z), material, tag):
            return True
    return False


def ego_box(length: float, width: float, x_centre: float) -> np.ndarray:
    """The ego vehicle's footprint [7] around the sensor (blocks placement, never drawn)."""
    return np.array([x_centre, 0.0, 0.0, length, width, 1.0, 0.0], dtype=np.float64)


def check_intervals(cfg: object, where: str) -> None:
    """Raise :class:`ConfigError` for any ``(lo, hi)`` field of dataclass ``cfg`` with hi < lo."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, tuple) and len(value) == 2 and value[1] < value[0]:
            raise ConfigError(f"{where}.{f.name}: ({value[0]}, {value[1]}) is not an interval")
