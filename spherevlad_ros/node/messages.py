"""ROS messages the node publishes, built from pipeline objects (pure functions, unit-tested).

`~/loop_candidates` is a std_msgs/String holding one JSON object per accepted candidate (an ament_python package
cannot define messages; JSON keeps the fields named and lets new ones be added without breaking readers):

    {"version": 1, "query_id": int, "match_id": int, "query_stamp": float s, "match_stamp": float s,
     "descriptor_distance": float, "fitness": float, "rmse": float m, "yaw": float rad,
     "constraint": float, "ambiguity": float,
     "relative_pose": [16 floats, row-major 4x4 T_match_query], "covariance": [36 floats, row-major 6x6]}
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray
from nav_msgs.msg import Odometry
from scipy.spatial.transform import Rotation
from std_msgs.msg import ColorRGBA, Float64MultiArray, Header, MultiArrayDimension, String
from visualization_msgs.msg import Marker, MarkerArray

from spherevlad_ros.core.geometry import quaternion_xyzw
from spherevlad_ros.core.types import LoopCandidate
from spherevlad_ros.io.pointcloud import sec_to_stamp

CANDIDATE_FORMAT_VERSION = 1


def pose_msg(T: np.ndarray) -> Pose:
    """geometry_msgs/Pose of a 4x4 homogeneous transform."""
    T = np.asarray(T, dtype=np.float64)
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    q = quaternion_xyzw(T[:3, :3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q
    return pose


def header(stamp: float, frame_id: str) -> Header:
    return Header(stamp=sec_to_stamp(stamp, "rclpy"), frame_id=frame_id)


def loop_closure_msg(candidate: Any) -> Float64MultiArray:
    """LIO-SAM's `lio_loop/loop_closure_detection`: exactly [t_query, t_match] in seconds."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="stamps", size=2, stride=2)]
    msg.data = [float(candidate.query_stamp), float(candidate.match_stamp)]
    return msg


MESSAGE_FIELDS = (
    "query_id",
    "match_id",
    "query_stamp",
    "match_stamp",
    "descriptor_distance",
    "fitness",
    "rmse",
    "yaw",
    "constraint",
    "ambiguity",
    "relative_pose",
    "covariance",
)


def candidate_dict(candidate: LoopCandidate) -> dict[str, Any]:
    """The JSON-ready fields of a LoopCandidate (layout in the module docstring; matrices row-major, flat)."""
    return {"version": CANDIDATE_FORMAT_VERSION, **candidate.to_dict(MESSAGE_FIELDS, flat=True)}


def candidate_msg(candidate: LoopCandidate) -> String:
    """`~/loop_candidates`: one candidate as JSON (non-finite numbers become null so any JSON parser reads it)."""
    return String(data=json.dumps(candidate_dict(candidate), allow_nan=False))


def constraint_msg(candidate: Any, submap_prefix: str) -> Odometry:
    """`~/loop_constraint`: relative pose T_match_query with its 6x6 covariance (x, y, z, rot x, rot y, rot z).

    header.frame_id is the match submap frame, child_frame_id the query submap frame, header.stamp the query stamp.
    """
    msg = Odometry()
    msg.header = header(candidate.query_stamp, f"{submap_prefix}{int(candidate.match_id)}")
    msg.child_frame_id = f"{submap_prefix}{int(candidate.query_id)}"
    msg.pose.pose = pose_msg(candidate.relative_pose)
    cov = np.asarray(candidate.covariance, dtype=np.float64).reshape(6, 6)
    msg.pose.covariance = [float(v) for v in cov.reshape(-1)]
    msg.twist.covariance = [-1.0] + [0.0] * 35  # twist unknown (REP 145 style)
    return msg


def odometry_msg(stamp: float, T_world_sensor: np.ndarray, frame_id: str, child_frame_id: str) -> Odometry:
    msg = Odometry()
    msg.header = header(stamp, frame_id)
    msg.child_frame_id = child_frame_id
    msg.pose.pose = pose_msg(T_world_sensor)
    return msg


def submap_poses_msg(poses: Sequence[tuple[int, float, np.ndarray]], frame_id: str, stamp: float) -> PoseArray:
    """`~/submap_poses`: every submap's gravity-aligned pose in the odometry frame, in id order."""
    msg = PoseArray()
    msg.header = header(stamp, frame_id)
    msg.poses = [pose_msg(T) for _, _, T in sorted(poses, key=lambda p: p[0])]
    return msg


def loop_markers_msg(
    poses: Sequence[tuple[int, float, np.ndarray]], loops: Sequence[tuple[np.ndarray, np.ndarray]], frame_id: str
) -> MarkerArray:
    """RViz markers: submap positions (spheres, blue) and loop closures (lines, red), replacing earlier ones."""
    stamp = header(0.0, frame_id)
    clear = Marker(header=stamp, action=Marker.DELETEALL)
    nodes = Marker(header=stamp, ns="submaps", id=0, type=Marker.SPHERE_LIST, action=Marker.ADD)
    nodes.scale.x = nodes.scale.y = nodes.scale.z = 1.0
    nodes.color = ColorRGBA(r=0.2, g=0.4, b=1.0, a=0.9)
    nodes.pose.orientation.w = 1.0
    nodes.points = [_point(T) for _, _, T in poses]
    edges = Marker(header=stamp, ns="loops", id=1, type=Marker.LINE_LIST, action=Marker.ADD)
    edges.scale.x = 0.3
    edges.color = ColorRGBA(r=1.0, g=0.1, b=0.1, a=1.0)
    edges.pose.orientation.w = 1.0
    edges.points = [p for a, b in loops for p in (_point(a), _point(b))]
    return MarkerArray(markers=[clear, nodes, edges])


def _point(T: np.ndarray) -> Point:
    x, y, z = (float(v) for v in np.asarray(T)[:3, 3])
    return Point(x=x, y=y, z=z)


def diagnostics_msg(name: str, hardware_id: str, level: int, message: str, values: dict[str, Any]) -> DiagnosticArray:
    """/diagnostics with one status carrying `values` as key/value strings."""
    status = DiagnosticStatus(level=bytes([level]), name=name, message=message, hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    msg = DiagnosticArray()
    msg.status = [status]
    return msg


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if math.isfinite(v) else str(v)
    return str(v)


def constraint_from_msg(msg: Odometry, submap_prefix: str) -> tuple[int, int, np.ndarray, np.ndarray]:
    """What a pose-graph backend takes from `~/loop_constraint`: (match id, query id, T_match_query, 6x6
    covariance in x, y, z, rot x, rot y, rot z). Inverse of `constraint_msg`."""
    ids = []
    for frame in (msg.header.frame_id, msg.child_frame_id):
        if not frame.startswith(submap_prefix) or not frame[len(submap_prefix) :].isdigit():
            raise ValueError(f"loop constraint frame {frame!r} is not {submap_prefix}<id>")
        ids.append(int(frame[len(submap_prefix) :]))
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat((q.x, q.y, q.z, q.w)).as_matrix()
    T[:3, 3] = (p.x, p.y, p.z)
    return ids[0], ids[1], T, np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
