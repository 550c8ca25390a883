"""The world of one drive: a scenario's layout stretched along the route, set in motion.

The scene samplers (``urban_layout``, ``highway_layout``, ``parking_layout``) lay out the
static world once, over the whole route: from ``world_behind`` metres behind the ego's
start to ``world_ahead`` metres beyond its farthest planned position. Their ranges along
x are stretched to that length and their counts scaled with it, so densities per metre
stay the base scene's (times the drive's ``density``, which also scales the kerbside
parking fill, capped at full). Each object a sampler tagged as
moving is put on a :class:`~alwork.sim.traffic.Path`: vehicles on their lane, pedestrians
and cyclists along their sidewalk (or across the street, for those on a crosswalk).
Spawners at the lanes' starts keep the flow up as vehicles leave.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

from alwork.sim.classes import LABELED_CLASSES, MATERIAL_ID, sample_material, sample_size
from alwork.sim.highway import HighwayConfig, Ramp, Section, highway_layout
from alwork.sim.layout import Placer
from alwork.sim.objects import Motion, draw_class, place_object
from alwork.sim.parking import parking_layout
from alwork.sim.scenarios import (
    ArterialScenario,
    DriveConfig,
    IntersectionScenario,
    OnRampScenario,
    QueueScenario,
    Signalled,
    Traffic,
)
from alwork.sim.traffic import (
    CYCLIST,
    aligned,
    EGO,
    PEDESTRIAN,
    STATIC,
    VEHICLE,
    Path,
    Signal,
    Spawner,
    World,
    straight,
)
from alwork.sim.urban import UrbanConfig, UrbanLayout, urban_layout

_VRU_HEADWAY = 0.3  # metres a pedestrian or cyclist keeps free in front
_LANE_SPREAD = 1.5  # m/s: a vehicle's desired speed around its lane's
_KINDS = {"vehicle": VEHICLE, "pedestrian": PEDESTRIAN, "cyclist": CYCLIST}


@dataclass
class DriveWorld:
    """A drive's world, its scenario type and where the ego is (index into the world)."""

    world: World
    scenario: str
    ego: int
    ego_x_centre: float  # x of the ego's box centre relative to the sensor (m)

    def ego_x(self) -> float:
        """The sensor's x in the world frame (m); it stays at y = 0, heading +x."""
        return float(self.world.boxes[self.ego][0] - self.ego_x_centre)


def _span(r: tuple[float, float]) -> float:
    return r[1] - r[0]


def _scale(count: tuple[int, int], factor: float) -> tuple[int, int]:
    return int(round(count[0] * factor)), int(round(count[1] * factor))


def _draw_int(r: tuple[int, int], rng: np.random.Generator) -> int:
    return int(rng.integers(r[0], r[1] + 1))


@dataclass
class _Plan:
    """What a scenario builder hands to :func:`_assemble`."""

    placer: Placer
    paths: list[Path]  # lane paths first, in the layout's lane order
    ego_lane: int  # the path the ego drives on (at y = 0, its offset from that lane)
    vru_path: Callable[[float, float, float, str], Path]  # (x, y, yaw, kind) -> path
    spawners: list[Spawner]
    signal: Signal | None = None
    desired: Callable[[World, float, np.ndarray], np.ndarray] | None = None
    extra: tuple[Spawner, int] | None = None  # vehicles put on a spawner's path at the start


def _nearest(forward: list[float]) -> int:
    """The forward lane (index, forward lanes come first) whose centre is nearest y = 0."""
    return int(np.argmin(np.abs(forward)))


def _signal(scfg: Signalled, rng: np.random.Generator, red_left: float | None = None) -> Signal:
    """Main green, all red, cross green, all red; ``red_left``: seconds of main-street red
    left at time 0 (else a uniformly random point of the cycle)."""
    phases = (("main", rng.uniform(*scfg.main_green)), ("", scfg.all_red),
              ("cross", rng.uniform(*scfg.cross_green)), ("", scfg.all_red))
    cycle = sum(d for _, d in phases)
    if red_left is None:
        return Signal(phases, rng.uniform(0.0, cycle))
    return Signal(phases, cycle - min(red_left, cycle - phases[0][1]))


