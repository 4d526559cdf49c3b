"""Write a simulated drive in the KITTI odometry layout and as a rosbag2 (MCAP or sqlite3) with rosbags.

KITTI layout (one sequence folder): velodyne/NNNNNN.bin (float32 x, y, z, intensity, sensor frame), poses.txt
(3x4 rows T_world_lidar at each sweep start, in the simulated world frame, z up), calib.txt (Tr = identity, so
the usual KITTI conversion inv(Tr) @ P @ Tr leaves the LiDAR poses unchanged), times.txt (sweep start, seconds
from the first), velodyne_times/NNNNNN.bin (float32 per-point seconds after the sweep start) and sim.json.
The bag holds sensor_msgs/PointCloud2 (x, y, z, intensity float32, ring uint16, time float32, as a Velodyne
driver publishes them), nav_msgs/Odometry ground truth and sensor_msgs/Imu at 100 Hz consistent with it.
Frames are rendered and written one at a time (`write_drive` writes several outputs in one pass), so memory stays
flat with the length of the drive.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..io.pointcloud import make_cloud_structured, sec_to_stamp
from ..io.scan_io import write_kitti_bin
from .simulation import SimDrive, SimFrame

STORAGES = ("mcap", "sqlite3")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


class _KittiSink:
    """One KITTI odometry sequence folder, written frame by frame."""

    def __init__(self, drive: SimDrive, out_dir: str | Path) -> None:
        self.out = Path(out_dir)
        (self.out / "velodyne").mkdir(parents=True, exist_ok=True)
        (self.out / "velodyne_times").mkdir(exist_ok=True)
        self.drive = drive

    def add(self, frame: SimFrame) -> None:
        name = f"{frame.index:06d}.bin"
        if frame.points.shape[0]:
            write_kitti_bin(self.out / "velodyne" / name, frame.points)
        else:  # an all-sky sweep: KITTI has no other way to say "no returns"
            (self.out / "velodyne" / name).write_bytes(b"")
        np.asarray(frame.times, dtype="<f4").tofile(self.out / "velodyne_times" / name)

    def close(self) -> Path:
        out, drive = self.out, self.drive
        poses = drive.poses[:, :3, :].reshape(-1, 12)
        np.savetxt(out / "poses.txt", poses, fmt="%.9e")
        stamps = drive.stamps
        np.savetxt(out / "times.txt", (stamps - (stamps[0] if len(stamps) else 0.0))[:, None], fmt="%.6e")
        eye = "1 0 0 0 0 1 0 0 0 0 1 0"
        cam = "1 0 0 0 0 1 0 0 0 0 1 0"
        (out / "calib.txt").write_text("".join(f"P{i}: {cam}\n" for i in range(4)) + f"Tr: {eye}\n")
        meta = dict(drive.metadata, first_stamp=float(stamps[0]) if len(stamps) else 0.0)
        (out / "sim.json").write_text(json.dumps(_jsonable(meta), indent=1, sort_keys=True) + "\n")
        return out


def write_kitti(drive: SimDrive, out_dir: str | Path) -> Path:
    """Write the drive as one KITTI odometry sequence folder (created if needed); returns the folder."""
    return write_drive(drive, kitti=out_dir)[0]


def _odometry(types: dict, stamp: float, pose: np.ndarray, twist: np.ndarray, frame_id: str, child: str):
    header = types["std_msgs/msg/Header"](stamp=sec_to_stamp(stamp, "rosbags"), frame_id=frame_id)
    q = Rotation.from_matrix(pose[:3, :3]).as_quat()  # x, y, z, w
    g = "geometry_msgs/msg/"
    p = types[g + "Pose"](
        position=types[g + "Point"](x=float(pose[0, 3]), y=float(pose[1, 3]), z=float(pose[2, 3])),
        orientation=types[g + "Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )
    tw = types[g + "Twist"](
        linear=types[g + "Vector3"](x=float(twist[0]), y=float(twist[1]), z=float(twist[2])),
        angular=types[g + "Vector3"](x=float(twist[3]), y=float(twist[4]), z=float(twist[5])),
    )
    return types["nav_msgs/msg/Odometry"](
        header=header,
        child_frame_id=child,
        pose=types[g + "PoseWithCovariance"](pose=p, covariance=np.zeros(36)),
        twist=types[g + "TwistWithCovariance"](twist=tw, covariance=np.zeros(36)),
    )


def _twists(drive: SimDrive) -> np.ndarray:
    """(n, 6) body-frame linear and angular velocity at each frame, by central differences of the trajectory."""
    t0 = drive.stamps - drive.start_stamp
    h = 0.01
    a, b = drive.trajectory.pose_at(t0 - h), drive.trajectory.pose_at(t0 + h)
    rel = np.linalg.inv(a) @ b
    lin = rel[:, :3, 3] / (2 * h)
    ang = Rotation.from_matrix(rel[:, :3, :3]).as_rotvec() / (2 * h)
    return np.concatenate([lin, ang], axis=1)


_CLOUD_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("time", "<f4")]
)
IMU_RATE_HZ = 100.0
GRAVITY = 9.80665


def _imu_samples(drive: SimDrive) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(stamps, orientations (n, 4) xyzw, angular velocity (n, 3), specific force (n, 3)) of an IMU at the
    sensor, in its frame, at IMU_RATE_HZ over the drive: exact derivatives of the ground-truth trajectory."""
    if not len(drive):
        return np.zeros(0), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3))
    t0, t1 = drive.stamps[0] - drive.start_stamp, drive.stamps[-1] - drive.start_stamp + drive.sensor.period
    t = np.arange(t0, t1 + 1e-9, 1.0 / IMU_RATE_HZ)
    h = 0.005
    a, b, c = (drive.trajectory.pose_at(t + d) for d in (-h, 0.0, h))
    R = b[:, :3, :3]
    omega = Rotation.from_matrix(np.linalg.inv(a[:, :3, :3]) @ c[:, :3, :3]).as_rotvec() / (2 * h)
    acc_world = (c[:, :3, 3] - 2 * b[:, :3, 3] + a[:, :3, 3]) / h**2
    force = np.einsum("nji,nj->ni", R, acc_world + np.array([0.0, 0.0, GRAVITY]))
    return drive.start_stamp + t, Rotation.from_matrix(R).as_quat(), omega, force


