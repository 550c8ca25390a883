"""Placing boxes in a scene without overlap (separating-axis test in bird's-eye view).

The scene samplers propose boxes one at a time; a proposal that overlaps anything placed
before, inflated by a safety gap, is rejected and the sampler draws again. Touching
rectangles count as separate, so a zero gap allows bumper-to-bumper parking.
"""

from __future__ import annotations

import math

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


def overlaps_any_centred(box: np.ndarray, others: np.ndarray) -> bool:
    """Whether BEV rectangle ``box`` [7] overlaps any of ``others`` [K, 7] (no gap).

    The same test as :func:`overlaps_any` written with centre distances and half sizes
    (a rectangle's projection on a unit axis is its centre's +- a radius), a handful of
    operations where a drive asks it thousands of times a frame; for the few boxes a
    probe usually meets, plain floats are faster than arrays. Touching (up to a relative
    1e-9) counts as separate.
    """
    if len(others) == 0:
        return False
    x, y, _, l, w, _, yaw = (float(v) for v in box)
    ca, sa = math.cos(yaw), math.sin(yaw)
    hl, hw = l / 2, w / 2
    if len(others) > 4:
        o = np.asarray(others, dtype=np.float64)
        return bool((~_separated(x, y, hl, hw, ca, sa, o[:, 0], o[:, 1], o[:, 3] / 2,
                                 o[:, 4] / 2, np.cos(o[:, 6]), np.sin(o[:, 6]), np.abs)).any())
    for ox, oy, _, ol, ow, _, oyaw in np.asarray(others, dtype=np.float64).tolist():
        if not _separated(x, y, hl, hw, ca, sa, ox, oy, ol / 2, ow / 2, math.cos(oyaw),
                          math.sin(oyaw), abs):
            return True
    return False


def _separated(x, y, hl, hw, ca, sa, ox, oy, ol, ow, cb, sb, absf):
    """Separating-axis test of a rectangle (centre x, y; half sizes hl, hw; heading cos,
    sin ca, sa) against others (the same with o-names and cb, sb), floats or arrays
    alike (``absf`` is ``abs`` or ``np.abs``): whether some edge axis separates them."""
    c = absf(ca * cb + sa * sb)  # |cos| and |sin| of the yaw difference
    s = absf(sa * cb - ca * sb)
    dx, dy = ox - x, oy - y
    tol = 1e-9 * (1.0 + absf(dx) + absf(dy) + hl + hw + ol + ow)
    separated = (absf(dx * ca + dy * sa) >= hl + ol * c + ow * s - tol) \
        | (absf(-dx * sa + dy * ca) >= hw + ol * s + ow * c - tol) \
        | (absf(dx * cb + dy * sb) >= ol + hl * c + hw * s - tol) \
        | (absf(-dx * sb + dy * cb) >= ow + hl * s + hw * c - tol)
    return separated


class Placer:
    """Accumulates non-overlapping boxes; ``try_add`` is the rejection step of a sampler.

    ``keep_out`` boxes (the ego vehicle, a ramp's corridor) block placement but are not
    part of the scene. ``tags`` holds, per placed box, what the sampler said the object
    does (``None`` for static structure and parked vehicles; a drive reads the others to
    know what moves and along which lane).
    """

    def __init__(self, gap: float, keep_out: np.ndarray | None = None) -> None:
        self.gap = gap
        blockers = np.zeros((0, 7)) if keep_out is None else np.atleast_2d(keep_out)
        # A growing array (doubling) rather than a list converted on every proposal: a
        # drive's world holds hundreds of boxes and is proposed into thousands of times.
        self._blockers = np.zeros((max(16, 2 * len(blockers)), 7), dtype=np.float64)
        self._blockers[: len(blockers)] = blockers
        self._radius = np.zeros(len(self._blockers), dtype=np.float64)
        self._radius[: len(blockers)] = _grown_radius(blockers, gap)
        self._count = len(blockers)
        self.boxes: list[np.ndarray] = []
        self.names: list[str] = []
        self.materials: list[int] = []
        self.tags: list[object] = []

    def blocked(self, box: np.ndarray) -> bool:
        """Whether ``box`` [7] would overlap something placed (or kept out)."""
        placed = self._blockers[: self._count]
        # Boxes farther apart than their grown circumradii cannot overlap: skipping them
        # changes no answer, only the cost, which grows with the world otherwise.
        dist = np.hypot(placed[:, 0] - box[0], placed[:, 1] - box[1])
        near = dist <= self._radius[: self._count] + _grown_radius(box[None], self.gap)[0] + 1e-6
        return overlaps_any(box, placed[near], self.gap)

    def try_add(self, name: str, box: np.ndarray, material: int, tag: object = None) -> bool:
        """Add ``box`` [7] unless it overlaps something placed; returns whether it was added."""
        box = np.asarray(box, dtype=np.float64)
        if self.blocked(box):
            return False
        if self._count == len(self._blockers):
            self._blockers = np.concatenate([self._blockers, np.zeros_like(self._blockers)])
            self._radius = np.concatenate([self._radius, np.zeros_like(self._radius)])
        self._blockers[self._count] = box
        self._radius[self._count] = _grown_radius(box[None], self.gap)[0]
        self._count += 1
        self.boxes.append(box)
        self.names.append(name)
        self.materials.append(material)
        self.tags.append(tag)
        return True


def _grown_radius(boxes: np.ndarray, gap: float) -> np.ndarray:
    """[N] half diagonals (m) of boxes [N, 7] grown by ``gap`` in length and width."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    return np.hypot(boxes[:, 3] + gap, boxes[:, 4] + gap) / 2