def _urban_config(scfg: Traffic, base: UrbanConfig, rng: np.random.Generator, x_range: tuple[float, float],
                  density: float, route: float) -> tuple[UrbanConfig, tuple[int, int], int]:
    """The urban sampler's config stretched over ``x_range`` (m) and scaled by ``density``,
    the cross street's moving vehicles per lane and the lanes per direction (drawn from
    ``rng`` first, the drive's only draw here)."""
    x_lo, x_hi = x_range
    over: dict = {}
    lanes = _draw_int(getattr(scfg, "lanes_per_direction", (base.lanes_per_direction,) * 2), rng)
    over["lanes_per_direction"] = lanes
    vru = density * getattr(scfg, "pedestrian_density", 1.0)
    if isinstance(scfg, ArterialScenario):
        over.update(lane_width=scfg.lane_width, parked_fill=scfg.parked_fill,
                    building_setback=scfg.building_setback)
    # Kerbside parking is as busy as the street: density scales its fill too.
    over["parked_fill"] = min(1.0, over.get("parked_fill", base.parked_fill) * density)
    lw = over.get("lane_width", base.lane_width)
    if isinstance(scfg, IntersectionScenario):
        # Cross street placed so the ego's stop line is junction_ahead metres before it.
        front = base.ego_x_centre + base.ego_length / 2
        half = lanes * lw + 3.0
        over["cross_street_x"] = tuple(front + a + half for a in scfg.junction_ahead)
        over["crossing_fraction"] = scfg.crossing_fraction
        cross = scfg.cross_per_lane
    else:
        over["cross_street_x"] = (base.cross_street_x[0], base.cross_street_x[1] + route)
        cross = _scale(base.moving_per_lane, density)
    f = (x_hi - x_lo) / _span(base.moving_x_range)
    fv = (x_hi - x_lo) / _span(base.vru_x_range) * vru
    cfg = dataclasses.replace(
        base, **over, building_x_range=x_range, parked_x_range=x_range, moving_x_range=x_range,
        vru_x_range=x_range, moving_per_lane=_scale(base.moving_per_lane, f * density),
        pedestrians=_scale(base.pedestrians, fv), cyclists=_scale(base.cyclists, fv))
    return cfg, cross, lanes


def _urban_lane_paths(layout: UrbanLayout, cfg: UrbanConfig, x_range: tuple[float, float]) -> list[Path]:
    """One path per lane of ``layout``, in its lane order: the main street's lanes run
    over ``x_range`` and stop before the junction, the cross street's run across it."""
    x_lo, x_hi = x_range
    st = layout.street
    lw = cfg.lane_width
    y_end = max(cfg.cross_building_extent, *np.abs(cfg.cross_y_range)) + 10.0
    main_stop = (st.cross_x - st.cross_half - 3.0, st.cross_x + st.cross_half + 3.0)
    paths = []
    for centre, heading, axis in layout.lanes:
        if axis == "x" and heading == 0.0:
            paths.append(straight(x_lo, centre, 0.0, x_hi - x_lo, stop=main_stop[0] - x_lo,
                                  group="main", width=lw))
        elif axis == "x":
            paths.append(straight(x_hi, centre, np.pi, x_hi - x_lo, stop=x_hi - main_stop[1],
                                  group="main", width=lw))
        elif heading > 0:
            paths.append(straight(centre, -y_end, np.pi / 2, 2 * y_end,
                                  stop=st.curb[0] - 1.0 + y_end, group="cross", width=lw))
        else:
            paths.append(straight(centre, y_end, -np.pi / 2, 2 * y_end,
                                  stop=y_end - st.curb[1] - 1.0, group="cross", width=lw))
    return paths


def _urban_vru_path(layout: UrbanLayout, x_range: tuple[float, float]) -> Callable[[float, float, float, str], Path]:
    """``(x, y, yaw, kind) -> Path`` of a pedestrian or cyclist: across the street on a
    crosswalk, else along the sidewalk to the end of ``x_range`` it faces."""
    x_lo, x_hi = x_range
    st = layout.street

    def vru_path(x: float, y: float, yaw: float, kind: str) -> Path:
        if kind == "pedestrian" and st.curb[0] < y < st.curb[1]:  # on a crosswalk
            up = np.sin(yaw) >= 0
            far = st.curb[1] + 1.5 if up else st.curb[0] - 1.5
            return straight(x, y, np.pi / 2 if up else -np.pi / 2, abs(far - y))
        if np.cos(yaw) >= 0:
            return straight(x, y, 0.0, max(x_hi - x, 1.0))
        return straight(x, y, np.pi, max(x - x_lo, 1.0))

    return vru_path


