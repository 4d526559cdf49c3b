"""What changes between visits and during a sweep: parked cars, movable items, gates and garage doors, vegetation
density (per visit), and moving cars, cyclists and pedestrians (per moment).

A *visit* of an object starts when the sensor comes within `VISIT_RADIUS` of it after at least `VISIT_GAP` seconds
further away (`VisitTable`). Each object's state on its k-th visit is a hash of (seed, object, k), so it stays
the same through one visit, differs from one visit to the next, and any frame can be rendered on its own.
`FrameLayer` holds, for one sweep, the changing objects as small Embree scenes (one per quarter of the sweep for
the moving road users, which move while the sensor turns) and the vegetation density of each crown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .mesh import MeshBuilder
from .world import SLOT_CAR, SLOT_DOOR, SLOT_GATE, Material, World

VISIT_RADIUS = 50.0
VISIT_GAP = 20.0
SECTORS = 4
"""Moving road users are placed at the mid-time of each quarter of a sweep."""
_REACH = 125.0
_KEEP = 0.73
"""Probability that a changing object is, on a later visit, as it was on the first."""


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def hash_uniform(seed: int, ids: np.ndarray, visits: np.ndarray, channel: int) -> np.ndarray:
    """Uniform [0, 1) numbers, a pure function of (seed, id, visit, channel), element-wise."""
    x = _mix(np.full(1, np.uint64(seed & 0xFFFFFFFF) + np.uint64(channel << 40), np.uint64))
    with np.errstate(over="ignore"):
        x = _mix(x.reshape(()) + np.asarray(ids, np.int64).astype(np.uint64))
        x = _mix(x + np.asarray(visits, np.int64).astype(np.uint64) * np.uint64(0x632BE59BD9B4E019))
    return (x >> np.uint64(11)).astype(np.float64) * 2.0**-53


class VisitTable:
    """When each object's visits start, from the sensor path sampled at times (T,) and positions (T, 2)."""

    def __init__(self, xy: np.ndarray, times: np.ndarray, path_xy: np.ndarray) -> None:
        self.n = len(xy)
        last = np.full(self.n, -np.inf)
        objs, starts = [], []
        if self.n:
            tree = cKDTree(xy)
            for t, near in zip(times, tree.query_ball_point(path_xy, VISIT_RADIUS), strict=True):
                if not near:
                    continue
                near = np.asarray(near, np.int64)
                new = near[last[near] < t - VISIT_GAP]
                objs.append(new)
                starts.append(np.full(len(new), t))
                last[near] = t
        o = np.concatenate(objs) if objs else np.zeros(0, np.int64)
        s = np.concatenate(starts) if starts else np.zeros(0)
        order = np.lexsort((s, o))
        self._obj, self._start = o[order], s[order]
        self._span = float(s.max() + 1.0) if len(s) else 1.0

    def visits(self, ids: np.ndarray, t: float) -> np.ndarray:
        """Visit index (0 = first) of objects ids at time t; 0 before the first visit."""
        ids = np.asarray(ids, np.int64)
        lo = np.searchsorted(self._obj, ids, side="left")
        key = self._obj.astype(np.float64) * (self._span + 1.0) + self._start
        idx = np.searchsorted(key, ids * (self._span + 1.0) + t, side="right")
        return np.maximum(idx - lo - 1, 0)


def _car_boxes(base: np.ndarray, size: np.ndarray, yaw: np.ndarray, refl: np.ndarray, mb: MeshBuilder) -> None:
    """Cars as a body and a cabin on top (size = length, width, height)."""
    if not len(base):
        return
    body = size * np.array([1.0, 1.0, 0.55])
    body_b = base + np.array([0.0, 0.0, 0.25])
    mb.add_boxes(body_b, body, yaw, Material.CAR, refl)
    cabin_b = body_b + np.stack([np.zeros(len(base)), np.zeros(len(base)), body[:, 2]], axis=1)
    mb.add_boxes(cabin_b, size * np.array([0.55, 0.95, 0.45]), yaw, Material.CAR, refl * 0.5)


