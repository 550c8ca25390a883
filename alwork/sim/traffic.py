"""What moves in a drive: lanes as polylines, signals, and a world that steps in time.

Every object of a drive's world is a box in the world frame (x along the route, y to
the left, metres; the ego starts at the origin). Static objects (structure and parked
vehicles) never change. Movers (vehicles, pedestrians, cyclists and the ego) each follow
a :class:`Path`: their state is the arc length ``s`` of the box centre along it, a
lateral offset and a yaw offset from the path's heading (a car a little off its lane
centre or a little askew keeps that through the drive; a blocked pedestrian steps aside).

A step first limits every mover's move by the rules along its path: a vehicle keeps
``headway + time_gap * speed`` behind the mover ahead on its lane and stops at a red
line; a pedestrian stops at its path's end. A candidate move sweeps a rectangle from the
mover's old box to its new one plus that headway in front; movers whose sweeps can meet
nothing move at once, the others one at a time, leaders first, each shortening its move
(bisection) to the longest that fits the others' latest boxes, or waiting. So no two
objects ever overlap after a step: that is the invariant the tests check, and it is what
makes queues, yielding to crossing pedestrians and merging emerge without a traffic
model. Vehicles leave when their rear passes the end of their path; spawners let new
ones in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from alwork.sim.classes import LABELED_CLASSES, sample_material, sample_size
from alwork.sim.layout import overlaps_any_centred
from alwork.sim.objects import box_on_ground, draw_class

STATIC, VEHICLE, PEDESTRIAN, CYCLIST, EGO = 0, 1, 2, 3, 4
"""Mover kinds (``World.kind``)."""

_BISECT = 3  # halvings when a vehicle's move is blocked: the longest fit within 1/8 of it
_BISECT_VRU = 2  # a blocked pedestrian's or cyclist's (it walks a metre: 1/4 will do)
_SIDESTEP = 0.6  # metres a blocked pedestrian or cyclist steps aside
_MAX_SIDESTEP = 1.2  # ... and at most this far from its path
_MAX_OFFSET = 0.3  # metres a driving vehicle keeps off its lane's centre line, at most
_MAX_CORNER = 0.2  # metres its askew front corner may swing out across its lane


def aligned(yaw_off: float, offset: float, length: float, width: float,
            lane_width: float = np.inf) -> tuple[float, float]:
    """A driving vehicle's yaw offset (rad) and lateral offset (m) from its lane, clipped
    so that it keeps within its lane (``lane_width``, m) as far as its width allows: its
    askew corners swing out at most ``_MAX_CORNER`` and it is at most ``_MAX_OFFSET`` off
    the centre line. Two vehicles in neighbouring lanes then always pass each other."""
    spare = (lane_width - width) / 2 - 0.01  # what the lane leaves either side, a hair less
    corner = float(np.clip(spare, 0.0, _MAX_CORNER))
    limit = float(np.arcsin(min(1.0, corner / max(length / 2, 1e-9))))
    room = float(np.clip(spare - corner, 0.0, _MAX_OFFSET))
    return float(np.clip(yaw_off, -limit, limit)), float(np.clip(offset, -room, room))


@dataclass(frozen=True)
class Path:
    """A polyline ``points`` [M, 2] (world x, y, metres) travelled from first to last point.

    ``stop``: arc length (m) of a stop line the front of a vehicle may not pass while the
    signal of ``group`` is red (None: no signal on this path); ``width``: the lane's width
    (m), which a vehicle on it keeps within as far as it can.
    """

    points: np.ndarray
    stop: Optional[float] = None
    group: str = ""
    width: float = np.inf
    _cum: np.ndarray = field(init=False, repr=False, compare=False)
    _dirs: np.ndarray = field(init=False, repr=False, compare=False)
    _first: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64).reshape(-1, 2)
        seg = np.diff(pts, axis=0)
        lengths = np.hypot(seg[:, 0], seg[:, 1])
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "_cum", np.concatenate([[0.0], np.cumsum(lengths)]))
        object.__setattr__(self, "_dirs", seg / lengths[:, None])
        # Scalars of the first segment: most paths are straight, and a mover's pose is
        # asked for on every try of every step.
        x0, y0 = (float(v) for v in pts[0])
        dx, dy = (float(v) for v in self._dirs[0])
        object.__setattr__(self, "_first", (x0, y0, dx, dy, math.atan2(dy, dx)))

    @property
    def length(self) -> float:
        return float(self._cum[-1])

    def pose(self, s: float) -> tuple[float, float, float]:
        """Point ``(x, y)`` and heading (rad) at arc length ``s``; beyond either end the
        first or last segment is extended."""
        if len(self._dirs) == 1:
            x0, y0, dx, dy, heading = self._first
            return x0 + dx * s, y0 + dy * s, heading
        k = int(np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self._dirs) - 1))
        d = self._dirs[k]
        x, y = self.points[k] + d * (s - self._cum[k])
        return float(x), float(y), float(np.arctan2(d[1], d[0]))

    def project(self, x: float, y: float) -> tuple[float, float]:
        """Arc length and signed lateral offset (m, + to the left) of the nearest point."""
        rel = np.array([x, y]) - self.points[:-1]  # [S, 2]
        seg_len = np.diff(self._cum)
        along = np.clip(np.einsum("sd,sd->s", rel, self._dirs), 0.0, seg_len)
        foot = self.points[:-1] + self._dirs * along[:, None]
        k = int(np.argmin(np.hypot(*(np.array([x, y]) - foot).T)))
        across = self._dirs[k, 0] * rel[k, 1] - self._dirs[k, 1] * rel[k, 0]
        return float(self._cum[k] + along[k]), float(across)


def straight(x0: float, y0: float, heading: float, length: float, **kw) -> Path:
    """A straight :class:`Path` of ``length`` metres from ``(x0, y0)`` along ``heading``."""
    return Path(np.array([[x0, y0], [x0 + length * np.cos(heading), y0 + length * np.sin(heading)]]),
                **kw)


@dataclass(frozen=True)
class Signal:
    """A fixed-time traffic light: phases ``(group or "" for all red, seconds)`` repeated,
    shifted so that time 0 falls ``offset`` seconds into the cycle."""

    phases: tuple[tuple[str, float], ...]
    offset: float = 0.0

    def green(self, group: str, t: float) -> bool:
        cycle = sum(d for _, d in self.phases)
        u = (t + self.offset) % cycle
        for g, d in self.phases:
            if u < d:
                return g == group
            u -= d
        return False


@dataclass(frozen=True)
class Spawner:
    """New vehicles entering at the start of path ``path`` as a Poisson stream.

    rate: vehicles per second; mix: class weights; speed: desired speed range (m/s);
    offset_sigma: lateral offset spread (m); jitter: yaw offset spread (rad).
    """

    path: int
    rate: float
    mix: dict[str, float]
    speed: tuple[float, float]
    offset_sigma: float = 0.25
    jitter: float = 0.03


@dataclass
class World:
    """A drive's objects at one instant; arrays are [N], boxes [N, 7] in the world frame.

    track: labeled objects' persistent ids (-1 for structure and the ego); alive: False
    once an object left; kind: STATIC, VEHICLE, PEDESTRIAN, CYCLIST or EGO; path: index
    into ``paths`` (-1 static); s, offset, yaw_off: a mover's place on its path (m, m,
    rad); v_des: desired speed (m/s); speed: distance moved in the last step over its
    duration (m/s); headway: metres kept free before a vehicle, plus ``time_gap`` seconds
    at its speed. ``desired(world, t, idx)`` may override ``v_des`` (stop-and-go waves).
    """

    boxes: np.ndarray
    names: list[str]
    materials: np.ndarray
    track: np.ndarray
    kind: np.ndarray
    path: np.ndarray
    s: np.ndarray
    offset: np.ndarray
    yaw_off: np.ndarray
    v_des: np.ndarray
    headway: np.ndarray
    paths: list[Path]
    ground_z: float
    signal: Optional[Signal] = None
    spawners: list[Spawner] = field(default_factory=list)
    time_gap: float = 0.8
    desired: Optional[Callable[["World", float, np.ndarray], np.ndarray]] = None
    alive: np.ndarray = field(init=False)
    speed: np.ndarray = field(init=False)
    travelled: np.ndarray = field(init=False)
    next_track: int = field(init=False)

    def __post_init__(self) -> None:
        self.alive = np.ones(len(self.names), dtype=bool)
        self.speed = np.zeros(len(self.names))
        self.travelled = np.zeros(len(self.names))  # arc length moved since creation (m)
        self.next_track = int(self.track.max(initial=-1)) + 1
        self._extent = _half_extents(self.boxes) + 1e-6
        # Per-path arrays, so a step poses and limits all movers at once.
        first = np.array([p._first for p in self.paths], dtype=np.float64).reshape(-1, 5)
        self._p0, self._pdir, self._phead = first[:, :2], first[:, 2:4], first[:, 4]
        self._pstraight = np.array([len(p.points) == 2 for p in self.paths], dtype=bool)
        self._plen = np.array([p.length for p in self.paths], dtype=np.float64)
        self._pstop = np.array([np.nan if p.stop is None else p.stop for p in self.paths])
        self._groups = sorted({p.group for p in self.paths})
        self._pgroup = np.array([self._groups.index(p.group) for p in self.paths], dtype=np.int64)

    # ------------------------------------------------------------------ geometry

    def box_at(self, i: int, s: float, offset: float | None = None) -> np.ndarray:
        """Mover ``i``'s box [7] at arc length ``s`` (and lateral ``offset``) on its path."""
        x, y, heading = self.paths[self.path[i]].pose(s)
        off = float(self.offset[i] if offset is None else offset)
        b = self.boxes[i]
        yaw = (heading + float(self.yaw_off[i]) + math.pi) % (2 * math.pi) - math.pi
        return np.array([x - math.sin(heading) * off, y + math.cos(heading) * off, b[2], b[3],
                         b[4], b[5], yaw])

    def _blocked(self, i: int | None, probe: np.ndarray) -> bool:
        """Whether ``probe`` [7] overlaps a live object other than ``i``."""
        # Axis-aligned bounds first: most probes touch no other object's bounds, and then
        # the exact (rotated) test is not needed at all.
        ex, ey = _half_extent(probe)
        near = self.alive & (np.abs(self.boxes[:, 0] - probe[0]) <= self._extent[:, 0] + ex) \
            & (np.abs(self.boxes[:, 1] - probe[1]) <= self._extent[:, 1] + ey)
        if i is not None:
            near[i] = False
        return bool(near.any()) and overlaps_any_centred(probe, self.boxes[near])

    def _set_box(self, i: int, box: np.ndarray) -> None:
        self.boxes[i] = box
        self._extent[i] = _half_extent(box)

    def _sweep(self, old: np.ndarray, new: np.ndarray, ahead: float) -> np.ndarray:
        """The rectangle [7] from ``old``'s rear to ``new``'s front plus ``ahead`` metres,
        along the direction of travel (the box's heading when it does not move)."""
        nx, ny, nz, nl, nw, nh, nyaw = (float(v) for v in new)
        dx, dy = nx - float(old[0]), ny - float(old[1])
        dist = math.hypot(dx, dy)
        yaw = math.atan2(dy, dx) if dist > 1e-9 else nyaw
        c, s = math.cos(yaw), math.sin(yaw)
        # The box's extent along the travel direction (its heading may differ a little).
        cd, sd = abs(math.cos(nyaw - yaw)), abs(math.sin(nyaw - yaw))
        half_l, half_w = (cd * nl + sd * nw) / 2, (sd * nl + cd * nw) / 2
        return np.array([(float(old[0]) + nx) / 2 + c * ahead / 2,
                         (float(old[1]) + ny) / 2 + s * ahead / 2, nz,
                         dist + 2 * half_l + ahead, 2 * half_w, nh, yaw])

    def _fits(self, i: int, s_new: float, ahead: float) -> np.ndarray | None:
        """Mover ``i``'s box at ``s_new`` if the move there is free, else None."""
        new = self.box_at(i, s_new)
        if self._blocked(i, self._sweep(self.boxes[i], new, ahead)):
            return None
        if abs(((new[6] - self.boxes[i][6]) + np.pi) % (2 * np.pi) - np.pi) > 1e-6 \
                and self._blocked(i, new):  # on a bend the sweep may not cover the new box
            return None
        return new

    # ------------------------------------------------------------------ time

    def step(self, t: float, dt: float, rng: np.random.Generator) -> None:
        """Advance from time ``t`` by ``dt`` seconds; ``rng`` draws the spawns.

        Every mover's move is first limited by the rules along its path (its leader's
        position at the start of the step, a red light, a pedestrian's path end). A mover
        whose reach (old box, new box and the sweep between, as axis-aligned bounds)
        meets no other object's reach moves at once: it cannot touch anything wherever
        the others end up. The rest move one by one, leaders first, each checked against
        the others' boxes of the moment (:meth:`_move`).
        """
        self._spawn(dt, rng)
        movers = np.flatnonzero(self.alive & (self.kind != STATIC))
        order = movers[np.lexsort((-self.s[movers], self.path[movers]))]
        self.speed[:] = 0.0
        if len(order):
            v = self.v_des[order] if self.desired is None else self.desired(self, t, order)
            travel = self._limits(order, np.asarray(v, dtype=np.float64) * dt, t + dt, dt)
            go = travel > 0
            idx, d = order[go], travel[go]
            new = self._boxes_at(idx, self.s[idx] + d)
            vehicle = (self.kind[idx] == VEHICLE) | (self.kind[idx] == EGO)
            ahead = self.headway[idx] + np.where(vehicle, self.time_gap * d / dt, 0.0)
            free = self._free(idx, self.boxes[idx], new, _sweeps(self.boxes[idx], new, ahead))
            fi = idx[free]
            self.boxes[fi] = new[free]
            self._extent[fi] = _half_extents(new[free]) + 1e-6
            self.s[fi] += d[free]
            self.travelled[fi] += d[free]
            self.speed[fi] = d[free] / dt
            for k in np.flatnonzero(~free):
                i = int(idx[k])
                moved = self._move(i, float(d[k]), dt)
                if moved == 0.0 and self.kind[i] in (PEDESTRIAN, CYCLIST):
                    self._sidestep(i)
                self.speed[i] = moved / dt
        # A vehicle whose rear passed the end of its lane has left.
        rear = self.s - self.boxes[:, 3] / 2
        self.alive &= ~((self.kind == VEHICLE) & (rear > self._plen[self.path]))

    def _halves(self, idx: np.ndarray) -> np.ndarray:
        """[n] half extents (m) of movers ``idx``'s boxes along their paths' directions."""
        c, s = np.abs(np.cos(self.yaw_off[idx])), np.abs(np.sin(self.yaw_off[idx]))
        return (c * self.boxes[idx, 3] + s * self.boxes[idx, 4]) / 2

    def _limits(self, order: np.ndarray, travel: np.ndarray, t_end: float,
                dt: float) -> np.ndarray:
        """``travel`` [M] of movers ``order`` (sorted by path, leaders first) cut so that a
        vehicle (or the ego) keeps ``headway + time_gap * speed`` to the rear of the mover
        ahead on its path and stops at a red line ahead of its front, and so that a
        pedestrian stops at the end of its path (where it stands)."""
        kind, s, half = self.kind[order], self.s[order], self._halves(order)
        vehicle = (kind == VEHICLE) | (kind == EGO)
        path = self.path[order]
        led = np.zeros(len(order), dtype=bool)
        led[1:] = path[1:] == path[:-1]
        rear = np.full(len(order), np.inf)
        rear[1:] = s[:-1] - half[:-1]
        # A hair (1 mm) short, so the sweep that follows finds the leader just clear.
        gap = rear - s - half - self.headway[order] - 1e-3
        keep = np.maximum(0.0, gap / (1.0 + self.time_gap / dt))
        travel = np.where(vehicle & led, np.minimum(travel, keep), travel)
        if self.signal is not None:
            green = np.array([self.signal.green(g, t_end) for g in self._groups])
            stop, front = self._pstop[path], s + half
            with np.errstate(invalid="ignore"):
                red = vehicle & ~green[self._pgroup[path]] & (front <= stop + 1e-6)
            travel = np.where(red, np.minimum(travel, np.maximum(0.0, stop - front)), travel)
        walker = kind == PEDESTRIAN
        return np.where(walker, np.minimum(travel, np.maximum(0.0, self._plen[path] - s)), travel)

    def _boxes_at(self, idx: np.ndarray, s: np.ndarray) -> np.ndarray:
        """[n, 7] boxes of movers ``idx`` at arc lengths ``s`` [n] on their paths."""
        path = self.path[idx]
        xy = self._p0[path] + self._pdir[path] * s[:, None]
        heading = self._phead[path].copy()
        for k in np.flatnonzero(~self._pstraight[path]):  # polylines (a ramp): one by one
            x, y, heading[k] = self.paths[path[k]].pose(float(s[k]))
            xy[k] = x, y
        off = self.offset[idx]
        box = self.boxes[idx].copy()
        box[:, 0] = xy[:, 0] - np.sin(heading) * off
        box[:, 1] = xy[:, 1] + np.cos(heading) * off
        box[:, 6] = (heading + self.yaw_off[idx] + np.pi) % (2 * np.pi) - np.pi
        return box

    def _free(self, idx: np.ndarray, old: np.ndarray, new: np.ndarray,
              sweep: np.ndarray) -> np.ndarray:
        """[n] bool: whether mover ``idx[k]``'s reach (the bounds of its old and new box
        and sweep) meets no other live object's reach (a still object's is its box)."""
        lo = self.boxes[:, :2] - self._extent
        hi = self.boxes[:, :2] + self._extent
        parts = [(b[:, :2], _half_extents(b) + 1e-6) for b in (old, new, sweep)]
        r_lo = np.minimum.reduce([c - e for c, e in parts])
        r_hi = np.maximum.reduce([c + e for c, e in parts])
        lo[idx], hi[idx] = np.minimum(lo[idx], r_lo), np.maximum(hi[idx], r_hi)
        live = np.flatnonzero(self.alive)
        meet = ((r_lo[:, None, :] <= hi[None, live, :]) & (lo[None, live, :] <= r_hi[:, None, :])).all(-1)
        meet[np.arange(len(idx)), np.searchsorted(live, idx)] = False  # not itself
        return ~meet.any(axis=1)

    def _move(self, i: int, travel: float, dt: float) -> float:
        """Move ``i`` by the longest part of ``travel`` that fits; returns the distance.

        A vehicle keeps ``headway + time_gap * speed`` free ahead, at the speed of the
        candidate move: a shorter move needs a shorter gap, so a follower too close for
        its desired speed slows to the speed its gap allows instead of stopping.
        """
        vehicle = self.kind[i] in (VEHICLE, EGO)

        def fits(d: float) -> np.ndarray | None:
            ahead = self.headway[i] + (self.time_gap * d / dt if vehicle else 0.0)
            return self._fits(i, self.s[i] + d, ahead)

        new, done = fits(travel), travel
        if new is None:
            lo, hi, done = 0.0, travel, 0.0
            for _ in range(_BISECT if vehicle else _BISECT_VRU):
                mid = (lo + hi) / 2
                box = fits(mid)
                if box is not None:
                    lo, new, done = mid, box, mid
                else:
                    hi = mid
        if new is not None:
            self._set_box(i, new)
            self.s[i] += done
            self.travelled[i] += done
        return done

    def _sidestep(self, i: int) -> None:
        """A blocked pedestrian or cyclist steps aside (left first) if that is free, else
        stops and waits (it would otherwise push against the same obstacle every step)."""
        for side in (1.0, -1.0):
            off = self.offset[i] + side * _SIDESTEP
            if abs(off) > _MAX_SIDESTEP:
                continue
            box = self.box_at(i, self.s[i], off)
            if not self._blocked(i, box):
                self._set_box(i, box)
                self.offset[i] = off
                return
        self.v_des[i] = 0.0

    def _spawn(self, dt: float, rng: np.random.Generator) -> None:
        for sp in self.spawners:
            # Every spawner draws the same numbers each step, whether or not a vehicle
            # comes, so one spawner's luck never shifts another's stream.
            arrive = rng.random() < 1.0 - np.exp(-sp.rate * dt)
            name = draw_class(sp.mix, rng)
            lwh = sample_size(name, rng)
            material = sample_material(name, rng)
            speed = rng.uniform(*sp.speed)
            offset = rng.normal(0.0, sp.offset_sigma)
            yaw_off = rng.normal(0.0, sp.jitter)
            if arrive:
                self.add(name, lwh, material, VEHICLE, sp.path, float(lwh[0]) / 2 + 0.1,
                         offset, yaw_off, speed, headway=2.0, only_if_free=True)

    def add(self, name: str, lwh: np.ndarray, material: int, kind: int, path: int, s: float,
            offset: float, yaw_off: float, v_des: float, headway: float,
            only_if_free: bool = False) -> bool:
        """Append a mover (a vehicle straightened by :func:`aligned`); with
        ``only_if_free`` not where it would overlap (then returns False)."""
        if kind == VEHICLE:
            yaw_off, offset = aligned(yaw_off, offset, float(lwh[0]), float(lwh[1]),
                                      self.paths[path].width)
        x, y, heading = self.paths[path].pose(s)
        box = box_on_ground(x - np.sin(heading) * offset, y + np.cos(heading) * offset, lwh,
                            heading + yaw_off, self.ground_z)
        if only_if_free and self._blocked(None, box):
            return False
        track = self.next_track if name in LABELED_CLASSES else -1
        self.next_track += track >= 0
        self.boxes = np.vstack([self.boxes, box])
        self.names.append(name)
        for attr, value in (("materials", material), ("track", track), ("kind", kind),
                            ("path", path), ("s", s), ("offset", offset), ("yaw_off", yaw_off),
                            ("v_des", v_des), ("headway", headway), ("alive", True),
                            ("speed", 0.0), ("travelled", 0.0)):
            setattr(self, attr, np.append(getattr(self, attr), value))
        self._extent = np.vstack([self._extent, _half_extent(box)])
        return True


