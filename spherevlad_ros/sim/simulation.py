"""`simulate_drive`: a town, a revisiting route through it and the LiDAR sweeps along it, from one seed."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from .drive import MAX_ROUTE_M, DriveStyle, Trajectory, plan_route
from .dynamic import Dynamics, Traffic, VisitTable
from .render import render_scan
from .sensors import SensorModel, get_sensor
from .world import World, generate_world


@dataclass
class SimFrame:
    """One sweep: stamp (s, start of the sweep), points (N,4) float32 in the sensor frame, pose T_world_lidar at the
    stamp, per-point times (N,) float64 seconds after the stamp."""

    stamp: float
    points: np.ndarray
    pose: np.ndarray
    times: np.ndarray
    index: int = 0
    distance: float = 0.0
    """Distance travelled since the start of the drive at the stamp, metres."""
    rings: np.ndarray | None = None
    """(N,) uint16 beam index of each point (0 = top beam), or None."""


@dataclass
class SimDrive:
    """A simulated drive: the world it runs in, the poses of its sweeps and how it was made.

    Sweeps are rendered when asked for: `scan(k)` renders one, `iter_frames()` renders them in order without
    keeping them (memory stays flat with the length of the drive), `frames` renders all once and keeps them.
    """

    world: World
    sensor: SensorModel
    trajectory: Trajectory
    frame_stamps: np.ndarray
    """(n,) sweep start stamps, seconds."""
    frame_poses: np.ndarray
    """(n, 4, 4) T_world_lidar at each sweep start."""
    frame_distances: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    start_stamp: float = 0.0
    """Stamp of trajectory time 0: frame stamp = start_stamp + trajectory time."""
    render_fn: Callable[[int], SimFrame] | None = field(default=None, repr=False)
    _frames: list[SimFrame] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.frame_stamps)

    def scan(self, k: int) -> SimFrame:
        """Sweep k, rendered now (the same bytes whatever else was rendered before)."""
        if self._frames is not None:
            return self._frames[k]
        if self.render_fn is None:
            T = self.frame_poses[k]
            return SimFrame(
                float(self.frame_stamps[k]),
                np.zeros((0, 4), np.float32),
                T,
                np.zeros(0),
                k,
                float(self.frame_distances[k]),
                np.zeros(0, np.uint16),
            )
        return self.render_fn(k)

    def iter_frames(self) -> Iterator[SimFrame]:
        """Every sweep in order, rendered one at a time and not kept."""
        for k in range(len(self)):
            yield self.scan(k)

    @property
    def frames(self) -> list[SimFrame]:
        """Every sweep, rendered on first use and kept (use iter_frames for long drives)."""
        if self._frames is None:
            self._frames = [self.scan(k) for k in range(len(self))]
        return self._frames

    @property
    def poses(self) -> np.ndarray:
        """(n, 4, 4) ground-truth T_world_lidar of every frame."""
        return self.frame_poses if len(self) else np.zeros((0, 4, 4))

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) sensor positions."""
        return self.poses[:, :3, 3]

    @property
    def stamps(self) -> np.ndarray:
        return np.asarray(self.frame_stamps, dtype=np.float64)

    def revisits(self, radius: float = 5.0, min_separation: float = 60.0) -> list[tuple[int, int, bool]]:
        """(earlier frame, later frame, same direction) pairs closer than radius metres whose travelled distance
        differs by more than min_separation metres; for each later frame only its nearest earlier frame."""
        pos = self.positions[:, :2]
        dist = self.frame_distances
        heading = np.arctan2(self.frame_poses[:, 1, 0], self.frame_poses[:, 0, 0])
        out = []
        for j in range(len(self)):
            cand = np.flatnonzero(dist < dist[j] - min_separation)
            if cand.size == 0:
                continue
            d = np.linalg.norm(pos[cand] - pos[j], axis=1)
            k = int(np.argmin(d))
            if d[k] < radius:
                i = int(cand[k])
                same = bool(np.cos(heading[i] - heading[j]) > 0.0)
                out.append((i, j, same))
        return out


@lru_cache(maxsize=2)
def _world(preset: str, seed: int, size: float) -> World:
    # Worlds are deterministic and treated as read-only, so repeated drives in one town share one.
    return generate_world(preset, seed, size)


MAX_LENGTH_M = 100_000.0
"""Longest drive simulate_drive accepts (100 km: about 3.5 hours at town speeds)."""
DEFAULT_START_STAMP = 1_717_243_200.0
"""2024-06-01T12:00:00Z: a realistic wall-clock start for bags (the CLI's default --start-stamp)."""


