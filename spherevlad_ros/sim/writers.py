"""Write a simulated drive in the KITTI odometry layout and as a rosbag2 (MCAP or sqlite3) with rosbags.

KITTI layout (one sequence folder): velodyne/NNNNNN.bin (float32 x, y, z, intensity, sensor frame), poses.txt
(3x4 rows T_world_lidar at each sweep start, in the simulated world frame, z up), calib.txt (Tr = identity, so
the usual KITTI conversion inv(Tr) @ P @ Tr leaves the LiDAR poses unchanged), times.txt (sweep start, seconds
from the first), velodyne_times/NNNNNN.bin (float32 per-point seconds after the sweep start) and sim.json.
The bag holds sensor_msgs/PointCloud2 (x, y, z, intensity, time float32) and nav_msgs/Odometry ground truth.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..pointcloud import make_cloud, sec_to_stamp
from ..scan_io import write_kitti_bin
from .simulation import SimDrive

STORAGES = ("mcap", "sqlite3")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def write_kitti(drive: SimDrive, out_dir: str | Path) -> Path:
    """Write the drive as one KITTI odometry sequence folder (created if needed); returns the folder."""
    out = Path(out_dir)
    (out / "velodyne").mkdir(parents=True, exist_ok=True)
    (out / "velodyne_times").mkdir(exist_ok=True)
    for k, frame in enumerate(drive.frames):
        name = f"{k:06d}.bin"
        if frame.points.shape[0]:
            write_kitti_bin(out / "velodyne" / name, frame.points)
        else:  # an all-sky sweep: KITTI has no other way to say "no returns"
            (out / "velodyne" / name).write_bytes(b"")
        np.asarray(frame.times, dtype="<f4").tofile(out / "velodyne_times" / name)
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


def write_rosbag(
    drive: SimDrive,
    path: str | Path,
    storage: str = "mcap",
    topic: str = "/points",
    odom_topic: str = "/ground_truth/odom",
    frame_id: str = "lidar",
    world_frame: str = "world",
) -> Path:
    """Write the drive as a rosbag2 folder at path (must not exist) with clouds and ground-truth odometry."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists: rosbag2 writes a new folder")
    typestore = get_typestore(Stores.ROS2_JAZZY)
    types = typestore.types
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    twists = _twists(drive)
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        pc_type, od_type = "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry"
        pc_conn = writer.add_connection(topic, pc_type, typestore=typestore)
        od_conn = writer.add_connection(odom_topic, od_type, typestore=typestore)
        for frame, twist in zip(drive.frames, twists, strict=True):
            msg = make_cloud(
                frame.points[:, :3],
                intensity=frame.points[:, 3],
                times=frame.times,
                stamp=frame.stamp,
                frame_id=frame_id,
                flavour="rosbags",
                time_field="time",
            )
            # Bag time = end of the sweep, when a driver publishes it.
            t_ns = round((frame.stamp + drive.sensor.period) * 1e9)
            writer.write(pc_conn, t_ns, typestore.serialize_cdr(msg, pc_type))
            odom = _odometry(types, frame.stamp, frame.pose, twist, world_frame, frame_id)
            writer.write(od_conn, round(frame.stamp * 1e9), typestore.serialize_cdr(odom, od_type))
    return path
