"""Scenario types of a drive and the config that mixes them (a TOML table ``[sim.drives]``).

Each scenario type is a frozen config dataclass: how its world differs from the domain's
base scene (``UrbanConfig`` / ``HighwayConfig``) and how fast things move in it. Lengths
in metres, speeds in metres per second, times in seconds, ranges ``(lo, hi)`` drawn
uniformly once per drive. ``density`` scales the base scene's traffic and pedestrian
counts (and the kerbside parking fill) per drive: real recordings range from an empty residential street at night to
rush hour, and that spread, not only the scenario type, is what makes some frames rare.

Urban: ``urban_street`` (today's urban scene), ``arterial`` (two or three lanes each way,
faster, little parking), ``intersection`` (the ego waits at a red light while cross
traffic passes), ``parking_lot`` (rows of perpendicular or angled bays, densely filled),
``queue`` (stop-and-go in packed lanes: heavy occlusion). Highway: ``highway`` (today's
highway) and ``on_ramp`` (a ramp merging from the right).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Union

import numpy as np

from alwork.config.load import check_range, from_dict
from alwork.errors import ConfigError
from alwork.seeding import numpy_rng
from alwork.sim.classes import VEHICLE_CLASSES
from alwork.sim.objects import check_intervals

SCENARIOS: dict[str, tuple[str, ...]] = {
    "urban": ("urban_street", "arterial", "intersection", "parking_lot", "queue"),
    "highway": ("highway", "on_ramp"),
}
"""Scenario types per domain; the first of each is the domain's i.i.d. scene."""


def _urban_shares() -> dict[str, float]:
    # Shares of drives, skewed the way urban recordings are (KITTI raw, nuScenes): most
    # recorded time is ordinary driving along streets (0.55) and wider arterials (0.25);
    # waiting at an intersection with cross traffic (0.10), a parking lot (0.05) and a
    # stop-and-go queue (0.05) are the rare, hard scenes. These are judged proportions,
    # not a measurement of any data set; configure them to match a target recording.
    return {"urban_street": 0.55, "arterial": 0.25, "intersection": 0.10,
            "parking_lot": 0.05, "queue": 0.05}


def _highway_shares() -> dict[str, float]:
    # Most highway time is cruising between junctions; a merging on-ramp is in view for
    # a small part of it.
    return {"highway": 0.85, "on_ramp": 0.15}


@dataclass(frozen=True)
class Traffic:
    """Motion shared by every scenario type (speeds m/s, lengths m, times s)."""

    ego_speed: tuple[float, float] = (5.0, 12.0)
    vehicle_speed: tuple[float, float] = (5.0, 13.0)
    density: tuple[float, float] = (0.3, 1.6)
    pedestrian_speed: tuple[float, float] = (0.7, 1.7)
    standing_fraction: float = 0.35
    cyclist_speed: tuple[float, float] = (2.5, 6.0)
    headway: float = 2.0  # kept free before a vehicle, plus time_gap * speed
    time_gap: float = 0.8

    def __post_init__(self) -> None:
        where = f"sim.drives.{self.name}"
        check_intervals(self, where)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            # Only merge_ahead (where the ramp meets the road) may lie behind the ego.
            if isinstance(value, tuple) and len(value) == 2 and f.name != "merge_ahead" \
                    and min(value) < 0:
                raise ConfigError(f"{where}.{f.name}: must be non-negative, got {list(value)}")
        check_range(where, self, "standing_fraction", 0.0, 1.0)
        check_range(where, self, "headway", 0.0)
        check_range(where, self, "time_gap", 0.0)
        self._check(where)

    @property
    def name(self) -> str:
        """The scenario type's name (``"urban_street"``, ...)."""
        return SCENARIO_NAMES.get(type(self), type(self).__name__)

    def _check(self, where: str) -> None:
        """Scenario-specific checks (subclasses)."""


@dataclass(frozen=True)
class Signalled(Traffic):
    """A street with a junction controlled by a fixed-time light (s)."""

    main_green: tuple[float, float] = (15.0, 40.0)
    cross_green: tuple[float, float] = (10.0, 25.0)
    all_red: float = 2.0

    def _check(self, where: str) -> None:
        check_range(where, self, "all_red", 0.0)
        if self.main_green[0] <= 0 or self.cross_green[0] <= 0:
            raise ConfigError(f"{where}: main_green and cross_green must be positive")


