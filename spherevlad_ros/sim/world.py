"""Procedural towns from a seed: road graph, terrain, buildings, vegetation, street furniture and parked cars.

`generate_world(preset, seed, size)` returns a `World`: one triangle mesh (with a material and reflectivity per
face), the road graph the drives follow, and the terrain height function. Everything is drawn from one seeded
numpy Generator in a fixed order, so the same arguments give the same world, bit for bit.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from .mesh import _BLOB_F as _BLOB_F_COUNT
from .mesh import MeshBuilder

# Street objects along sidewalks (length, width, height): bin, bollard, bench, crate, hydrant, planter, low wall,
# bike stand; bins, crates and planters are moved or taken away between visits.
_CLUTTER = np.array(
    [
        [0.6, 0.6, 1.1],
        [0.25, 0.25, 0.9],
        [1.8, 0.6, 0.5],
        [1.2, 1.0, 1.4],
        [0.3, 0.3, 0.75],
        [1.0, 1.0, 0.8],
        [3.0, 0.3, 0.7],
        [2.0, 0.1, 0.9],
    ]
)
_MOVABLE = (0, 3, 5)


class Material(IntEnum):
    """Surface classes; the renderer reads porosity and dropout from them."""

    GROUND = 0
    ROAD = 1
    SIDEWALK = 2
    CURB = 3
    FACADE = 4
    ROOF = 5
    GLASS = 6
    TRUNK = 7
    FOLIAGE = 8
    HEDGE = 9
    POLE = 10
    SIGN = 11
    CAR = 12
    WALL = 13
    FENCE = 14


N_MATERIALS = len(Material)
# Mean penetration depth (m) of a ray into porous surfaces (0 = solid): tree crowns scatter returns in depth.
POROSITY = np.zeros(N_MATERIALS, np.float64)
POROSITY[[Material.FOLIAGE, Material.HEDGE]] = [0.5, 0.2]
# Probability that a ray passes straight through (gaps between leaves, fence lattice, glass).
PASS_THROUGH = np.zeros(N_MATERIALS, np.float64)
PASS_THROUGH[[Material.FOLIAGE, Material.HEDGE, Material.FENCE, Material.GLASS]] = [0.25, 0.05, 0.45, 0.5]


@dataclass(frozen=True)
class TownPreset:
    """Parameters of one kind of town."""

    name: str
    block: tuple[float, float]
    road_width: tuple[float, float]
    node_jitter: float
    curve_prob: float
    curve_bulge: float
    edge_removal: float
    open_fraction: float
    frontage: tuple[float, float]
    depth: tuple[float, float]
    height: tuple[float, float]
    setback: tuple[float, float]
    gap: tuple[float, float]
    sidewalk: float
    gable_prob: float
    relief_prob: float
    wing_prob: float
    street_tree_spacing: float
    street_tree_prob: float
    pole_spacing: float
    parked_car_prob: float
    curb_parking: bool
    hedge_prob: float
    fence_prob: float
    wall_prob: float
    park_tree_density: float
    terrain_amplitude: float
    ground: Material
    ground_roughness: float = 0.02
    clutter_spacing: float = 10.0
    """Mean spacing of small street objects (bins, bollards, benches, boxes) along each sidewalk, metres."""
    garden_bushes: float = 0.0
    """Mean number of bushes in front of each building."""
    hills: float = 0.5
    """Amplitude of the shorter (60-140 m) terrain undulations, metres: streets rise and fall."""
    guard_rail: bool = False
    """Guard rails (posts and a rail) along every street edge."""
    noise_wall_prob: float = 0.0
    """Probability that a street side has a noise wall of repeated panels instead of buildings."""
    garage_prob: float = 0.0
    """Probability that a house has an open-fronted garage with a door (open or shut per visit)."""
    traffic: float = 1.0
    """Moving road users (cars, cyclists, pedestrians) per 100 m of street."""
    item_prob: float = 0.5
    """Probability that a movable street item (bin, crate, temporary sign, barrier) is there on a visit."""
    shrubs: float = 0.0
    """Low shrubs and tufts per 100 m2 of free ground (verges, lawns, back yards)."""
    infill: float = 0.0
    """Buildings tried per 10,000 m2 inside the blocks, behind the street fronts (a town is not one row deep)."""


PRESETS: dict[str, TownPreset] = {
    "urban": TownPreset(
        name="urban",
        block=(55.0, 85.0),
        road_width=(10.0, 14.0),
        node_jitter=0.08,
        curve_prob=0.25,
        curve_bulge=0.08,
        edge_removal=0.08,
        open_fraction=0.06,
        frontage=(12.0, 30.0),
        depth=(12.0, 22.0),
        height=(9.0, 32.0),
        setback=(0.0, 1.5),
        gap=(0.0, 2.5),
        sidewalk=3.0,
        gable_prob=0.05,
        relief_prob=0.6,
        wing_prob=0.35,
        street_tree_spacing=12.0,
        street_tree_prob=0.65,
        pole_spacing=25.0,
        parked_car_prob=0.6,
        curb_parking=True,
        hedge_prob=0.15,
        fence_prob=0.05,
        wall_prob=0.15,
        park_tree_density=0.004,
        terrain_amplitude=0.8,
        ground=Material.SIDEWALK,
        clutter_spacing=7.0,
        hills=0.6,
        traffic=1.2,
        shrubs=0.25,
        infill=6.0,
    ),
    "suburban": TownPreset(
        name="suburban",
        block=(75.0, 120.0),
        road_width=(8.5, 11.0),
        node_jitter=0.12,
        curve_prob=0.35,
        curve_bulge=0.12,
        edge_removal=0.15,
        open_fraction=0.08,
        frontage=(9.0, 15.0),
        depth=(8.0, 13.0),
        height=(3.0, 7.0),
        setback=(4.0, 9.0),
        gap=(4.0, 10.0),
        sidewalk=1.8,
        gable_prob=0.8,
        relief_prob=0.1,
        wing_prob=0.4,
        street_tree_spacing=15.0,
        street_tree_prob=0.7,
        pole_spacing=35.0,
        parked_car_prob=0.42,
        curb_parking=True,
        hedge_prob=0.5,
        fence_prob=0.35,
        wall_prob=0.05,
        park_tree_density=0.006,
        terrain_amplitude=1.5,
        ground=Material.GROUND,
        clutter_spacing=11.0,
        garden_bushes=2.5,
        hills=1.0,
        garage_prob=0.35,
        traffic=0.8,
        shrubs=0.6,
        infill=5.0,
    ),
    "campus": TownPreset(
        name="campus",
        block=(110.0, 170.0),
        road_width=(9.0, 12.0),
        node_jitter=0.12,
        curve_prob=0.5,
        curve_bulge=0.15,
        edge_removal=0.12,
        open_fraction=0.2,
        frontage=(25.0, 60.0),
        depth=(15.0, 35.0),
        height=(7.0, 22.0),
        setback=(6.0, 18.0),
        gap=(10.0, 30.0),
        sidewalk=2.5,
        gable_prob=0.1,
        relief_prob=0.4,
        wing_prob=0.5,
        street_tree_spacing=10.0,
        street_tree_prob=0.75,
        pole_spacing=30.0,
        parked_car_prob=0.34,
        curb_parking=True,
        hedge_prob=0.25,
        fence_prob=0.1,
        wall_prob=0.2,
        park_tree_density=0.008,
        terrain_amplitude=1.0,
        ground=Material.GROUND,
        clutter_spacing=14.0,
        garden_bushes=1.5,
        hills=0.6,
        traffic=1.0,
        shrubs=0.6,
        infill=2.0,
    ),
    "highway": TownPreset(
        name="highway",
        block=(260.0, 420.0),
        road_width=(16.0, 22.0),
        node_jitter=0.02,
        curve_prob=0.3,
        curve_bulge=0.04,
        edge_removal=0.25,
        open_fraction=0.05,
        frontage=(30.0, 70.0),
        depth=(20.0, 40.0),
        height=(6.0, 14.0),
        setback=(18.0, 35.0),
        gap=(60.0, 160.0),
        sidewalk=2.5,
        gable_prob=0.0,
        relief_prob=0.0,
        wing_prob=0.2,
        street_tree_spacing=30.0,
        street_tree_prob=0.15,
        pole_spacing=40.0,
        parked_car_prob=0.0,
        curb_parking=False,
        hedge_prob=0.0,
        fence_prob=0.1,
        wall_prob=0.0,
        park_tree_density=0.0015,
        terrain_amplitude=2.0,
        ground=Material.GROUND,
        clutter_spacing=80.0,
        garden_bushes=0.5,
        hills=1.2,
        guard_rail=True,
        noise_wall_prob=0.35,
        traffic=1.2,
        item_prob=0.3,
        shrubs=0.3,
        infill=0.6,
    ),
    "village": TownPreset(
        name="village",
        block=(80.0, 140.0),
        road_width=(5.5, 7.5),
        node_jitter=0.12,
        curve_prob=0.6,
        curve_bulge=0.15,
        edge_removal=0.25,
        open_fraction=0.25,
        frontage=(8.0, 14.0),
        depth=(7.0, 12.0),
        height=(3.0, 8.0),
        setback=(2.0, 12.0),
        gap=(8.0, 40.0),
        sidewalk=1.0,
        gable_prob=0.9,
        relief_prob=0.05,
        wing_prob=0.3,
        street_tree_spacing=11.0,
        street_tree_prob=0.6,
        pole_spacing=45.0,
        parked_car_prob=0.3,
        curb_parking=False,
        hedge_prob=0.5,
        fence_prob=0.3,
        wall_prob=0.1,
        park_tree_density=0.02,
        terrain_amplitude=2.5,
        ground=Material.GROUND,
        clutter_spacing=18.0,
        garden_bushes=3.0,
        hills=1.5,
        garage_prob=0.4,
        traffic=0.4,
        shrubs=0.6,
        infill=1.5,
    ),
}
PRESETS["rural"] = PRESETS["village"]

# Kinds of objects that change between visits (`Slots.kind`).
SLOT_CAR, SLOT_ITEM, SLOT_GATE, SLOT_DOOR = 0, 1, 2, 3


@dataclass
class Slots:
    """Places of objects that change between visits (parked cars, movable items, gates, garage doors).

    Each slot is drawn in a state per visit (`sim.dynamic`): present or not, moved along its yaw axis by up to
    `slide` metres, open or shut. Boxes: base = centre of the bottom face, size = length, width, height.
    """

    kind: np.ndarray
    base: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    refl: np.ndarray
    presence: np.ndarray
    slide: np.ndarray
    material: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)


@dataclass
class RoadGraph:
    """Streets as an undirected graph; each edge has a centre-line polyline from its first to its second node."""

    nodes: np.ndarray
    """(K, 2) float64 node positions."""
    edges: np.ndarray
    """(E, 2) int64 node indices."""
    polylines: list[np.ndarray]
    """Per edge, (M, 2) float64 centre-line points from edges[e, 0] to edges[e, 1]."""
    widths: np.ndarray
    """(E,) road width, metres."""
    max_lane_offset: np.ndarray
    """(E,) largest lateral offset of a driven lane from the centre line (parked cars and curbs stay clear)."""

    def neighbours(self, node: int) -> list[tuple[int, int]]:
        """(edge index, other node) pairs incident to node, in edge order."""
        out = []
        for e in np.flatnonzero((self.edges[:, 0] == node) | (self.edges[:, 1] == node)):
            a, b = self.edges[e]
            out.append((int(e), int(b if a == node else a)))
        return out

    def edge_length(self, e: int) -> float:
        """Length of an edge's centre line, metres."""
        return float(np.linalg.norm(np.diff(self.polylines[e], axis=0), axis=1).sum())