def _imu_msg(types: dict, stamp: float, q: np.ndarray, w: np.ndarray, f: np.ndarray, frame_id: str):
    g = "geometry_msgs/msg/"
    cov = np.zeros(9)
    return types["sensor_msgs/msg/Imu"](
        header=types["std_msgs/msg/Header"](stamp=sec_to_stamp(stamp, "rosbags"), frame_id=frame_id),
        orientation=types[g + "Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        orientation_covariance=cov,
        angular_velocity=types[g + "Vector3"](x=float(w[0]), y=float(w[1]), z=float(w[2])),
        angular_velocity_covariance=cov,
        linear_acceleration=types[g + "Vector3"](x=float(f[0]), y=float(f[1]), z=float(f[2])),
        linear_acceleration_covariance=cov,
    )


class _BagSink:
    """A rosbag2 folder with clouds, ground-truth odometry and an IMU, written frame by frame."""

    def __init__(
        self,
        drive: SimDrive,
        path: str | Path,
        storage: str,
        topic: str,
        odom_topic: str,
        imu_topic: str | None,
        frame_id: str,
        world_frame: str,
    ) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists: rosbag2 writes a new folder")
        self.drive, self.frame_id, self.world_frame = drive, frame_id, world_frame
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.types = self.typestore.types
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.twists = _twists(drive)
        self.writer = Writer(self.path, version=9, storage_plugin=plugin)
        self.writer.open()
        ts = self.typestore
        self.pc = self.writer.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=ts)
        self.od = self.writer.add_connection(odom_topic, "nav_msgs/msg/Odometry", typestore=ts)
        self.imu = self.writer.add_connection(imu_topic, "sensor_msgs/msg/Imu", typestore=ts) if imu_topic else None
        self.imu_data = _imu_samples(drive) if imu_topic else None
        self.imu_next = 0

    def _imu_until(self, t_end: float) -> None:
        if self.imu is None:
            return
        stamps, q, w, f = self.imu_data
        while self.imu_next < len(stamps) and stamps[self.imu_next] <= t_end:
            k = self.imu_next
            msg = _imu_msg(self.types, stamps[k], q[k], w[k], f[k], self.frame_id)
            self.writer.write(
                self.imu, round(stamps[k] * 1e9), self.typestore.serialize_cdr(msg, "sensor_msgs/msg/Imu")
            )
            self.imu_next += 1

    def add(self, frame: SimFrame) -> None:
        n = frame.points.shape[0]
        pts = np.zeros(n, _CLOUD_DTYPE)
        for i, name in enumerate(("x", "y", "z", "intensity")):
            pts[name] = frame.points[:, i]
        pts["ring"] = frame.rings if frame.rings is not None and len(frame.rings) == n else 0
        pts["time"] = frame.times
        if n:
            msg = make_cloud_structured(pts, stamp=frame.stamp, frame_id=self.frame_id, flavour="rosbags")
        else:
            msg = make_cloud_structured(
                np.zeros(1, _CLOUD_DTYPE), stamp=frame.stamp, frame_id=self.frame_id, flavour="rosbags"
            )
            msg.width, msg.row_step, msg.data = 0, 0, np.zeros(0, np.uint8)
        t_end = frame.stamp + self.drive.sensor.period
        odom = _odometry(self.types, frame.stamp, frame.pose, self.twists[frame.index], self.world_frame, self.frame_id)
        self._imu_until(frame.stamp)
        self.writer.write(
            self.od, round(frame.stamp * 1e9), self.typestore.serialize_cdr(odom, "nav_msgs/msg/Odometry")
        )
        self._imu_until(t_end)
        # Bag time = end of the sweep, when a driver publishes it.
        self.writer.write(self.pc, round(t_end * 1e9), self.typestore.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))

    def close(self) -> Path:
        self._imu_until(np.inf)
        self.writer.close()
        return self.path