@dataclass(frozen=True)
class UrbanStreetScenario(Signalled):
    """Today's urban scene as a drive: the base ``UrbanConfig`` laid out along the route."""


@dataclass(frozen=True)
class ArterialScenario(Signalled):
    """A multi-lane arterial: more and faster lanes, little parking, fewer pedestrians."""

    ego_speed: tuple[float, float] = (9.0, 16.0)
    vehicle_speed: tuple[float, float] = (9.0, 17.0)
    density: tuple[float, float] = (0.7, 1.8)
    lanes_per_direction: tuple[int, int] = (2, 3)
    lane_width: float = 3.5
    parked_fill: float = 0.25
    pedestrian_density: float = 0.5  # times the base scene's pedestrians and cyclists
    building_setback: tuple[float, float] = (1.0, 6.0)
    main_green: tuple[float, float] = (30.0, 60.0)

    def _check(self, where: str) -> None:
        super()._check(where)
        _check_lanes(self.lanes_per_direction, where)
        check_range(where, self, "lane_width", 2.5, 5.0)
        check_range(where, self, "parked_fill", 0.0, 1.0)
        check_range(where, self, "pedestrian_density", 0.0)


@dataclass(frozen=True)
class IntersectionScenario(Signalled):
    """The ego approaches a junction on red; dense cross traffic passes, then it goes."""

    ego_speed: tuple[float, float] = (4.0, 10.0)
    vehicle_speed: tuple[float, float] = (4.0, 12.0)
    density: tuple[float, float] = (0.6, 1.6)
    lanes_per_direction: tuple[int, int] = (1, 2)
    junction_ahead: tuple[float, float] = (8.0, 30.0)  # ego to the stop line at the start
    cross_per_lane: tuple[int, int] = (2, 6)  # vehicles per cross-street lane at the start
    red_left: tuple[float, float] = (3.0, 15.0)  # main-street red remaining at the start
    crossing_fraction: float = 0.5
    cross_green: tuple[float, float] = (15.0, 30.0)

    def _check(self, where: str) -> None:
        super()._check(where)
        _check_lanes(self.lanes_per_direction, where)
        check_range(where, self, "crossing_fraction", 0.0, 1.0)


@dataclass(frozen=True)
class QueueScenario(Traffic):
    """Stop-and-go: forward lanes packed bumper to bumper, a wave of stops running back.

    Every forward vehicle (and the ego) wants ``ego_speed``'s peak times a wave in
    [0, 1] of period ``wave_period`` s that travels upstream ``wave_length`` m a period.
    """

    ego_speed: tuple[float, float] = (2.0, 6.0)
    density: tuple[float, float] = (0.5, 1.5)
    lanes_per_direction: tuple[int, int] = (1, 2)
    gap: tuple[float, float] = (0.8, 3.0)
    class_mix: dict[str, float] = field(
        default_factory=lambda: {"Car": 0.62, "Van": 0.22, "Truck": 0.16})
    wave_period: tuple[float, float] = (8.0, 20.0)
    wave_length: tuple[float, float] = (60.0, 150.0)
    headway: float = 1.0
    time_gap: float = 0.5

    def _check(self, where: str) -> None:
        _check_lanes(self.lanes_per_direction, where)
        _check_mix(self.class_mix, f"{where}.class_mix")
        if self.wave_period[0] <= 0 or self.wave_length[0] <= 0:
            raise ConfigError(f"{where}: wave_period and wave_length must be positive")


