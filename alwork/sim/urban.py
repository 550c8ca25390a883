"""Urban domain: a main street along x, a cross street at a random x, buildings, parked
cars, moving traffic, poles, pedestrians and cyclists.

Cross-section of the main street, from the road centre line outwards on each side:
driving lanes, a parking strip, the curb, a sidewalk, then the building line. The ego
vehicle drives in a right-hand (forward, -y side) lane at y = 0. Driving is on the right:
forward traffic heads +x, oncoming -x; on the cross street traffic heading +y uses the
lanes at x below the street centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Optional

import numpy as np

from alwork.errors import ConfigError
from alwork.sim.classes import VEHICLE_CLASSES, sample_material, sample_size
from alwork.sim.layout import Placer
from alwork.sim.objects import (
    Motion,
    Scene,
    box_on_ground,
    check_intervals,
    draw_class,
    ego_box,
    place_object,
)


def _moving_mix() -> dict[str, float]:
    return {"Car": 0.78, "Van": 0.14, "Truck": 0.08}


def _parked_mix() -> dict[str, float]:
    return {"Car": 0.86, "Van": 0.12, "Truck": 0.02}


def _parking_styles() -> dict[str, float]:
    return {"parallel": 0.7, "perpendicular": 0.15, "angled": 0.15}


@dataclass(frozen=True)
class UrbanConfig:
    """Urban scene statistics; lengths in metres, angles in degrees, ranges ``(lo, hi)``."""

    domain: ClassVar[str] = "urban"

    lanes_per_direction: int = 1
    lane_width: float = 3.3
    parking_width: float = 2.3
    sidewalk_width: float = 3.5
    ego_lateral_jitter: float = 0.3
    # Cross street: its centre line x, drawn uniformly.
    cross_street_x: tuple[float, float] = (15.0, 45.0)
    # Buildings (class 'Wall') line both streets.
    building_x_range: tuple[float, float] = (-15.0, 100.0)
    building_length: tuple[float, float] = (8.0, 30.0)
    building_gap: tuple[float, float] = (0.0, 8.0)
    building_depth: tuple[float, float] = (6.0, 15.0)
    building_height: tuple[float, float] = (4.0, 18.0)
    building_setback: tuple[float, float] = (0.0, 2.0)
    cross_building_extent: float = 60.0
    # Poles along the curbs.
    pole_spacing: tuple[float, float] = (12.0, 30.0)
    pole_curb_offset: float = 0.5
    pole_width: float = 0.25
    pole_height: tuple[float, float] = (4.0, 9.0)
    # Parked cars in the parking strips.
    parked_x_range: tuple[float, float] = (-5.0, 80.0)
    parked_fill: float = 0.7
    parked_gap: tuple[float, float] = (0.4, 1.8)
    parked_mix: dict[str, float] = field(default_factory=_parked_mix)
    parking_styles: dict[str, float] = field(default_factory=_parking_styles)
    angled_deg: float = 45.0
    parked_heading_jitter_deg: float = 4.0
    parked_flip_fraction: float = 0.15
    curb_gap: float = 0.2
    corner_clearance: float = 4.0
    # Moving traffic.
    moving_per_lane: tuple[int, int] = (0, 3)
    moving_x_range: tuple[float, float] = (4.0, 70.0)
    cross_y_range: tuple[float, float] = (-40.0, 40.0)
    class_mix: dict[str, float] = field(default_factory=_moving_mix)
    heading_jitter_deg: float = 3.0
    lane_offset_sigma: float = 0.25
    # Vulnerable road users on the sidewalks.
    pedestrians: tuple[int, int] = (3, 12)
    cyclists: tuple[int, int] = (1, 4)
    vru_x_range: tuple[float, float] = (2.0, 60.0)
    crossing_fraction: float = 0.2
    cyclist_heading_jitter_deg: float = 10.0
    # Placement.
    min_gap: float = 0.2
    max_tries: int = 20
    ego_length: float = 4.5
    ego_width: float = 1.9
    ego_x_centre: float = -0.9

    def __post_init__(self) -> None:
        where = f"sim.{self.domain}"
        check_intervals(self, where)
        if self.lanes_per_direction < 1:
            raise ConfigError(f"{where}.lanes_per_direction: must be at least 1")
        for name in ("class_mix", "parked_mix"):
            mix = getattr(self, name)
            if set(mix) - set(VEHICLE_CLASSES) or not mix or min(mix.values()) < 0 \
                    or sum(mix.values()) <= 0:
                raise ConfigError(
                    f"{where}.{name}: non-negative weights for {', '.join(VEHICLE_CLASSES)}"
                )
        styles = set(_parking_styles())
        if set(self.parking_styles) - styles or sum(self.parking_styles.values()) <= 0:
            raise ConfigError(f"{where}.parking_styles: weights for {', '.join(sorted(styles))}")
        if not 0.0 <= self.parked_fill <= 1.0:
            raise ConfigError(f"{where}.parked_fill: must be in [0, 1]")


@dataclass(frozen=True)
class Street:
    """Cross-section of the main street (y of each boundary) and the cross street."""

    forward: list[float]  # lane centres heading +x
    oncoming: list[float]  # lane centres heading -x
    curb: tuple[float, float]  # (right, left): parking strip meets sidewalk
    building_line: tuple[float, float]  # (right, left), before setback
    cross_x: float
    cross_half: float  # half width of the cross street's driving lanes


def _street(cfg: UrbanConfig, rng: np.random.Generator) -> Street:
    lw, n = cfg.lane_width, cfg.lanes_per_direction
    ego_lane = int(rng.integers(n))
    offset = rng.uniform(-cfg.ego_lateral_jitter, cfg.ego_lateral_jitter)
    forward = [(ego_lane - k) * lw - offset for k in range(n)]
    centre = forward[0] + lw / 2
    oncoming = [centre + (j + 0.5) * lw for j in range(n)]
    right_curb = centre - n * lw - cfg.parking_width
    left_curb = centre + n * lw + cfg.parking_width
    return Street(
        forward=forward,
        oncoming=oncoming,
        curb=(right_curb, left_curb),
        building_line=(right_curb - cfg.sidewalk_width, left_curb + cfg.sidewalk_width),
        cross_x=rng.uniform(*cfg.cross_street_x),
        cross_half=n * lw,
    )


def _wall(placer: Placer, x0: float, x1: float, y0: float, y1: float, height: float,
          ground_z: float, rng: np.random.Generator) -> None:
    box = np.array([(x0 + x1) / 2, (y0 + y1) / 2, ground_z + height / 2, x1 - x0, y1 - y0,
                    height, 0.0])
    placer.try_add("Wall", box, sample_material("Wall", rng))


def _add_buildings(placer: Placer, cfg: UrbanConfig, st: Street, ground_z: float,
                   rng: np.random.Generator) -> None:
    # Along the main street, leaving the cross street (with its sidewalks) open.
    corridor = st.cross_half + cfg.parking_width + cfg.sidewalk_width
    gap_lo, gap_hi = st.cross_x - corridor, st.cross_x + corridor
    for side in (-1.0, 1.0):
        line = st.building_line[0] if side < 0 else st.building_line[1]
        x = cfg.building_x_range[0]
        while x < cfg.building_x_range[1]:
            x_end = x + rng.uniform(*cfg.building_length)
            if x < gap_hi and x_end > gap_lo:
                if x >= gap_lo:  # block starts inside the corridor: jump past it
                    x = gap_hi
                    continue
                x_end = gap_lo
            near = line + side * rng.uniform(*cfg.building_setback)
            far = near + side * rng.uniform(*cfg.building_depth)
            _wall(placer, x, x_end, min(near, far), max(near, far),
                  rng.uniform(*cfg.building_height), ground_z, rng)
            x = x_end + rng.uniform(*cfg.building_gap)
    # Along the cross street, beyond the deepest main-street building.
    for side_y in (-1.0, 1.0):
        line = st.building_line[0] if side_y < 0 else st.building_line[1]
        start = line + side_y * (cfg.building_setback[1] + cfg.building_depth[1])
        for side_x in (-1.0, 1.0):
            near_x = st.cross_x + side_x * (corridor + rng.uniform(*cfg.building_setback))
            far_x = near_x + side_x * rng.uniform(*cfg.building_depth)
            y = abs(start)
            while y < cfg.cross_building_extent:
                y_end = y + rng.uniform(*cfg.building_length)
                ys = sorted((side_y * y, side_y * y_end))
                _wall(placer, min(near_x, far_x), max(near_x, far_x), ys[0], ys[1],
                      rng.uniform(*cfg.building_height), ground_z, rng)
                y = y_end + rng.uniform(*cfg.building_gap)


def _add_poles(placer: Placer, cfg: UrbanConfig, st: Street, ground_z: float,
               rng: np.random.Generator) -> None:
    for side, curb in ((-1.0, st.curb[0]), (1.0, st.curb[1])):
        x = cfg.parked_x_range[0] + rng.uniform(0.0, cfg.pole_spacing[1])
        while x < cfg.parked_x_range[1]:
            h = rng.uniform(*cfg.pole_height)
            box = np.array([x, curb + side * cfg.pole_curb_offset, ground_z + h / 2,
                            cfg.pole_width, cfg.pole_width, h, 0.0])
            placer.try_add("Pole", box, sample_material("Pole", rng))
            x += rng.uniform(*cfg.pole_spacing)


def _parked_pose(cfg: UrbanConfig, style: str, side: float, rng: np.random.Generator,
                 lwh: np.ndarray) -> tuple[float, float, float]:
    """Heading and footprint of a parked car: (yaw, extent along x, extent across)."""
    l, w = float(lwh[0]), float(lwh[1])
    jitter = rng.normal(0.0, np.deg2rad(cfg.parked_heading_jitter_deg))
    if style == "parallel":
        # Cars face the traffic direction of their side, a few the other way.
        yaw = 0.0 if side < 0 else np.pi
        if rng.random() < cfg.parked_flip_fraction:
            yaw += np.pi
        return yaw + jitter, l, w
    if style == "perpendicular":
        yaw = np.pi / 2 if rng.random() < 0.5 else -np.pi / 2
        return yaw + jitter, w, l
    a = np.deg2rad(cfg.angled_deg)
    yaw = (a if rng.random() < 0.5 else np.pi - a) * (1.0 if rng.random() < 0.5 else -1.0)
    return yaw + jitter, l * np.cos(a) + w * np.sin(a), l * np.sin(a) + w * np.cos(a)


def _add_parked(placer: Placer, cfg: UrbanConfig, st: Street, ground_z: float,
                rng: np.random.Generator) -> None:
    styles = sorted(cfg.parking_styles)
    weights = np.array([cfg.parking_styles[s] for s in styles])
    keep_clear = st.cross_half + cfg.parking_width + cfg.corner_clearance
    for side, curb in ((-1.0, st.curb[0]), (1.0, st.curb[1])):
        inward = -side  # from the curb towards the road centre
        x = cfg.parked_x_range[0]
        while x < cfg.parked_x_range[1]:
            name = draw_class(cfg.parked_mix, rng)
            style = styles[int(rng.choice(len(styles), p=weights / weights.sum()))]
            lwh = sample_size(name, rng)
            yaw, along, across = _parked_pose(cfg, style, side, rng, lwh)
            if across <= cfg.parking_width - cfg.curb_gap:
                y = curb + inward * (cfg.curb_gap + across / 2)
            else:  # too long for the strip: the bay is cut into the sidewalk
                y = curb + inward * (cfg.parking_width - across / 2)
            centre = x + along / 2
            if rng.random() < cfg.parked_fill and abs(centre - st.cross_x) > keep_clear + along / 2:
                placer.try_add(name, box_on_ground(centre, y, lwh, yaw, ground_z),
                               sample_material(name, rng))
            # An empty slot is as long as the car that would have parked there.
            x += along + rng.uniform(*cfg.parked_gap)


Lane = tuple[float, float, str]
"""A straight lane of an urban layout: (centre across its axis (m), heading (rad), axis
``"x"`` for the main street or ``"y"`` for the cross street)."""


def street_lanes(cfg: UrbanConfig, st: Street) -> list[Lane]:
    """The lanes of both streets: main forward, main oncoming, cross +y, cross -y."""
    lw = cfg.lane_width
    lanes = [(y, 0.0, "x") for y in st.forward] + [(y, np.pi, "x") for y in st.oncoming]
    n = cfg.lanes_per_direction
    lanes += [(st.cross_x - (k + 0.5) * lw, np.pi / 2, "y") for k in range(n)]
    lanes += [(st.cross_x + (k + 0.5) * lw, -np.pi / 2, "y") for k in range(n)]
    return lanes


def _add_moving(placer: Placer, cfg: UrbanConfig, st: Street, ground_z: float,
                rng: np.random.Generator,
                cross_per_lane: Optional[tuple[int, int]] = None) -> None:
    """Vehicles in every lane; ``cross_per_lane`` overrides the count on the cross street."""
    jitter = np.deg2rad(cfg.heading_jitter_deg)
    for lane, (centre, heading, axis) in enumerate(street_lanes(cfg, st)):
        counts = cfg.moving_per_lane if axis == "x" or cross_per_lane is None else cross_per_lane
        for _ in range(int(rng.integers(counts[0], counts[1] + 1))):
            def propose(lwh, centre=centre, heading=heading, axis=axis):
                along = rng.uniform(*(cfg.moving_x_range if axis == "x" else cfg.cross_y_range))
                across = centre + rng.normal(0.0, cfg.lane_offset_sigma)
                yaw = heading + rng.normal(0.0, jitter)
                return (along, across, yaw) if axis == "x" else (across, along, yaw)

            place_object(placer, draw_class(cfg.class_mix, rng), rng, propose, ground_z,
                         cfg.max_tries, Motion("vehicle", lane))


def _add_vrus(placer: Placer, cfg: UrbanConfig, st: Street, ground_z: float,
              rng: np.random.Generator) -> None:
    """Pedestrians (any heading, some crossing) and cyclists (along the sidewalk)."""
    def on_sidewalk(lwh):
        side = int(rng.integers(2))  # 0 right, 1 left
        curb, line = st.curb[side], st.building_line[side]
        margin = max(lwh[0], lwh[1]) / 2 + 0.1
        lo, hi = sorted((curb, line))
        return rng.uniform(*cfg.vru_x_range), rng.uniform(lo + margin, hi - margin)

    def pedestrian(lwh):
        if rng.random() < cfg.crossing_fraction:  # on the crosswalk next to the junction
            x = st.cross_x + (1 if rng.random() < 0.5 else -1) * (st.cross_half + 1.5)
            y = rng.uniform(st.curb[0], st.curb[1])
            return x, y, (np.pi / 2 if rng.random() < 0.5 else -np.pi / 2) + rng.normal(0, 0.2)
        x, y = on_sidewalk(lwh)
        return x, y, rng.uniform(-np.pi, np.pi)

    def cyclist(lwh):
        x, y = on_sidewalk(lwh)
        heading = 0.0 if rng.random() < 0.5 else np.pi
        return x, y, heading + rng.normal(0.0, np.deg2rad(cfg.cyclist_heading_jitter_deg))

    for name, count, propose in (("Pedestrian", cfg.pedestrians, pedestrian),
                                 ("Cyclist", cfg.cyclists, cyclist)):
        for _ in range(int(rng.integers(count[0], count[1] + 1))):
            place_object(placer, name, rng, propose, ground_z, cfg.max_tries,
                         Motion(name.lower()))


@dataclass
class UrbanLayout:
    """An urban world being built: the placer (boxes, their tags), the street and its lanes.

    A drive keeps placing into ``placer`` (a scenario's extra objects) before it takes
    the scene with :meth:`Scene.from_placer`.
    """

    placer: Placer
    street: Street
    lanes: list[Lane]


def urban_layout(cfg: UrbanConfig, rng: np.random.Generator, ground_z: float,
                 cross_per_lane: Optional[tuple[int, int]] = None) -> UrbanLayout:
    """The urban scene as a layout; with the defaults it draws exactly what
    :func:`sample_urban` draws (same generator calls in the same order)."""
    st = _street(cfg, rng)
    placer = Placer(cfg.min_gap, keep_out=ego_box(cfg.ego_length, cfg.ego_width, cfg.ego_x_centre))
    _add_buildings(placer, cfg, st, ground_z, rng)
    _add_poles(placer, cfg, st, ground_z, rng)
    _add_parked(placer, cfg, st, ground_z, rng)
    _add_moving(placer, cfg, st, ground_z, rng, cross_per_lane)
    _add_vrus(placer, cfg, st, ground_z, rng)
    return UrbanLayout(placer, st, street_lanes(cfg, st))


def sample_urban(cfg: UrbanConfig, rng: np.random.Generator, ground_z: float) -> Scene:
    """One urban scene; ``ground_z`` is the ground height in the sensor frame (m)."""
    return Scene.from_placer(urban_layout(cfg, rng, ground_z).placer, ground_z)