def slot_geometry(world: World, ids: np.ndarray, visits: np.ndarray, seed: int, mb: MeshBuilder) -> np.ndarray:
    """Add the slots ids in their state on those visits to mb; returns the bounding cylinders of those shown."""
    sl = world.slots
    if sl is None or not len(ids):
        return np.zeros((0, 5))
    # On a later visit most things are as they were; the rest is drawn anew.
    visits = np.where(hash_uniform(seed, ids, visits, 5) < _KEEP, 0, visits)
    u = [hash_uniform(seed, ids, visits, c) for c in range(4)]
    kind, base, size, yaw = sl.kind[ids], sl.base[ids].copy(), sl.size[ids].copy(), sl.yaw[ids].copy()
    here = u[0] < sl.presence[ids]
    # Moved along their own axis, a little different in size and colour (another car in the same space).
    shift = (2.0 * u[1] - 1.0) * sl.slide[ids]
    base[:, 0] += shift * np.cos(yaw)
    base[:, 1] += shift * np.sin(yaw)
    movable = kind != SLOT_GATE
    size[movable, 0] *= 0.9 + 0.2 * u[2][movable]
    refl = np.where(kind == SLOT_CAR, 0.08 + 0.75 * u[3], sl.refl[ids])
    # Gates: shut (in the gap) or swung open by 90 degrees about one end; garage doors: shut or gone (open).
    gate_open = (kind == SLOT_GATE) & ~here
    if gate_open.any():
        L = size[gate_open, 0]
        y0 = yaw[gate_open]
        hinge = base[gate_open, :2] - 0.5 * L[:, None] * np.stack([np.cos(y0), np.sin(y0)], 1)
        y1 = y0 + np.pi / 2
        base[gate_open, :2] = hinge + 0.5 * L[:, None] * np.stack([np.cos(y1), np.sin(y1)], 1)
        yaw[gate_open] = y1
    show = here | gate_open
    show &= ~((kind == SLOT_DOOR) & ~here)
    cars = show & (kind == SLOT_CAR)
    _car_boxes(base[cars], size[cars], yaw[cars], refl[cars], mb)
    for m in np.unique(sl.material[ids][show & ~cars]):
        sel = show & ~cars & (sl.material[ids] == m)
        mb.add_boxes(base[sel], size[sel], yaw[sel], int(m), refl[sel])
    return _cylinders(base[show], size[show])


