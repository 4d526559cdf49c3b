"""`simulate_drive`: a town, a revisiting route through it and the LiDAR sweeps along it, from one seed."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from .drive import DriveStyle, Trajectory, plan_route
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


@dataclass
class SimDrive:
    """A simulated drive: its frames, the world it ran in and how it was made."""

    frames: list[SimFrame]
    world: World
    sensor: SensorModel
    trajectory: Trajectory
    metadata: dict[str, Any] = field(default_factory=dict)
    start_stamp: float = 0.0
    """Stamp of trajectory time 0: frame stamp = start_stamp + trajectory time."""

    @property
    def poses(self) -> np.ndarray:
        """(n, 4, 4) ground-truth T_world_lidar of every frame."""
        return np.stack([f.pose for f in self.frames]) if self.frames else np.zeros((0, 4, 4))

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) sensor positions."""
        return self.poses[:, :3, 3]

    @property
    def stamps(self) -> np.ndarray:
        return np.array([f.stamp for f in self.frames], dtype=np.float64)

    def revisits(self, radius: float = 5.0, min_separation: float = 60.0) -> list[tuple[int, int, bool]]:
        """(earlier frame, later frame, same direction) pairs closer than radius metres whose travelled distance
        differs by more than min_separation metres; for each later frame only its nearest earlier frame."""
        pos = self.positions[:, :2]
        dist = np.array([f.distance for f in self.frames])
        heading = np.array([np.arctan2(f.pose[1, 0], f.pose[0, 0]) for f in self.frames])
        out = []
        for j in range(len(self.frames)):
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


def world_size_for(length: float) -> float:
    """A town big enough that a drive of this length explores rather than circles (300 m .. 1.2 km)."""
    return float(np.clip(18.0 * np.sqrt(max(length, 1.0)), 300.0, 1200.0))


def simulate_drive(
    preset: str = "urban",
    sensor: str | SensorModel = "hdl64",
    seed: int = 0,
    length: float = 500.0,
    revisit: str = "both",
    *,
    frame_rate: float | None = None,
    scan_spacing: float | None = None,
    motion_distortion: bool = False,
    world: World | None = None,
    world_size: float | None = None,
    style: DriveStyle | None = None,
    start_stamp: float = 0.0,
    render: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> SimDrive:
    """Simulate a drive of about `length` metres through a procedural town.

    frame_rate (Hz) sets the sweep rate (default: the sensor's, 10 Hz); scan_spacing (m), if given, keeps only
    sweeps at least that far apart (a sparser drive, same timing per sweep). motion_distortion fires each column
    from the pose at its own time. render=False plans the drive only (frames with no points: fast, for poses).
    progress(done, total) is called after each frame.
    """
    if not np.isfinite(length) or length <= 0:
        raise ValueError(f"length must be a positive number of metres, got {length}")
    model = get_sensor(sensor)
    if frame_rate is not None:
        if not np.isfinite(frame_rate) or not 1.0 <= frame_rate <= 40.0:
            raise ValueError(f"frame_rate must be within 1..40 Hz, got {frame_rate}")
        model = dataclasses.replace(model, rate_hz=float(frame_rate))
    if scan_spacing is not None and (not np.isfinite(scan_spacing) or scan_spacing < 0):
        raise ValueError(f"scan_spacing must be >= 0 metres, got {scan_spacing}")
    if world is None:
        world = _world(preset, int(seed), float(world_size or world_size_for(length)))
    style = style or DriveStyle()
    rng = np.random.default_rng([int(seed), 2])
    legs, plan = plan_route(world.roads, length, revisit, rng)
    traj = Trajectory(world, legs, rng, style, model.mount_height)
    # Sweeps every 1/rate seconds until the planned length is driven.
    end_t = float(np.interp(min(length, traj.length), traj.s_knots, traj.t_knots))
    stamps = np.arange(0.0, max(end_t - model.period, 0.0) + 1e-9, model.period)
    dist = traj.distance_at(stamps)
    if scan_spacing:
        kept, last = [], -np.inf
        for k, d in enumerate(dist):
            if d - last >= scan_spacing:
                kept.append(k)
                last = d
        stamps, dist = stamps[kept], dist[kept]
    poses = traj.pose_at(stamps)
    frames = []
    for k, (t, d, T) in enumerate(zip(stamps, dist, poses, strict=True)):
        frame_rng = np.random.default_rng([int(seed), 1, k])
        pose_at = (lambda tt, t0=t: traj.pose_at(t0 + tt)) if motion_distortion else None
        if render:
            pts, times = render_scan(world, model, T, rng=frame_rng, pose_at=pose_at, return_times=True)
        else:
            pts, times = np.zeros((0, 4), np.float32), np.zeros(0)
        frames.append(SimFrame(stamp=float(start_stamp + t), points=pts, pose=T, times=times, index=k, distance=d))
        if progress is not None:
            progress(k + 1, len(stamps))
    metadata = {
        "preset": world.preset,
        "sensor": model.name,
        "seed": int(seed),
        "length_requested_m": float(length),
        "length_driven_m": float(dist[-1]) if len(dist) else 0.0,
        "frame_rate_hz": model.rate_hz,
        "scan_spacing_m": scan_spacing,
        "motion_distortion": bool(motion_distortion),
        "frames": len(frames),
        "stops": traj.stops,
        "route": plan,
        "world": world.metadata(),
        "pose_frame": "world (z up); T_world_lidar at the start of each sweep",
        "point_time": "seconds after the frame stamp (sweep start)",
    }
    return SimDrive(
        frames=frames, world=world, sensor=model, trajectory=traj, metadata=metadata, start_stamp=float(start_stamp)
    )
