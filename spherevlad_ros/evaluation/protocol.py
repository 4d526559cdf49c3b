"""The SphereVLAD++ paper's evaluation protocol, run for several descriptors on the same data.

Database: submaps every `database_spacing` (~5 m) metres of a drive, built by the shared `SubmapBuilder`.
Query sets, each scored with Recall@1..25 and Recall@1% (`metrics.py`):

- "perturbed": one query per database submap, seen from a perturbed pose: translation uniform in
  [-3, 3] m along x and y of the submap frame, yaw uniform in [-30, 30] deg;
- "sweep_<yaw>": the viewpoint sweep, yaw fixed at 0, 15, ..., 180 deg, translation uniform in [-1, 1] m;
- "offset_<m>": the offset sweep, the query moved by exactly 0 / 1 / 2 / 3 m in a random direction, at a
  random yaw in [-180, 180) deg (the same draws at every offset, so "offset_0" is yaw alone);
- "density_<voxel>" (on request, `sets` must name "density"): the perturbed queries' poses (new draws),
  re-cropped from the raw map (scans merged without voxels) and voxelised at 0.1 / 0.25 / 0.4 / 0.8 m or
  kept raw ("density_raw"), against the same database: does the place come back whatever density the query's
  submapper makes. Raw queries are large (millions of points each on a dense sensor): limit `max_queries`;
- "revisits_same" / "revisits_reverse": natural revisits of the drive itself. Each database submap is a
  query against the submaps of its past (more than `revisit_exclude_m` metres of travel and
  `revisit_exclude_s` seconds before it); it is a revisit when one of them lies within the success radius,
  in the same direction when the headings differ by less than 45 deg, reverse when by more than 135 deg.
  With `one_sided_queries` (default, as the pipeline's `matching.one_sided_queries`) a revisit query and the
  database entries also have their cuts from the scans ahead of and behind their key pose; an entry's distance
  is the smallest over the nine pairs of views.

Every query of every set is also searched from four centres `shifted_queries_m` (2 m) ahead of, behind, left and
right of its own (the pipeline's `matching.shifted_queries_m`): against the entries and, for revisits, their cuts.

Where perturbed queries come from (`query_source`):

- "map" (default; any data): the map around the key pose, accumulated from the same scans as the database
  submap but over a radius larger by the largest offset, is re-cropped around the perturbed pose, rotated
  into its frame and voxel-downsampled again. This is "re-rendering from the map" for real data, which has
  no renderer.
- "render" (simulated drives only): the submap's scans are ray cast again by the simulator from poses moved
  by the same offset and yaw (`render_scans` of them per query, evenly spaced), then accumulated into the
  perturbed frame. Closer to a real second visit (new beam pattern and occlusions) and much slower.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.core.geometry import transform_points, yaw_matrix
from spherevlad_ros.core.matching import SHIFT_DIRECTIONS, shifted_views
from spherevlad_ros.core.submaps import (
    SIDES,
    Submap,
    SubmapCache,
    SubmapConfig,
    accumulate,
    build_query_cuts,
    build_submaps,
    crop_radius,
    iter_submaps,
    voxel_downsample,
)
from spherevlad_ros.descriptors.base import Descriptor
from spherevlad_ros.descriptors.spherevlad import SphereVladDescriptor
from spherevlad_ros.errors import ConfigError, DatasetError
from spherevlad_ros.evaluation.metrics import MAX_N, horizontal_distances, positives_within, recall_from_distances
from spherevlad_ros.model.snr import model_statistics
from spherevlad_ros.sim.render import render_scan

LOG = logging.getLogger(__name__)

QUERY_SOURCES = ("map", "render")
QUERY_SETS = ("perturbed", "sweep", "revisits", "offset", "density")
DEFAULT_SETS = ("perturbed", "sweep", "revisits", "offset")
_PERTURBED_SETS = {"perturbed", "sweep", "offset", "density"}


@dataclass
class ProtocolConfig:
    """Settings of the protocol (defaults: the paper's)."""

    database_spacing: float = 5.0
    window: float = SubmapConfig.window
    radius: float = SubmapConfig.radius
    voxel_size: float = SubmapConfig.voxel_size
    max_scans: int = SubmapConfig.max_scans
    success_radius: float = 5.0
    """A retrieved submap is correct within this horizontal distance (m); the paper uses 3 m on its Campus set."""
    perturb_translation: float = 3.0
    perturb_yaw_deg: float = 30.0
    sweep_yaws_deg: tuple[float, ...] = tuple(float(y) for y in range(0, 181, 15))
    sweep_translation: float = 1.0
    max_queries: int | None = None
    """At most this many queries per perturbed / sweep set (evenly spaced source submaps); None = all."""
    query_source: str = "map"
    render_scans: int = 5
    revisit_exclude_m: float = 50.0
    revisit_exclude_s: float = 0.0
    one_sided_queries: bool = True
    """Revisit queries are also searched with their one-sided cuts (the pipeline's `matching.one_sided_queries`)."""
    shifted_queries_m: float = 2.0
    """Every query is also searched from centres this far ahead, behind, left and right (the pipeline's
    `matching.shifted_queries_m`; 0: not)."""
    shifted_rings: int = 1
    """Rings of shifted centres, ring k at k * shifted_queries_m (the pipeline's `matching.shifted_rings`)."""
    same_direction_deg: float = 45.0
    reverse_direction_deg: float = 135.0
    max_n: int = MAX_N
    sets: tuple[str, ...] = DEFAULT_SETS
    seed: int = 0
    batch_size: int = 16
    snr_submaps: int = 64
    """Submaps used for the SNR diagnostic of SphereVLAD models (0 disables it)."""
    offset_sweep_m: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0)
    density_voxels: tuple[float, ...] = (0.1, 0.25, 0.4, 0.8, 0.0)
    """Query voxel sizes of the density sweep (0 = raw)."""

    def __post_init__(self) -> None:
        if self.query_source not in QUERY_SOURCES:
            raise ConfigError(f"query_source must be one of {QUERY_SOURCES}, got {self.query_source!r}")
        unknown = set(self.sets) - set(QUERY_SETS)
        if unknown:
            raise ConfigError(f"unknown query sets {sorted(unknown)}; choose from {QUERY_SETS}")
        if not self.success_radius > 0:
            raise ConfigError("success_radius must be > 0")
        if not 0.0 <= self.shifted_queries_m < float("inf"):
            raise ConfigError(f"shifted_queries_m must be finite metres >= 0, got {self.shifted_queries_m!r}")
        if isinstance(self.shifted_rings, bool) or not isinstance(self.shifted_rings, int) or self.shifted_rings < 1:
            raise ConfigError(f"shifted_rings must be an integer >= 1, got {self.shifted_rings!r}")
        self.sweep_yaws_deg = tuple(float(y) for y in self.sweep_yaws_deg)
        self.sets = tuple(self.sets)

    def submap_config(self, extra_radius: float = 0.0) -> SubmapConfig:
        return SubmapConfig(
            spacing=self.database_spacing,
            window=self.window,
            radius=self.radius + extra_radius,
            voxel_size=self.voxel_size,
            max_scans=self.max_scans,
        )

    @property
    def map_margin(self) -> float:
        """Extra radius of the source maps: the largest horizontal offset of a query, plus a voxel."""
        t = max([np.sqrt(2.0) * max(self.perturb_translation, self.sweep_translation), *self.offset_sweep_m])
        return float(t + self.voxel_size)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class QuerySet:
    """Queries of one kind: points in each query's own frame, its world pose, and which entries it may match."""

    name: str
    points: list[np.ndarray]
    poses: np.ndarray
    source: np.ndarray
    """(Q,) index of the database submap a query was made from (its own index for revisits)."""
    allowed: np.ndarray | None = None
    """(Q, M) bool: database entries the query may match (None = all)."""
    yaw: np.ndarray | None = None
    """(Q,) yaw perturbation (rad) of the query frame relative to its source submap."""
    reuse_database_descriptors: bool = False
    """Revisit queries are database submaps: their descriptors are the database rows `source`."""

    def __len__(self) -> int:
        return len(self.poses)


