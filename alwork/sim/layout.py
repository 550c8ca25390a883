"""Placing boxes in a scene without overlap (separating-axis test in bird's-eye view).

The scene samplers propose boxes one at a time; a proposal that overlaps anything placed
before, inflated by a safety gap, is rejected and the sampler draws again. Touching
rectangles count as separate, so a zero gap allows bumper-to-bumper parking.
"""

from __future__ import annotations

import numpy as np


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """BEV corners [..., 4, 2] of boxes [..., 7], docs/conventions.md order (FL, RL, RR, FR)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    half_l = boxes[..., 3:4] / 2
    half_w = boxes[..., 4:5] / 2
    u = np.concatenate([half_l, -half_l, -half_l, half_l], axis=-1)
    v = np.concatenate([half_w, half_w, -half_w, -half_w], axis=-1)
    c = np.cos(boxes[..., 6:7])
    s = np.sin(boxes[..., 6:7])
    x = boxes[..., 0:1] + c * u - s * v
    y = boxes[..., 1:2] + s * u + c * v
    return np.stack([x, y], axis=-1)


def _edge_normals(corners: np.ndarray) -> np.ndarray:
    """The two edge directions [..., 2, 2] of rectangles [..., 4, 2] (their SAT axes)."""
    e0 = corners[..., 1, :] - corners[..., 0, :]
    e1 = corners[..., 2, :] - corners[..., 1, :]
    return np.stack([e0, e1], axis=-2)


def overlaps_any(box: np.ndarray, placed: np.ndarray, gap: float = 0.0) -> bool:
    """Whether ``box`` [7] overlaps any of ``placed`` [N, 7] in BEV after growing both by
    ``gap`` metres in length and width (so the rectangles keep ``gap`` apart)."""
    if len(placed) == 0:
        return False
    grow = np.array([0, 0, 0, gap, gap, 0, 0], dtype=np.float64)
    a = bev_corners(np.asarray(box, dtype=np.float64) + grow)  # [4, 2]
    b = bev_corners(np.asarray(placed, dtype=np.float64) + grow)  # [N, 4, 2]
    n = len(b)
    # Rectangles are convex, so four axes (two edges of each) decide separation.
    axes = np.concatenate([np.broadcast_to(_edge_normals(a), (n, 2, 2)), _edge_normals(b)], axis=1)
    proj_a = np.einsum("kd,nad->nak", a, axes)  # [N, 4 axes, 4 corners]
    proj_b = np.einsum("nkd,nad->nak", b, axes)
    # A relative tolerance keeps exactly touching rectangles (shared edge) separate.
    tol = 1e-9 * (1.0 + np.abs(proj_a).max())
    separated = (proj_a.max(-1) <= proj_b.min(-1) + tol) | (proj_b.max(-1) <= proj_a.min(-1) + tol)
    return bool((~separated.any(axis=1)).any())


class Placer:
    """Accumulates non-overlapping boxes; ``try_add`` is the rejection step of a sampler.

    ``keep_out`` boxes (the ego vehicle) block placement but are not part of the scene.
    """

    def __init__(self, gap: float, keep_out: np.ndarray | None = None) -> None:
        self.gap = gap
        self._blockers: list[np.ndarray] = [] if keep_out is None else list(np.atleast_2d(keep_out))
        self.boxes: list[np.ndarray] = []
        self.names: list[str] = []
        self.materials: list[int] = []

    def try_add(self, name: str, box: np.ndarray, material: int) -> bool:
        """Add ``box`` [7] unless it overlaps something placed; returns whether it was added."""
        box = np.asarray(box, dtype=np.float64)
        placed = np.array(self._blockers) if self._blockers else np.zeros((0, 7))
        if overlaps_any(box, placed, self.gap):
            return False
        self._blockers.append(box)
        self.boxes.append(box)
        self.names.append(name)
        self.materials.append(material)
        return True
