"""Submaps: key poses every `spacing` metres, each the scans around it in a gravity-aligned frame.

One implementation for the live pipeline (`SubmapBuilder.add`, scan by scan) and for training and
evaluation (`build_submaps`, the same builder run over a whole drive), so descriptors learnt offline see
exactly what the robot produces online. `SubmapCache` stores a drive's submaps on disk with a manifest,
so a second run over the same inputs and configuration is instant.

Memory stays bounded: the builder keeps a scan only when the sensor has moved `window / max_scans` metres
since the last kept one (so a parked robot keeps one scan), crops each kept scan to the largest radius
that can still reach a submap and voxel-downsamples it, and drops scans once no pending or future key
pose can use them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.core.geometry import gravity_aligned, transform_points, yaw_of
from spherevlad_ros.core.schema import check_fields, param
from spherevlad_ros.errors import DatasetError, PointCloudError

LOG = logging.getLogger(__name__)

CACHE_FORMAT = 1


def _voxel_groups(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group of every point (voxels numbered in ascending (x, y, z) order) and the points per voxel, from the
    non-negative voxel indices idx (3, N): `np.unique(idx.T, axis=0)`'s inverse and counts.

    Where the packed voxel key and the point's position fit one int64 together, both are packed into it and
    sorted as values: numpy's SIMD sort of values is several times faster than its argsort or a row-wise unique.
    """
    span = idx.max(axis=1) + 1
    shift = max(1, int(idx.shape[1] - 1).bit_length())
    if float(np.prod(span, dtype=np.float64)) >= 2.0 ** (62 - shift):
        _, inverse, counts = np.unique(idx.T, axis=0, return_inverse=True, return_counts=True)
        return inverse.reshape(-1), counts
    key = (idx[0] * span[1] + idx[1]) * span[2] + idx[2]
    packed = np.sort((key << shift) | np.arange(len(key), dtype=np.int64))
    ordered = packed >> shift
    first = np.empty(len(key), dtype=bool)
    first[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    inverse = np.empty(len(key), dtype=np.intp)
    inverse[packed & ((1 << shift) - 1)] = np.cumsum(first) - 1
    return inverse, np.diff(np.append(np.flatnonzero(first), len(key)))


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Centroid of the points in each occupied voxel (all columns averaged), float32, in ascending voxel-key order.

    Vectorised numpy (a packed integer key, one sort, `np.bincount`) rather than open3d: it keeps extra columns
    such as intensity, needs no conversion to an open3d cloud and no heavy import in the node. Columns are worked on
    as contiguous rows, and the grouping is `np.unique`'s (same inverse and counts) without its extra passes.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise PointCloudError(f"points must be (N, >=3), got shape {points.shape}")
    if voxel_size <= 0 or len(points) == 0:
        return points.astype(np.float32, copy=True)
    rows = np.ascontiguousarray(points.T, dtype=np.float64)  # (C, N)
    cell = np.floor(rows[:3] / voxel_size)
    cell -= cell.min(axis=1, keepdims=True)  # exact: whole numbers well below 2^53
    inverse, counts = _voxel_groups(cell.astype(np.int64))
    out = np.empty((len(counts), points.shape[1]), dtype=np.float32)
    for c in range(points.shape[1]):
        out[:, c] = np.bincount(inverse, weights=rows[c], minlength=len(counts)) / counts
    return out


def thin_scan(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per voxel of a single scan, float32 (N, 3): the per-scan step of the submap builder.

    This runs for every scan in the live callback, so it uses KISS-ICP's C++ voxel filter (first point of each
    voxel, about twice as fast as `voxel_downsample` on a 120k-point scan) when kiss-icp is installed; the
    submap itself is then averaged per voxel by `voxel_downsample`.
    """
    try:
        from kiss_icp.voxelization import voxel_down_sample
    except ImportError:  # kiss-icp is a dependency of the pipeline, not of the offline tools
        return voxel_downsample(points[:, :3], voxel_size)
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    return np.asarray(voxel_down_sample(np.asarray(points[:, :3], np.float64), voxel_size), dtype=np.float32)


def crop_radius(points: np.ndarray, radius: float) -> np.ndarray:
    """Points within `radius` metres (3-D distance) of the origin."""
    if radius <= 0:
        return points
    return points[np.einsum("ij,ij->i", points[:, :3], points[:, :3]) <= radius * radius]


def accumulate(
    scans: Iterable[tuple[np.ndarray, np.ndarray]], T_world_submap: np.ndarray, config: SubmapConfig
) -> np.ndarray:
    """Scans (sensor-frame points, T_world_sensor) merged in the frame `T_world_submap`, cropped to
    `config.radius` and voxel-downsampled: the points of a submap, float32 (N, 3)."""
    T_submap_world = np.linalg.inv(T_world_submap)
    parts = [transform_points(points, T_submap_world @ T) for points, T in scans]
    points = np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)
    points = crop_radius(points, config.radius)
    if config.voxel_size > 0:
        points = voxel_downsample(points, config.voxel_size)
    return np.ascontiguousarray(points, dtype=np.float32)


@dataclass
class SubmapConfig:
    """How submaps are made; the same settings online and offline (max_scans also sets the thinning step
    window / max_scans)."""

    spacing: float = param(3.0, "A new submap every this many metres of travelled distance.", 0.1, 1000.0)
    window: float = param(
        20.0, "Metres of trajectory around the key pose whose scans are accumulated (+- window/2).", 0.0, 1000.0
    )
    radius: float = param(50.0, "Submap points farther than this (m, 3-D) from the key pose are dropped.", 1.0, 1000.0)
    voxel_size: float = param(0.4, "Voxel edge (m) of the submap's final downsampling; 0 disables it.", 0.0, 10.0)
    max_scans: int = param(40, "Most scans accumulated into one submap.", 1, 100000)

    def __post_init__(self) -> None:
        self.max_scans = int(self.max_scans)
        check_fields(self, "submap")

    @property
    def min_step(self) -> float:
        """Travelled distance between kept scans (thinning), metres."""
        return self.window / self.max_scans

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


@dataclass
class Submap:
    """One submap: points (N, 3) float32 in the gravity-aligned frame of its key pose.

    pose is T_world_submap (gravity aligned), stamp the key scan's stamp, distance the travelled
    distance (metres) at the key pose, scan_stamps the stamps of the accumulated scans.
    """

    id: int
    stamp: float
    pose: np.ndarray
    points: np.ndarray
    scan_stamps: np.ndarray
    distance: float
    pose_stamp: float | None = None
    """When `pose` holds, if not the stamp (a deskewed sweep's pose is that of its last point)."""

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3]

    @property
    def yaw(self) -> float:
        return yaw_of(self.pose)


@dataclass
class PendingSubmap:
    """A completed submap whose scans are not merged yet (`SubmapBuilder(deferred=True)`).

    Merging 40 scans costs tens of milliseconds; deferring it lets a live pipeline do it on its worker thread
    instead of the scan callback. `build()` gives exactly the submap the builder would have returned.
    """

    id: int
    stamp: float
    pose: np.ndarray
    scan_stamps: np.ndarray
    distance: float
    scans: list[tuple[np.ndarray, np.ndarray]]
    config: SubmapConfig
    pose_stamp: float | None = None
    scan_distances: np.ndarray | None = None
    """Travelled distance at each scan (for `side`); None: unknown, no one-sided cuts."""

    def build(self) -> Submap:
        points = accumulate(self.scans, self.pose, self.config)
        return Submap(self.id, self.stamp, self.pose, points, self.scan_stamps, self.distance, self.pose_stamp)

    def side(self, side: str) -> PendingSubmap | None:
        """The same submap from the scans on one side of its key pose only ("ahead" or "behind", the key scan in
        both), as a drive's first (last) submap is; None when that is every scan, or no scan distances are known."""
        if side not in SIDES:
            raise ValueError(f"side must be one of {SIDES}, got {side!r}")
        if self.scan_distances is None or len(self.scan_distances) != len(self.scans):
            return None
        sign = 1.0 if side == "ahead" else -1.0
        keep = np.flatnonzero(sign * (self.scan_distances - self.distance) >= -1e-9)
        if len(keep) in (0, len(self.scans)):
            return None
        return replace(
            self,
            scans=[self.scans[i] for i in keep],
            scan_stamps=self.scan_stamps[keep],
            scan_distances=self.scan_distances[keep],
        )


@dataclass
class _Scan:
    stamp: float
    distance: float
    pose: np.ndarray  # T_world_sensor
    points: np.ndarray  # sensor frame, cropped and voxelised


@dataclass
class _Key:
    id: int
    stamp: float
    distance: float
    pose: np.ndarray  # gravity aligned T_world_submap
    pose_stamp: float | None = None


class SubmapBuilder:
    """Incremental submap builder: feed scans with their poses, get submaps as they complete.

    A scan becomes a key pose when the travelled distance since the previous key reaches `spacing` (the
    first scan is the first key). A key's submap completes once the sensor has travelled `window / 2`
    beyond it (or at `flush`), and holds the kept scans within +-window/2 of travelled distance.
    """

    def __init__(self, config: SubmapConfig | None = None, deferred: bool = False) -> None:
        self.config = config or SubmapConfig()
        self.deferred = bool(deferred)
        """Return `PendingSubmap`s (merged later by their `build()`) instead of `Submap`s."""
        self.reset()

    def reset(self) -> None:
        """Forget every scan and key pose; ids start again from 0."""
        self._scans: deque[_Scan] = deque()
        self._pending: deque[_Key] = deque()
        self._distance = 0.0
        self._last_position: np.ndarray | None = None
        self._last_stamp: float | None = None
        self._last_kept_distance = -np.inf
        self._next_key_distance = 0.0
        self._next_id = 0

    @property
    def distance(self) -> float:
        """Travelled distance so far (metres)."""
        return self._distance

    @property
    def buffered_scans(self) -> int:
        """Scans held in memory now (bounded; see the module docstring)."""
        return len(self._scans)

    def add(
        self, points_sensor: np.ndarray, T_world_sensor: np.ndarray, stamp: float, pose_stamp: float | None = None
    ) -> list[Any]:
        """Add one scan (sensor-frame points, its pose, its stamp); returns the submaps it completes
        (`PendingSubmap`s when the builder is deferred).

        Non-finite points are dropped. Raises PointCloudError on a malformed array and ValueError on a
        non-finite pose or stamp.
        """
        points = np.asarray(points_sensor)
        if points.ndim != 2 or points.shape[1] < 3:
            raise PointCloudError(f"scan points must be (N, >=3), got shape {points.shape}")
        T = np.asarray(T_world_sensor, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise PointCloudError("scan pose must be a finite 4x4 matrix")
        stamp = float(stamp)
        if not np.isfinite(stamp):
            raise PointCloudError(f"scan stamp must be finite, got {stamp}")

        position = T[:3, 3].copy()
        if self._last_position is not None:
            self._distance += float(np.linalg.norm(position - self._last_position))
        self._last_position = position
        self._last_stamp = stamp
        d = self._distance

        is_key = d >= self._next_key_distance
        if is_key:
            self._pending.append(_Key(self._next_id, stamp, d, gravity_aligned(T), pose_stamp))
            self._next_id += 1
            self._next_key_distance = d + self.config.spacing
        if is_key or d - self._last_kept_distance >= self.config.min_step:
            self._scans.append(_Scan(stamp, d, T, self._prepare(points)))
            self._last_kept_distance = d

        done: list[Submap] = []
        half = self.config.window / 2.0
        while self._pending and self._pending[0].distance + half <= d:
            done.append(self._build(self._pending.popleft()))
        self._prune()
        return done

    def flush(self) -> list[Any]:
        """Complete every pending key pose with the scans available (end of a drive or a bag)."""
        done = [self._build(key) for key in self._pending]
        self._pending.clear()
        self._prune()
        return done

    def _prepare(self, points: np.ndarray) -> np.ndarray:
        xyz = np.asarray(points[:, :3], dtype=np.float32)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        # A point further than radius + window/2 from its sensor can never fall inside a submap's radius.
        xyz = crop_radius(xyz, self.config.radius + self.config.window / 2.0)
        if self.config.voxel_size > 0:
            xyz = thin_scan(xyz, self.config.voxel_size)
        return xyz

    def _prune(self) -> None:
        oldest_needed = self._pending[0].distance if self._pending else self._distance
        lower = oldest_needed - self.config.window / 2.0
        while len(self._scans) > 1 and self._scans[0].distance < lower:
            self._scans.popleft()

    def _window_scans(self, key: _Key) -> list[_Scan]:
        """The kept scans a key's submap accumulates: those within +-window/2 of its travelled distance."""
        half = self.config.window / 2.0
        return [s for s in self._scans if abs(s.distance - key.distance) <= half + 1e-9]

    def _build(self, key: _Key) -> Submap | PendingSubmap:
        scans = self._window_scans(key)
        if len(scans) > self.config.max_scans:
            # Evenly thinned, always keeping the key scan itself.
            keep = set(np.linspace(0, len(scans) - 1, self.config.max_scans).round().astype(int).tolist())
            key_index = min(range(len(scans)), key=lambda i: abs(scans[i].distance - key.distance))
            keep.add(key_index)
            scans = [scans[i] for i in sorted(keep)]
        pending = PendingSubmap(
            id=key.id,
            stamp=key.stamp,
            pose=key.pose,
            scan_stamps=np.array([s.stamp for s in scans], dtype=np.float64),
            distance=key.distance,
            scans=[(s.points, s.pose) for s in scans],
            config=self.config,
            pose_stamp=key.pose_stamp,
            scan_distances=np.array([s.distance for s in scans], dtype=np.float64),
        )
        return pending if self.deferred else pending.build()


def _frame_tuple(frame: Any) -> tuple[float, np.ndarray, np.ndarray]:
    """(stamp, points, pose) from a tuple or a Frame-like object."""
    if isinstance(frame, tuple):
        stamp, points, pose = frame[:3]
        return float(stamp), points, pose
    return float(frame.stamp), frame.points, frame.pose


def iter_submaps(
    frames: Iterable[Any], config: SubmapConfig | None = None, *, progress: bool = False, total: int | None = None
) -> Iterator[Submap]:
    """Submaps of a drive as they complete; frames are (stamp, points, T_world_sensor) or Frame objects."""
    builder = SubmapBuilder(config)
    iterable: Iterable[Any] = frames
    if progress:
        from tqdm import tqdm

        if total is None and hasattr(frames, "__len__"):
            total = len(frames)  # type: ignore[arg-type]
        iterable = tqdm(frames, total=total, desc="submaps", unit="scan")
    yield from _feed(builder, iterable)


def _feed(builder: SubmapBuilder, frames: Iterable[Any]) -> Iterator[Any]:
    for frame in frames:
        stamp, points, pose = _frame_tuple(frame)
        yield from builder.add(points, pose, stamp)
    yield from builder.flush()


def build_submaps(frames: Iterable[Any], config: SubmapConfig | None = None, *, progress: bool = False) -> list[Submap]:
    """All submaps of a drive (offline; the same `SubmapBuilder` the live pipeline uses)."""
    return list(iter_submaps(frames, config, progress=progress))


SIDES = ("ahead", "behind")


class _OneSidedBuilder(SubmapBuilder):
    """A `SubmapBuilder` whose submaps hold only the scans on one side of their key pose."""

    def __init__(self, config: SubmapConfig, side: str) -> None:
        super().__init__(config)
        self.side = side

    def _window_scans(self, key: _Key) -> list[_Scan]:
        sign = 1.0 if self.side == "ahead" else -1.0
        return [s for s in super()._window_scans(key) if sign * (s.distance - key.distance) >= -1e-9]


def build_one_sided_submaps(frames: Iterable[Any], config: SubmapConfig, side: str) -> list[Submap]:
    """The submaps of `build_submaps` at the same key poses, each from the scans of one side of its key pose only
    ("ahead": the half window after it, as a drive's first submap is; "behind": the half before, as its last)."""
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {side!r}")
    return list(_feed(_OneSidedBuilder(config, side), frames))


def build_query_cuts(frames: Iterable[Any], config: SubmapConfig, side: str) -> list[Submap]:
    """Per key pose of `build_submaps`, the one-sided cut the pipeline also searches with (`PendingSubmap.side`,
    `matching.one_sided_queries`), or the submap itself where that cut would hold every scan."""
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {side!r}")
    return [(pending.side(side) or pending).build() for pending in _feed(SubmapBuilder(config, deferred=True), frames)]


def fingerprint_frames(frames: Iterable[Any]) -> str:
    """Content hash of a sequence of frames (stamps, poses, points), for inputs without a cheaper identity."""
    h = hashlib.sha256()
    for frame in frames:
        stamp, points, pose = _frame_tuple(frame)
        h.update(np.float64(stamp).tobytes())
        h.update(np.ascontiguousarray(pose, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(points, dtype=np.float32).tobytes())
    return h.hexdigest()


@dataclass
class SubmapCache:
    """On-disk cache of a drive's submaps: `<root>/<key>/submaps.npz` plus `manifest.json`.

    The key is a hash of the inputs' fingerprint (a dataset's `fingerprint()`, or a content hash of the
    frames), the submap configuration and the cache format, so changed inputs or settings never return
    stale submaps. Files are written to a temporary name and renamed, so an interrupted run leaves no
    half-written cache.
    """

    root: Path
    logger: logging.Logger = field(default=LOG)

    def __post_init__(self) -> None:
        self.root = Path(self.root)

    def key(self, fingerprint: str, config: SubmapConfig) -> str:
        blob = json.dumps({"format": CACHE_FORMAT, "inputs": fingerprint, "config": config.to_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:24]

    def get_or_build(
        self,
        frames: Iterable[Any] | Callable[[], Iterable[Any]],
        config: SubmapConfig,
        *,
        fingerprint: str | None = None,
        progress: bool = True,
        build: Callable[[Iterable[Any], SubmapConfig], list[Submap]] | None = None,
    ) -> list[Submap]:
        """Cached submaps for these inputs and settings, building (and storing) them on a miss.

        `frames` may be a callable returning the frames, so a hit never reads a scan. Without a
        `fingerprint` the dataset's `fingerprint()` is used, else a content hash of the frames. `build` replaces
        `build_submaps` (its fingerprint must then say what it builds).
        """
        if fingerprint is None:
            source = frames() if callable(frames) else frames
            fp = getattr(source, "fingerprint", None)
            fingerprint = fp() if callable(fp) else fingerprint_frames(source)
        directory = self.root / self.key(fingerprint, config)
        cached = self.load(directory, config)
        if cached is not None:
            self.logger.info("submap cache hit: %s (%d submaps)", directory, len(cached))
            return cached
        source = frames() if callable(frames) else frames
        submaps = build_submaps(source, config, progress=progress) if build is None else build(source, config)
        self.save(directory, submaps, config, fingerprint)
        return submaps

    @staticmethod
    def save(directory: Path, submaps: list[Submap], config: SubmapConfig, fingerprint: str) -> None:
        """Write submaps and manifest atomically into `directory`."""
        directory.mkdir(parents=True, exist_ok=True)
        counts = np.array([len(s.points) for s in submaps], dtype=np.int64)
        scan_counts = np.array([len(s.scan_stamps) for s in submaps], dtype=np.int64)
        arrays = {
            "ids": np.array([s.id for s in submaps], dtype=np.int64),
            "stamps": np.array([s.stamp for s in submaps], dtype=np.float64),
            "poses": np.array([s.pose for s in submaps], dtype=np.float64).reshape(-1, 4, 4),
            "distances": np.array([s.distance for s in submaps], dtype=np.float64),
            "counts": counts,
            "points": np.concatenate([s.points for s in submaps]) if submaps else np.zeros((0, 3), np.float32),
            "scan_counts": scan_counts,
            "scan_stamps": np.concatenate([s.scan_stamps for s in submaps]) if submaps else np.zeros(0),
        }
        with tempfile.NamedTemporaryFile(dir=directory, suffix=".npz.tmp", delete=False) as tmp:
            np.savez(tmp, **arrays)
        os.replace(tmp.name, directory / "submaps.npz")
        manifest = {
            "format": CACHE_FORMAT,
            "inputs": fingerprint,
            "config": config.to_dict(),
            "submaps": len(submaps),
            "points": int(counts.sum()),
        }
        with tempfile.NamedTemporaryFile("w", dir=directory, suffix=".json.tmp", delete=False) as tmp:
            json.dump(manifest, tmp, indent=2)
        os.replace(tmp.name, directory / "manifest.json")

    def load(self, directory: Path, config: SubmapConfig) -> list[Submap] | None:
        """Submaps stored in `directory`, or None when absent, unreadable or made with other settings."""
        manifest_path, data_path = directory / "manifest.json", directory / "submaps.npz"
        if not manifest_path.exists() or not data_path.exists():
            return None
        try:
            manifest = json.loads(manifest_path.read_text())
            if manifest.get("format") != CACHE_FORMAT or manifest.get("config") != config.to_dict():
                return None
            with np.load(data_path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
            if len(d["ids"]) != manifest["submaps"]:
                raise DatasetError("submap count differs from the manifest")
            offsets = np.concatenate([[0], np.cumsum(d["counts"])])
            scan_offsets = np.concatenate([[0], np.cumsum(d["scan_counts"])])
            return [
                Submap(
                    id=int(d["ids"][i]),
                    stamp=float(d["stamps"][i]),
                    pose=d["poses"][i],
                    points=d["points"][offsets[i] : offsets[i + 1]],
                    scan_stamps=d["scan_stamps"][scan_offsets[i] : scan_offsets[i + 1]],
                    distance=float(d["distances"][i]),
                )
                for i in range(len(d["ids"]))
            ]
        except (OSError, ValueError, KeyError) as exc:
            self.logger.warning("submap cache %s unreadable (%s); rebuilding", directory, exc)
            return None