@dataclass
class Traffic:
    """Moving road users along the streets: position at any time, exactly (wrapping along their street, hidden
    near its ends, where they would be in the junction)."""

    edge: np.ndarray
    kind: np.ndarray
    """0 car, 1 cyclist, 2 pedestrian"""
    s0: np.ndarray
    speed: np.ndarray
    """signed, m/s along the street's polyline"""
    offset: np.ndarray
    """lateral offset left of the polyline, metres"""
    size: np.ndarray
    refl: np.ndarray
    _cum: np.ndarray
    _xy: np.ndarray
    _base: np.ndarray
    _length: np.ndarray
    _margin: np.ndarray

    @classmethod
    def generate(cls, world: World, seed: int, per_100m: float) -> Traffic:
        """Road users drawn from the seed, per_100m of them per 100 m of street on average."""
        roads = world.roads
        rng = np.random.default_rng([int(seed), 0x7AF])
        lengths = np.array([roads.edge_length(e) for e in range(len(roads.edges))])
        cums, xys, bases = [], [], []
        base = 0.0
        for pl in roads.polylines:
            c = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pl, axis=0), axis=1))])
            cums.append(c + base)
            xys.append(pl)
            bases.append(base)
            base += c[-1] + 10.0
        n = rng.poisson(per_100m * lengths / 100.0)
        edge = np.repeat(np.arange(len(lengths)), n)
        m = len(edge)
        kind = rng.choice(3, m, p=[0.6, 0.15, 0.25])
        direction = np.where(rng.random(m) < 0.5, 1.0, -1.0)
        hw = roads.widths[edge] / 2.0
        speed = np.select(
            [kind == 0, kind == 1],
            [rng.uniform(5.0, 13.0, m), rng.uniform(3.0, 6.0, m)],
            rng.uniform(0.8, 1.6, m) * (rng.random(m) < 0.7),
        )
        # Right-hand traffic: cars in the right half, cyclists at the right edge, pedestrians on a sidewalk.
        offset = np.select(
            [kind == 0, kind == 1],
            [-direction * hw * rng.uniform(0.3, 0.6, m), -direction * (hw - 0.8)],
            np.where(rng.random(m) < 0.5, 1.0, -1.0) * (hw + 1.0),
        )
        size = np.select(
            [kind[:, None] == 0, kind[:, None] == 1],
            [
                np.stack([rng.uniform(3.9, 5.0, m), rng.uniform(1.7, 1.95, m), rng.uniform(1.4, 1.8, m)], 1),
                np.tile([1.7, 0.5, 1.7], (m, 1)),
            ],
            np.stack([rng.uniform(0.4, 0.6, m), rng.uniform(0.35, 0.5, m), rng.uniform(1.5, 1.9, m)], 1),
        )
        return cls(
            edge=edge,
            kind=kind,
            s0=rng.uniform(0.0, 1.0, m) * lengths[edge],
            speed=direction * speed,
            offset=offset,
            size=size,
            refl=rng.uniform(0.1, 0.8, m),
            _cum=np.concatenate(cums) if cums else np.zeros(1),
            _xy=np.concatenate(xys) if xys else np.zeros((1, 2)),
            _base=np.asarray(bases),
            _length=lengths,
            _margin=np.array([roads.widths.max() / 2.0 + 4.0]),
        )

    def boxes_at(self, t: float, centre: np.ndarray, radius: float, clear: float) -> tuple[np.ndarray, ...]:
        """(kind, base (n,3), size, yaw, refl) of the road users within radius of centre (xy) at time t, except
        those within clear metres (they would overlap the carrying vehicle)."""
        if not len(self.edge):
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0)
        L = self._length[self.edge]
        s = np.mod(self.s0 + self.speed * t, L)
        visible = (s > self._margin[0]) & (s < L - self._margin[0])
        g = self._base[self.edge] + s
        x, y = np.interp(g, self._cum, self._xy[:, 0]), np.interp(g, self._cum, self._xy[:, 1])
        x2, y2 = np.interp(g + 0.5, self._cum, self._xy[:, 0]), np.interp(g + 0.5, self._cum, self._xy[:, 1])
        heading = np.arctan2(y2 - y, x2 - x)
        x = x - np.sin(heading) * self.offset
        y = y + np.cos(heading) * self.offset
        d = np.hypot(x - centre[0], y - centre[1])
        sel = visible & (d < radius) & (d > clear)
        yaw = heading + np.where(self.speed < 0, np.pi, 0.0)
        return (
            self.kind[sel],
            np.stack([x[sel], y[sel], np.zeros(sel.sum())], 1),
            self.size[sel],
            yaw[sel],
            self.refl[sel],
        )


class _Scene:
    """A small Embree scene with its faces' material, reflectivity and normals, and the bounding cylinders
    (x, y, z bottom, z top, radius) of its objects, so only rays that can reach one are cast."""

    def __init__(self, mb: MeshBuilder, objs: np.ndarray, origin: np.ndarray) -> None:
        from .raycast import Raycaster

        verts, faces, self.material, self.refl = mb.build()
        self.caster = Raycaster(_Mesh(verts, faces), origin=origin)
        self.normals = self.caster.face_normals
        self.objs = objs


