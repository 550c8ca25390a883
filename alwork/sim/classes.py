"""Object classes of the synthetic world: KITTI-like sizes and surface materials.

Size statistics are the rounded means and spreads of the KITTI object training labels
(metres, ``l`` along the heading, ``w`` across, ``h`` vertical). Sizes are drawn from a
normal clipped to ``mean +- clip_sigma * std`` so a rare draw never yields a 20 m car or
a negative width.

Structure classes (walls, rails, poles, bushes) are boxes the sensor sees but the label
files never hold: they exist to occlude and to clutter, as buildings and guard rails do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VEHICLE_CLASSES: tuple[str, ...] = ("Car", "Van", "Truck")
"""The positive class of the detector (docs/conventions.md section 5)."""

LABELED_CLASSES: tuple[str, ...] = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
"""Classes written to ``label_2``; everything else in a scene is unlabeled structure."""

STRUCTURE_CLASSES: tuple[str, ...] = ("Wall", "Rail", "Pole", "Bush")


@dataclass(frozen=True)
class SizeStats:
    """Mean and standard deviation of ``(l, w, h)`` in metres."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]


CLASS_SIZES: dict[str, SizeStats] = {
    "Car": SizeStats((3.89, 1.62, 1.53), (0.43, 0.10, 0.14)),
    "Van": SizeStats((5.08, 1.90, 2.21), (0.49, 0.17, 0.32)),
    "Truck": SizeStats((10.9, 2.59, 3.25), (2.50, 0.25, 0.45)),
    "Pedestrian": SizeStats((0.84, 0.62, 1.76), (0.23, 0.12, 0.11)),
    "Cyclist": SizeStats((1.76, 0.60, 1.74), (0.18, 0.12, 0.09)),
}


def sample_size(name: str, rng: np.random.Generator, clip_sigma: float = 2.5) -> np.ndarray:
    """One ``(l, w, h)`` draw [3] in metres for class ``name`` (a key of CLASS_SIZES)."""
    stats = CLASS_SIZES[name]
    mean = np.asarray(stats.mean)
    std = np.asarray(stats.std)
    draw = rng.normal(mean, std)
    return np.clip(draw, mean - clip_sigma * std, mean + clip_sigma * std)


# Surface materials: a name and a diffuse reflectivity in [0, 1]. The returned intensity
# is reflectivity times the cosine of the incidence angle, so these are the values a
# surface facing the sensor head-on returns. Orders follow KITTI's look: dark asphalt,
# mid-grey paint, bright rails and signs.
MATERIALS: tuple[tuple[str, float], ...] = (
    ("asphalt", 0.10),
    ("paint_dark", 0.12),
    ("paint_mid", 0.28),
    ("paint_light", 0.50),
    ("metal", 0.45),
    ("concrete", 0.32),
    ("brick", 0.22),
    ("steel_rail", 0.65),
    ("vegetation", 0.18),
    ("cloth", 0.30),
)

MATERIAL_ID: dict[str, int] = {name: i for i, (name, _) in enumerate(MATERIALS)}

REFLECTIVITY: np.ndarray = np.array([r for _, r in MATERIALS], dtype=np.float64)
"""[n_materials] reflectivity indexed by material id."""

# Which materials each class may be made of (drawn uniformly).
CLASS_MATERIALS: dict[str, tuple[str, ...]] = {
    "Car": ("paint_dark", "paint_mid", "paint_light"),
    "Van": ("paint_mid", "paint_light"),
    "Truck": ("metal", "paint_mid", "paint_light"),
    "Pedestrian": ("cloth",),
    "Cyclist": ("cloth", "metal"),
    "Wall": ("concrete", "brick"),
    "Rail": ("steel_rail",),
    "Pole": ("metal",),
    "Bush": ("vegetation",),
}


def sample_material(name: str, rng: np.random.Generator) -> int:
    """A material id for an object of class ``name``."""
    choices = CLASS_MATERIALS[name]
    return MATERIAL_ID[choices[int(rng.integers(len(choices)))]]