@dataclass
class Terrain:
    """Gentle hills: a sum of a few long-wavelength sinusoids."""

    amplitudes: np.ndarray
    wavevectors: np.ndarray
    phases: np.ndarray

    def _phase(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        return x[..., None] * self.wavevectors[:, 0] + y[..., None] * self.wavevectors[:, 1] + self.phases

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height at (x, y), metres."""
        return (self.amplitudes * np.sin(self._phase(x, y))).sum(axis=-1)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(..., 2) slope dh/dx, dh/dy."""
        c = self.amplitudes * np.cos(self._phase(x, y))
        return np.stack([(c * self.wavevectors[:, 0]).sum(-1), (c * self.wavevectors[:, 1]).sum(-1)], axis=-1)


@dataclass
class World:
    """A procedural town: one triangle mesh plus the road graph and terrain it was built on."""

    preset: str
    seed: int
    size: float
    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    face_reflectivity: np.ndarray
    roads: RoadGraph
    terrain: Terrain
    counts: dict[str, int] = field(default_factory=dict)
    slots: Slots | None = None
    """Objects that change between visits (not in the static mesh)."""
    crowns: tuple[int, int, np.ndarray] | None = None
    """(first face, faces per crown, (K, 2) crown centres) of the tree crowns and bushes, whose density varies
    between visits."""
    _raycaster: Any = field(default=None, repr=False, compare=False)

    @property
    def raycaster(self):
        """The ray-casting scene of this world (built on first use)."""
        if self._raycaster is None:
            from .raycast import Raycaster

            self._raycaster = Raycaster(self)
        return self._raycaster

    def height(self, x, y) -> np.ndarray:
        """Terrain height under (x, y)."""
        return self.terrain.height(x, y)

    def metadata(self) -> dict[str, Any]:
        """JSON-friendly description."""
        return {
            "preset": self.preset,
            "seed": self.seed,
            "size_m": self.size,
            "triangles": int(self.faces.shape[0]),
            "road_nodes": int(self.roads.nodes.shape[0]),
            "road_edges": int(self.roads.edges.shape[0]),
            **{f"n_{k}": v for k, v in self.counts.items()},
        }


def _u(rng: np.random.Generator, lo_hi: tuple[float, float], n: int | None = None):
    return rng.uniform(lo_hi[0], lo_hi[1], n)


def _connected(n_nodes: int, edges: list[tuple[int, int]]) -> bool:
    adj: list[list[int]] = [[] for _ in range(n_nodes)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen = {0}
    queue = deque([0])
    while queue:
        for nb in adj[queue.popleft()]:
            if nb not in seen:
                seen.add(nb)
                queue.append(nb)
    return len(seen) == n_nodes


def _make_roads(p: TownPreset, rng: np.random.Generator, size: float) -> RoadGraph:
    def axis() -> np.ndarray:
        pos = [0.0]
        while pos[-1] < size:
            pos.append(pos[-1] + _u(rng, p.block))
        arr = np.asarray(pos)
        return arr - arr[-1] / 2.0

    xs, ys = axis(), axis()
    nx, ny = len(xs), len(ys)
    gx, gy = np.meshgrid(xs, ys)
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
    nodes += rng.normal(0.0, p.node_jitter * np.mean(p.block), nodes.shape)
    edges: list[tuple[int, int]] = []
    for j in range(ny):
        for i in range(nx):
            k = j * nx + i
            if i + 1 < nx:
                edges.append((k, k + 1))
            if j + 1 < ny:
                edges.append((k, k + nx))
    # Remove some streets (T junctions, bigger blocks) while the network stays connected.
    alive = np.ones(len(edges), dtype=bool)
    n_remove = int(p.edge_removal * len(edges))
    removed = 0
    for idx in rng.permutation(len(edges)):
        if removed >= n_remove:
            break
        alive[idx] = False
        trial = [e for k, e in enumerate(edges) if alive[k]]
        degree = np.bincount(np.asarray(trial).ravel(), minlength=len(nodes))
        if degree[edges[idx][0]] >= 2 and degree[edges[idx][1]] >= 2 and _connected(len(nodes), trial):
            removed += 1
        else:
            alive[idx] = True
    edges = [e for k, e in enumerate(edges) if alive[k]]
    polylines, widths = [], []
    for a, b in edges:
        pa, pb = nodes[a], nodes[b]
        length = float(np.linalg.norm(pb - pa))
        n_pts = max(int(length / 2.0), 2) + 1
        t = np.linspace(0.0, 1.0, n_pts)[:, None]
        bulge = rng.uniform(-p.curve_bulge, p.curve_bulge) * length if rng.random() < p.curve_prob else 0.0
        normal = np.array([-(pb - pa)[1], (pb - pa)[0]]) / max(length, 1e-9)
        ctrl = (pa + pb) / 2.0 + 2.0 * bulge * normal
        polylines.append((1 - t) ** 2 * pa + 2 * (1 - t) * t * ctrl + t**2 * pb)
        widths.append(_u(rng, p.road_width))
    widths_arr = np.asarray(widths)
    # How far a lane stays from the road edge: with kerb parking, the sensor keeps 2.65 m from the parked cars'
    # sides (its own car is 1.8 m wide); returns from nearer than the HDL-64's 2.5 m minimum range are lost.
    clearance = 4.8 if p.curb_parking else 1.4
    return RoadGraph(
        nodes=nodes,
        edges=np.asarray(edges, dtype=np.int64),
        polylines=polylines,
        widths=widths_arr,
        max_lane_offset=np.clip(widths_arr / 2.0 - clearance, 0.0, 4.0),
    )


class _Occupancy:
    """A 1 m grid of taken ground, so objects never overlap each other or the streets."""

    def __init__(self, size: float) -> None:
        self.half = size / 2.0 + 10.0
        self.n = int(2 * self.half) + 1
        self.grid = np.zeros((self.n, self.n), dtype=bool)

    def _window(self, centre: np.ndarray, length: float, width: float, yaw: float) -> tuple[slice, slice, np.ndarray]:
        r = 0.5 * np.hypot(length, width)
        i0, i1 = max(int(centre[0] - r + self.half), 0), min(int(centre[0] + r + self.half) + 1, self.n)
        j0, j1 = max(int(centre[1] - r + self.half), 0), min(int(centre[1] + r + self.half) + 1, self.n)
        dx = np.arange(max(i0, 0), max(i1, i0)) + 0.5 - self.half - centre[0]
        dy = np.arange(max(j0, 0), max(j1, j0)) + 0.5 - self.half - centre[1]
        c, s = np.cos(yaw), np.sin(yaw)
        inside = (np.abs(c * dx[:, None] + s * dy[None, :]) <= length / 2) & (
            np.abs(-s * dx[:, None] + c * dy[None, :]) <= width / 2
        )
        return slice(i0, max(i1, i0)), slice(j0, max(j1, j0)), inside

    def claim(self, centre: np.ndarray, length: float, width: float, yaw: float) -> bool:
        """Take the rectangle if it is free; True when it was."""
        si, sj, inside = self._window(centre, length, width, yaw)
        if not inside.any() or self.grid[si, sj][inside].any():
            return False
        self.grid[si, sj] |= inside
        return True


def _rect_corners(centre: np.ndarray, length: float, width: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    u, v = np.array([c, s]), np.array([-s, c])
    pts = [centre + a * length / 2 * u + b * width / 2 * v for a in (-1, 0, 1) for b in (-1, 0, 1)]
    return np.asarray(pts)


@dataclass
class _Parts:
    """Instances of one primitive collected before they go into the mesh (boxes: base = centre of the bottom face,
    size = length, width, height; blobs: base = centre, size = radii), with yaw, reflectivity and material where
    they vary per instance."""

    base: list = field(default_factory=list)
    size: list = field(default_factory=list)
    yaw: list = field(default_factory=list)
    refl: list = field(default_factory=list)
    mat: list = field(default_factory=list)

    def add(self, base, size, yaw: float | None = None, refl: float | None = None, mat: int | None = None) -> None:
        self.base.append(base)
        self.size.append(size)
        for dst, v in ((self.yaw, yaw), (self.refl, refl), (self.mat, mat)):
            if v is not None:
                dst.append(v)

    def __len__(self) -> int:
        return len(self.base)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(n, 3) base, (n, 3) size, (n,) yaw (zeros when no yaw was given)."""
        yaw = self.yaw if self.yaw else np.zeros(len(self.base))
        return _arr(self.base, 3), _arr(self.size, 3), _arr(yaw)


def _arr(v: list, width: int | None = None) -> np.ndarray:
    return np.asarray(v, np.float64).reshape(-1, width) if width else np.asarray(v, np.float64)


class _SlotList:
    """Slots collected while the town is built (see `Slots`)."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, kind: int, base, size, yaw: float, refl: float, presence: float, slide: float, mat: int) -> None:
        self.rows.append((kind, base, size, yaw, refl, presence, slide, mat))

    def slots(self) -> Slots:
        cols = list(zip(*self.rows, strict=True)) if self.rows else [[] for _ in range(8)]
        return Slots(
            kind=np.asarray(cols[0], np.int64),
            base=_arr(list(cols[1]), 3),
            size=_arr(list(cols[2]), 3),
            yaw=_arr(list(cols[3])),
            refl=_arr(list(cols[4])),
            presence=_arr(list(cols[5])),
            slide=_arr(list(cols[6])),
            material=np.asarray(cols[7], np.int64),
        )


class _Street:
    """One street edge: positions and directions along its centre line."""

    def __init__(self, polyline: np.ndarray, half_width: float) -> None:
        self.pl = polyline
        self.hw = half_width
        self.seg = np.diff(polyline, axis=0)
        self.seg_len = np.linalg.norm(self.seg, axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.total = self.cum[-1]

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """Centre-line point and unit tangent s metres along the street."""
        s = float(np.clip(s, 0.0, self.cum[-1] - 1e-6))
        i = int(np.searchsorted(self.cum, s, side="right") - 1)
        i = min(i, len(self.seg) - 1)
        t = (s - self.cum[i]) / max(self.seg_len[i], 1e-9)
        return self.pl[i] + t * self.seg[i], self.seg[i] / max(self.seg_len[i], 1e-9)

    def frame(self, s: float, side: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Centre-line point, tangent, unit normal towards `side` (+1 left, -1 right) and yaw, s metres along."""
        pt, tg = self.at(s)
        return pt, tg, np.array([-tg[1], tg[0]]) * side, float(np.arctan2(tg[1], tg[0]))


@dataclass
class _Lot:
    """A building plot along a street: where the house stands and how it faces the street."""

    pt: np.ndarray
    tg: np.ndarray
    nrm: np.ndarray
    yaw: float
    centre: np.ndarray
    w: float
    d: float
    h: float
    setback: float
    hw: float
    z0: float = 0.0
    height: float = 0.0


def _terrain(p: TownPreset, rng: np.random.Generator) -> Terrain:
    """Long hills and shorter undulations: the ground is never one plane, streets rise and fall."""
    wavelengths = np.concatenate([rng.uniform(180.0, 420.0, 3), rng.uniform(60.0, 140.0, 3)])
    angles = rng.uniform(0, 2 * np.pi, 6)
    k = (2 * np.pi / wavelengths)[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    amps = np.concatenate(
        [p.terrain_amplitude * rng.uniform(0.5, 1.0, 3) / 1.5, p.hills * rng.uniform(0.4, 1.0, 3) / 1.5]
    )
    return Terrain(amplitudes=amps, wavevectors=k, phases=rng.uniform(0, 2 * np.pi, 6))


class _TownBuilder:
    """The state of one town while it is built: one random stream, drawn in a fixed order by the steps of
    `generate_world`, the ground taken so far, and the objects collected for the mesh."""

    def __init__(self, p: TownPreset, rng: np.random.Generator, roads: RoadGraph, terrain: Terrain, size: float):
        self.p, self.rng, self.roads, self.terrain, self.size = p, rng, roads, terrain, size
        # Road centre-line samples with their half widths, to keep everything off the streets.
        samples = np.concatenate(roads.polylines)
        widths = zip(roads.polylines, roads.widths, strict=True)
        self.sample_hw = np.concatenate([np.full(len(pl), w / 2.0) for pl, w in widths])
        self.road_tree = cKDTree(samples)
        # Ground and objects reach 60 m past the outermost street, so no sensor sees the edge of the world nearby.
        self.half = float(np.abs(roads.nodes).max()) + 60.0
        self.occ = _Occupancy(2.0 * self.half)
        # Open areas (parks, plazas, parking lots): no buildings inside these discs.
        n_open = max(1, int(p.open_fraction * (size / np.mean(p.block)) ** 2))
        self.open_c = rng.uniform(-size / 2, size / 2, (n_open, 2))
        self.open_r = rng.uniform(0.4, 0.8, n_open) * np.mean(p.block)
        self.counts: dict[str, int] = {}
        self.curbs, self.buildings, self.roofs, self.relief = _Parts(), _Parts(), _Parts(), _Parts()
        self.trunks, self.crowns, self.poles, self.signs = _Parts(), _Parts(), _Parts(), _Parts()
        self.cars, self.hedges, self.clutter, self.fences = _Parts(), _Parts(), _Parts(), _Parts()
        self.shrubs = _Parts()
        self.slots = _SlotList()

    # --- queries -------------------------------------------------------------------------------------------------
    def road_clear(self, pts: np.ndarray, margin: float) -> bool:
        """True when every point is more than margin metres off the road surface."""
        d, idx = self.road_tree.query(pts, k=6)
        return bool(np.all(d > self.sample_hw[idx] + margin))

    def in_open(self, pt: np.ndarray) -> bool:
        return bool(np.any(np.linalg.norm(self.open_c - pt, axis=1) < self.open_r))

    def ground_z(self, pt: np.ndarray) -> float:
        return float(self.terrain.height(pt[0], pt[1]))

    # --- ground --------------------------------------------------------------------------------------------------
    def ground(self, mb: MeshBuilder) -> None:
        """The terrain as a height field with the road surface, raised sidewalks, a road crown and roughness."""
        p, rng = self.p, self.rng
        cell = 2.0 if self.size <= 700 else 3.0
        gxs = np.arange(-self.half, self.half + cell, cell)
        gx, gy = np.meshgrid(gxs, gxs)
        gz = self.terrain.height(gx, gy)
        d_road, idx = self.road_tree.query(np.stack([gx.ravel(), gy.ravel()], 1), k=1)
        excess = (d_road - self.sample_hw[idx]).reshape(gx.shape)
        gz = gz + np.where(excess > 0.0, 0.14, 0.0)  # sidewalks and verges sit at curb height
        # Road camber (the crown drains to the curbs; level with the terrain halfway to the curb, where cars drive)
        # and surface roughness fixed in the world: a perfectly smooth plane is not what real ground looks like,
        # and it lets scan matching drift in height.
        hw_grid = self.sample_hw[idx].reshape(gx.shape)
        gz = gz + np.where(excess < 0.0, -0.015 * (excess + 0.5 * hw_grid), 0.0)
        gz = gz + rng.normal(0.0, p.ground_roughness, gz.shape)
        ex = 0.25 * (excess[:-1, :-1] + excess[1:, :-1] + excess[:-1, 1:] + excess[1:, 1:])
        road, walk = int(Material.ROAD), int(Material.SIDEWALK)
        mat = np.where(ex < 0.0, road, np.where(ex < p.sidewalk, walk, int(p.ground)))
        refl_table = np.zeros(N_MATERIALS)
        refl_table[[Material.ROAD, Material.SIDEWALK, Material.GROUND]] = [0.36, 0.4, 0.42]
        refl = refl_table[mat] * rng.uniform(0.85, 1.15, mat.shape)
        mb.add_grid(gxs, gxs, gz, mat, refl)

    # --- along every street side ---------------------------------------------------------------------------------
    def streets(self) -> None:
        """Both sides of every street: curbs, roadside barriers, buildings, trees, clutter, poles, parked cars."""
        for e in range(len(self.roads.edges)):
            street = _Street(self.roads.polylines[e], self.roads.widths[e] / 2.0)
            for side in (-1.0, 1.0):
                self._curbs(street, side)
                noise_wall = self.rng.random() < self.p.noise_wall_prob
                if self.p.guard_rail or noise_wall:
                    self._roadside(street, side, noise_wall)
                self._street_front(street, side, noise_wall)
                self._street_trees(street, side)
                self._street_clutter(street, side)
                self._construction_barriers(street, side)
                self._poles(street, side)
                if self.p.curb_parking:
                    self._curb_cars(street, side)

    def _curbs(self, st: _Street, side: float) -> None:
        for s0 in np.arange(st.hw + 1.0, st.total - st.hw - 1.0, 4.0):
            pt, _, nrm, yaw = st.frame(s0 + 2.0, side)
            c = pt + nrm * (st.hw + 0.12)
            self.curbs.add([c[0], c[1], self.ground_z(c) - 0.1], [4.0, 0.25, 0.26], yaw)

    def _roadside(self, st: _Street, side: float, noise_wall: bool) -> None:
        """Highways: a guard rail along the edge, and on some sides a noise wall of identical panels."""
        for s0 in np.arange(st.hw + 2.0, st.total - st.hw - 2.0, 4.0):
            pt, tg, nrm, yaw = st.frame(s0 + 2.0, side)
            if self.p.guard_rail:
                c = pt + nrm * (st.hw + 0.6)
                self.fences.add([c[0], c[1], self.ground_z(c) + 0.45], [4.0, 0.08, 0.32], yaw, mat=int(Material.POLE))
                post = [c[0] + nrm[0] * 0.08, c[1] + nrm[1] * 0.08, self.ground_z(c) - 0.1]
                self.poles.add(post, [0.1, 0.1, 0.8], yaw)
            if noise_wall:
                c = pt + nrm * (st.hw + self.p.sidewalk + 1.5)
                if self.occ.claim(c, 4.0, 0.5, yaw):
                    self.fences.add([c[0], c[1], self.ground_z(c) - 0.3], [3.9, 0.15, 4.0], yaw, mat=int(Material.WALL))
                    post = [c[0] + tg[0] * 1.98, c[1] + tg[1] * 1.98, self.ground_z(c) - 0.3]
                    self.poles.add(post, [0.2, 0.3, 4.2], yaw)

    def _street_front(self, st: _Street, side: float, noise_wall: bool) -> None:
        """Buildings along the street side (none behind a noise wall), each with what its plot holds."""
        p, rng, hw, total = self.p, self.rng, st.hw, st.total
        s = hw + 6.0 + rng.uniform(0.0, 4.0)
        while s < total - hw - 6.0 and not noise_wall:
            w, d, h = _u(rng, p.frontage), _u(rng, p.depth), _u(rng, p.height)
            sb = _u(rng, p.setback)
            if s + w > total - hw - 4.0:
                w = total - hw - 4.0 - s
            if w < 6.0:
                break
            pt, tg, nrm, yaw = st.frame(s + w / 2, side)
            centre = pt + nrm * (hw + p.sidewalk + sb + d / 2)
            ok = not self.in_open(centre) and self.road_clear(_rect_corners(centre, w, d, yaw), p.sidewalk + 0.5)
            if ok and self.occ.claim(centre, w + 1.0, d + 1.0, yaw):
                lot = _Lot(pt, tg, nrm, yaw, centre, w, d, h, sb, hw)
                self._house(lot)
                if rng.random() < p.relief_prob:
                    self._facade_relief(lot)
                if not p.curb_parking and rng.random() < p.parked_car_prob:
                    self._driveway_car(lot)
                if rng.random() < p.garage_prob and sb > 3.0:
                    self._garage(lot)
                self._garden(lot)
            s += w + _u(rng, p.gap)

    def _house(self, lot: _Lot) -> None:
        """The main building of a plot, a gable roof on some, and an L-shaped wing behind on some."""
        p, rng = self.p, self.rng
        corners = _rect_corners(lot.centre, lot.w, lot.d, lot.yaw)
        lot.z0 = min(self.ground_z(q) for q in corners) - 0.5
        zt = max(self.ground_z(q) for q in corners)
        lot.height = lot.h + (zt - lot.z0)
        r_fac = rng.uniform(0.2, 0.6)
        self.buildings.add([lot.centre[0], lot.centre[1], lot.z0], [lot.w, lot.d, lot.height], lot.yaw, r_fac)
        self._maybe_roof(lot.centre, lot.w, lot.d, lot.yaw, lot.z0 + lot.height)
        if rng.random() < p.wing_prob:
            ww, wd = rng.uniform(0.3, 0.6) * lot.w, rng.uniform(0.4, 0.9) * lot.d
            off = rng.uniform(-0.5, 0.5) * (lot.w - ww)
            wc = lot.centre + lot.nrm * (lot.d / 2 + wd / 2 - 0.2) + off * lot.tg
            if self.road_clear(_rect_corners(wc, ww, wd, lot.yaw), 1.0) and self.occ.claim(wc, ww, wd, lot.yaw):
                self.buildings.add([wc[0], wc[1], lot.z0], [ww, wd, lot.height * rng.uniform(0.5, 1.0)], lot.yaw, r_fac)

    def _maybe_roof(self, c: np.ndarray, w: float, d: float, yaw: float, z: float) -> None:
        """A gable roof on a building top at height z, with the preset's probability."""
        rng = self.rng
        if rng.random() < self.p.gable_prob:
            self.roofs.add([c[0], c[1], z], [w + 0.6, d + 0.6, rng.uniform(1.5, 4.0)], yaw, rng.uniform(0.15, 0.45))

    def _facade_relief(self, lot: _Lot) -> None:
        """Pilasters or balconies on the street facade."""
        rng = self.rng
        spacing = rng.uniform(3.0, 6.0)
        n_rel = int(lot.w // spacing)
        balcony = rng.random() < 0.5
        for q in range(n_rel):
            u = -lot.w / 2 + (q + 0.5) * lot.w / n_rel
            fc = lot.centre - lot.nrm * (lot.d / 2) + lot.tg * u
            if balcony:
                for fl in np.arange(3.2, lot.h - 1.0, 3.1):
                    fc2 = fc - lot.nrm * 0.6
                    self.relief.add([fc2[0], fc2[1], lot.z0 + 0.5 + fl], [min(spacing * 0.6, 3.0), 1.2, 0.9], lot.yaw)
            else:
                fc2 = fc - lot.nrm * 0.2
                self.relief.add([fc2[0], fc2[1], lot.z0], [0.6, 0.5, lot.height], lot.yaw)

    def _driveway_car(self, lot: _Lot) -> None:
        """A car parked in front of a house (presets without kerb parking); there or not per visit."""
        p, rng = self.p, self.rng
        off = lot.hw + p.sidewalk + min(lot.setback, 5.0) / 2 + 0.3
        cc = lot.pt + lot.nrm * off + lot.tg * rng.uniform(-lot.w / 3, lot.w / 3)
        if self.occ.claim(cc, 2.0, 4.6, lot.yaw):
            base = [cc[0], cc[1], self.ground_z(cc)]
            self.cars.add(base, None)
            mat = int(Material.CAR)
            self.slots.add(SLOT_CAR, base, [4.5, 1.9, 1.5], lot.yaw + np.pi / 2, rng.uniform(0.1, 0.8), 0.75, 0.5, mat)

    def _garage(self, lot: _Lot) -> None:
        """A garage beside the house, open to the street; its door is open or shut per visit."""
        gw, gd, gh = 3.2, 6.0, 2.6
        yaw, tg, nrm = lot.yaw, lot.tg, lot.nrm
        gc = lot.centre + tg * (lot.w / 2 + gw / 2 + 0.3)
        if not (self.road_clear(_rect_corners(gc, gw, gd, yaw), 1.0) and self.occ.claim(gc, gw + 0.4, gd, yaw)):
            return
        gz = self.ground_z(gc) - 0.2
        back = gc + nrm * (gd / 2 - 0.1)
        self.relief.add([back[0], back[1], gz], [gw, 0.2, gh], yaw)
        for sgn in (-1.0, 1.0):
            sc = gc + tg * sgn * (gw / 2 - 0.1)
            self.relief.add([sc[0], sc[1], gz], [0.2, gd, gh], yaw)
        self.relief.add([gc[0], gc[1], gz + gh], [gw, gd, 0.2], yaw)
        door = gc - nrm * (gd / 2 - 0.15)
        refl = self.rng.uniform(0.3, 0.8)
        self.slots.add(
            SLOT_DOOR, [door[0], door[1], gz], [gw - 0.4, 0.08, gh - 0.1], yaw, refl, 0.5, 0.0, int(Material.WALL)
        )

    def _garden(self, lot: _Lot) -> None:
        """Bushes in the front garden and a hedge, fence or low wall along the plot front."""
        p, rng, sb, w = self.p, self.rng, lot.setback, lot.w
        front = lot.hw + p.sidewalk
        for _ in range(int(rng.poisson(p.garden_bushes)) if sb > 2.5 else 0):
            br = rng.uniform(0.5, 1.4)
            bc = lot.pt + lot.nrm * (front + rng.uniform(1.0, sb - 0.5)) + lot.tg * rng.uniform(-w / 2, w / 2)
            if self.occ.claim(bc, 2 * br, 2 * br, 0.0):
                self.crowns.add(
                    [bc[0], bc[1], self.ground_z(bc) + 0.5 * br],
                    [br, br * rng.uniform(0.7, 1.3), br * rng.uniform(0.6, 1.0)],
                )
        r_front = rng.random()
        if sb > 2.0 and r_front < p.hedge_prob + p.fence_prob:
            hc = lot.pt + lot.nrm * (front + 0.6)
            if self.occ.claim(hc, w * 0.8, 0.8, lot.yaw):
                if r_front < p.hedge_prob:
                    dims = [w * 0.8, rng.uniform(0.6, 1.2), rng.uniform(0.9, 1.9)]
                    self._front_line(self.hedges, hc, lot.tg, lot.yaw, dims, self.ground_z(hc) - 0.2, None)
                else:
                    dims = [w * 0.8, 0.08, rng.uniform(1.0, 1.9)]
                    mat = int(Material.FENCE)
                    self._front_line(self.fences, hc, lot.tg, lot.yaw, dims, self.ground_z(hc) - 0.2, mat)
        elif rng.random() < p.wall_prob:
            hc = lot.pt + lot.nrm * (front + 0.4)
            if self.occ.claim(hc, w, 0.4, lot.yaw):
                dims = [w, 0.35, rng.uniform(0.6, 2.5)]
                self._front_line(self.fences, hc, lot.tg, lot.yaw, dims, self.ground_z(hc) - 0.3, int(Material.WALL))

    def _front_line(
        self, dst: _Parts, c: np.ndarray, tg: np.ndarray, yaw: float, dims: list, z: float, mat: int | None
    ) -> None:
        """A hedge, fence or wall along a plot front; long ones get a 3 m gate in the middle (open or shut)."""
        rng = self.rng
        length = dims[0]
        parts = [(c, length)]
        if length > 9.0 and rng.random() < 0.6:
            half_len = (length - 3.0) / 2.0
            parts = [(c + tg * sgn * (1.5 + half_len / 2), half_len) for sgn in (-1.0, 1.0)]
            gate_mat = int(Material.FENCE if mat == int(Material.FENCE) else Material.WALL)
            gate = [3.0, 0.06, min(dims[2], 1.6)]
            self.slots.add(SLOT_GATE, [c[0], c[1], z + 0.1], gate, yaw, rng.uniform(0.2, 0.6), 0.6, 0.0, gate_mat)
        for q, part_len in parts:
            dst.add([q[0], q[1], z], [part_len, dims[1], dims[2]], yaw, mat=mat)

    def _street_trees(self, st: _Street, side: float) -> None:
        p, rng = self.p, self.rng
        s_tree = st.hw + 5.0 + rng.uniform(0, p.street_tree_spacing)
        while s_tree < st.total - st.hw - 5.0:
            if rng.random() < p.street_tree_prob:
                pt, _, nrm, _ = st.frame(s_tree, side)
                c = pt + nrm * (st.hw + min(p.sidewalk * 0.6, 1.8) + 0.3)
                if self.road_clear(c[None], 0.8) and self.occ.claim(c, 1.0, 1.0, 0.0):
                    th = rng.uniform(2.0, 4.0)
                    cr = rng.uniform(1.5, 3.5)
                    self._tree(c, 0.35, th, cr, rng.uniform(0.8, 1.2), rng.uniform(0.7, 1.1))
            s_tree += p.street_tree_spacing * rng.uniform(0.7, 1.3)

    def _tree(self, c: np.ndarray, trunk: float, th: float, cr: float, s1: float, s2: float) -> None:
        """A trunk of width `trunk` and a crown of radius cr (squashed by s1, s2) at height th above the ground."""
        gz = self.ground_z(c)
        self.trunks.add([c[0], c[1], gz - 0.2], [trunk, trunk, th + cr])
        self.crowns.add([c[0], c[1], gz + th + cr * 0.8], [cr, cr * s1, cr * s2])

    def _street_clutter(self, st: _Street, side: float) -> None:
        """Bins, bollards, benches, crates, hydrants, planters, low walls, bike stands along the sidewalk."""
        p, rng = self.p, self.rng
        s_cl = st.hw + 3.0 + rng.exponential(p.clutter_spacing)
        while s_cl < st.total - st.hw - 3.0:
            pt, _, nrm, yaw = st.frame(s_cl, side)
            c = pt + nrm * (st.hw + rng.uniform(0.5, max(p.sidewalk - 0.4, 0.6)))
            kind = int(rng.integers(len(_CLUTTER)))
            dims = _CLUTTER[kind] * rng.uniform(0.8, 1.2, 3)
            if self.road_clear(c[None], 0.3) and self.occ.claim(c, dims[0], dims[1], yaw):
                base = [c[0], c[1], self.ground_z(c) - 0.1]
                size = dims + np.array([0.0, 0.0, 0.1])
                if kind in _MOVABLE:
                    yaw_k = yaw + rng.uniform(-0.3, 0.3)
                    mat = int(Material.WALL)
                    self.slots.add(SLOT_ITEM, base, size, yaw_k, rng.uniform(0.15, 0.7), p.item_prob, 0.6, mat)
                else:
                    self.clutter.add(base, size, yaw, rng.uniform(0.15, 0.7))
            s_cl += rng.exponential(p.clutter_spacing) + 1.0

    def _construction_barriers(self, st: _Street, side: float) -> None:
        """Barriers at the road edge: there on some visits only."""
        rng, hw = self.rng, st.hw
        for _ in range(int(rng.poisson(st.total / 150.0))):
            pt, _, nrm, yaw = st.frame(rng.uniform(hw + 5.0, max(st.total - hw - 5.0, hw + 5.1)), side)
            c = pt + nrm * (hw - 0.4)
            size = [rng.uniform(2.0, 6.0), 0.4, 1.0]
            mat = int(Material.SIGN)
            self.slots.add(
                SLOT_ITEM, [c[0], c[1], self.ground_z(c)], size, yaw, 0.85, 0.25 * self.p.item_prob, 1.0, mat
            )

    def _poles(self, st: _Street, side: float) -> None:
        """Street lights with an arm over the road, and signs."""
        p, rng = self.p, self.rng
        s_pole = st.hw + 3.0 + rng.uniform(0, p.pole_spacing)
        while s_pole < st.total - st.hw - 3.0:
            pt, _, nrm, yaw = st.frame(s_pole, side)
            c = pt + nrm * (st.hw + 0.6)
            if self.occ.claim(c, 0.6, 0.6, 0.0):
                z = self.ground_z(c) - 0.2
                if rng.random() < 0.6:
                    ph = rng.uniform(6.0, 9.0)
                    self.poles.add([c[0], c[1], z], [0.22, 0.22, ph], yaw)
                    arm = c - nrm * 1.2
                    self.poles.add([arm[0], arm[1], z + ph - 0.15], [0.15, 2.4, 0.15], yaw)
                else:
                    self.poles.add([c[0], c[1], z], [0.08, 0.08, 2.6], yaw)
                    self.signs.add([c[0], c[1], z + 2.2], [0.05, 0.7, 0.7], yaw)
            s_pole += p.pole_spacing * rng.uniform(0.6, 1.4)

    def _curb_cars(self, st: _Street, side: float) -> None:
        """Cars parked along the curb lane; each there or not, moved, another size per visit."""
        p, rng = self.p, self.rng
        s_car = st.hw + 8.0 + rng.uniform(0, 6.0)
        while s_car < st.total - st.hw - 8.0:
            pt, _, nrm, yaw = st.frame(s_car, side)
            c = pt + nrm * (st.hw - 1.25)
            base = [c[0], c[1], self.ground_z(c)]
            self.cars.add(base, None)
            size = [rng.uniform(3.9, 5.0), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.8)]
            self.slots.add(SLOT_CAR, base, size, yaw, rng.uniform(0.1, 0.8), p.parked_car_prob, 0.6, int(Material.CAR))
            s_car += rng.uniform(5.5, 7.5)

    # --- inside the blocks ---------------------------------------------------------------------------------------
    def infill(self) -> None:
        """Buildings behind the street fronts, inside the blocks."""
        p, rng, half = self.p, self.rng, self.half
        n_inf = int(p.infill * (2 * half) ** 2 / 1e4)
        for c, w, d, h, yaw in zip(
            rng.uniform(-half, half, (n_inf, 2)),
            _u(rng, p.frontage, n_inf),
            _u(rng, p.depth, n_inf),
            _u(rng, p.height, n_inf),
            rng.uniform(0, np.pi, n_inf),
            strict=True,
        ):
            corners = _rect_corners(c, w, d, yaw)
            if (
                self.in_open(c)
                or not self.road_clear(corners, p.sidewalk + 6.0)
                or not self.occ.claim(c, w + 2.0, d + 2.0, yaw)
            ):
                continue
            z0 = min(self.ground_z(q) for q in corners) - 0.5
            height = h * rng.uniform(0.8, 1.2) + max(self.ground_z(q) for q in corners) - z0
            self.buildings.add([c[0], c[1], z0], [w, d, height], yaw, rng.uniform(0.2, 0.6))
            self._maybe_roof(c, w, d, yaw, z0 + height)

    def park_trees(self) -> None:
        """Trees and bushes in open areas and back yards, where the ground is still free."""
        p, rng, half = self.p, self.rng, self.half
        n_park = int(p.park_tree_density * (2 * half) ** 2)
        cand = rng.uniform(-half, half, (n_park, 2))
        cr_all = rng.uniform(1.5, 4.0, n_park)
        th_all = rng.uniform(1.5, 4.0, n_park)
        bush = rng.random(n_park) < 0.35
        sq = rng.uniform(0.7, 1.2, (n_park, 2))
        for c, cr, th, is_bush, (s1, s2) in zip(cand, cr_all, th_all, bush, sq, strict=True):
            foot = 2.0 * cr if is_bush else 1.2
            if not (self.road_clear(c[None], 1.5 + cr * 0.5) and self.occ.claim(c, foot, foot, 0.0)):
                continue
            if is_bush:
                self.crowns.add([c[0], c[1], self.ground_z(c) + 0.3 * cr], [cr * 0.5, cr * 0.5 * s1, cr * 0.4 * s2])
            else:
                self._tree(c, 0.4, th, cr, s1, s2)

    def shrubs_on_free_ground(self) -> None:
        """Shrubs and tufts on free ground: low, porous clutter that breaks up the ground plane."""
        p, rng, half = self.p, self.rng, self.half
        n_shrub = int(p.shrubs * (2 * half) ** 2 / 100.0)
        for c, sr in zip(rng.uniform(-half, half, (n_shrub, 2)), rng.uniform(0.3, 0.9, n_shrub), strict=True):
            if self.road_clear(c[None], 0.8 + sr) and self.occ.claim(c, 2 * sr, 2 * sr, 0.0):
                self.shrubs.add(
                    [c[0], c[1], self.ground_z(c) + 0.3 * sr],
                    [sr, sr * rng.uniform(0.7, 1.3), sr * rng.uniform(0.5, 0.9)],
                )
        self.counts["shrubs"] = len(self.shrubs)

    # --- into the mesh -------------------------------------------------------------------------------------------
    def mesh(self, mb: MeshBuilder) -> int:
        """Every collected object into the mesh, in a fixed order; returns the first face of the tree crowns."""
        mb.add_boxes(*self.curbs.arrays(), Material.CURB, 0.45)
        mb.add_boxes(*self.buildings.arrays(), Material.FACADE, _arr(self.buildings.refl))
        mb.add_prisms(*self.roofs.arrays(), Material.ROOF, _arr(self.roofs.refl))
        mb.add_boxes(*self.relief.arrays(), Material.FACADE, 0.35)
        mb.add_boxes(*self.trunks.arrays(), Material.TRUNK, 0.3)
        crown_first = mb.n_faces
        mb.add_blobs(*self.crowns.arrays()[:2], self.rng, Material.FOLIAGE, 0.45)
        mb.add_boxes(*self.poles.arrays(), Material.POLE, 0.5)
        mb.add_boxes(*self.signs.arrays(), Material.SIGN, 0.95)
        mb.add_boxes(*self.clutter.arrays(), Material.WALL, _arr(self.clutter.refl))
        mb.add_boxes(*self.hedges.arrays(), Material.HEDGE, 0.4)
        mb.add_blobs(*self.shrubs.arrays()[:2], self.rng, Material.HEDGE, 0.4)
        fm = np.asarray(self.fences.mat, np.int64)
        fb, fs, fy = self.fences.arrays()
        for m in (Material.FENCE, Material.WALL, Material.POLE):
            sel = fm == int(m)
            mb.add_boxes(fb[sel], fs[sel], fy[sel], m, 0.35)
        self.counts.update(
            buildings=len(self.buildings),
            trees=len(self.trunks),
            bushes=len(self.crowns) - len(self.trunks),
            poles=len(self.poles),
            cars=len(self.cars),
            hedges=len(self.hedges),
            street_objects=len(self.clutter),
            fences_walls=len(self.fences),
        )
        return crown_first


def generate_world(preset: str = "urban", seed: int = 0, size: float = 400.0) -> World:
    """A town of about size x size metres of the given preset (see `PRESETS`).

    The steps draw from one random stream in a fixed order: roads, terrain, open areas, ground, street sides,
    inner buildings, park trees, shrubs, then the crown and shrub shapes as the mesh is built.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
    if not np.isfinite(size) or size < 100.0 or size > 5000.0:
        raise ValueError(f"world size must be within 100..5000 m, got {size}")
    p = PRESETS[preset]
    rng = np.random.default_rng([int(seed), 0x5EED])
    roads = _make_roads(p, rng, size)
    terrain = _terrain(p, rng)
    town = _TownBuilder(p, rng, roads, terrain, size)
    mb = MeshBuilder()
    town.ground(mb)
    town.streets()
    town.infill()
    town.park_trees()
    town.shrubs_on_free_ground()
    crown_first = town.mesh(mb)
    slots = town.slots.slots()
    town.counts.update(changing_objects=len(slots), gates_doors=int(np.sum(slots.kind >= SLOT_GATE)))
    verts, faces, material, reflectivity = mb.build()
    return World(
        preset=preset,
        seed=int(seed),
        size=float(size),
        vertices=verts,
        faces=faces,
        face_material=material,
        face_reflectivity=reflectivity,
        roads=roads,
        terrain=terrain,
        counts=town.counts,
        slots=slots,
        crowns=(crown_first, len(_BLOB_F_COUNT), _arr(town.crowns.base, 3)[:, :2].copy()),
    )