def _urban_spawners(scfg: Traffic, base: UrbanConfig, cfg: UrbanConfig, layout: UrbanLayout,
                    cross: tuple[int, int], density: float) -> list[Spawner]:
    """One spawner per lane, its rate (vehicles per second) the base scene's density per
    metre times the mean speed, so the flow stays what the layout started with."""
    speed = scfg.vehicle_speed
    k_main = np.mean(base.moving_per_lane) * density / _span(base.moving_x_range)
    k_cross = np.mean(cross) / _span(cfg.cross_y_range)
    return [Spawner(j, (k_main if axis == "x" else k_cross) * np.mean(speed),
                    cfg.class_mix, speed, cfg.lane_offset_sigma,
                    np.deg2rad(cfg.heading_jitter_deg))
            for j, (_, _, axis) in enumerate(layout.lanes)]


def _urban(scfg: Traffic, base: UrbanConfig, rng: np.random.Generator,
           ground_z: float, x_range: tuple[float, float], density: float, route: float,
           v_ego: float) -> _Plan:
    # The draws from ``rng`` come in a fixed order (lanes, layout, queue, signal, wave), so
    # a drive's world is a function of its seed.
    cfg, cross, lanes = _urban_config(scfg, base, rng, x_range, density, route)
    layout = urban_layout(cfg, rng, ground_z, cross)
    st = layout.street
    if isinstance(scfg, QueueScenario):
        _pack_queue(layout.placer, cfg, scfg, st.forward, x_range, ground_z, rng)
    # The sampler puts kerb poles every few metres, across the cross street's mouth too;
    # a snapshot's cross traffic is placed around them, but moving traffic would stop.
    _drop(layout.placer, lambda name, box: name == "Pole"
          and abs(box[0] - st.cross_x) < st.cross_half + 1.0)
    plan = _Plan(layout.placer, _urban_lane_paths(layout, cfg, x_range), _nearest(st.forward),
                 _urban_vru_path(layout, x_range), _urban_spawners(scfg, base, cfg, layout, cross, density))
    if isinstance(scfg, Signalled):
        plan.signal = _signal(scfg, rng, rng.uniform(*scfg.red_left)
                              if isinstance(scfg, IntersectionScenario) else None)
    else:  # the queue's street has a light too (the queue may end at it)
        plan.signal = _signal(Signalled(), rng)
    if isinstance(scfg, QueueScenario):
        plan.desired = _wave(scfg, rng, v_ego, set(range(lanes)))  # forward lanes come first
    return plan


def _drop(placer: Placer, unwanted: Callable[[str, np.ndarray], bool]) -> None:
    """Remove the placed objects ``unwanted(name, box)`` names (before the world is built)."""
    keep = [k for k, (n, b) in enumerate(zip(placer.names, placer.boxes)) if not unwanted(n, b)]
    for attr in ("boxes", "names", "materials", "tags"):
        values = getattr(placer, attr)
        setattr(placer, attr, [values[k] for k in keep])


def _pack_queue(placer: Placer, cfg: UrbanConfig, scfg: QueueScenario, forward: list[float],
                x_range: tuple[float, float], ground_z: float, rng: np.random.Generator) -> None:
    """Fill the forward lanes bumper to bumper (gaps ``scfg.gap``) around what is there."""
    jitter = np.deg2rad(cfg.heading_jitter_deg)
    for lane, y in enumerate(forward):
        cursor = [x_range[0]]

        def propose(lwh, y=y, cursor=cursor):
            x = cursor[0] + rng.uniform(*scfg.gap) + lwh[0] / 2
            cursor[0] = x + lwh[0] / 2  # a failed try moves on past what blocked it
            return x, y + rng.normal(0.0, cfg.lane_offset_sigma), rng.normal(0.0, jitter)

        while cursor[0] < x_range[1]:
            place_object(placer, draw_class(scfg.class_mix, rng), rng, propose, ground_z,
                         3, Motion("vehicle", lane))


