"""Drives along a town's road graph: routes with same- and reverse-direction revisits, lanes, speeds, stops.

`plan_route` picks a sequence of street traversals; `Trajectory` turns it into a smooth, timed path with
exact poses at any time (terrain following: z, roll and pitch from the ground under the car).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from .world import RoadGraph, World

REVISIT_MODES = ("none", "same", "reverse", "both")
MAX_ROUTE_M = 200_000.0
"""Longest route the planner builds (a drive of 100 km plus its detours)."""


@dataclass(frozen=True)
class Leg:
    """One traversal of a street: edge index, direction (True = from edges[e,0] to edges[e,1]), U-turn before it."""

    edge: int
    forward: bool
    uturn_before: bool = False


def _end(roads: RoadGraph, leg: Leg) -> int:
    a, b = roads.edges[leg.edge]
    return int(b if leg.forward else a)


def _start(roads: RoadGraph, leg: Leg) -> int:
    a, b = roads.edges[leg.edge]
    return int(a if leg.forward else b)


def _leg_from(roads: RoadGraph, node: int, edge: int) -> Leg:
    return Leg(edge, bool(roads.edges[edge, 0] == node))


def _legs_length(roads: RoadGraph, legs: list[Leg]) -> float:
    return float(sum(roads.edge_length(leg.edge) for leg in legs))


def _random_walk(
    roads: RoadGraph,
    node: int,
    prev_edge: int,
    target: float,
    rng: np.random.Generator,
    avoid: set[int],
    strict: bool = False,
) -> list[Leg]:
    """Legs from node for at least target metres (at most, if strict, but one leg at least), never turning back
    unless at a dead end, preferring streets not driven yet."""
    legs: list[Leg] = []
    used = set(avoid)
    total = 0.0
    if not np.isfinite(target) or target > MAX_ROUTE_M:
        raise ValueError(f"route of {target:.0f} m is longer than the {MAX_ROUTE_M:.0f} m a drive may plan")
    while total < target:
        options = [(e, nb) for e, nb in roads.neighbours(node) if e != prev_edge]
        if not options:
            options = roads.neighbours(node)  # dead end: turn back
        fresh = [o for o in options if o[0] not in used]
        pool = fresh or options
        e, nb = pool[int(rng.integers(len(pool)))]
        if strict and legs and total + roads.edge_length(e) > target:
            break
        leg = _leg_from(roads, node, e)
        if e == prev_edge:
            leg = Leg(leg.edge, leg.forward, uturn_before=True)
        legs.append(leg)
        used.add(e)
        total += roads.edge_length(e)
        node, prev_edge = nb, e
    return legs


def _shortest(roads: RoadGraph, src: int, src_edge: int, dst: int, bad_last: int, penalised: set[int]) -> list[Leg]:
    """Shortest legs from src (arrived via src_edge, no U-turn) to dst, not arriving via bad_last; [] if none."""
    # States are (node, edge we arrived by), so U-turns can be forbidden.
    best: dict[tuple[int, int], float] = {(src, src_edge): 0.0}
    back: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(0.0, src, src_edge)]
    while heap:
        cost, node, via = heapq.heappop(heap)
        if cost > best.get((node, via), np.inf):
            continue
        if node == dst and via != bad_last and (node, via) != (src, src_edge):
            legs = []
            state = (node, via)
            while state in back:
                prev = back[state]
                legs.append(_leg_from(roads, prev[0], state[1]))
                state = prev
            return legs[::-1]
        for e, nb in roads.neighbours(node):
            if e == via:
                continue
            c = cost + roads.edge_length(e) * (5.0 if e in penalised else 1.0)
            if c < best.get((nb, e), np.inf):
                best[(nb, e)] = c
                back[(nb, e)] = (node, via)
                heapq.heappush(heap, (c, nb, e))
    return []


def _reverse(legs: list[Leg]) -> list[Leg]:
    return [Leg(leg.edge, not leg.forward) for leg in legs[::-1]]


def _extend(roads: RoadGraph, plan: list[Leg], length: float, rng: np.random.Generator) -> list[Leg]:
    """The plan followed by a random walk to make it at least length (+ 20 m for smoothing) metres long."""
    rest = length + 20.0 - _legs_length(roads, plan)
    if rest <= 0:
        return plan
    used = {leg.edge for leg in plan}
    return plan + _random_walk(roads, _end(roads, plan[-1]), plan[-1].edge, rest, rng, used)


def plan_route(roads: RoadGraph, length: float, revisit: str, rng: np.random.Generator) -> tuple[list[Leg], dict]:
    """Legs covering at least `length` metres, with the revisits asked for, and a description of the plan."""
    if revisit not in REVISIT_MODES:
        raise ValueError(f"revisit must be one of {REVISIT_MODES}, got {revisit!r}")
    start = int(rng.integers(len(roads.nodes)))
    if revisit == "none":
        return _random_walk(roads, start, -1, length, rng, set()), {"revisit": "none", "loop": "none"}
    target = length / 3.0
    for _attempt in range(8):
        core = _random_walk(roads, start, -1, target, rng, set(), strict=True)
        s_edges = {leg.edge for leg in core}
        first, last = core[0], core[-1]
        plan: list[Leg] = list(core)
        ok = True
        if revisit in ("same", "both"):
            back = _shortest(roads, _end(roads, last), last.edge, _start(roads, first), first.edge, s_edges)
            ok &= bool(back)
            plan += back + core
        if revisit in ("reverse", "both"):
            loop = _shortest(roads, _end(roads, last), last.edge, _end(roads, last), last.edge, s_edges)
            ok &= bool(loop)
            plan += loop + _reverse(core)
        if ok and _legs_length(roads, plan) <= length:
            return _extend(roads, plan, length, rng), {"revisit": revisit, "loop": "detour", "core_legs": len(core)}
        target = max(target * 0.7, 1.0)
    # Too short for detours: turn around at the ends of the core instead.
    n_pass = 3.0 if revisit in ("same", "both") else 2.0
    core = _random_walk(roads, start, -1, max(length / n_pass - 8.0, 1.0), rng, set(), strict=True)
    rev = _reverse(core)
    rev[0] = Leg(rev[0].edge, rev[0].forward, uturn_before=True)
    plan = list(core) + rev
    if revisit in ("same", "both"):
        # Same direction after a second U-turn (this fallback always contains the reverse pass too).
        plan += [Leg(core[0].edge, core[0].forward, uturn_before=True), *core[1:]]
    return _extend(roads, plan, length, rng), {"revisit": revisit, "loop": "uturn", "core_legs": len(core)}


@dataclass
class DriveStyle:
    """How the car is driven."""

    speed: tuple[float, float] = (6.0, 11.0)
    """Range of the cruising speed of each street, m/s."""
    lateral_accel: float = 2.0
    accel: float = 1.5
    decel: float = 2.5
    stop_prob: float = 0.25
    """Probability of a stop at an intersection."""
    stop_duration: tuple[float, float] = (1.0, 4.0)
    smoothing: float = 3.0
    """Gaussian smoothing of the path (m): rounds corners into turns."""
    start_moving: bool = True
    """Start at cruising speed (as KITTI sequences do) rather than from rest."""
    body_pitch_deg: float = 0.25
    """Suspension: pitch of the body while braking/accelerating and on road unevenness (amplitude, degrees)."""
    body_roll_deg: float = 0.15
    mount_tilt_deg: float = 0.3
    """Fixed tilt of the sensor on its mount, drawn per drive (standard deviation, degrees)."""


def _lane_points(
    roads: RoadGraph, legs: list[Leg], rng: np.random.Generator, stop_prob: float
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """The driven path before smoothing: each leg's lane (offset right of the centre line, drawn per leg) with
    U-turn arcs where a leg turns back; the leg of each point, and the legs after which the vehicle stops."""
    pts, leg_id, stops = [], [], []
    prev_pt = None
    for k, leg in enumerate(legs):
        cl = roads.polylines[leg.edge]
        cl = cl if leg.forward else cl[::-1]
        tang = np.gradient(cl, axis=0)
        tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
        right = np.stack([tang[:, 1], -tang[:, 0]], axis=1)
        offset = rng.uniform(0.0, roads.max_lane_offset[leg.edge])
        lane = cl + offset * right
        if leg.uturn_before and prev_pt is not None:
            # A left U-turn around the node, radius at least 3 m.
            node = cl[0]
            r = max(float(np.linalg.norm(prev_pt - node)), 3.0)
            a0 = np.arctan2(prev_pt[1] - node[1], prev_pt[0] - node[0])
            theta = a0 + np.linspace(0.0, np.pi, 12)[1:-1]
            arc = node + r * np.stack([np.cos(theta), np.sin(theta)], axis=1)
            pts.append(arc)
            leg_id.append(np.full(len(arc), k))
        pts.append(lane if k == 0 else lane[1:])
        leg_id.append(np.full(len(pts[-1]), k))
        prev_pt = lane[-1]
        if k + 1 < len(legs) and rng.random() < stop_prob:
            stops.append(k)
    return np.concatenate(pts), np.concatenate(leg_id), stops


class Trajectory:
    """A smooth timed path: pose of the sensor at any time, exactly."""

    def __init__(
        self, world: World, legs: list[Leg], rng: np.random.Generator, style: DriveStyle, mount_height: float
    ) -> None:
        raw, lid, stops = _lane_points(world.roads, legs, rng, style.stop_prob)
        # Resample at 0.25 m, then smooth into drivable curves.
        seg = np.linalg.norm(np.diff(raw, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        ds = 0.25
        s = np.arange(0.0, cum[-1], ds)
        xy = np.stack([np.interp(s, cum, raw[:, 0]), np.interp(s, cum, raw[:, 1])], axis=1)
        lid_s = lid[np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(lid) - 1)]
        xy = gaussian_filter1d(xy, style.smoothing / ds, axis=0, mode="nearest")
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-6])
        xy, lid_s = xy[keep], lid_s[keep]
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        self.xy = xy
        self.leg_index = lid_s
        d = np.gradient(xy, self.s, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        curvature = np.abs(np.gradient(self.heading, self.s))
        # Speed profile: per-street cruising speed, curvature limit, stops, acceleration limits.
        cruise = rng.uniform(style.speed[0], style.speed[1], len(legs))[lid_s]
        v = np.minimum(cruise, np.sqrt(style.lateral_accel / np.maximum(curvature, 1e-6)))
        if not style.start_moving:
            v[0] = 0.0
        stop_idx, dwell = [], []
        for k in stops:
            idx = int(np.searchsorted(lid_s, k + 1)) - 1
            if 0 < idx < len(v) - 1:
                v[idx] = 0.0
                stop_idx.append(idx)
                dwell.append(rng.uniform(*style.stop_duration))
        dsv = np.diff(self.s)
        for i in range(1, len(v)):
            v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * style.accel * dsv[i - 1]))
        for i in range(len(v) - 2, -1, -1):
            v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * style.decel * dsv[i]))
        self.speed = v
        dt = 2.0 * dsv / np.maximum(v[:-1] + v[1:], 1e-3)
        t = np.concatenate([[0.0], np.cumsum(dt)])
        # Dwell at stops: duplicate the knot, shifting everything after it.
        t_knots, s_knots = list(t), list(self.s)
        shift = np.zeros(len(t))
        for idx, w in zip(stop_idx, dwell, strict=True):
            shift[idx:] += w
        t_knots = t + shift
        ins_t = t[stop_idx] + shift[stop_idx] - np.asarray(dwell)
        self.t_knots = np.concatenate([t_knots, ins_t])
        self.s_knots = np.concatenate([s_knots, self.s[stop_idx]])
        order = np.lexsort((self.s_knots, self.t_knots))
        self.t_knots, self.s_knots = self.t_knots[order], self.s_knots[order]
        self.duration = float(self.t_knots[-1])
        self.length = float(self.s[-1])
        self.stops = len(stop_idx)
        self._world = world
        self._mount = mount_height
        # Body motion on the suspension (a few slow sinusoids) and the sensor's fixed tilt on its mount.
        self._wobble_f = rng.uniform(0.3, 1.5, (2, 3))
        self._wobble_phase = rng.uniform(0.0, 2 * np.pi, (2, 3))
        self._wobble_amp = np.deg2rad([style.body_pitch_deg, style.body_roll_deg]) / np.sqrt(3.0)
        self._tilt = np.deg2rad(rng.normal(0.0, style.mount_tilt_deg, 2))

    def distance_at(self, t: np.ndarray) -> np.ndarray:
        """Travelled distance at times t (seconds from the start)."""
        return np.interp(np.asarray(t, np.float64), self.t_knots, self.s_knots)

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        """Sensor poses T_world_lidar (n, 4, 4) at times t (n,) seconds from the start of the drive."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        s = self.distance_at(t)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        yaw = np.interp(s, self.s, self.heading)
        terrain = self._world.terrain
        grad = terrain.gradient(x, y)
        fwd = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        left = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
        wob = np.sin(2 * np.pi * self._wobble_f[:, None, :] * t[None, :, None] + self._wobble_phase[:, None, :])
        wob = wob.sum(-1) * self._wobble_amp[:, None]
        pitch = -np.arctan((grad * fwd).sum(1)) + wob[0] + self._tilt[0]
        roll = np.arctan((grad * left).sum(1)) + wob[1] + self._tilt[1]
        cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
        T = np.zeros((t.size, 4, 4))
        T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
        T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
        T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = -sp, cp * sr, cp * cr
        up = T[:, :3, 2]
        ground = np.stack([x, y, terrain.height(x, y)], axis=1)
        T[:, :3, 3] = ground + self._mount * up
        T[:, 3, 3] = 1.0
        return T
