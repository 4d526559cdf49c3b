"""A pose-graph backend on place_node's typed outputs only: `~/submap_poses` (geometry_msgs/PoseArray, the
submaps' key poses in id order) and `~/loop_constraint` (nav_msgs/Odometry: T_match_query between the frames
`submap_<match>` and `submap_<query>`, with its 6x6 covariance). Each constraint becomes a GTSAM between factor;
the optimised key poses are printed after every closure.

    python examples/gtsam_backend.py --ros-args -r __ns:=/robot1   # needs gtsam (requirements.lock)
"""

from __future__ import annotations

import sys

import numpy as np
import rclpy
from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from scipy.spatial.transform import Rotation

from spherevlad_ros.evaluation.pose_graph import LoopConstraint, optimise_pose_graph
from spherevlad_ros.node.messages import constraint_from_msg

PREFIX = "submap_"  # place_node's frames.submap_prefix


class GtsamBackend(Node):
    def __init__(self) -> None:
        super().__init__("gtsam_backend")
        latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.poses: list[np.ndarray] = []
        self.loops: list[LoopConstraint] = []
        self.create_subscription(PoseArray, "place_node/submap_poses", self._on_poses, latched)
        self.create_subscription(Odometry, "place_node/loop_constraint", self._on_constraint, reliable)

    def _on_poses(self, msg: PoseArray) -> None:
        self.poses = [_matrix(p) for p in msg.poses]

    def _on_constraint(self, msg: Odometry) -> None:
        match, query, T, cov = constraint_from_msg(msg, PREFIX)
        self.loops.append(LoopConstraint(match, query, T, cov))
        if len(self.poses) > max(match, query):
            optimised = optimise_pose_graph(self.poses, self.loops)
            shift = np.linalg.norm(optimised[:, :3, 3] - np.stack(self.poses)[:, :3, 3], axis=1).max()
            self.get_logger().info(f"{len(self.loops)} closures; largest correction {shift:.2f} m")


def _matrix(pose) -> np.ndarray:
    T = np.eye(4)
    q = pose.orientation
    T[:3, :3] = Rotation.from_quat((q.x, q.y, q.z, q.w)).as_matrix()
    T[:3, 3] = (pose.position.x, pose.position.y, pose.position.z)
    return T


def main() -> int:
    rclpy.init(args=sys.argv)
    node = GtsamBackend()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