def perturbation(dx: float, dy: float, yaw: float) -> np.ndarray:
    """T_submap_query of a query displaced by (dx, dy) m and rotated by yaw (rad) in the submap frame."""
    T = yaw_matrix(yaw)
    T[:2, 3] = [dx, dy]
    return T


def _pick(n: int, limit: int | None) -> np.ndarray:
    if limit is None or limit >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max(1, limit)).round().astype(np.int64))


def _draw_perturbations(
    n: int, translation: float, yaw_deg: float | None, fixed_yaw_deg: float | None, rng: np.random.Generator
) -> np.ndarray:
    dxy = rng.uniform(-translation, translation, (n, 2))
    if fixed_yaw_deg is not None:
        yaw = np.full(n, np.deg2rad(fixed_yaw_deg))
    else:
        yaw = np.deg2rad(rng.uniform(-yaw_deg, yaw_deg, n))
    return np.stack([perturbation(dx, dy, y) for (dx, dy), y in zip(dxy, yaw, strict=True)]).reshape(n, 4, 4)


def requery_from_map(source_points: np.ndarray, T_submap_query: np.ndarray, radius: float, voxel: float) -> np.ndarray:
    """A query re-cropped from a source map (points in the submap frame) at a perturbed pose, in its frame."""
    pts = transform_points(source_points, np.linalg.inv(T_submap_query))
    pts = crop_radius(pts, radius)
    return voxel_downsample(pts, voxel) if voxel > 0 else pts


