"""Helpers for the pipeline and replay tests: a fast synthetic loop drive and a bag writer for every format.

The drive samples a fixed point world (ground, building walls, poles around a ring road) within range of the
sensor: no ray casting, so a 150-scan loop takes a moment, and KISS-ICP tracks it like a real street.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class SynthFrame:
    stamp: float
    points: np.ndarray  # (N, 3) float32 sensor frame
    pose: np.ndarray  # T_world_lidar


def ring_world(radius: float = 16.0, seed: int = 0) -> np.ndarray:
    """Ground, walls of irregular buildings on both sides of a ring road, and poles: world points (M, 3)."""
    rng = np.random.default_rng(seed)
    parts = [np.c_[rng.uniform(-60, 60, (40000, 2)), rng.normal(0.0, 0.02, 40000)]]
    for ring, count in ((radius - 9.0, 10), (radius + 9.0, 18)):
        for k in range(count):
            ang = 2 * np.pi * (k + rng.uniform(-0.2, 0.2)) / count
            centre = np.array([np.cos(ang), np.sin(ang)]) * (ring + rng.uniform(-1.5, 1.5))
            size = rng.uniform(2.5, 6.0, 2)
            height = rng.uniform(3.0, 12.0)
            n = 1500
            u = rng.uniform(-0.5, 0.5, (n, 2)) * size
            side = rng.integers(0, 4, n)
            u[side == 0, 0], u[side == 1, 0] = -size[0] / 2, size[0] / 2
            u[side == 2, 1], u[side == 3, 1] = -size[1] / 2, size[1] / 2
            c, s = np.cos(ang), np.sin(ang)
            parts.append(np.c_[centre + u @ np.array([[c, s], [-s, c]]), rng.uniform(0, height, n)])
    for _ in range(40):
        ang = rng.uniform(0, 2 * np.pi)
        r = radius + rng.choice([-4.5, 4.5])
        parts.append(np.c_[np.tile([np.cos(ang) * r, np.sin(ang) * r], (150, 1)), rng.uniform(0, 6, 150)])
    return np.concatenate(parts)


def loop_drive(
    laps: float = 1.5, radius: float = 16.0, step: float = 1.0, dt: float = 0.1, seed: int = 0, density: float = 0.25
):
    """Frames of a drive around the ring road (counter-clockwise), `step` metres apart, `dt` seconds apart;
    each scan keeps a random `density` fraction of the world points within 35 m."""
    world = ring_world(radius, seed)
    rng = np.random.default_rng(seed + 1)
    n = int(laps * 2 * np.pi * radius / step)
    frames = []
    for i in range(n):
        theta = i * step / radius
        pose = np.eye(4)
        yaw = theta + np.pi / 2
        pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        pose[:3, 3] = [radius * np.cos(theta), radius * np.sin(theta), 1.7]
        local = (world - pose[:3, 3]) @ pose[:3, :3]
        d = np.linalg.norm(local, axis=1)
        keep = (d < 35.0) & (rng.random(len(local)) < density)
        pts = local[keep] + rng.normal(0, 0.01, (int(keep.sum()), 3))
        frames.append(SynthFrame(100.0 + i * dt, pts.astype(np.float32), pose))
    return frames


def write_bag(path: Path, frames: list[SynthFrame], storage: str, topic: str = "/points", odom: str = "/gt") -> Path:
    """Write clouds (x, y, z, time) and ground-truth odometry as rosbag2 ("mcap"/"sqlite3") or ROS 1 ("ros1")."""
    from rosbags.typesys import Stores, get_typestore
    from scipy.spatial.transform import Rotation

    from spherevlad_ros.io.pointcloud import make_cloud, sec_to_stamp

    ros2 = get_typestore(Stores.ROS2_JAZZY)
    pc_type, od_type = "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry"

    def odometry(types, f, header):
        g = "geometry_msgs/msg/"
        q = Rotation.from_matrix(f.pose[:3, :3]).as_quat()
        pose = types[g + "Pose"](
            position=types[g + "Point"](x=f.pose[0, 3], y=f.pose[1, 3], z=f.pose[2, 3]),
            orientation=types[g + "Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        zero = types[g + "Vector3"](x=0.0, y=0.0, z=0.0)
        return types["nav_msgs/msg/Odometry"](
            header=header,
            child_frame_id="lidar",
            pose=types[g + "PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=types[g + "TwistWithCovariance"](
                twist=types[g + "Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
            ),
        )

    def cloud(f):
        times = np.linspace(0.0, 0.09, len(f.points))
        return make_cloud(f.points, times=times, stamp=f.stamp, frame_id="lidar", flavour="rosbags")

    if storage in ("mcap", "sqlite3"):
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        with Writer(path, version=9, storage_plugin=plugin) as writer:
            pc = writer.add_connection(topic, pc_type, typestore=ros2)
            od = writer.add_connection(odom, od_type, typestore=ros2)
            for f in frames:
                t_ns = round(f.stamp * 1e9)
                writer.write(pc, t_ns, ros2.serialize_cdr(cloud(f), pc_type))
                header = ros2.types["std_msgs/msg/Header"](stamp=sec_to_stamp(f.stamp, "rosbags"), frame_id="world")
                writer.write(od, t_ns, ros2.serialize_cdr(odometry(ros2.types, f, header), od_type))
        return path
    if storage != "ros1":
        raise ValueError(storage)
    from rosbags.rosbag1 import Writer as Writer1

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    t1 = ros1.types
    with Writer1(path) as writer:
        pc = writer.add_connection(topic, pc_type, typestore=ros1)
        od = writer.add_connection(odom, od_type, typestore=ros1)
        for seq, f in enumerate(frames):
            msg = cloud(f)
            stamp = t1["builtin_interfaces/msg/Time"](sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec)
            header = t1["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id="lidar")
            fields = [
                t1["sensor_msgs/msg/PointField"](name=p.name, offset=p.offset, datatype=p.datatype, count=p.count)
                for p in msg.fields
            ]
            msg1 = t1[pc_type](
                header=header,
                height=msg.height,
                width=msg.width,
                fields=fields,
                is_bigendian=msg.is_bigendian,
                point_step=msg.point_step,
                row_step=msg.row_step,
                data=msg.data,
                is_dense=msg.is_dense,
            )
            t_ns = round(f.stamp * 1e9)
            writer.write(pc, t_ns, ros1.serialize_ros1(msg1, pc_type))
            oh = t1["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id="world")
            writer.write(od, t_ns, ros1.serialize_ros1(odometry(t1, f, oh), od_type))
    return path


def test_loop_drive_revisits_its_start():
    frames = loop_drive(laps=1.2)
    start, end = frames[0].pose[:3, 3], frames[-1].pose[:3, 3]
    travelled = sum(np.linalg.norm(b.pose[:3, 3] - a.pose[:3, 3]) for a, b in itertools.pairwise(frames))
    assert travelled > 100 and np.linalg.norm(end - start) < 25
    assert all(2000 < len(f.points) < 40000 for f in frames)