def _sweeps(old: np.ndarray, new: np.ndarray, ahead: np.ndarray) -> np.ndarray:
    """:meth:`World._sweep` of boxes [n, 7] at once."""
    dx, dy = new[:, 0] - old[:, 0], new[:, 1] - old[:, 1]
    dist = np.hypot(dx, dy)
    yaw = np.where(dist > 1e-9, np.arctan2(dy, dx), new[:, 6])
    cd, sd = np.abs(np.cos(new[:, 6] - yaw)), np.abs(np.sin(new[:, 6] - yaw))
    half_l, half_w = (cd * new[:, 3] + sd * new[:, 4]) / 2, (sd * new[:, 3] + cd * new[:, 4]) / 2
    return np.stack([(old[:, 0] + new[:, 0]) / 2 + np.cos(yaw) * ahead / 2,
                     (old[:, 1] + new[:, 1]) / 2 + np.sin(yaw) * ahead / 2, new[:, 2],
                     dist + 2 * half_l + ahead, 2 * half_w, new[:, 5], yaw], axis=1)


def _half_extent(box: np.ndarray) -> tuple[float, float]:
    """Half sizes along x and y (m) of the axis-aligned bounds of one box [7], a hair
    grown so that bounds that only touch still count as near."""
    c, s = abs(math.cos(box[6])), abs(math.sin(box[6]))
    hl, hw = float(box[3]) / 2, float(box[4]) / 2
    return c * hl + s * hw + 1e-6, s * hl + c * hw + 1e-6


def _half_extents(boxes: np.ndarray) -> np.ndarray:
    """[N, 2] half sizes along x and y (m) of the axis-aligned bounds of boxes [N, 7]."""
    c, s = np.abs(np.cos(boxes[:, 6])), np.abs(np.sin(boxes[:, 6]))
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    return np.stack([c * hl + s * hw, s * hl + c * hw], axis=1)