@dataclass
class Renderer:
    """Re-renders a submap's scans from perturbed poses with the simulator (query_source "render")."""

    world: Any
    sensor: Any
    scan_poses: Mapping[float, np.ndarray]
    """T_world_lidar of every scan by its stamp."""
    scans: int = 5
    seed: int = 0

    def query(self, submap: Submap, T_submap_query: np.ndarray, config: SubmapConfig) -> np.ndarray:
        stamps = submap.scan_stamps[_pick(len(submap.scan_stamps), self.scans)]
        T_world_query = submap.pose @ T_submap_query
        delta = T_world_query[:3, 3] - submap.pose[:3, 3]
        Rz = np.eye(4)
        Rz[:3, :3] = T_submap_query[:3, :3]
        scans = []
        for k, stamp in enumerate(stamps):
            T = np.array(self.scan_poses[float(stamp)], dtype=np.float64)
            moved = T @ Rz
            moved[:3, 3] = T[:3, 3] + delta
            pts = render_scan(self.world, self.sensor, moved, rng=self.seed * 100003 + submap.id * 101 + k)
            scans.append((np.asarray(pts)[:, :3], moved))
        return accumulate(scans, T_world_query, config)


def perturbed_set(
    name: str,
    database: Sequence[Submap],
    sources: Sequence[Submap],
    config: ProtocolConfig,
    *,
    translation: float,
    yaw_deg: float | None = None,
    fixed_yaw_deg: float | None = None,
    rng: np.random.Generator,
    renderer: Renderer | None = None,
) -> QuerySet:
    """Queries made from database submaps at random perturbed poses (see the module docstring)."""
    index = _pick(len(database), config.max_queries)
    T_pert = _draw_perturbations(len(index), translation, yaw_deg, fixed_yaw_deg, rng)
    return queries_at(name, database, sources, config, index, T_pert, renderer)