def write_drive(
    drive: SimDrive,
    *,
    kitti: str | Path | None = None,
    bags: dict[str, str | Path] | None = None,
    topic: str = "/points",
    odom_topic: str = "/ground_truth/odom",
    imu_topic: str | None = "/imu",
    frame_id: str = "lidar",
    world_frame: str = "world",
    progress: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """Render the drive once, frame by frame, into a KITTI folder and/or bags ({storage: path}); returns the
    paths written (KITTI first). Nothing is kept in memory but the frame being written."""
    sinks: list[Any] = []
    try:
        if kitti is not None:
            sinks.append(_KittiSink(drive, kitti))
        for storage, path in (bags or {}).items():
            sinks.append(_BagSink(drive, path, storage, topic, odom_topic, imu_topic, frame_id, world_frame))
        for frame in drive.iter_frames():
            for sink in sinks:
                sink.add(frame)
            if progress is not None:
                progress(frame.index + 1, len(drive))
    except BaseException:
        for sink in sinks:
            if isinstance(sink, _BagSink):
                sink.writer.close()
        raise
    return [sink.close() for sink in sinks]


def write_rosbag(
    drive: SimDrive,
    path: str | Path,
    storage: str = "mcap",
    topic: str = "/points",
    odom_topic: str = "/ground_truth/odom",
    frame_id: str = "lidar",
    world_frame: str = "world",
    imu_topic: str | None = "/imu",
) -> Path:
    """Write the drive as a rosbag2 folder at path (must not exist) with clouds, ground-truth odometry and IMU."""
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
    return write_drive(
        drive,
        bags={storage: path},
        topic=topic,
        odom_topic=odom_topic,
        imu_topic=imu_topic,
        frame_id=frame_id,
        world_frame=world_frame,
    )[0]