def _wave(scfg: QueueScenario, rng: np.random.Generator, peak: float,
          lanes: set[int]) -> Callable[[World, float, np.ndarray], np.ndarray]:
    """Desired speeds of forward vehicles and the ego in a stop-and-go wave moving upstream:
    ``peak * clip(0.5 + 0.8 sin(2 pi (t / T + x / L) + phase), 0, 1)``."""
    period, length = rng.uniform(*scfg.wave_period), rng.uniform(*scfg.wave_length)
    phase = rng.uniform(0.0, 2 * np.pi)
    forward = np.array(sorted(lanes))

    def desired(world: World, t: float, idx: np.ndarray) -> np.ndarray:
        kind = world.kind[idx]
        queued = (kind == EGO) | ((kind == VEHICLE) & np.isin(world.path[idx], forward))
        u = 2 * np.pi * (t / period + world.boxes[idx, 0] / length) + phase
        return np.where(queued, peak * np.clip(0.5 + 0.8 * np.sin(u), 0.0, 1.0), world.v_des[idx])

    return desired


def _parking(scfg: Traffic, base: UrbanConfig, rng: np.random.Generator, ground_z: float,
             x_range: tuple[float, float], density: float) -> _Plan:
    x_lo, x_hi = x_range
    layout = parking_layout(scfg, rng, ground_z, x_range, density,
                            (base.ego_length, base.ego_width, base.ego_x_centre))
    lw = scfg.aisle_width / 2
    paths = [straight(x_lo, y, 0.0, x_hi - x_lo, width=lw) if h == 0.0
             else straight(x_hi, y, np.pi, x_hi - x_lo, width=lw) for y, h in layout.lanes]

    def vru_path(x: float, y: float, yaw: float, kind: str) -> Path:
        return straight(x, y, 0.0, max(x_hi - x, 1.0)) if np.cos(yaw) >= 0 \
            else straight(x, y, np.pi, max(x - x_lo, 1.0))

    rate = np.mean(scfg.aisle_vehicles) / 100.0 * density * np.mean(scfg.vehicle_speed)
    spawners = [Spawner(j, rate, {"Car": 1.0}, scfg.vehicle_speed, 0.2) for j in range(len(paths))]
    return _Plan(layout.placer, paths, 0, vru_path, spawners)  # lane 0 runs at y = 0


def _ramp(scfg: OnRampScenario, cfg: HighwayConfig, rng: np.random.Generator,
          ground_z: float, x_hi: float) -> Callable[[Section], Ramp]:
    x_m = rng.uniform(*scfg.merge_ahead)
    accel = rng.uniform(*scfg.accel_length)

    def build(sec: Section) -> Ramp:
        lw = cfg.lane_width
        y_r = sec.forward[-1]
        y_a = y_r - lw  # the acceleration lane: a shoulder one lane wide
        p0 = np.array([x_m - scfg.ramp_length, y_a - scfg.ramp_offset])
        p1 = np.array([x_m, y_a])
        path = np.array([p0, p1, [x_m + accel, y_a], [x_m + accel + scfg.taper, y_r],
                         [max(x_hi, x_m + accel + scfg.taper + 1.0), y_r]])
        d = p1 - p0
        length = float(np.hypot(*d))
        yaw = float(np.arctan2(d[1], d[0]))
        normal = np.array([-np.sin(yaw), np.cos(yaw)])
        mid = (p0 + p1) / 2
        h = cfg.rail_height
        corridor = np.array([[*mid, ground_z + 0.5, length, lw, 1.0, yaw]])
        side = lw / 2 + 0.6
        # Outer rail along the ramp up to 2 m short of the main rail; the inner one (the
        # gore) stops early enough to stay off the right lane.
        outer_c = mid - normal * side - d / length
        inner_c = p0 + 0.3 * d + normal * side
        rails = np.array([[*outer_c, ground_z + h / 2, length - 2.0, cfg.rail_width, h, yaw],
                          [*inner_c, ground_z + h / 2, 0.6 * length, cfg.rail_width, h, yaw]])
        return Ramp(corridor, (p0[0], x_m), rails, path)

    return build


