"""Parking lot: rows of perpendicular or angled bays either side of aisles along x.

World frame: x along the route, y to the left (m). The ego drives in the right-hand lane
of the first aisle, at y = 0 (that aisle's centre is at ``aisle_width / 4``). Away from
it on each side: a row of bays, then alternately an aisle and two rows back to back.
Blocks of bays along x are separated by cross aisles, with a light pole at each row's
block end; buildings close the lot beyond the last rows. Parked cars stand in their bays
nose in or nose out; a few vehicles drive along the aisles and pedestrians walk in them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from alwork.sim.classes import sample_material
from alwork.sim.layout import Placer
from alwork.sim.objects import Motion, draw_class, ego_box, place_object
from alwork.sim.scenarios import ParkingLotScenario
from alwork.sim.urban import _wall


@dataclass
class ParkingLayout:
    """A parking lot being built: the placer and its aisle lanes ``(y, heading)``."""

    placer: Placer
    lanes: list[tuple[float, float]]


@dataclass(frozen=True)
class _Row:
    near: float  # y of the edge nearer the ego's aisle
    far: float  # y of the edge farther from it
    entry: float  # +1 / -1: the y direction a car drives in to enter a bay


def _rows(cfg: ParkingLotScenario, rng: np.random.Generator) -> tuple[list[_Row], list[float],
                                                                       tuple[float, float]]:
    """Rows of bays, aisle centres (y) and the lot's outer edges (y right, y left)."""
    a, d = cfg.aisle_width, cfg.bay_depth
    centre = a / 4
    rows, aisles, edges = [], [centre], []
    for side in (-1.0, 1.0):
        edge = centre + side * a / 2
        for r in range(int(rng.integers(cfg.rows_per_side[0], cfg.rows_per_side[1] + 1))):
            if r % 2 == 1:  # an aisle before rows 1, 3, ...: they are entered from it
                aisles.append(edge + side * a / 2)
                edge += side * a
            entry = side if r == 0 or r % 2 == 1 else -side
            rows.append(_Row(edge, edge + side * d, entry))
            edge += side * d
        edges.append(edge)
    return rows, sorted(aisles), (edges[0], edges[1])


def _bay_pose(cfg: ParkingLotScenario, row: _Row, style: str, lean: float,
              rng: np.random.Generator) -> float:
    """A parked car's yaw (rad) in a bay of ``row``: facing into the bay (nose in) or out."""
    inward = row.entry if rng.random() < cfg.nose_in_fraction else -row.entry
    jitter = rng.normal(0.0, np.deg2rad(cfg.parked_heading_jitter_deg))
    if style == "perpendicular":
        return inward * np.pi / 2 + jitter
    a = np.deg2rad(cfg.angled_deg)
    # Angled bays lean the same way along a row: the direction of the aisle's traffic.
    return float(np.arctan2(inward * np.sin(a), lean * np.cos(a))) + jitter