@dataclass(frozen=True)
class ParkingLotScenario(Traffic):
    """Rows of bays either side of aisles along the route; the ego creeps down an aisle.

    Rows pair back to back beyond the first (row, aisle, row row, aisle, ...); blocks of
    ``block_length`` metres are separated by cross aisles.
    """

    ego_speed: tuple[float, float] = (1.5, 4.0)
    vehicle_speed: tuple[float, float] = (1.5, 4.5)
    density: tuple[float, float] = (0.5, 1.5)
    aisle_width: float = 7.0
    bay_width: float = 2.6
    bay_depth: float = 5.4
    rows_per_side: tuple[int, int] = (1, 4)
    block_length: tuple[float, float] = (30.0, 60.0)
    cross_aisle: float = 7.0
    styles: dict[str, float] = field(
        default_factory=lambda: {"perpendicular": 0.65, "angled": 0.35})
    angled_deg: float = 60.0
    nose_in_fraction: float = 0.8
    fill: tuple[float, float] = (0.65, 0.97)
    parked_mix: dict[str, float] = field(default_factory=lambda: {"Car": 0.88, "Van": 0.12})
    parked_heading_jitter_deg: float = 3.0
    aisle_vehicles: tuple[float, float] = (0.0, 2.0)  # per 100 m of aisle lane
    pedestrians: tuple[float, float] = (4.0, 14.0)  # per 100 m of aisle
    pole_height: tuple[float, float] = (5.0, 9.0)
    wall_height: tuple[float, float] = (3.0, 12.0)
    wall_depth: tuple[float, float] = (6.0, 15.0)
    min_gap: float = 0.15
    max_tries: int = 10

    def _check(self, where: str) -> None:
        for name in ("aisle_width", "bay_width", "bay_depth", "cross_aisle"):
            check_range(where, self, name, 0.0, lo_open=True)
        if self.rows_per_side[0] < 0 or self.block_length[0] <= 0:
            raise ConfigError(f"{where}: rows_per_side >= 0 and block_length > 0 needed")
        styles = {"perpendicular", "angled"}
        if set(self.styles) - styles or min(self.styles.values(), default=-1) < 0 \
                or sum(self.styles.values()) <= 0:
            raise ConfigError(f"{where}.styles: non-negative weights for angled, perpendicular")
        check_range(where, self, "angled_deg", 10.0, 90.0)
        check_range(where, self, "nose_in_fraction", 0.0, 1.0)
        if not 0 <= self.fill[0] <= self.fill[1] <= 1:
            raise ConfigError(f"{where}.fill: must lie in [0, 1]")
        _check_mix(self.parked_mix, f"{where}.parked_mix")
        check_range(where, self, "max_tries", 1)


@dataclass(frozen=True)
class HighwayScenario(Traffic):
    """Today's highway scene as a drive.

    The base scene's 1-5 vehicles per lane in 67 m are a jam at highway speeds with a
    0.6 s time gap, so densities reach at most the base scene's (free flow or dense).
    """

    ego_speed: tuple[float, float] = (22.0, 32.0)
    vehicle_speed: tuple[float, float] = (22.0, 36.0)
    density: tuple[float, float] = (0.25, 1.0)
    time_gap: float = 0.6


@dataclass(frozen=True)
class OnRampScenario(Traffic):
    """A ramp from the right meets a widened shoulder (the acceleration lane) ``merge_ahead``
    metres ahead of the ego's start, runs ``accel_length`` beside the right lane and tapers
    into it over ``taper``; ramp vehicles arrive at ``ramp_rate`` per second."""

    ego_speed: tuple[float, float] = (22.0, 32.0)
    vehicle_speed: tuple[float, float] = (22.0, 36.0)
    density: tuple[float, float] = (0.25, 1.0)
    time_gap: float = 0.6
    merge_ahead: tuple[float, float] = (-20.0, 60.0)
    ramp_length: float = 70.0
    ramp_offset: float = 12.0
    accel_length: tuple[float, float] = (80.0, 160.0)
    taper: float = 50.0
    ramp_rate: tuple[float, float] = (0.15, 0.5)
    ramp_speed: tuple[float, float] = (14.0, 24.0)
    ramp_vehicles: tuple[int, int] = (1, 3)

    def _check(self, where: str) -> None:
        for name in ("ramp_length", "ramp_offset", "taper"):
            check_range(where, self, name, 0.0, lo_open=True)


ScenarioConfig = Union[UrbanStreetScenario, ArterialScenario, IntersectionScenario,
                       QueueScenario, ParkingLotScenario, HighwayScenario, OnRampScenario]

SCENARIO_NAMES: dict[type, str] = {
    UrbanStreetScenario: "urban_street", ArterialScenario: "arterial",
    IntersectionScenario: "intersection", ParkingLotScenario: "parking_lot",
    QueueScenario: "queue", HighwayScenario: "highway", OnRampScenario: "on_ramp",
}


def _check_lanes(lanes: tuple[int, int], where: str) -> None:
    if lanes[0] < 1:
        raise ConfigError(f"{where}.lanes_per_direction: must be at least 1, got {list(lanes)}")


def _check_mix(mix: dict[str, float], where: str) -> None:
    if set(mix) - set(VEHICLE_CLASSES) or not mix or min(mix.values()) < 0 \
            or sum(mix.values()) <= 0:
        raise ConfigError(f"{where}: non-negative weights for {', '.join(VEHICLE_CLASSES)}")