def _highway(scfg: Traffic, base: HighwayConfig, rng: np.random.Generator,
             ground_z: float, x_range: tuple[float, float], density: float) -> _Plan:
    x_lo, x_hi = x_range
    length = x_hi - x_lo
    over: dict = {}
    if isinstance(scfg, OnRampScenario):
        over["shoulder_width"] = base.lane_width + 0.5
    cfg = dataclasses.replace(
        base, **over, vehicle_x_range=x_range, rail_x_range=x_range, clutter_x_range=x_range,
        vehicles_per_lane=_scale(base.vehicles_per_lane, length / _span(base.vehicle_x_range) * density),
        clutter_count=_scale(base.clutter_count, length / _span(base.clutter_x_range)))
    ramp = _ramp(scfg, cfg, rng, ground_z, x_hi) if isinstance(scfg, OnRampScenario) else None
    layout = highway_layout(cfg, rng, ground_z, ramp)
    lw = cfg.lane_width
    paths = [straight(x_lo, y, 0.0, length, width=lw) if h == 0.0
             else straight(x_hi, y, np.pi, length, width=lw) for y, h in layout.lanes]
    speed = scfg.vehicle_speed
    k = np.mean(base.vehicles_per_lane) * density / _span(base.vehicle_x_range)
    jitter = np.deg2rad(cfg.heading_jitter_deg)
    spawners = [Spawner(j, k * np.mean(speed), cfg.class_mix, speed, cfg.lane_offset_sigma, jitter)
                for j in range(len(paths))]
    extra = None
    if layout.ramp is not None:
        paths.append(Path(layout.ramp.path, width=lw))
        spawners.append(Spawner(len(paths) - 1, rng.uniform(*scfg.ramp_rate), cfg.class_mix,
                                scfg.ramp_speed, 0.1, jitter))
        extra = (spawners[-1], _draw_int(scfg.ramp_vehicles, rng))

    def vru_path(x: float, y: float, yaw: float, kind: str) -> Path:
        return straight(x, y, yaw, 1.0)  # the highway has none

    return _Plan(layout.placer, paths, _nearest(layout.section.forward), vru_path, spawners,
                 extra=extra)


