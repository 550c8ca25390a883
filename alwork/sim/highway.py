"""Highway domain: a straight divided road along x with guard rails and sparse clutter.

The ego vehicle drives in one of the forward lanes (y = 0 is its position); lane 0 of each
direction is the one next to the median. Forward traffic heads along +x (yaw ~ 0),
oncoming traffic along -x (yaw ~ pi). Road offset and curvature are zero: the road
always runs along the x axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, ClassVar, Optional

import numpy as np

from alwork.errors import ConfigError
from alwork.sim.classes import VEHICLE_CLASSES, sample_material
from alwork.sim.layout import Placer
from alwork.sim.objects import (
    Motion,
    Scene,
    check_intervals,
    draw_class,
    ego_box,
    place_object,
)


def _default_mix() -> dict[str, float]:
    return {"Car": 0.76, "Van": 0.12, "Truck": 0.12}


@dataclass(frozen=True)
class HighwayConfig:
    """Highway scene statistics; lengths in metres, angles in degrees, ranges ``(lo, hi)``."""

    domain: ClassVar[str] = "highway"

    lanes_forward: int = 2
    lanes_oncoming: int = 2
    lane_width: float = 3.7
    median_width: float = 3.0
    shoulder_width: float = 2.5
    ego_lateral_jitter: float = 0.4
    # Vehicles: centres uniform in x within vehicle_x_range, a count per lane.
    vehicles_per_lane: tuple[int, int] = (1, 5)
    vehicle_x_range: tuple[float, float] = (3.0, 70.0)
    class_mix: dict[str, float] = field(default_factory=_default_mix)
    heading_jitter_deg: float = 2.0
    lane_offset_sigma: float = 0.3
    # Guard rails along both road edges and the median.
    rail_width: float = 0.3
    rail_height: float = 0.8
    rail_x_range: tuple[float, float] = (-20.0, 130.0)
    # Clutter off the road: poles and bushes beyond the rails.
    clutter_count: tuple[int, int] = (2, 8)
    clutter_x_range: tuple[float, float] = (0.0, 90.0)
    clutter_offset: tuple[float, float] = (1.0, 12.0)
    pole_fraction: float = 0.5
    pole_width: float = 0.25
    pole_height: tuple[float, float] = (3.0, 9.0)
    bush_size: tuple[float, float] = (1.0, 3.5)
    bush_height: tuple[float, float] = (0.6, 2.2)
    # Placement.
    min_gap: float = 0.3
    max_tries: int = 30
    ego_length: float = 4.5
    ego_width: float = 1.9
    ego_x_centre: float = -0.9

    def __post_init__(self) -> None:
        where = f"sim.{self.domain}"
        if self.lanes_forward < 1 or self.lanes_oncoming < 0:
            raise ConfigError(f"{where}: need lanes_forward >= 1 and lanes_oncoming >= 0")
        unknown = sorted(set(self.class_mix) - set(VEHICLE_CLASSES))
        if unknown or not self.class_mix or min(self.class_mix.values()) < 0:
            raise ConfigError(
                f"{where}.class_mix: weights must be non-negative for {', '.join(VEHICLE_CLASSES)}"
            )
        if sum(self.class_mix.values()) <= 0:
            raise ConfigError(f"{where}.class_mix: weights sum to zero")
        check_intervals(self, where)


def _add_rails(placer: Placer, cfg: HighwayConfig, ys: list[float], ground_z: float,
               rng: np.random.Generator, right_gap: Optional[tuple[float, float]] = None) -> None:
    """Rails along x at each y; the first (the right edge) is open over ``right_gap``."""
    x0, x1 = cfg.rail_x_range
    for k, y in enumerate(ys):
        spans = [(x0, x1)]
        if k == 0 and right_gap is not None:
            spans = [(a, b) for a, b in ((x0, right_gap[0]), (right_gap[1], x1)) if b > a]
        material = sample_material("Rail", rng)  # one draw per rail, open or not
        for a, b in spans:
            box = np.array([(a + b) / 2, y, ground_z + cfg.rail_height / 2, b - a,
                            cfg.rail_width, cfg.rail_height, 0.0])
            placer.try_add("Rail", box, material)


def _add_clutter(placer: Placer, cfg: HighwayConfig, right_rail: float, left_rail: float,
                 ground_z: float, rng: np.random.Generator) -> None:
    for _ in range(int(rng.integers(cfg.clutter_count[0], cfg.clutter_count[1] + 1))):
        is_pole = rng.random() < cfg.pole_fraction
        if is_pole:
            name, l, w = "Pole", cfg.pole_width, cfg.pole_width
            h = rng.uniform(*cfg.pole_height)
        else:
            name = "Bush"
            l, w = rng.uniform(*cfg.bush_size, size=2)
            h = rng.uniform(*cfg.bush_height)
        side = 1.0 if rng.random() < 0.5 else -1.0
        edge = left_rail if side > 0 else right_rail
        y = edge + side * (rng.uniform(*cfg.clutter_offset) + w / 2)
        x = rng.uniform(*cfg.clutter_x_range)
        yaw = rng.uniform(-np.pi, np.pi)
        placer.try_add(name, np.array([x, y, ground_z + h / 2, l, w, h, yaw]),
                       sample_material(name, rng))


@dataclass(frozen=True)
class Section:
    """Cross-section of a highway: lane centres (y, m) and the road edges."""

    forward: list[float]  # lane centres heading +x, from the median outwards (-y)
    oncoming: list[float]  # lane centres heading -x
    right_edge: float  # y of the outer edge of the right shoulder
    left_edge: float


@dataclass(frozen=True)
class Ramp:
    """An on-ramp joining from the right: boxes kept free of clutter ``corridor`` [K, 7],
    the x interval ``rail_gap`` where the right rail is open, extra ``rails`` [R, 7] and
    the lane polyline ``path`` [M, 2] (world x, y in metres) its vehicles follow."""

    corridor: np.ndarray
    rail_gap: tuple[float, float]
    rails: np.ndarray
    path: np.ndarray


@dataclass
class HighwayLayout:
    """A highway world being built: the placer, its lanes ``(y, heading)`` and the ramp."""

    placer: Placer
    section: Section
    lanes: list[tuple[float, float]]
    ramp: Optional[Ramp] = None


def _section(cfg: HighwayConfig, rng: np.random.Generator) -> Section:
    lw = cfg.lane_width
    ego_lane = int(rng.integers(cfg.lanes_forward))
    ego_offset = rng.uniform(-cfg.ego_lateral_jitter, cfg.ego_lateral_jitter)
    # Lane centres (y): forward lanes step right (-y) away from the median.
    forward = [(ego_lane - k) * lw - ego_offset for k in range(cfg.lanes_forward)]
    median_left = forward[0] + lw / 2 + cfg.median_width
    oncoming = [median_left + (j + 0.5) * lw for j in range(cfg.lanes_oncoming)]
    right_edge = forward[-1] - lw / 2 - cfg.shoulder_width
    left_edge = (oncoming[-1] + lw / 2 if oncoming else median_left) + cfg.shoulder_width
    return Section(forward, oncoming, right_edge, left_edge)


def highway_layout(cfg: HighwayConfig, rng: np.random.Generator, ground_z: float,
                   ramp: Optional[Callable[[Section], Ramp]] = None) -> HighwayLayout:
    """The highway scene as a layout; ``ramp(section)`` adds an on-ramp. Without one it
    draws exactly what :func:`sample_highway` draws (same generator calls, same order)."""
    sec = _section(cfg, rng)
    lw = cfg.lane_width
    median_right = sec.forward[0] + lw / 2
    median_left = median_right + cfg.median_width
    on_ramp = ramp(sec) if ramp is not None else None
    keep_out = ego_box(cfg.ego_length, cfg.ego_width, cfg.ego_x_centre)[None]
    if on_ramp is not None:
        keep_out = np.concatenate([keep_out, on_ramp.corridor])
    placer = Placer(cfg.min_gap, keep_out=keep_out)
    right_rail = sec.right_edge - cfg.rail_width / 2
    left_rail = sec.left_edge + cfg.rail_width / 2
    rails = [right_rail, left_rail]
    if cfg.median_width > cfg.rail_width and sec.oncoming:
        rails.append((median_right + median_left) / 2)
    _add_rails(placer, cfg, rails, ground_z, rng,
               on_ramp.rail_gap if on_ramp is not None else None)
    if on_ramp is not None:
        for box in on_ramp.rails:
            placer.try_add("Rail", box, sample_material("Rail", rng))

    jitter = np.deg2rad(cfg.heading_jitter_deg)
    lanes = [(y, 0.0) for y in sec.forward] + [(y, np.pi) for y in sec.oncoming]
    for lane, (lane_y, heading) in enumerate(lanes):
        count = int(rng.integers(cfg.vehicles_per_lane[0], cfg.vehicles_per_lane[1] + 1))
        for _ in range(count):
            def propose(lwh, lane_y=lane_y, heading=heading):
                x = rng.uniform(*cfg.vehicle_x_range)
                y = lane_y + rng.normal(0.0, cfg.lane_offset_sigma)
                return x, y, heading + rng.normal(0.0, jitter)

            place_object(placer, draw_class(cfg.class_mix, rng), rng, propose, ground_z,
                         cfg.max_tries, Motion("vehicle", lane))

    _add_clutter(placer, cfg, right_rail - cfg.rail_width / 2, left_rail + cfg.rail_width / 2,
                 ground_z, rng)
    return HighwayLayout(placer, sec, lanes, on_ramp)


def sample_highway(cfg: HighwayConfig, rng: np.random.Generator, ground_z: float) -> Scene:
    """One highway scene; ``ground_z`` is the ground height in the sensor frame (m)."""
    return Scene.from_placer(highway_layout(cfg, rng, ground_z).placer, ground_z)