def check_shares(shares: dict[str, float], domain: str, where: str) -> None:
    """Refuse unknown scenario types, negative shares and shares summing to zero."""
    known = SCENARIOS[domain]
    for name, value in shares.items():
        if name not in known:
            raise ConfigError(f"{where}: unknown scenario type {name!r} for {domain} "
                              f"(known: {', '.join(known)})")
        if not np.isfinite(value) or value < 0:
            raise ConfigError(f"{where}.{name}: must be >= 0, got {value!r}")
    if sum(shares.values()) <= 0:
        raise ConfigError(f"{where}: shares sum to zero (give at least one positive share)")


@dataclass(frozen=True)
class DriveConfig:
    """Drives: how many frames, how often, which scenario types in which shares.

    ``label_x_range`` / ``label_y_range``: the box around the sensor (m, sensor frame)
    whose vehicles, pedestrians and cyclists a frame holds and labels, the extent of an
    i.i.d. urban scene's traffic, so counts per frame compare. ``world_behind`` /
    ``world_ahead``: how far the world reaches behind the ego's start and beyond its
    farthest planned position (m), so what overtakes or comes towards it already exists.
    ``max_step``: the longest motion step (s); a frame interval is cut into equal steps.
    ``warmup``: seconds the world moves before the first frame, so traffic settles from
    the samplers' placement (a snapshot's gaps are random; a flow's fit its speeds).
    """

    frames_per_drive: int = 20
    frame_interval: float = 0.5
    urban_shares: dict[str, float] = field(default_factory=_urban_shares)
    highway_shares: dict[str, float] = field(default_factory=_highway_shares)
    label_x_range: tuple[float, float] = (-10.0, 80.0)
    label_y_range: tuple[float, float] = (-40.0, 40.0)
    world_behind: float = 80.0
    world_ahead: float = 140.0
    max_step: float = 0.5
    warmup: float = 5.0
    urban_street: UrbanStreetScenario = field(default_factory=UrbanStreetScenario)
    arterial: ArterialScenario = field(default_factory=ArterialScenario)
    intersection: IntersectionScenario = field(default_factory=IntersectionScenario)
    parking_lot: ParkingLotScenario = field(default_factory=ParkingLotScenario)
    queue: QueueScenario = field(default_factory=QueueScenario)
    highway: HighwayScenario = field(default_factory=HighwayScenario)
    on_ramp: OnRampScenario = field(default_factory=OnRampScenario)

    def __post_init__(self) -> None:
        where = "sim.drives"
        check_range(where, self, "frames_per_drive", 1)
        check_range(where, self, "frame_interval", 0.0, lo_open=True)
        check_range(where, self, "max_step", 0.0, lo_open=True)
        check_range(where, self, "world_behind", 0.0)
        check_range(where, self, "world_ahead", 0.0)
        check_range(where, self, "warmup", 0.0)
        check_shares(self.urban_shares, "urban", f"{where}.urban_shares")
        check_shares(self.highway_shares, "highway", f"{where}.highway_shares")
        check_intervals(self, where)

    def shares(self, domain: str) -> dict[str, float]:
        """The scenario shares of ``domain``, normalised to sum to one, in type order."""
        raw = self.urban_shares if domain == "urban" else self.highway_shares
        total = sum(raw.values())
        return {name: raw.get(name, 0.0) / total for name in SCENARIOS[domain]}

    def scenario(self, name: str) -> ScenarioConfig:
        """The config of scenario type ``name``."""
        return getattr(self, name)


def drive_config(overrides: dict[str, Any] | None = None) -> DriveConfig:
    """A :class:`DriveConfig` from a TOML-like table; unknown keys raise ConfigError."""
    return from_dict(DriveConfig, dict(overrides or {}), where="sim.drives")


def sample_scenario(cfg: DriveConfig, domain: str, seed: int, drive: int) -> str:
    """The scenario type of drive ``drive``: drawn by the shares from its own stream, so
    it does not depend on how many drives come before or what they drew."""
    if domain not in SCENARIOS:
        raise ConfigError(f"sim.domain: unknown domain {domain!r} (known: {', '.join(SCENARIOS)})")
    shares = cfg.shares(domain)
    names = list(shares)
    u = numpy_rng(seed, "drive", domain, drive, "scenario").random()
    k = int(np.searchsorted(np.cumsum([shares[n] for n in names]), u, side="right"))
    return names[min(k, len(names) - 1)]