def queries_at(
    name: str,
    database: Sequence[Submap],
    sources: Sequence[Submap] | Mapping[int, Submap],
    config: ProtocolConfig,
    index: np.ndarray,
    T_pert: np.ndarray,
    renderer: Renderer | None = None,
    voxel: float | None = None,
) -> QuerySet:
    """Queries from database submaps `index` at the perturbed poses T_pert (T_submap_query, (Q, 4, 4)),
    voxelised at `voxel` (None: the configured voxel size; 0: not at all)."""
    voxel = config.voxel_size if voxel is None else float(voxel)
    cfg = dataclasses.replace(config.submap_config(), voxel_size=voxel)
    points, poses = [], []
    for i, T in zip(index, T_pert, strict=True):
        if renderer is not None:
            points.append(renderer.query(database[i], T, cfg))
        else:
            points.append(requery_from_map(sources[i].points, T, config.radius, voxel))
        poses.append(database[i].pose @ T)
    return QuerySet(
        name,
        points,
        np.array(poses).reshape(-1, 4, 4),
        index,
        yaw=np.arctan2(T_pert[:, 1, 0], T_pert[:, 0, 0]),
    )


def offset_sets(
    database: Sequence[Submap],
    sources: Sequence[Submap],
    config: ProtocolConfig,
    rng: np.random.Generator,
    renderer: Renderer | None = None,
) -> list[QuerySet]:
    """The offset sweep: one set per `offset_sweep_m`, each query moved by exactly that distance in a random
    direction at a random yaw (the same directions and yaws in every set)."""
    index = _pick(len(database), config.max_queries)
    direction, yaw = rng.uniform(-np.pi, np.pi, (2, len(index)))
    sets = []
    for offset in config.offset_sweep_m:
        T = [perturbation(offset * np.cos(a), offset * np.sin(a), y) for a, y in zip(direction, yaw, strict=True)]
        T_pert = np.array(T).reshape(-1, 4, 4)
        sets.append(queries_at(f"offset_{offset:g}", database, sources, config, index, T_pert, renderer))
    return sets


def density_sets(
    database: Sequence[Submap],
    frames: Iterable[Any] | None,
    config: ProtocolConfig,
    rng: np.random.Generator,
    renderer: Renderer | None = None,
) -> list[QuerySet]:
    """The density sweep: perturbed queries (as "perturbed") voxelised at each of `density_voxels`.

    Re-cropped from the raw map around each source submap (`frames` merged again without voxels, only the
    submaps queried are kept), or re-rendered by `renderer` and merged at that voxel size.
    """
    index = _pick(len(database), config.max_queries)
    T_pert = _draw_perturbations(len(index), config.perturb_translation, config.perturb_yaw_deg, None, rng)
    raw: dict[int, Submap] = {}
    if renderer is None:
        if frames is None:
            raise ConfigError("the density sweep needs the drive's frames")
        wanted = set(index.tolist())
        raw_cfg = dataclasses.replace(config.submap_config(config.map_margin), voxel_size=0.0)
        for k, submap in enumerate(iter_submaps(frames, raw_cfg)):
            if k in wanted:
                if submap.stamp != database[k].stamp:
                    raise RuntimeError("raw maps and database submaps have different key poses")
                raw[k] = submap
    return [
        queries_at(f"density_{'raw' if v <= 0 else f'{v:g}'}", database, raw, config, index, T_pert, renderer, v)
        for v in config.density_voxels
    ]


def heading_difference(yaw_a: np.ndarray, yaw_b: np.ndarray) -> np.ndarray:
    """Absolute heading difference in [0, pi]."""
    d = np.mod(np.asarray(yaw_a) - np.asarray(yaw_b) + np.pi, 2 * np.pi) - np.pi
    return np.abs(d)


@dataclass
class Revisits:
    """Natural revisits of a drive: which submaps revisit an earlier place, and in which direction."""

    queries: np.ndarray
    """Indices of the submaps that revisit an earlier place."""
    direction: np.ndarray
    """"same", "reverse" or "oblique" per query."""
    allowed: np.ndarray
    """(Q, M) bool: the earlier submaps each query may match."""
    heading_diff_deg: np.ndarray


