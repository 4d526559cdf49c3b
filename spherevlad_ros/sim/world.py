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
        parked_car_prob=0.75,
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
        shrubs=0.15,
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
        parked_car_prob=0.5,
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
        shrubs=0.4,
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
        parked_car_prob=0.4,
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
        shrubs=0.4,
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
    clearance = 3.3 if p.curb_parking else 1.4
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


def generate_world(preset: str = "urban", seed: int = 0, size: float = 400.0) -> World:
    """A town of about size x size metres of the given preset (see `PRESETS`)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
    if not np.isfinite(size) or size < 100.0 or size > 5000.0:
        raise ValueError(f"world size must be within 100..5000 m, got {size}")
    p = PRESETS[preset]
    rng = np.random.default_rng([int(seed), 0x5EED])
    roads = _make_roads(p, rng, size)
    # Long hills and shorter undulations: the ground is never one plane, streets rise and fall.
    wavelengths = np.concatenate([rng.uniform(180.0, 420.0, 3), rng.uniform(60.0, 140.0, 3)])
    angles = rng.uniform(0, 2 * np.pi, 6)
    k = (2 * np.pi / wavelengths)[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    amps = np.concatenate(
        [p.terrain_amplitude * rng.uniform(0.5, 1.0, 3) / 1.5, p.hills * rng.uniform(0.4, 1.0, 3) / 1.5]
    )
    terrain = Terrain(amplitudes=amps, wavevectors=k, phases=rng.uniform(0, 2 * np.pi, 6))
    mb = MeshBuilder()
    counts: dict[str, int] = {}

    # Road centre-line samples with their half widths, to keep everything off the streets.
    samples = np.concatenate(roads.polylines)
    sample_hw = np.concatenate([np.full(len(pl), w / 2.0) for pl, w in zip(roads.polylines, roads.widths, strict=True)])
    road_tree = cKDTree(samples)

    def road_clear(pts: np.ndarray, margin: float) -> bool:
        d, idx = road_tree.query(pts, k=6)
        return bool(np.all(d > sample_hw[idx] + margin))

    # Ground and objects reach 60 m past the outermost street, so no sensor ever sees the edge of the world nearby.
    half = float(np.abs(roads.nodes).max()) + 60.0
    occ = _Occupancy(2.0 * half)
    # Open areas (parks, plazas, parking lots): no buildings inside these discs.
    n_open = max(1, int(p.open_fraction * (size / np.mean(p.block)) ** 2))
    open_c = rng.uniform(-size / 2, size / 2, (n_open, 2))
    open_r = rng.uniform(0.4, 0.8, n_open) * np.mean(p.block)

    def in_open(pt: np.ndarray) -> bool:
        return bool(np.any(np.linalg.norm(open_c - pt, axis=1) < open_r))

    # --- terrain with road surface and raised sidewalks --------------------------------------------------------
    cell = 2.0 if size <= 700 else 3.0
    gxs = np.arange(-half, half + cell, cell)
    gx, gy = np.meshgrid(gxs, gxs)
    gz = terrain.height(gx, gy)
    d_road, idx = road_tree.query(np.stack([gx.ravel(), gy.ravel()], 1), k=1)
    excess = (d_road - sample_hw[idx]).reshape(gx.shape)
    gz = gz + np.where(excess > 0.0, 0.14, 0.0)  # sidewalks and verges sit at curb height
    # Road camber (the crown drains to the curbs; level with the terrain halfway to the curb, where cars drive)
    # and surface roughness fixed in the world: a perfectly smooth plane is not what real ground looks like, and
    # it lets scan matching drift in height.
    hw_grid = sample_hw[idx].reshape(gx.shape)
    gz = gz + np.where(excess < 0.0, -0.015 * (excess + 0.5 * hw_grid), 0.0)
    gz = gz + rng.normal(0.0, p.ground_roughness, gz.shape)
    ex = 0.25 * (excess[:-1, :-1] + excess[1:, :-1] + excess[:-1, 1:] + excess[1:, 1:])
    mat = np.where(ex < 0.0, int(Material.ROAD), np.where(ex < p.sidewalk, int(Material.SIDEWALK), int(p.ground)))
    refl_table = np.zeros(N_MATERIALS)
    refl_table[[Material.ROAD, Material.SIDEWALK, Material.GROUND]] = [0.36, 0.4, 0.42]
    refl = refl_table[mat] * rng.uniform(0.85, 1.15, mat.shape)
    mb.add_grid(gxs, gxs, gz, mat, refl)

    # --- along every street side: curbs, buildings, trees, poles, cars, hedges, fences -------------------------
    curbs_b, curbs_s, curbs_y = [], [], []
    bld: dict[str, list] = {k: [] for k in ("b", "s", "y", "r")}
    roofs: dict[str, list] = {k: [] for k in ("b", "s", "y", "r")}
    relief: dict[str, list] = {k: [] for k in ("b", "s", "y")}
    trunks: dict[str, list] = {k: [] for k in ("b", "s")}
    crowns: dict[str, list] = {k: [] for k in ("c", "r")}
    poles: dict[str, list] = {k: [] for k in ("b", "s", "y")}
    signs: dict[str, list] = {k: [] for k in ("b", "s", "y")}
    cars: dict[str, list] = {k: [] for k in ("b", "s", "y", "r")}
    hedges: dict[str, list] = {k: [] for k in ("b", "s", "y")}
    clutter: dict[str, list] = {k: [] for k in ("b", "s", "y", "r")}
    fences: dict[str, list] = {k: [] for k in ("b", "s", "y", "m")}
    slot: dict[str, list] = {k: [] for k in ("k", "b", "s", "y", "r", "p", "l", "m")}

    def front_line(dst: dict, c: np.ndarray, tg: np.ndarray, yaw: float, dims: list, z: float, mat) -> None:
        """A hedge, fence or wall along a plot front; long ones get a 3 m gate in the middle (open or shut)."""
        length = dims[0]
        parts = [(c, length)]
        if length > 9.0 and rng.random() < 0.6:
            half_len = (length - 3.0) / 2.0
            parts = [(c + tg * sgn * (1.5 + half_len / 2), half_len) for sgn in (-1.0, 1.0)]
            add_slot(
                SLOT_GATE,
                [c[0], c[1], z + 0.1],
                [3.0, 0.06, min(dims[2], 1.6)],
                yaw,
                rng.uniform(0.2, 0.6),
                0.6,
                0.0,
                int(Material.FENCE if mat == int(Material.FENCE) else Material.WALL),
            )
        for q, part_len in parts:
            dst["b"].append([q[0], q[1], z])
            dst["s"].append([part_len, dims[1], dims[2]])
            dst["y"].append(yaw)
            if mat is not None:
                dst["m"].append(mat)

    def add_slot(kind: int, b, sz, yaw: float, refl: float, presence: float, slide: float, mat: int) -> None:
        for key, v in zip("kbsyrplm", (kind, b, sz, yaw, refl, presence, slide, mat), strict=True):
            slot[key].append(v)

    def ground_z(pt: np.ndarray) -> float:
        return float(terrain.height(pt[0], pt[1]))

    for e in range(len(roads.edges)):
        pl = roads.polylines[e]
        hw = roads.widths[e] / 2.0
        seg = np.diff(pl, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        total = cum[-1]

        def at(s: float, pl=pl, cum=cum, seg=seg, seg_len=seg_len) -> tuple[np.ndarray, np.ndarray]:
            s = float(np.clip(s, 0.0, cum[-1] - 1e-6))
            i = int(np.searchsorted(cum, s, side="right") - 1)
            i = min(i, len(seg) - 1)
            t = (s - cum[i]) / max(seg_len[i], 1e-9)
            return pl[i] + t * seg[i], seg[i] / max(seg_len[i], 1e-9)

        for side in (-1.0, 1.0):
            # curb segments
            s_curb = np.arange(hw + 1.0, total - hw - 1.0, 4.0)
            for s0 in s_curb:
                pt, tg = at(s0 + 2.0)
                nrm = np.array([-tg[1], tg[0]]) * side
                c = pt + nrm * (hw + 0.12)
                curbs_b.append([c[0], c[1], ground_z(c) - 0.1])
                curbs_s.append([4.0, 0.25, 0.26])
                curbs_y.append(np.arctan2(tg[1], tg[0]))
            # Highways: a guard rail along the edge, and on some sides a noise wall of identical panels.
            noise_wall = rng.random() < p.noise_wall_prob
            if p.guard_rail or noise_wall:
                for s0 in np.arange(hw + 2.0, total - hw - 2.0, 4.0):
                    pt, tg = at(s0 + 2.0)
                    nrm = np.array([-tg[1], tg[0]]) * side
                    yaw0 = float(np.arctan2(tg[1], tg[0]))
                    if p.guard_rail:
                        c = pt + nrm * (hw + 0.6)
                        fences["b"] += [[c[0], c[1], ground_z(c) + 0.45]]
                        fences["s"] += [[4.0, 0.08, 0.32]]
                        fences["y"] += [yaw0]
                        fences["m"] += [int(Material.POLE)]
                        poles["b"].append([c[0] + nrm[0] * 0.08, c[1] + nrm[1] * 0.08, ground_z(c) - 0.1])
                        poles["s"].append([0.1, 0.1, 0.8])
                        poles["y"].append(yaw0)
                    if noise_wall:
                        c = pt + nrm * (hw + p.sidewalk + 1.5)
                        if occ.claim(c, 4.0, 0.5, yaw0):
                            fences["b"] += [[c[0], c[1], ground_z(c) - 0.3]]
                            fences["s"] += [[3.9, 0.15, 4.0]]
                            fences["y"] += [yaw0]
                            fences["m"] += [int(Material.WALL)]
                            poles["b"].append([c[0] + tg[0] * 1.98, c[1] + tg[1] * 1.98, ground_z(c) - 0.3])
                            poles["s"].append([0.2, 0.3, 4.2])
                            poles["y"].append(yaw0)
            # buildings
            s = hw + 6.0 + rng.uniform(0.0, 4.0)
            while s < total - hw - 6.0 and not noise_wall:
                w, d, h = _u(rng, p.frontage), _u(rng, p.depth), _u(rng, p.height)
                sb = _u(rng, p.setback)
                if s + w > total - hw - 4.0:
                    w = total - hw - 4.0 - s
                if w < 6.0:
                    break
                pt, tg = at(s + w / 2)
                yaw = float(np.arctan2(tg[1], tg[0]))
                nrm = np.array([-tg[1], tg[0]]) * side
                centre = pt + nrm * (hw + p.sidewalk + sb + d / 2)
                ok = not in_open(centre) and road_clear(_rect_corners(centre, w, d, yaw), p.sidewalk + 0.5)
                if ok and occ.claim(centre, w + 1.0, d + 1.0, yaw):
                    z0 = min(ground_z(q) for q in _rect_corners(centre, w, d, yaw)) - 0.5
                    zt = max(ground_z(q) for q in _rect_corners(centre, w, d, yaw))
                    height = h + (zt - z0)
                    r_fac = rng.uniform(0.2, 0.6)
                    bld["b"].append([centre[0], centre[1], z0])
                    bld["s"].append([w, d, height])
                    bld["y"].append(yaw)
                    bld["r"].append(r_fac)
                    if rng.random() < p.gable_prob:
                        roofs["b"].append([centre[0], centre[1], z0 + height])
                        roofs["s"].append([w + 0.6, d + 0.6, rng.uniform(1.5, 4.0)])
                        roofs["y"].append(yaw)
                        roofs["r"].append(rng.uniform(0.15, 0.45))
                    if rng.random() < p.wing_prob:
                        ww, wd = rng.uniform(0.3, 0.6) * w, rng.uniform(0.4, 0.9) * d
                        off = rng.uniform(-0.5, 0.5) * (w - ww)
                        wc = centre + nrm * (d / 2 + wd / 2 - 0.2) + off * tg
                        if road_clear(_rect_corners(wc, ww, wd, yaw), 1.0) and occ.claim(wc, ww, wd, yaw):
                            bld["b"].append([wc[0], wc[1], z0])
                            bld["s"].append([ww, wd, height * rng.uniform(0.5, 1.0)])
                            bld["y"].append(yaw)
                            bld["r"].append(r_fac)
                    if rng.random() < p.relief_prob:
                        # Pilasters or balconies on the street facade.
                        spacing = rng.uniform(3.0, 6.0)
                        n_rel = int(w // spacing)
                        balcony = rng.random() < 0.5
                        for q in range(n_rel):
                            u = -w / 2 + (q + 0.5) * w / n_rel
                            fc = centre - nrm * (d / 2) + tg * u
                            if balcony:
                                for fl in np.arange(3.2, h - 1.0, 3.1):
                                    fc2 = fc - nrm * 0.6
                                    relief["b"].append([fc2[0], fc2[1], z0 + 0.5 + fl])
                                    relief["s"].append([min(spacing * 0.6, 3.0), 1.2, 0.9])
                                    relief["y"].append(yaw)
                            else:
                                fc2 = fc - nrm * 0.2
                                relief["b"].append([fc2[0], fc2[1], z0])
                                relief["s"].append([0.6, 0.5, height])
                                relief["y"].append(yaw)
                    # Driveway car in front of houses.
                    if not p.curb_parking and rng.random() < p.parked_car_prob:
                        cc = pt + nrm * (hw + p.sidewalk + min(sb, 5.0) / 2 + 0.3) + tg * rng.uniform(-w / 3, w / 3)
                        if occ.claim(cc, 2.0, 4.6, yaw):
                            cars["b"].append([cc[0], cc[1], ground_z(cc)])
                            add_slot(
                                SLOT_CAR,
                                [cc[0], cc[1], ground_z(cc)],
                                [4.5, 1.9, 1.5],
                                yaw + np.pi / 2,
                                rng.uniform(0.1, 0.8),
                                0.75,
                                0.5,
                                int(Material.CAR),
                            )
                    # A garage beside the house, open to the street; its door is open or shut per visit.
                    if rng.random() < p.garage_prob and sb > 3.0:
                        gw, gd, gh = 3.2, 6.0, 2.6
                        gc = centre + tg * (w / 2 + gw / 2 + 0.3)
                        if road_clear(_rect_corners(gc, gw, gd, yaw), 1.0) and occ.claim(gc, gw + 0.4, gd, yaw):
                            gz = ground_z(gc) - 0.2
                            back = gc + nrm * (gd / 2 - 0.1)
                            relief["b"] += [[back[0], back[1], gz]]
                            relief["s"] += [[gw, 0.2, gh]]
                            relief["y"] += [yaw]
                            for sgn in (-1.0, 1.0):
                                sc = gc + tg * sgn * (gw / 2 - 0.1)
                                relief["b"].append([sc[0], sc[1], gz])
                                relief["s"].append([0.2, gd, gh])
                                relief["y"].append(yaw)
                            relief["b"].append([gc[0], gc[1], gz + gh])
                            relief["s"].append([gw, gd, 0.2])
                            relief["y"].append(yaw)
                            door = gc - nrm * (gd / 2 - 0.15)
                            add_slot(
                                SLOT_DOOR,
                                [door[0], door[1], gz],
                                [gw - 0.4, 0.08, gh - 0.1],
                                yaw,
                                rng.uniform(0.3, 0.8),
                                0.5,
                                0.0,
                                int(Material.WALL),
                            )
                    for _ in range(int(rng.poisson(p.garden_bushes)) if sb > 2.5 else 0):
                        br = rng.uniform(0.5, 1.4)
                        bc = pt + nrm * (hw + p.sidewalk + rng.uniform(1.0, sb - 0.5)) + tg * rng.uniform(-w / 2, w / 2)
                        if occ.claim(bc, 2 * br, 2 * br, 0.0):
                            crowns["c"].append([bc[0], bc[1], ground_z(bc) + 0.5 * br])
                            crowns["r"].append([br, br * rng.uniform(0.7, 1.3), br * rng.uniform(0.6, 1.0)])
                    # Hedge or fence along the front of the plot.
                    r_front = rng.random()
                    if sb > 2.0 and r_front < p.hedge_prob + p.fence_prob:
                        hc = pt + nrm * (hw + p.sidewalk + 0.6)
                        kind = hedges if r_front < p.hedge_prob else fences
                        if occ.claim(hc, w * 0.8, 0.8, yaw):
                            if kind is hedges:
                                dims = [w * 0.8, rng.uniform(0.6, 1.2), rng.uniform(0.9, 1.9)]
                                front_line(hedges, hc, tg, yaw, dims, ground_z(hc) - 0.2, None)
                            else:
                                dims = [w * 0.8, 0.08, rng.uniform(1.0, 1.9)]
                                front_line(fences, hc, tg, yaw, dims, ground_z(hc) - 0.2, int(Material.FENCE))
                    elif rng.random() < p.wall_prob:
                        hc = pt + nrm * (hw + p.sidewalk + 0.4)
                        if occ.claim(hc, w, 0.4, yaw):
                            dims = [w, 0.35, rng.uniform(0.6, 2.5)]
                            front_line(fences, hc, tg, yaw, dims, ground_z(hc) - 0.3, int(Material.WALL))
                s += w + _u(rng, p.gap)
            # Street trees and poles on the sidewalk, parked cars on the curb lane.
            s_tree = hw + 5.0 + rng.uniform(0, p.street_tree_spacing)
            while s_tree < total - hw - 5.0:
                if rng.random() < p.street_tree_prob:
                    pt, tg = at(s_tree)
                    nrm = np.array([-tg[1], tg[0]]) * side
                    c = pt + nrm * (hw + min(p.sidewalk * 0.6, 1.8) + 0.3)
                    if road_clear(c[None], 0.8) and occ.claim(c, 1.0, 1.0, 0.0):
                        th = rng.uniform(2.0, 4.0)
                        cr = rng.uniform(1.5, 3.5)
                        trunks["b"].append([c[0], c[1], ground_z(c) - 0.2])
                        trunks["s"].append([0.35, 0.35, th + cr])
                        crowns["c"].append([c[0], c[1], ground_z(c) + th + cr * 0.8])
                        crowns["r"].append([cr, cr * rng.uniform(0.8, 1.2), cr * rng.uniform(0.7, 1.1)])
                s_tree += p.street_tree_spacing * rng.uniform(0.7, 1.3)
            s_cl = hw + 3.0 + rng.exponential(p.clutter_spacing)
            while s_cl < total - hw - 3.0:
                pt, tg = at(s_cl)
                nrm = np.array([-tg[1], tg[0]]) * side
                c = pt + nrm * (hw + rng.uniform(0.5, max(p.sidewalk - 0.4, 0.6)))
                kind = int(rng.integers(len(_CLUTTER)))
                dims = _CLUTTER[kind] * rng.uniform(0.8, 1.2, 3)
                yaw = float(np.arctan2(tg[1], tg[0]))
                if road_clear(c[None], 0.3) and occ.claim(c, dims[0], dims[1], yaw):
                    base = [c[0], c[1], ground_z(c) - 0.1]
                    if kind in _MOVABLE:
                        add_slot(
                            SLOT_ITEM,
                            base,
                            dims + np.array([0.0, 0.0, 0.1]),
                            yaw + rng.uniform(-0.3, 0.3),
                            rng.uniform(0.15, 0.7),
                            p.item_prob,
                            0.6,
                            int(Material.WALL),
                        )
                    else:
                        clutter["b"].append(base)
                        clutter["s"].append(dims + np.array([0.0, 0.0, 0.1]))
                        clutter["y"].append(yaw)
                        clutter["r"].append(rng.uniform(0.15, 0.7))
                s_cl += rng.exponential(p.clutter_spacing) + 1.0
            # Construction barriers at the road edge: there on some visits only.
            for _ in range(int(rng.poisson(total / 150.0))):
                pt, tg = at(rng.uniform(hw + 5.0, max(total - hw - 5.0, hw + 5.1)))
                nrm = np.array([-tg[1], tg[0]]) * side
                c = pt + nrm * (hw - 0.4)
                add_slot(
                    SLOT_ITEM,
                    [c[0], c[1], ground_z(c)],
                    [rng.uniform(2.0, 6.0), 0.4, 1.0],
                    float(np.arctan2(tg[1], tg[0])),
                    0.85,
                    0.25 * p.item_prob,
                    1.0,
                    int(Material.SIGN),
                )
            s_pole = hw + 3.0 + rng.uniform(0, p.pole_spacing)
            while s_pole < total - hw - 3.0:
                pt, tg = at(s_pole)
                nrm = np.array([-tg[1], tg[0]]) * side
                c = pt + nrm * (hw + 0.6)
                yaw = float(np.arctan2(tg[1], tg[0]))
                if occ.claim(c, 0.6, 0.6, 0.0):
                    z = ground_z(c) - 0.2
                    if rng.random() < 0.6:  # street light with an arm over the road
                        ph = rng.uniform(6.0, 9.0)
                        poles["b"].append([c[0], c[1], z])
                        poles["s"].append([0.22, 0.22, ph])
                        poles["y"].append(yaw)
                        arm = c - nrm * 1.2
                        poles["b"].append([arm[0], arm[1], z + ph - 0.15])
                        poles["s"].append([0.15, 2.4, 0.15])
                        poles["y"].append(yaw)
                    else:  # sign
                        poles["b"].append([c[0], c[1], z])
                        poles["s"].append([0.08, 0.08, 2.6])
                        poles["y"].append(yaw)
                        signs["b"].append([c[0], c[1], z + 2.2])
                        signs["s"].append([0.05, 0.7, 0.7])
                        signs["y"].append(yaw)
                s_pole += p.pole_spacing * rng.uniform(0.6, 1.4)
            if p.curb_parking:
                s_car = hw + 8.0 + rng.uniform(0, 6.0)
                while s_car < total - hw - 8.0:
                    pt, tg = at(s_car)
                    nrm = np.array([-tg[1], tg[0]]) * side
                    c = pt + nrm * (hw - 1.25)
                    cars["b"].append([c[0], c[1], ground_z(c)])
                    add_slot(
                        SLOT_CAR,
                        [c[0], c[1], ground_z(c)],
                        [rng.uniform(3.9, 5.0), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.8)],
                        float(np.arctan2(tg[1], tg[0])),
                        rng.uniform(0.1, 0.8),
                        p.parked_car_prob,
                        0.6,
                        int(Material.CAR),
                    )
                    s_car += rng.uniform(5.5, 7.5)

    # Buildings behind the street fronts, inside the blocks.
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
        if in_open(c) or not road_clear(corners, p.sidewalk + 6.0) or not occ.claim(c, w + 2.0, d + 2.0, yaw):
            continue
        z0 = min(ground_z(q) for q in corners) - 0.5
        height = h * rng.uniform(0.8, 1.2) + max(ground_z(q) for q in corners) - z0
        bld["b"].append([c[0], c[1], z0])
        bld["s"].append([w, d, height])
        bld["y"].append(yaw)
        bld["r"].append(rng.uniform(0.2, 0.6))
        if rng.random() < p.gable_prob:
            roofs["b"].append([c[0], c[1], z0 + height])
            roofs["s"].append([w + 0.6, d + 0.6, rng.uniform(1.5, 4.0)])
            roofs["y"].append(yaw)
            roofs["r"].append(rng.uniform(0.15, 0.45))

    # Trees and bushes in open areas and back yards, where the ground is still free.
    n_park = int(p.park_tree_density * (2 * half) ** 2)
    cand = rng.uniform(-half, half, (n_park, 2))
    cr_all = rng.uniform(1.5, 4.0, n_park)
    th_all = rng.uniform(1.5, 4.0, n_park)
    bush = rng.random(n_park) < 0.35
    sq = rng.uniform(0.7, 1.2, (n_park, 2))
    for c, cr, th, is_bush, (s1, s2) in zip(cand, cr_all, th_all, bush, sq, strict=True):
        foot = 2.0 * cr if is_bush else 1.2
        if not (road_clear(c[None], 1.5 + cr * 0.5) and occ.claim(c, foot, foot, 0.0)):
            continue
        gz0 = ground_z(c)
        if is_bush:
            crowns["c"].append([c[0], c[1], gz0 + 0.3 * cr])
            crowns["r"].append([cr * 0.5, cr * 0.5 * s1, cr * 0.4 * s2])
        else:
            trunks["b"].append([c[0], c[1], gz0 - 0.2])
            trunks["s"].append([0.4, 0.4, th + cr])
            crowns["c"].append([c[0], c[1], gz0 + th + cr * 0.8])
            crowns["r"].append([cr, cr * s1, cr * s2])

    # Shrubs and tufts on free ground: low, porous clutter that breaks up the ground plane.
    n_shrub = int(p.shrubs * (2 * half) ** 2 / 100.0)
    shrub_c, shrub_r = [], []
    for c, sr in zip(rng.uniform(-half, half, (n_shrub, 2)), rng.uniform(0.3, 0.9, n_shrub), strict=True):
        if road_clear(c[None], 0.8 + sr) and occ.claim(c, 2 * sr, 2 * sr, 0.0):
            shrub_c.append([c[0], c[1], ground_z(c) + 0.3 * sr])
            shrub_r.append([sr, sr * rng.uniform(0.7, 1.3), sr * rng.uniform(0.5, 0.9)])
    counts["shrubs"] = len(shrub_c)

    def arr(v: list, width: int | None = None) -> np.ndarray:
        return np.asarray(v, np.float64).reshape(-1, width) if width else np.asarray(v, np.float64)

    mb.add_boxes(arr(curbs_b, 3), arr(curbs_s, 3), arr(curbs_y), Material.CURB, 0.45)
    mb.add_boxes(arr(bld["b"], 3), arr(bld["s"], 3), arr(bld["y"]), Material.FACADE, arr(bld["r"]))
    mb.add_prisms(arr(roofs["b"], 3), arr(roofs["s"], 3), arr(roofs["y"]), Material.ROOF, arr(roofs["r"]))
    mb.add_boxes(arr(relief["b"], 3), arr(relief["s"], 3), arr(relief["y"]), Material.FACADE, 0.35)
    mb.add_boxes(arr(trunks["b"], 3), arr(trunks["s"], 3), np.zeros(len(trunks["b"])), Material.TRUNK, 0.3)
    crown_first = mb.n_faces
    mb.add_blobs(arr(crowns["c"], 3), arr(crowns["r"], 3), rng, Material.FOLIAGE, 0.45)
    mb.add_boxes(arr(poles["b"], 3), arr(poles["s"], 3), arr(poles["y"]), Material.POLE, 0.5)
    mb.add_boxes(arr(signs["b"], 3), arr(signs["s"], 3), arr(signs["y"]), Material.SIGN, 0.95)
    mb.add_boxes(arr(clutter["b"], 3), arr(clutter["s"], 3), arr(clutter["y"]), Material.WALL, arr(clutter["r"]))
    mb.add_boxes(arr(hedges["b"], 3), arr(hedges["s"], 3), arr(hedges["y"]), Material.HEDGE, 0.4)
    mb.add_blobs(arr(shrub_c, 3), arr(shrub_r, 3), rng, Material.HEDGE, 0.4)
    fm = np.asarray(fences["m"], np.int64)
    for m in (Material.FENCE, Material.WALL, Material.POLE):
        sel = fm == int(m)
        mb.add_boxes(arr(fences["b"], 3)[sel], arr(fences["s"], 3)[sel], arr(fences["y"])[sel], m, 0.35)
    counts.update(
        buildings=len(bld["b"]),
        trees=len(trunks["b"]),
        bushes=len(crowns["c"]) - len(trunks["b"]),
        poles=len(poles["b"]),
        cars=len(cars["b"]),
        hedges=len(hedges["b"]),
        street_objects=len(clutter["b"]),
        fences_walls=len(fences["b"]),
    )
    slots = Slots(
        kind=np.asarray(slot["k"], np.int64),
        base=arr(slot["b"], 3),
        size=arr(slot["s"], 3),
        yaw=arr(slot["y"]),
        refl=arr(slot["r"]),
        presence=arr(slot["p"]),
        slide=arr(slot["l"]),
        material=np.asarray(slot["m"], np.int64),
    )
    counts.update(changing_objects=len(slots), gates_doors=int(np.sum(slots.kind >= SLOT_GATE)))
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
        counts=counts,
        slots=slots,
        crowns=(crown_first, len(_BLOB_F_COUNT), arr(crowns["c"], 3)[:, :2].copy()),
    )
