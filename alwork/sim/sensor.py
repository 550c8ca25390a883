"""A spinning multi-beam LiDAR as a vectorised ray caster over boxes and a flat ground.

The sensor sits at the origin of the LiDAR frame. Its rays form a grid: ``E`` beams
(elevations, ascending) by ``A`` azimuth columns across the horizontal field of view
(ascending, 0 = +x, positive to the left). Geometry first (:func:`trace`): for every ray
the range of the nearest surface, which object it belongs to, and the cosine of the
incidence angle, so occlusion and the thinning of points with distance come from the
geometry alone. Then the sensor's imperfections (:func:`sample_returns`): range noise,
random drop-out growing with range, intensity from reflectivity and incidence.

Speed: each box is tested only against the block of rays that can reach it, the rows
of its elevation interval by the columns of its azimuth interval (both exact bounds from
its corners and its nearest point), never against every ray.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from alwork.errors import ConfigError
from alwork.sim.classes import REFLECTIVITY
from alwork.sim.layout import bev_corners
from alwork.sim.objects import Scene

_EPS = 1e-9  # radians of slack when selecting ray blocks, so boundary rays are kept


@dataclass(frozen=True)
class LidarConfig:
    """A Velodyne HDL-64E-like sensor (KITTI). Angles in degrees, lengths in metres.

    ``dropout`` is the drop probability of any return, ``dropout_far`` the extra drop
    probability at ``max_range`` (growing linearly from zero at the sensor).
    ``range_noise`` is the 1-sigma range error (metres) of every return, and
    ``range_noise_slope`` adds ``slope * range`` to it (0 by default): a stand-in for
    what makes far returns less exact than the datasheet's constant figure (a wider beam
    footprint mixing the surfaces it covers), not a datasheet value itself.
    """

    beams: int = 64
    elevation_top_deg: float = 2.0
    elevation_bottom_deg: float = -24.8
    azimuth_resolution_deg: float = 0.2
    horizontal_fov_deg: float = 180.0
    max_range: float = 120.0
    mount_height: float = 1.73
    range_noise: float = 0.02
    range_noise_slope: float = 0.0
    dropout: float = 0.05
    dropout_far: float = 0.10
    intensity_noise: float = 0.02

    def __post_init__(self) -> None:
        if self.beams < 1:
            raise ConfigError(f"sim.lidar.beams: must be at least 1, got {self.beams}")
        if not self.elevation_top_deg > self.elevation_bottom_deg:
            raise ConfigError("sim.lidar: elevation_top_deg must exceed elevation_bottom_deg")
        if not 0 < self.horizontal_fov_deg <= 360:
            raise ConfigError("sim.lidar.horizontal_fov_deg: must be in (0, 360]")
        if not 0 < self.azimuth_resolution_deg <= self.horizontal_fov_deg:
            raise ConfigError("sim.lidar.azimuth_resolution_deg: must be in (0, fov]")
        if self.max_range <= 0 or self.mount_height <= 0:
            raise ConfigError("sim.lidar: max_range and mount_height must be positive")
        if self.range_noise < 0 or self.intensity_noise < 0 or self.range_noise_slope < 0:
            raise ConfigError("sim.lidar: noise levels must be non-negative")
        if min(self.dropout, self.dropout_far) < 0 or self.dropout + self.dropout_far > 1:
            raise ConfigError("sim.lidar: dropout + dropout_far must lie in [0, 1]")

    @property
    def columns(self) -> int:
        """A, azimuth columns."""
        return max(1, int(round(self.horizontal_fov_deg / self.azimuth_resolution_deg)))

    @property
    def rays(self) -> int:
        return self.beams * self.columns


@dataclass(frozen=True)
class RayGrid:
    """Ray directions as two sorted angle axes [E] and [A] (radians) and their trig."""

    elevation: np.ndarray
    azimuth: np.ndarray
    cos_el: np.ndarray
    sin_el: np.ndarray
    cos_az: np.ndarray
    sin_az: np.ndarray

    def directions(self) -> np.ndarray:
        """Unit directions [E, A, 3]."""
        ce = self.cos_el[:, None]
        return np.stack(
            [ce * np.cos(self.azimuth)[None, :], ce * np.sin(self.azimuth)[None, :],
             np.broadcast_to(self.sin_el[:, None], (len(self.elevation), len(self.azimuth)))],
            axis=-1,
        )


@functools.lru_cache(maxsize=8)
def ray_grid(cfg: LidarConfig) -> RayGrid:
    """The (cached, read-only) ray grid of ``cfg``: beams evenly spaced in elevation,
    columns at the centres of equal azimuth bins across the field of view."""
    el = np.deg2rad(np.linspace(cfg.elevation_bottom_deg, cfg.elevation_top_deg, cfg.beams))
    fov = np.deg2rad(cfg.horizontal_fov_deg)
    az = -fov / 2 + (np.arange(cfg.columns) + 0.5) * (fov / cfg.columns)
    arrays = [el, az, np.cos(el), np.sin(el), np.cos(az), np.sin(az)]
    for a in arrays:
        a.setflags(write=False)
    return RayGrid(*arrays)


@dataclass(frozen=True)
class Trace:
    """Nearest hits of every ray, before sensor noise.

    range: [E, A] metres, inf where the ray returns nothing within max_range;
    index: [E, A] int, object hit (scene order), -1 for ground or nothing;
    cos_incidence: [E, A] cosine between the ray and the hit surface's normal;
    unobstructed: [N] rays that would hit each object if it stood alone;
    visible: [N] rays whose nearest hit is that object.
    """

    range: np.ndarray
    index: np.ndarray
    cos_incidence: np.ndarray
    unobstructed: np.ndarray
    visible: np.ndarray


def ray_box_hits(box: np.ndarray, cos_el: np.ndarray, sin_el: np.ndarray,
                 azimuth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slab test of rays from the origin against one yawed box [7].

    Rays are the grid ``cos_el, sin_el`` [r] by ``azimuth`` [c]. Working in the box frame
    keeps the slabs axis-aligned: rotating a ray by -yaw only shifts its azimuth.
    Returns entry range t [r, c] (m), cosine of incidence [r, c] and hit mask [r, c]
    (entry in front of the sensor; an origin inside the box counts as no hit).
    """
    x, y, z, l, w, h, yaw = (float(v) for v in box)
    c, s = np.cos(yaw), np.sin(yaw)
    origin = (-(c * x + s * y), -(-s * x + c * y), -z)  # sensor in the box frame
    rel = azimuth - yaw
    ce = cos_el[:, None]
    dirs = (ce * np.cos(rel)[None, :], ce * np.sin(rel)[None, :], sin_el[:, None])
    lows, highs = [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for o, d, half in zip(origin, dirs, (l / 2, w / 2, h / 2)):
            t1 = (-half - o) / d
            t2 = (half - o) / d
            lows.append(np.minimum(t1, t2))
            highs.append(np.maximum(t1, t2))
    t_near = np.maximum(np.maximum(lows[0], lows[1]), lows[2])
    t_far = np.minimum(np.minimum(highs[0], highs[1]), highs[2])
    hit = (t_near <= t_far) & (t_near > 0)
    # The entry face is the slab whose entry range is the largest; its normal is that axis.
    cos_inc = np.where(t_near == lows[0], np.abs(dirs[0]),
                       np.where(t_near == lows[1], np.abs(dirs[1]), np.abs(dirs[2])))
    return t_near, cos_inc, hit


def ray_blocks(box: np.ndarray, grid: RayGrid, max_range: float) -> list[tuple[slice, slice]]:
    """The (rows, columns) blocks of the ray grid that can hit ``box`` [7].

    The azimuth interval of a convex footprint not containing the sensor is spanned by
    its corners; the elevation extremes lie at the nearest or farthest footprint point at
    the top or bottom height. An interval crossing +-pi yields two column blocks.
    """
    return ray_blocks_all(np.asarray(box, dtype=np.float64)[None], grid, max_range)[0]


def ray_blocks_all(boxes: np.ndarray, grid: RayGrid,
                   max_range: float) -> list[list[tuple[slice, slice]]]:
    """:func:`ray_blocks` of every box [N, 7] at once (the bounds as arrays: a scene's
    boxes cost a few vector operations instead of a few dozen each)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    x, y, z, l, w, h, yaw = b.T
    c, s = np.cos(yaw), np.sin(yaw)
    u, v = c * x + s * y, -s * x + c * y  # box centres seen from the sensor, box frames
    rho_min = np.hypot(np.maximum(np.abs(u) - l / 2, 0.0), np.maximum(np.abs(v) - w / 2, 0.0))
    corners = bev_corners(b)  # [N, 4, 2]
    rho_max = np.hypot(corners[..., 0], corners[..., 1]).max(axis=-1)
    top, bottom = z + h / 2, z - h / 2
    el_hi = np.arctan2(top, np.where(top >= 0, rho_min, rho_max))
    el_lo = np.arctan2(bottom, np.where(bottom < 0, rho_min, rho_max))
    row0 = np.searchsorted(grid.elevation, el_lo - _EPS, side="left")
    row1 = np.searchsorted(grid.elevation, el_hi + _EPS, side="right")
    centre = np.arctan2(y, x)
    rel = np.arctan2(corners[..., 1], corners[..., 0]) - centre[:, None]
    rel = (rel + np.pi) % (2 * np.pi) - np.pi
    lo, hi = centre + rel.min(axis=-1), centre + rel.max(axis=-1)
    shifts = (-2 * np.pi, 0.0, 2 * np.pi)
    col0 = [np.searchsorted(grid.azimuth, lo + d - _EPS, side="left") for d in shifts]
    col1 = [np.searchsorted(grid.azimuth, hi + d + _EPS, side="right") for d in shifts]
    n_az = len(grid.azimuth)
    out: list[list[tuple[slice, slice]]] = []
    for k in range(len(b)):
        if rho_min[k] > max_range or row1[k] <= row0[k]:
            out.append([])
            continue
        rows = slice(int(row0[k]), int(row1[k]))
        if rho_min[k] == 0.0:  # sensor above or inside the footprint: every azimuth
            out.append([(rows, slice(0, n_az))])
            continue
        out.append([(rows, slice(int(a[k]), int(e[k]))) for a, e in zip(col0, col1)
                    if e[k] > a[k]])
    return out


def trace(scene: Scene, cfg: LidarConfig, wedges: bool = True) -> Trace:
    """Nearest hit per ray of ``cfg``'s grid in ``scene``.

    ``wedges=False`` tests every box against every ray: the same result, about ten
    times slower, kept as the reference the wedge selection is checked against.
    """
    grid = ray_grid(cfg)
    n_el, n_az = len(grid.elevation), len(grid.azimuth)
    with np.errstate(divide="ignore"):
        t_ground = np.where(grid.sin_el < 0, scene.ground_z / grid.sin_el, np.inf)
    t_ground = np.where(t_ground <= cfg.max_range, t_ground, np.inf)
    rng_buf = np.repeat(t_ground[:, None], n_az, axis=1)
    idx_buf = np.full((n_el, n_az), -1, dtype=np.int64)
    cos_buf = np.repeat(-grid.sin_el[:, None], n_az, axis=1)
    unobstructed = np.zeros(len(scene.names), dtype=np.int64)
    everything = [(slice(0, n_el), slice(0, n_az))]
    all_blocks = ray_blocks_all(scene.boxes, grid, cfg.max_range) if wedges else None
    for i, box in enumerate(scene.boxes):
        blocks = all_blocks[i] if all_blocks is not None else everything
        for rows, cols in blocks:
            t, cos_inc, hit = ray_box_hits(box, grid.cos_el[rows], grid.sin_el[rows],
                                           grid.azimuth[cols])
            hit &= t <= cfg.max_range
            unobstructed[i] += int(hit.sum())
            near = rng_buf[rows, cols]  # views: writing them updates the buffers
            closer = hit & (t < near)
            near[closer] = t[closer]
            idx_buf[rows, cols][closer] = i
            cos_buf[rows, cols][closer] = cos_inc[closer]
    visible = np.bincount(idx_buf[idx_buf >= 0], minlength=len(scene.names))
    return Trace(rng_buf, idx_buf, cos_buf, unobstructed, visible)


def sample_returns(tr: Trace, scene: Scene, cfg: LidarConfig,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Noisy returns of a trace: points [P, 4] float32 (x, y, z, intensity in [0, 1]) and
    the object index [P] int32 of each point (-1 for the ground).

    Every ray draws its noise whether it hits or not, so the random stream (and thus
    each ray's noise) does not depend on what the scene holds.
    """
    grid = ray_grid(cfg)
    shape = tr.range.shape
    range_noise = rng.standard_normal(shape)
    drop_draw = rng.random(shape)
    intensity_noise = rng.standard_normal(shape)
    with np.errstate(invalid="ignore"):
        p_drop = cfg.dropout + cfg.dropout_far * np.minimum(tr.range / cfg.max_range, 1.0)
    keep = np.isfinite(tr.range) & (drop_draw >= p_drop)
    rows, cols = np.nonzero(keep)
    true_range = tr.range[keep]
    r = true_range + (cfg.range_noise + cfg.range_noise_slope * true_range) * range_noise[keep]
    ce = grid.cos_el[rows]
    # The columns' trig from the grid's table: the same values as computing them per
    # return, at a thirtieth of the cost.
    xyz = np.stack([r * ce * grid.cos_az[cols], r * ce * grid.sin_az[cols],
                    r * grid.sin_el[rows]], axis=1)
    index = tr.index[keep]
    # Appending the ground material lets index -1 pick it.
    material = np.append(scene.materials, scene.ground_material)[index]
    reflect = REFLECTIVITY[material]
    intensity = np.clip(reflect * tr.cos_incidence[keep]
                        + cfg.intensity_noise * intensity_noise[keep], 0.0, 1.0)
    points = np.concatenate([xyz, intensity[:, None]], axis=1).astype(np.float32)
    return points, index.astype(np.int32)