def find_revisits(submaps: Sequence[Submap], config: ProtocolConfig) -> Revisits:
    """Submaps within the success radius of an earlier one (beyond the exclusion), classified by direction.

    The direction is that of the nearest earlier match: heading difference below `same_direction_deg` is
    "same", above `reverse_direction_deg` is "reverse", in between "oblique".
    """
    m = len(submaps)
    if m == 0:
        return Revisits(np.zeros(0, np.int64), np.zeros(0, "<U7"), np.zeros((0, 0), bool), np.zeros(0))
    pos = np.array([s.position for s in submaps])
    dist = np.array([s.distance for s in submaps])
    stamp = np.array([s.stamp for s in submaps])
    yaw = np.array([s.yaw for s in submaps])
    allowed = (dist[None, :] < dist[:, None] - config.revisit_exclude_m) & (
        stamp[None, :] <= stamp[:, None] - config.revisit_exclude_s
    )
    gap = horizontal_distances(pos, pos)
    match = allowed & (gap <= config.success_radius)
    queries = np.flatnonzero(match.any(axis=1))
    nearest = np.argmin(np.where(match[queries], gap[queries], np.inf), axis=1)
    diff = np.rad2deg(heading_difference(yaw[queries], yaw[nearest]))
    direction = np.where(
        diff < config.same_direction_deg, "same", np.where(diff > config.reverse_direction_deg, "reverse", "oblique")
    )
    return Revisits(queries, direction, allowed[queries], diff)


def revisit_sets(submaps: Sequence[Submap], config: ProtocolConfig) -> tuple[list[QuerySet], Revisits]:
    """One query set per revisit direction present ("revisits_same", "revisits_reverse", "revisits_oblique")."""
    rev = find_revisits(submaps, config)
    sets = []
    for direction in ("same", "reverse", "oblique"):
        sel = rev.direction == direction
        if not sel.any():
            continue
        idx = rev.queries[sel]
        sets.append(
            QuerySet(
                f"revisits_{direction}",
                [submaps[i].points for i in idx],
                np.array([submaps[i].pose for i in idx]).reshape(-1, 4, 4),
                idx,
                allowed=rev.allowed[sel],
                reuse_database_descriptors=True,
            )
        )
    return sets, rev


def encode(descriptor: Descriptor, clouds: Sequence[np.ndarray], batch_size: int, desc: str = "") -> np.ndarray:
    """Descriptors (B, dim) of clouds, in batches, with a progress bar for long runs."""
    from tqdm import tqdm

    out = []
    starts = range(0, len(clouds), batch_size)
    for start in tqdm(starts, desc=desc or f"encode {descriptor.name}", unit="batch", disable=len(starts) < 4):
        out.append(np.asarray(descriptor.compute_batch(list(clouds[start : start + batch_size])), np.float32))
    return np.concatenate(out) if out else np.zeros((0, descriptor.dim), np.float32)