def world_size_for(length: float) -> float:
    """A town big enough that a drive of this length explores rather than circles (300 m .. 1.2 km)."""
    return float(np.clip(18.0 * np.sqrt(max(length, 1.0)), 300.0, 1200.0))


def _sensor_model(sensor: str | SensorModel, ego_occlusion: bool, frame_rate: float | None) -> SensorModel:
    """The sensor as simulated: without the vehicle body if asked, at its own rate or frame_rate (1..40 Hz)."""
    model = get_sensor(sensor)
    if not ego_occlusion:
        model = model.without_ego()
    if frame_rate is not None:
        if not np.isfinite(frame_rate) or not 1.0 <= frame_rate <= 40.0:
            raise ValueError(f"frame_rate must be within 1..40 Hz, got {frame_rate}")
        model = dataclasses.replace(model, rate_hz=float(frame_rate))
    return model


def _sweep_times(
    traj: Trajectory, length: float, period: float, scan_spacing: float | None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Sweep start times every period seconds until the planned length is driven, thinned to scan_spacing metres;
    with the distance driven at each, and the time the drive ends."""
    end_t = float(np.interp(min(length, traj.length), traj.s_knots, traj.t_knots))
    stamps = np.arange(0.0, max(end_t - period, 0.0) + 1e-9, period)
    dist = traj.distance_at(stamps)
    if scan_spacing:
        kept, last = [], -np.inf
        for k, d in enumerate(dist):
            if d - last >= scan_spacing:
                kept.append(k)
                last = d
        stamps, dist = stamps[kept], dist[kept]
    return stamps, dist, end_t


def _changes(world: World, seed: int, traj: Trajectory, end_t: float) -> tuple[Dynamics, float]:
    """What changes between visits and moves (with the visits of each object along this drive), and the wetness
    of the road on this drive."""
    from .world import PRESETS

    dyn_rng = np.random.default_rng([seed, 3])
    wetness = float(dyn_rng.uniform(0.0, 1.0) ** 2)
    traffic = Traffic.generate(world, seed, PRESETS[world.preset].traffic)
    dynamics = Dynamics(world, seed, None, traffic)
    path_t = np.arange(0.0, end_t + 1.0, 0.5)
    dynamics.visits = VisitTable(dynamics.object_xy(), path_t, traj.pose_at(path_t)[:, :2, 3])
    return dynamics, wetness


@dataclass
class _FrameRenderer:
    """Renders sweep k of a planned drive (the same bytes whatever was rendered before)."""

    world: World
    model: SensorModel
    traj: Trajectory
    seed: int
    stamps: np.ndarray
    poses: np.ndarray
    dist: np.ndarray
    start_stamp: float
    motion_distortion: bool
    dynamics: Dynamics | None
    wetness: float

    def __call__(self, k: int) -> SimFrame:
        t, T = float(self.stamps[k]), self.poses[k]
        frame_rng = np.random.default_rng([self.seed, 1, k])
        pose_at = (lambda tt, t0=t: self.traj.pose_at(t0 + tt)) if self.motion_distortion else None
        layer = self.dynamics.layer(t, T, self.model.period) if self.dynamics is not None else None
        pts, times, rings = render_scan(
            self.world,
            self.model,
            T,
            rng=frame_rng,
            pose_at=pose_at,
            return_times=True,
            layer=layer,
            wetness=self.wetness,
            return_rings=True,
        )
        return SimFrame(float(self.start_stamp + t), pts, T, times, k, float(self.dist[k]), rings)


def _with_progress(render_fn: Callable[[int], SimFrame], n: int, progress: Callable[[int, int], None]):
    """render_fn that also reports progress(k + 1, n) after each frame."""

    def counted(k: int) -> SimFrame:
        frame = render_fn(k)
        progress(k + 1, n)
        return frame

    return counted


def _metadata(
    world: World,
    model: SensorModel,
    seed: int,
    length: float,
    dist: np.ndarray,
    scan_spacing: float | None,
    flags: dict[str, bool],
    wetness: float,
    traj: Trajectory,
    plan: Any,
) -> dict[str, Any]:
    """How a drive was made (JSON-friendly; written beside its output)."""
    return {
        "preset": world.preset,
        "sensor": model.name,
        "seed": seed,
        "length_requested_m": float(length),
        "length_driven_m": float(dist[-1]) if len(dist) else 0.0,
        "frame_rate_hz": model.rate_hz,
        "scan_spacing_m": scan_spacing,
        "motion_distortion": bool(flags["motion_distortion"]),
        "changes_between_visits": bool(flags["changes"]),
        "ego_occlusion": bool(flags["ego_occlusion"] and model.ego_boxes),
        "wetness": wetness,
        "frames": len(dist),
        "stops": traj.stops,
        "route": plan,
        "world": world.metadata(),
        "pose_frame": "world (z up); T_world_lidar at the start of each sweep",
        "point_time": "seconds after the frame stamp (sweep start)",
    }


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """A hash of the simulator's source files: what a cache of simulated drives is keyed by, so a simulator change
    is never served stale drives."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).resolve().parent.glob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def simulate_drive(
    preset: str = "urban",
    sensor: str | SensorModel = "hdl64",
    seed: int = 0,
    length: float = 500.0,
    revisit: str = "both",
    *,
    frame_rate: float | None = None,
    scan_spacing: float | None = None,
    motion_distortion: bool = True,
    world: World | None = None,
    world_size: float | None = None,
    style: DriveStyle | None = None,
    start_stamp: float = 0.0,
    render: bool = True,
    progress: Callable[[int, int], None] | None = None,
    changes: bool = True,
    ego_occlusion: bool = True,
) -> SimDrive:
    """Simulate a drive of about `length` metres through a procedural town.

    frame_rate (Hz) sets the sweep rate (default: the sensor's, 10 Hz); scan_spacing (m), if given, keeps only
    sweeps at least that far apart (a sparser drive, same timing per sweep). motion_distortion (default on) fires
    each column from the pose at its own time. changes (default on): parked cars, items, gates, garage doors and
    vegetation differ between visits, and cars, cyclists and pedestrians move; off gives a static world.
    ego_occlusion: the carrying vehicle hides what the sensor model says it does (HDL-64: KITTI's car).
    render=False plans the drive only (frames with no points: fast, for poses). Sweeps are rendered when asked
    for (`SimDrive.scan`, `iter_frames`, `frames`); progress(done, total) is called after each frame rendered
    by iter_frames or frames.
    """
    if not np.isfinite(length) or length <= 0:
        raise ValueError(f"length must be a positive number of metres, got {length}")
    if length > MAX_LENGTH_M:
        raise ValueError(f"length must be at most {MAX_LENGTH_M:.0f} m, got {length:g}")
    if not np.isfinite(start_stamp) or not 0.0 <= start_stamp < 4.0e9:
        raise ValueError(f"start_stamp must be within 0..4e9 s, got {start_stamp}")
    model = _sensor_model(sensor, ego_occlusion, frame_rate)
    if scan_spacing is not None and (not np.isfinite(scan_spacing) or scan_spacing < 0):
        raise ValueError(f"scan_spacing must be >= 0 metres, got {scan_spacing}")
    if world is None:
        world = _world(preset, int(seed), float(world_size or world_size_for(length)))
    style = style or DriveStyle()
    rng = np.random.default_rng([int(seed), 2])
    legs, plan = plan_route(world.roads, min(length, MAX_ROUTE_M), revisit, rng)
    traj = Trajectory(world, legs, rng, style, model.mount_height)
    stamps, dist, end_t = _sweep_times(traj, length, model.period, scan_spacing)
    poses = traj.pose_at(stamps)
    dynamics, wetness = _changes(world, int(seed), traj, end_t) if changes and render else (None, 0.0)
    n = len(stamps)
    flags = {"motion_distortion": motion_distortion, "changes": changes, "ego_occlusion": ego_occlusion}
    metadata = _metadata(world, model, int(seed), length, dist, scan_spacing, flags, wetness, traj, plan)
    render_fn = None
    if render:
        args = (world, model, traj, int(seed), stamps, poses, dist, float(start_stamp), motion_distortion)
        render_fn = _FrameRenderer(*args, dynamics, wetness)
        if progress is not None:
            render_fn = _with_progress(render_fn, n, progress)
    return SimDrive(
        world=world,
        sensor=model,
        trajectory=traj,
        frame_stamps=start_stamp + stamps,
        frame_poses=poses,
        frame_distances=np.asarray(dist, np.float64),
        metadata=metadata,
        start_stamp=float(start_stamp),
        render_fn=render_fn,
    )
