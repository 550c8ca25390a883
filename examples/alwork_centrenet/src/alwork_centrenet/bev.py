"""The example's own bird's-eye view: a coarse grid, three channels, centre heatmaps.

The grid covers x in [0, range_m) and y in [-range_m / 2, range_m / 2) (LiDAR frame,
metres) in square cells of ``resolution`` metres: ``[3, H, W]`` with H rows along x and W
columns along y. Channels: occupancy (any point above the ground), the highest point's
height above the ground over 3 m (clipped to [0, 1]), and log point density.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GROUND_Z = -1.73  # metres: the sensor's mount height above a flat ground


@dataclass(frozen=True)
class Grid:
    range_m: float = 40.0
    resolution: float = 0.5

    @property
    def shape(self) -> tuple[int, int]:
        n = int(round(self.range_m / self.resolution))
        return n, n

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(row, col, inside)`` of ``[N, 2]`` points (metres)."""
        h, w = self.shape
        row = np.floor(xy[:, 0] / self.resolution).astype(np.int64)
        col = np.floor((xy[:, 1] + self.range_m / 2) / self.resolution).astype(np.int64)
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        return row, col, inside

    def centre_of(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """``[N, 2]`` metres of cell centres."""
        x = (row + 0.5) * self.resolution
        y = (col + 0.5) * self.resolution - self.range_m / 2
        return np.stack([x, y], axis=-1)


def encode(points: np.ndarray, grid: Grid) -> np.ndarray:
    """``[3, H, W]`` float32 from a ``[P, 4]`` scan."""
    h, w = grid.shape
    out = np.zeros((3, h, w), dtype=np.float32)
    above = points[points[:, 2] > GROUND_Z + 0.2]
    row, col, inside = grid.cell_of(above[:, :2])
    row, col, z = row[inside], col[inside], above[inside, 2] - GROUND_Z
    out[0, row, col] = 1.0
    np.maximum.at(out[1], (row, col), np.clip(z / 3.0, 0.0, 1.0).astype(np.float32))
    np.add.at(out[2], (row, col), 1.0)
    out[2] = np.log1p(out[2]) / np.log(64.0)
    return out


def heatmap(centres: np.ndarray, grid: Grid, sigma_cells: float = 1.0) -> np.ndarray:
    """``[H, W]`` target: a Gaussian of ``sigma_cells`` at each ``[K, 2]`` centre (max)."""
    h, w = grid.shape
    rows, cols = np.mgrid[0:h, 0:w]
    out = np.zeros((h, w), dtype=np.float32)
    row, col, inside = grid.cell_of(centres)
    for r, c in zip(row[inside], col[inside]):
        g = np.exp(-((rows - r) ** 2 + (cols - c) ** 2) / (2 * sigma_cells**2))
        np.maximum(out, g.astype(np.float32), out=out)
    return out