def _assemble(plan: _Plan, scfg: Traffic, ground_z: float, rng: np.random.Generator,
              ego: tuple[float, float, float], v_ego: float) -> tuple[World, int]:
    """The world from a plan: movers on their paths, the ego appended last."""
    p = plan.placer
    n = len(p.names)
    boxes = np.array(p.boxes, dtype=np.float64).reshape(-1, 7)
    labeled = np.array([name in LABELED_CLASSES for name in p.names], dtype=bool)
    track = np.where(labeled, np.cumsum(labeled) - 1, -1)
    kind = np.full(n, STATIC)
    path = np.full(n, -1)
    s, offset, yaw_off, v_des = (np.zeros(n) for _ in range(4))
    headway = np.full(n, _VRU_HEADWAY)
    paths = list(plan.paths)
    # Each lane has its speed and its vehicles keep near it (+-_LANE_SPREAD): lanes do
    # not overtake within themselves, and independent speeds would pack every lane into
    # platoons behind its slowest vehicle within seconds.
    lo, hi = scfg.vehicle_speed
    lane_speed = rng.uniform(lo, hi, size=len(paths))
    lane_range = [(max(lo, m - _LANE_SPREAD), min(hi, m + _LANE_SPREAD)) for m in lane_speed]
    spawners = [dataclasses.replace(sp, speed=lane_range[sp.path]) if sp.path < len(paths)
                and sp.speed == scfg.vehicle_speed else sp for sp in plan.spawners]
    for i, tag in enumerate(p.tags):
        if not isinstance(tag, Motion):
            continue
        kind[i] = _KINDS[tag.kind]
        x, y, yaw = boxes[i, 0], boxes[i, 1], boxes[i, 6]
        if tag.kind == "vehicle":
            path[i] = tag.lane
            v_des[i] = rng.uniform(*lane_range[tag.lane])
            headway[i] = scfg.headway
        else:
            path[i] = len(paths)
            paths.append(plan.vru_path(x, y, yaw, tag.kind))
            walk = scfg.pedestrian_speed if tag.kind == "pedestrian" else scfg.cyclist_speed
            stands = tag.kind == "pedestrian" and rng.random() < scfg.standing_fraction
            v_des[i] = 0.0 if stands else rng.uniform(*walk)
        s[i], offset[i] = paths[path[i]].project(x, y)
        heading = paths[path[i]].pose(s[i])[2]
        yaw_off[i] = (yaw - heading + np.pi) % (2 * np.pi) - np.pi
    world = World(boxes, list(p.names), np.array(p.materials, dtype=np.int64), track, kind, path,
                  s, offset, yaw_off, v_des, headway, paths, ground_z, plan.signal,
                  spawners, scfg.time_gap, plan.desired)
    # Where it fits: walkers face where they walk (the samplers drew any heading), and
    # vehicles straighten up in their lanes. A snapshot's askew, off-centre car is fine;
    # driven so along its lane, a long truck's corner sweeps the next lane.
    for i in np.flatnonzero(kind != STATIC):
        keep = world.yaw_off[i], world.offset[i]
        if kind[i] == VEHICLE:
            world.yaw_off[i], world.offset[i] = aligned(
                world.yaw_off[i], world.offset[i], boxes[i, 3], boxes[i, 4], paths[path[i]].width)
        elif v_des[i] > 0:
            world.yaw_off[i] = rng.normal(0.0, 0.1)
        else:
            continue
        moved = world.box_at(i, world.s[i])
        if world._blocked(int(i), moved):
            world.yaw_off[i], world.offset[i] = keep
        else:
            world._set_box(int(i), moved)
    if plan.extra is not None:  # e.g. vehicles already on the ramp, before its merge
        sp, count = plan.extra
        for _ in range(count):
            name = draw_class(sp.mix, rng)
            lwh = sample_size(name, rng)
            world.add(name, lwh, sample_material(name, rng), VEHICLE, sp.path,
                      rng.uniform(0.0, 0.5 * paths[sp.path].length), rng.normal(0.0, sp.offset_sigma),
                      rng.normal(0.0, sp.jitter), rng.uniform(*sp.speed), scfg.headway,
                      only_if_free=True)
    # The ego drives on its lane's path, offset so that it stays at y = 0.
    length, width, x_centre = ego
    ego_s, lane_y = paths[plan.ego_lane].project(x_centre, 0.0)
    world.add("Ego", np.array([length, width, 1.5]), MATERIAL_ID["paint_mid"], EGO,
              plan.ego_lane, ego_s, lane_y, 0.0, v_ego, scfg.headway)
    return world, len(world.names) - 1


Base = Union[UrbanConfig, HighwayConfig]


def build_world(scenario: str, drive_cfg: DriveConfig, base: Base, rng: np.random.Generator,
                ground_z: float) -> DriveWorld:
    """The world of one drive of ``scenario`` over the base scene ``base``, all draws from
    ``rng``. The ego starts at the world origin heading +x; ground at ``ground_z`` (m)."""
    scfg = drive_cfg.scenario(scenario)
    v_ego = rng.uniform(*scfg.ego_speed)
    density = rng.uniform(*scfg.density)
    # Farthest the ego can get: its desired speed through the warm-up and every frame.
    route = v_ego * (drive_cfg.warmup + drive_cfg.frame_interval * (drive_cfg.frames_per_drive - 1))
    x_range = (-drive_cfg.world_behind, route + drive_cfg.world_ahead)
    if isinstance(base, HighwayConfig):
        plan = _highway(scfg, base, rng, ground_z, x_range, density)
    elif scenario == "parking_lot":
        plan = _parking(scfg, base, rng, ground_z, x_range, density)
    else:
        plan = _urban(scfg, base, rng, ground_z, x_range, density, route, v_ego)
    ego = (base.ego_length, base.ego_width, base.ego_x_centre)
    world, ego_index = _assemble(plan, scfg, ground_z, rng, ego, v_ego)
    return DriveWorld(world, scenario, ego_index, base.ego_x_centre)