def distance_matrix(descriptor: Descriptor, queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """(Q, M) descriptor distances, float64 (the descriptor's own distance, e.g. Scan Context's column-shift one)."""
    if len(queries) == 0:
        return np.zeros((0, len(database)))
    return np.asarray(descriptor.distance_matrix(queries, database), np.float64)


def score(
    distances: np.ndarray, queries: QuerySet, database: Sequence[Submap] | np.ndarray, config: ProtocolConfig
) -> dict[str, Any]:
    """Recall figures of one query set from its (Q, M) distances."""
    db_pos = np.array([s.position for s in database]) if not isinstance(database, np.ndarray) else database
    d = np.array(distances, dtype=np.float64)
    if queries.allowed is not None:
        d[~queries.allowed] = np.inf
    positives = positives_within(queries.poses[:, :3, 3], db_pos, config.success_radius)
    return recall_from_distances(d, positives, config.max_n).to_dict()


@dataclass
class ProtocolData:
    """Everything the protocol evaluates on: database submaps and the query sets (descriptor independent)."""

    database: list[Submap]
    query_sets: list[QuerySet]
    revisits: Revisits | None = None
    info: dict[str, Any] = field(default_factory=dict)
    query_cuts: list[list[Submap]] = field(default_factory=list)
    """Per side ("ahead", "behind"), the one-sided cut of every database submap (`build_query_cuts`), the extra
    views of revisit queries and of the entries they search; empty: none."""


def _database_and_sources(
    frames: Iterable[Any] | Callable[[], Iterable[Any]],
    config: ProtocolConfig,
    cache_dir: str | Path | None,
    fingerprint: str | None,
    progress: bool,
) -> tuple[list[Submap], list[Submap], list[Any] | None]:
    """The database submaps, for map-cut queries the larger source maps at the same key poses, and the frames
    when they were read (None on a cache hit)."""
    need_sources = config.query_source == "map" and (_PERTURBED_SETS - {"density"}) & set(config.sets)
    cfg_db, cfg_src = config.submap_config(), config.submap_config(config.map_margin)
    frame_list = None
    if cache_dir is not None:
        cache = SubmapCache(Path(cache_dir))
        database = cache.get_or_build(frames, cfg_db, fingerprint=fingerprint, progress=progress)
        sources = (
            cache.get_or_build(frames, cfg_src, fingerprint=fingerprint, progress=progress) if need_sources else []
        )
    else:
        frame_list = list(frames() if callable(frames) else frames)
        database = build_submaps(frame_list, cfg_db, progress=progress)
        sources = build_submaps(frame_list, cfg_src, progress=progress) if need_sources else []
    if need_sources and [s.stamp for s in sources] != [s.stamp for s in database]:
        raise RuntimeError("source maps and database submaps have different key poses")
    return database, sources, frame_list


def prepare(
    frames: Iterable[Any] | Callable[[], Iterable[Any]],
    config: ProtocolConfig,
    *,
    cache_dir: str | Path | None = None,
    fingerprint: str | None = None,
    renderer_factory: Callable[[], Renderer] | None = None,
    progress: bool = True,
) -> ProtocolData:
    """Database submaps and query sets of a drive (frames: (stamp, points, pose) tuples or Frame objects).

    With `cache_dir` the submaps are cached (see `SubmapCache`); `frames` may then be a callable so a cache
    hit reads no scan. `renderer_factory` is required for query_source "render".
    """
    if config.query_source == "render" and renderer_factory is None and (_PERTURBED_SETS & set(config.sets)):
        raise ConfigError('query_source "render" needs a simulated drive (its world and sensor)')
    t0 = time.perf_counter()
    database, sources, frame_list = _database_and_sources(frames, config, cache_dir, fingerprint, progress)
    t_submaps = time.perf_counter() - t0
    if not database:
        raise DatasetError("the drive produced no submap")
    renderer = None
    if config.query_source == "render" and (_PERTURBED_SETS & set(config.sets)):
        renderer = renderer_factory()  # type: ignore[misc]
    rng = np.random.default_rng(config.seed)
    sets: list[QuerySet] = []
    if "perturbed" in config.sets:
        sets.append(
            perturbed_set(
                "perturbed",
                database,
                sources,
                config,
                translation=config.perturb_translation,
                yaw_deg=config.perturb_yaw_deg,
                rng=rng,
                renderer=renderer,
            )
        )
    if "sweep" in config.sets:
        for yaw in config.sweep_yaws_deg:
            sets.append(
                perturbed_set(
                    f"sweep_{yaw:g}",
                    database,
                    sources,
                    config,
                    translation=config.sweep_translation,
                    fixed_yaw_deg=yaw,
                    rng=rng,
                    renderer=renderer,
                )
            )
    if "offset" in config.sets:
        sets.extend(offset_sets(database, sources, config, rng, renderer))
    if "density" in config.sets:
        again = None
        if renderer is None:
            again = frame_list if frame_list is not None else (frames() if callable(frames) else frames)
        sets.extend(density_sets(database, again, config, rng, renderer))
    revisits = None
    cuts: list[list[Submap]] = []
    if "revisits" in config.sets:
        rev_sets, revisits = revisit_sets(database, config)
        sets.extend(rev_sets)
        if config.one_sided_queries and rev_sets:
            cuts = _query_cuts(frames, frame_list, config, cache_dir, fingerprint)
    info = {
        "database_submaps": len(database),
        "drive_length_m": float(database[-1].distance),
        "mean_points_per_submap": float(np.mean([len(s.points) for s in database])),
        "submap_seconds": t_submaps,
        "query_sets": {qs.name: len(qs) for qs in sets},
        "query_source": config.query_source,
    }
    if revisits is not None:
        info["revisits"] = {d: int((revisits.direction == d).sum()) for d in ("same", "reverse", "oblique")}
        info["revisit_one_sided_queries"] = bool(cuts)
    return ProtocolData(database, sets, revisits, info, cuts)


def _query_cuts(
    frames: Iterable[Any] | Callable[[], Iterable[Any]],
    frame_list: list[Any] | None,
    config: ProtocolConfig,
    cache_dir: str | Path | None,
    fingerprint: str | None,
) -> list[list[Submap]]:
    """The one-sided cuts of the database submaps, per side (cached with the database when it is)."""
    cfg = config.submap_config()
    if cache_dir is not None and fingerprint is not None and frame_list is None:
        cache = SubmapCache(Path(cache_dir))
        builds = {side: partial(build_query_cuts, side=side) for side in SIDES}
        keys = {side: f"{fingerprint}:query-{side}" for side in SIDES}
        return [cache.get_or_build(frames, cfg, fingerprint=keys[s], progress=False, build=builds[s]) for s in SIDES]
    source = frame_list if frame_list is not None else list(frames() if callable(frames) else frames)
    return [build_query_cuts(source, cfg, side) for side in SIDES]


def snr_report(descriptor: Descriptor, database: Sequence[Submap], config: ProtocolConfig) -> Any:
    """The MODEL helper's SNR diagnostic for SphereVLAD descriptors (None for others)."""
    if config.snr_submaps <= 0 or not isinstance(descriptor, SphereVladDescriptor):
        return None
    model = descriptor.model
    idx = _pick(len(database), config.snr_submaps)
    return model_statistics(model, [database[i].points for i in idx], batch_size=config.batch_size)


def _shifted_descriptors(
    descriptor: Descriptor, clouds: Sequence[np.ndarray], config: ProtocolConfig
) -> list[np.ndarray]:
    """Per shift direction, the (Q, D) descriptors of the queries seen from that shifted centre (a batch of
    queries' shifted copies at a time: raw density queries hold millions of points)."""
    per = len(SHIFT_DIRECTIONS) * config.shifted_rings
    out = np.zeros((len(clouds), per, int(descriptor.dim)), np.float32)
    step = max(1, config.batch_size // per)
    for start in range(0, len(clouds), step):
        batch = clouds[start : start + step]
        views = [v for cloud in batch for v in shifted_views(cloud, config.shifted_queries_m, config.shifted_rings)]
        found = np.asarray(descriptor.compute_batch(views), np.float32)
        out[start : start + step] = found.reshape(-1, per, out.shape[2])
    return [out[:, k] for k in range(per)]


def evaluate_descriptor(descriptor: Descriptor, data: ProtocolData, config: ProtocolConfig) -> dict[str, Any]:
    """All query sets of `data` scored for one descriptor, with encode and search timings."""
    t0 = time.perf_counter()
    db = encode(descriptor, [s.points for s in data.database], config.batch_size, f"{descriptor.name} database")
    encode_s, encoded = time.perf_counter() - t0, len(db)
    search_s, searched = 0.0, 0
    db_pos = np.array([s.position for s in data.database])
    results: dict[str, Any] = {}
    cuts = []
    if data.query_cuts and any(qs.reuse_database_descriptors and len(qs) for qs in data.query_sets):
        t = time.perf_counter()
        cuts = [encode(descriptor, [c.points for c in side], config.batch_size) for side in data.query_cuts]
        encode_s, encoded = encode_s + time.perf_counter() - t, encoded + len(db) * len(cuts)
    for qs in data.query_sets:
        if len(qs) == 0:
            continue
        pairs = []
        if qs.reuse_database_descriptors:
            q = db[qs.source]
            # the query's cuts against the entries and their cuts, and the query against the entries' cuts
            views = [q, *(side[qs.source] for side in cuts)]
            pairs = [(a, b) for a in views for b in [db, *cuts]][1:]
        else:
            t = time.perf_counter()
            q = encode(descriptor, qs.points, config.batch_size, f"{descriptor.name} {qs.name}")
            encode_s += time.perf_counter() - t
            encoded += len(q)
        shifted: list[np.ndarray] = []
        if config.shifted_queries_m > 0:
            t = time.perf_counter()
            clouds = [data.database[i].points for i in qs.source] if qs.reuse_database_descriptors else qs.points
            shifted = _shifted_descriptors(descriptor, clouds, config)
            encode_s, encoded = encode_s + time.perf_counter() - t, encoded + len(qs) * len(shifted)
            pairs += [(view, b) for view in shifted for b in ([db, *cuts] if qs.reuse_database_descriptors else [db])]
        t = time.perf_counter()
        d = distance_matrix(descriptor, q, db)
        for a, b in pairs:  # extra views: an entry's distance is the smallest over the pairs of views
            d = np.minimum(d, distance_matrix(descriptor, a, b))
        search_s += time.perf_counter() - t
        searched += len(q)
        results[qs.name] = score(d, qs, db_pos, config)
    out: dict[str, Any] = {
        "name": descriptor.name,
        "identity": descriptor.identity,
        "dim": int(descriptor.dim),
        "sets": results,
        "encode_ms_per_submap": 1000.0 * encode_s / max(encoded, 1),
        "search_ms_per_query": 1000.0 * search_s / max(searched, 1),
    }
    sweep = {name[len("sweep_") :]: r["recall_at_1"] for name, r in results.items() if name.startswith("sweep_")}
    if sweep:
        out["recall_at_1_vs_yaw"] = sweep
    for kind in ("offset", "density"):
        cells = {name[len(kind) + 1 :]: r["recall_at_1"] for name, r in results.items() if name.startswith(kind + "_")}
        if cells:
            out[f"recall_at_1_vs_{kind}"] = cells
    report = snr_report(descriptor, data.database, config)
    if report is not None:
        out["snr"] = report.summary()
        out["cluster_hard_fraction"] = [float(v) for v in report.hard_fraction]
        out["_snr_report"] = report
    return out


def run_protocol(
    descriptors: Mapping[str, Descriptor] | Sequence[Descriptor],
    frames: Iterable[Any] | Callable[[], Iterable[Any]] | ProtocolData,
    config: ProtocolConfig | None = None,
    **prepare_kwargs: Any,
) -> dict[str, Any]:
    """The whole protocol for several descriptors on the same database and queries; a JSON-ready report.

    The report's "descriptors" map each label to its figures; SNR reports (objects, for plotting) are kept
    under the private key "_snr_report" of each entry and are dropped by `strip_private`.
    """
    config = config or ProtocolConfig()
    data = frames if isinstance(frames, ProtocolData) else prepare(frames, config, **prepare_kwargs)
    if not isinstance(descriptors, Mapping):
        descriptors = {d.name: d for d in descriptors}
    report: dict[str, Any] = {"config": config.to_dict(), "data": data.info, "descriptors": {}}
    for label, descriptor in descriptors.items():
        LOG.info("evaluating %s", label)
        report["descriptors"][label] = evaluate_descriptor(descriptor, data, config)
    return report


def strip_private(report: Any) -> Any:
    """A copy of the report without keys starting with "_" (non-JSON objects)."""
    if isinstance(report, dict):
        return {k: strip_private(v) for k, v in report.items() if not str(k).startswith("_")}
    if isinstance(report, list | tuple):
        return [strip_private(v) for v in report]
    return report
