"""Bird's-eye-view encoding of a LiDAR scan (MV3D, paper Sec. III-A; DESIGN.md section 2).

Tensor layout ``[C, H, W]`` with ``C = M + 2``: ``M`` height slices, one intensity map,
one density map. Rows run along x ascending, columns along y ascending.
"""

from __future__ import annotations

from dataclasses import dataclass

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
