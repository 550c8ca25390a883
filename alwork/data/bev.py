"""Bird's-eye-view encoding of a LiDAR scan (MV3D, paper Sec. III-A; docs/conventions.md section 2).

Tensor layout ``[C, H, W]`` with ``C = M + 2``: ``M`` height slices, one intensity map,
one density map. Rows run along x ascending, columns along y ascending.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alwork.errors import ConfigError


@dataclass(frozen=True)
class BevGrid:
    """The BEV raster: ranges in metres (half-open), resolution ``r`` in metres per cell.

    The default is the coarse CPU grid (60 m x 48 m at 0.25 m, 240 x 192 cells); the paper
    grid (x 0..100, y -30..30, r 0.1, 1000 x 600) lives in ``configs/paper.toml``.
    """

    x_range: tuple[float, float] = (0.0, 60.0)
    y_range: tuple[float, float] = (-24.0, 24.0)
    z_range: tuple[float, float] = (-3.5, 0.6)
    resolution: float = 0.25
    height_slices: int = 4

    def __post_init__(self) -> None:
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ConfigError(f"grid.{name}: upper bound {hi} must exceed lower bound {lo}")
        if self.resolution <= 0:
            raise ConfigError(f"grid.resolution: must be positive, got {self.resolution}")
        if self.height_slices < 1:
            raise ConfigError(f"grid.height_slices: must be at least 1, got {self.height_slices}")
        for name, (lo, hi) in (("x_range", self.x_range), ("y_range", self.y_range)):
            cells = (hi - lo) / self.resolution
            if abs(cells - round(cells)) > 1e-6:
                raise ConfigError(
                    f"grid.{name}: extent {hi - lo} m is not a whole number of "
                    f"{self.resolution} m cells"
                )

    @property
    def height(self) -> int:
        """H, cells along x."""
        return int(round((self.x_range[1] - self.x_range[0]) / self.resolution))

    @property
    def width(self) -> int:
        """W, cells along y."""
        return int(round((self.y_range[1] - self.y_range[0]) / self.resolution))

    @property
    def channels(self) -> int:
        """C = M height slices + intensity + density."""
        return self.height_slices + 2

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, H, W)``."""
        return (self.channels, self.height, self.width)


def bev_cell_of(xy: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The BEV cell under each point.

    ``xy``: ``[N, 2]`` (or ``[N, >=2]``; only the first two columns are read), metres, LiDAR
    frame. Returns ``(rows [N] int64, cols [N] int64, inside [N] bool)``: row ``i`` covers
    ``x in [x_min + i r, x_min + (i + 1) r)``, column ``j`` likewise along y. ``inside`` is
    the half-open range test on the coordinates themselves; rows and cols of points outside
    the grid are clipped into range (so they can still index an array) and mean nothing.
    """
    xy = np.asarray(xy)
    x = xy[:, 0].astype(np.float64)
    y = xy[:, 1].astype(np.float64)
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
    rows = _index(x, x0, grid.resolution, grid.height)
    cols = _index(y, y0, grid.resolution, grid.width)
    return rows, cols, inside


def _index(v: np.ndarray, lo: float, step: float, n: int) -> np.ndarray:
    """floor((v - lo) / step) clipped to [0, n - 1], as int64."""
    # The upper clip matters at the far edge, where v just below the bound can round up to n.
    return np.clip(np.floor((v - lo) / step), 0, n - 1).astype(np.int64)


def bev_cell_centres(rows: np.ndarray, cols: np.ndarray, grid: BevGrid) -> np.ndarray:
    """LiDAR-frame ``[N, 2]`` (x, y) of the centres of cells ``rows[N]``, ``cols[N]``, metres."""
    x = grid.x_range[0] + (np.asarray(rows, dtype=np.float64) + 0.5) * grid.resolution
    y = grid.y_range[0] + (np.asarray(cols, dtype=np.float64) + 0.5) * grid.resolution
    return np.stack([x, y], axis=-1)


def encode_bev(points: np.ndarray, grid: BevGrid) -> np.ndarray:
    """MV3D bird's-eye-view encoding of one scan (docs/conventions.md section 2).

    ``points``: ``[P, 4]`` (x, y, z in metres, LiDAR frame; reflectance). Returns float32
    ``[M + 2, H, W]``:

    - channels ``0..M-1``: the z range is cut into ``M`` equal slices of thickness
      ``t = (z_max - z_min) / M``; slice ``k`` holds, per cell, the height of its highest
      point above the slice floor divided by ``t``, so values lie in [0, 1]. A cell without
      points in that slice is 0 (as is a point lying exactly on the floor).
    - channel ``M``: reflectance of the cell's highest point over the whole z range (of the
      brightest one where several share the top height); 0 for an empty cell.
    - channel ``M + 1``: density ``min(1, log(N + 1) / log(64))`` with ``N`` points in the cell.

    Points outside ``[x_min, x_max) x [y_min, y_max) x [z_min, z_max)`` (or with NaN
    coordinates) are dropped. An empty cloud gives all zeros.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 4:
        raise ValueError(f"points must be [P, 4], got shape {points.shape}")
    m, h, w = grid.height_slices, grid.height, grid.width
    out = np.zeros((m + 2, h, w), dtype=np.float32)

    # Range tests in float64: float32 against a float32-rounded bound would move the edges.
    x, y, z = (points[:, i].astype(np.float64) for i in range(3))
    (x0, x1), (y0, y1), (z0, z1) = grid.x_range, grid.y_range, grid.z_range
    keep = np.flatnonzero((x >= x0) & (x < x1) & (y >= y0) & (y < y1) & (z >= z0) & (z < z1))
    if keep.size == 0:
        return out
    z = z[keep]
    cell = _index(x[keep], x0, grid.resolution, h) * w + _index(y[keep], y0, grid.resolution, w)
    refl = points[keep, 3].astype(np.float32)

    # ufunc.at has been a fast path since numpy 1.25 (a few tenths of a ms for 60k points),
    # quicker here than sorting by (cell, z), and it reads as the definition.
    slice_pos = (z - z0) / ((z1 - z0) / m)
    slice_k = np.minimum(np.floor(slice_pos), m - 1)
    frac = (slice_pos - slice_k).astype(np.float32)
    heights = out[:m].reshape(-1)  # a view: writes land in ``out``
    np.maximum.at(heights, slice_k.astype(np.int64) * (h * w) + cell, frac)

    top_z = np.full(h * w, -np.inf)
    np.maximum.at(top_z, cell, z)
    is_top = z == top_z[cell]
    np.maximum.at(out[m].reshape(-1), cell[is_top], refl[is_top])

    count = np.bincount(cell, minlength=h * w)
    occupied = np.flatnonzero(count)  # most of the paper grid is empty: skip its log
    out[m + 1].reshape(-1)[occupied] = np.minimum(1.0, np.log1p(count[occupied]) / np.log(64.0))
    return out