def _add_bays(placer: Placer, cfg: ParkingLotScenario, rows: list[_Row],
              x_range: tuple[float, float], fill: float, ground_z: float,
              rng: np.random.Generator) -> None:
    styles = sorted(cfg.styles)
    weights = np.array([cfg.styles[s] for s in styles], dtype=np.float64)
    for row in rows:
        style = styles[int(rng.choice(len(styles), p=weights / weights.sum()))]
        lean = 1.0 if rng.random() < 0.5 else -1.0
        pitch = cfg.bay_width if style == "perpendicular" else \
            cfg.bay_width / np.sin(np.deg2rad(cfg.angled_deg))
        y = (row.near + row.far) / 2
        x = x_range[0]
        while x < x_range[1]:
            block = rng.uniform(*cfg.block_length)
            h = rng.uniform(*cfg.pole_height)
            pole = np.array([x + 0.5, y, ground_z + h / 2, 0.3, 0.3, h, 0.0])
            placer.try_add("Pole", pole, sample_material("Pole", rng))
            for k in range(int(block // pitch)):
                if rng.random() >= fill:
                    continue
                bay_x = x + 1.0 + (k + 0.5) * pitch

                def propose(lwh, bay_x=bay_x, row=row, style=style, lean=lean, y=y):
                    yaw = _bay_pose(cfg, row, style, lean, rng)
                    return bay_x + rng.normal(0.0, 0.1), y + rng.normal(0.0, 0.15), yaw

                place_object(placer, draw_class(cfg.parked_mix, rng), rng, propose, ground_z,
                             cfg.max_tries)
            x += 1.0 + block + cfg.cross_aisle


def _add_walls(placer: Placer, cfg: ParkingLotScenario, edges: tuple[float, float],
               x_range: tuple[float, float], ground_z: float, rng: np.random.Generator) -> None:
    """Buildings closing the lot, 2 m beyond its outer rows."""
    for side, edge in ((-1.0, edges[0]), (1.0, edges[1])):
        x = x_range[0]
        while x < x_range[1]:
            x_end = x + rng.uniform(8.0, 30.0)
            near = edge + side * 2.0
            far = near + side * rng.uniform(*cfg.wall_depth)
            _wall(placer, x, x_end, min(near, far), max(near, far),
                  rng.uniform(*cfg.wall_height), ground_z, rng)
            x = x_end + rng.uniform(0.0, 8.0)


def _add_traffic(placer: Placer, cfg: ParkingLotScenario, aisles: list[float],
                 x_range: tuple[float, float], density: float, ground_z: float,
                 rng: np.random.Generator) -> list[tuple[float, float]]:
    """Vehicles in the aisles' lanes (right-hand traffic) and pedestrians walking in them."""
    a = cfg.aisle_width
    length = x_range[1] - x_range[0]
    lanes = []
    for centre in aisles:
        lanes += [(centre - a / 4, 0.0), (centre + a / 4, np.pi)]
    for lane, (lane_y, heading) in enumerate(lanes):
        count = int(round(rng.uniform(*cfg.aisle_vehicles) * length / 100.0 * density))
        for _ in range(count):
            def propose(lwh, lane_y=lane_y, heading=heading):
                return (rng.uniform(*x_range), lane_y + rng.normal(0.0, 0.2),
                        heading + rng.normal(0.0, 0.03))

            place_object(placer, "Car", rng, propose, ground_z, cfg.max_tries,
                         Motion("vehicle", lane))
    for centre in aisles:
        count = int(round(rng.uniform(*cfg.pedestrians) * length / 100.0 * density))
        for _ in range(count):
            def walker(lwh, centre=centre):
                heading = 0.0 if rng.random() < 0.5 else np.pi
                return (rng.uniform(*x_range), centre + rng.uniform(-a / 2 + 0.5, a / 2 - 0.5),
                        heading + rng.normal(0.0, 0.3))

            place_object(placer, "Pedestrian", rng, walker, ground_z, cfg.max_tries,
                         Motion("pedestrian"))
    return lanes


def parking_layout(cfg: ParkingLotScenario, rng: np.random.Generator, ground_z: float,
                   x_range: tuple[float, float], density: float,
                   ego: tuple[float, float, float] = (4.5, 1.9, -0.9)) -> ParkingLayout:
    """A parking lot over ``x_range`` (m); ``density`` scales its traffic and pedestrians;
    ``ego`` is the ego's (length, width, x of its centre) kept free at the origin."""
    placer = Placer(cfg.min_gap, keep_out=ego_box(*ego))
    rows, aisles, edges = _rows(cfg, rng)
    _add_bays(placer, cfg, rows, x_range, rng.uniform(*cfg.fill), ground_z, rng)
    _add_walls(placer, cfg, edges, x_range, ground_z, rng)
    lanes = _add_traffic(placer, cfg, aisles, x_range, density, ground_z, rng)
    return ParkingLayout(placer, lanes)