def _cylinders(base: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Bounding cylinders of boxes (base = bottom centre, size = length, width, height)."""
    return np.column_stack(
        [base[:, 0], base[:, 1], base[:, 2], base[:, 2] + size[:, 2] + 0.3, 0.5 * np.hypot(size[:, 0], size[:, 1])]
    )


def _candidates(
    objs: np.ndarray, origin: np.ndarray, world_dirs: np.ndarray, elev: np.ndarray, tilt: float
) -> np.ndarray:
    """Indices of the rays (ordered column by column, len(elev) beams each) whose direction passes near one of
    the cylinders objs, seen from origin (padded for the sensor's tilt and its motion during the sweep)."""
    n_beams = len(elev)
    n_cols = len(world_dirs) // n_beams
    col_dirs = world_dirs[::n_beams]
    col_az = np.arctan2(col_dirs[:, 1], col_dirs[:, 0])
    dx, dy = objs[:, 0] - origin[0], objs[:, 1] - origin[1]
    dh = np.hypot(dx, dy)
    az = np.arctan2(dy, dx)
    half = np.arcsin(np.clip((objs[:, 4] + 1.5) / np.maximum(dh, 1e-3), 0.0, 1.0)) + 0.05
    near = np.maximum(dh - objs[:, 4] - 1.5, 0.3)
    el_hi = np.arctan2(objs[:, 3] - origin[2], near) + tilt + 0.01
    el_lo = np.arctan2(objs[:, 2] - 0.5 - origin[2], dh + objs[:, 4]) - tilt - 0.01
    el_lo = np.where(
        objs[:, 2] - 0.5 - origin[2] < 0, np.arctan2(objs[:, 2] - 0.5 - origin[2], near) - tilt - 0.01, el_lo
    )
    desc = -elev  # beams are ordered top first: -elevation ascends
    b0 = np.searchsorted(desc, -el_hi, side="left")
    b1 = np.searchsorted(desc, -el_lo, side="right")
    # Column of each azimuth: columns step evenly (either way round) from the first.
    step = np.angle(np.exp(1j * (col_az[1] - col_az[0])))
    c_mid = np.mod(np.round(np.angle(np.exp(1j * (az - col_az[0]))) / step), n_cols).astype(np.int64)
    c_half = np.ceil(half / abs(step)).astype(np.int64) + 2
    mask = np.zeros((n_cols, n_beams), dtype=bool)
    for cm, ch, lo, hi in zip(c_mid, c_half, b0, b1, strict=True):
        if hi <= lo:
            continue
        if 2 * ch + 1 >= n_cols:
            mask[:, lo:hi] = True
            continue
        a, b = cm - ch, cm + ch + 1
        if a < 0:
            mask[a + n_cols :, lo:hi] = True
        if b > n_cols:
            mask[: b - n_cols, lo:hi] = True
        mask[max(a, 0) : min(b, n_cols), lo:hi] = True
    return np.flatnonzero(mask.ravel())


@dataclass
class _Mesh:
    vertices: np.ndarray
    faces: np.ndarray


def world_origin(world: World) -> np.ndarray:
    """A fixed point of the world (its centre at ground level) that every changing scene is cast around."""
    return np.array([0.0, 0.0, float(world.height(0.0, 0.0))])


def _has_faces(mb: MeshBuilder) -> bool:
    return mb.n_faces > 0


class FrameLayer:
    """The changing part of the world for one sweep: per-sector scenes and per-crown vegetation density."""

    def __init__(self, scenes: list[_Scene | None], static: _Scene | None, crown_density: np.ndarray | None):
        self.sector_scenes = scenes
        self.static = static
        self.crown_density = crown_density

    def cast(
        self, origins: np.ndarray, dirs: np.ndarray, elevations: np.ndarray, tilt: float, dist: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Cast rays idx (into origins/dirs, ordered column by column) against the changing objects; dist (all
        rays) is lowered where one is nearer. Returns (ray, material, reflectivity, normal) of those rays."""
        out_i, out_d, out_m, out_r, out_n = [], [], [], [], []
        n_beams = len(elevations)
        n_rays = len(dirs)
        for k, scene in enumerate([self.static, *self.sector_scenes]):
            if scene is None:
                continue
            rays = _candidates(scene.objs, origins[0], dirs, elevations, tilt)
            if k > 0:  # a moving road user's scene holds for its quarter of the sweep only
                lo, hi = (k - 1) * n_rays // SECTORS // n_beams * n_beams, k * n_rays // SECTORS // n_beams * n_beams
                rays = rays[(rays >= lo) & (rays < (hi if k < SECTORS else n_rays))]
            if not len(rays):
                continue
            o = np.take(origins, rays, axis=0) if origins.strides[0] else np.broadcast_to(origins[0], (len(rays), 3))
            d, f = scene.caster.cast(o, np.take(dirs, rays, axis=0))
            hit = (f >= 0) & (d < dist[rays])
            if hit.any():
                r, ff = rays[hit], f[hit]
                dist[r] = d[hit]
                out_i.append(r)
                out_d.append(d[hit])
                out_m.append(scene.material[ff])
                out_r.append(scene.refl[ff])
                out_n.append(np.take(scene.normals, ff, axis=0))
        if not out_i:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3), np.float32)
        # Later scenes only replace hits they are nearer than, so keep each ray's last (nearest) hit.
        i, m, r, n = (np.concatenate(a) for a in (out_i, out_m, out_r, out_n))
        _, last = np.unique(i[::-1], return_index=True)
        keep = len(i) - 1 - last
        return i[keep], m[keep].astype(np.int64), r[keep].astype(np.float64), n[keep]


class Dynamics:
    """Everything that changes, for one world, seed and drive: builds the `FrameLayer` of any sweep."""

    def __init__(self, world: World, seed: int, visits: VisitTable | None, traffic: Traffic | None) -> None:
        self.world, self.seed, self.visits, self.traffic = world, int(seed), visits, traffic
        sl = world.slots
        self._slot_tree = cKDTree(sl.base[:, :2]) if sl is not None and len(sl) else None
        self._n_slots = len(sl) if sl is not None else 0
        self._crown_tree = cKDTree(world.crowns[2]) if world.crowns is not None and len(world.crowns[2]) else None
        self._cache: tuple | None = None

    def _visit(self, ids: np.ndarray, t: float) -> np.ndarray:
        return self.visits.visits(ids, t) if self.visits is not None else np.zeros(len(ids), np.int64)

    def layer(self, t: float, T_start: np.ndarray, period: float, clear: float = 4.0) -> FrameLayer:
        """The layer for a sweep starting at drive time t from pose T_start."""
        xy = T_start[:2, 3]
        static = None
        if self._slot_tree is not None:
            ids = np.asarray(sorted(self._slot_tree.query_ball_point(xy, _REACH)), np.int64)
            vis = self._visit(ids, t)
            c = self._cache
            if c is not None and np.hypot(*(xy - c[0])) < 20.0:
                # Reuse while every slot in reach was in the cached set, on the same visit.
                pos = np.searchsorted(c[1], ids)
                pos = np.minimum(pos, len(c[1]) - 1) if len(c[1]) else pos
                if len(c[1]) and np.all(c[1][pos] == ids) and np.array_equal(c[2][pos], vis):
                    static = c[3]
                else:
                    c = None
            if static is None:
                ids2 = np.asarray(sorted(self._slot_tree.query_ball_point(xy, _REACH + 25.0)), np.int64)
                vis2 = self._visit(ids2, t)
                mb = MeshBuilder()
                shown = slot_geometry(self.world, ids2, vis2, self.seed, mb)
                static = _Scene(mb, shown, world_origin(self.world)) if _has_faces(mb) else None
                self._cache = (xy.copy(), ids2, vis2, static)
        scenes: list[_Scene | None] = [None] * SECTORS
        if self.traffic is not None:
            for k in range(SECTORS):
                kind, base, size, yaw, refl = self.traffic.boxes_at(t + (k + 0.5) * period / SECTORS, xy, _REACH, clear)
                if not len(kind):
                    continue
                base[:, 2] = self.world.height(base[:, 0], base[:, 1])
                mb = MeshBuilder()
                car = kind == 0
                _car_boxes(base[car], size[car], yaw[car], refl[car], mb)
                mb.add_boxes(base[~car], size[~car], yaw[~car], Material.CAR, refl[~car] * 0.6)
                scenes[k] = _Scene(mb, _cylinders(base, size), world_origin(self.world)) if _has_faces(mb) else None
        density = None
        if self._crown_tree is not None:
            ids = np.asarray(self._crown_tree.query_ball_point(xy, _REACH), np.int64)
            density = np.ones(len(self.world.crowns[2]))
            v = self._visit(ids + self._n_slots, t)
            density[ids] = 0.7 + 0.45 * hash_uniform(self.seed, ids + self._n_slots, v, 9)
        return FrameLayer(scenes, static, density)

    def object_xy(self) -> np.ndarray:
        """(M + K, 2) positions of the slots then the crowns: the objects whose visits are counted."""
        parts = []
        if self.world.slots is not None:
            parts.append(self.world.slots.base[:, :2])
        if self.world.crowns is not None:
            parts.append(self.world.crowns[2])
        return np.concatenate(parts) if parts else np.zeros((0, 2))


def default_layer(world: World) -> FrameLayer | None:
    """Every changing object of the world in its first-visit state, no road users (cached on the world)."""
    cached = getattr(world, "_default_layer", None)
    if cached is not None:
        return cached[0]
    layer = None
    if world.slots is not None and len(world.slots):
        mb = MeshBuilder()
        ids = np.arange(len(world.slots))
        shown = slot_geometry(world, ids, np.zeros(len(ids), np.int64), world.seed, mb)
        if _has_faces(mb):
            layer = FrameLayer([None] * SECTORS, _Scene(mb, shown, world_origin(world)), None)
    world._default_layer = (layer,)
    return layer
