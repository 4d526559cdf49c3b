"""Sensor-to-base extrinsics: frames.base_from_sensor turns the sensor's odometry into the base's (REP 105)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spherevlad_ros.core.extrinsics import Extrinsics
from spherevlad_ros.errors import ConfigError

MOUNT = [1.0, 0.0, 1.5, 0.0, 0.0, math.pi / 2]  # 1 m ahead, 1.5 m up, looking left


def test_base_pose_of_a_rotated_mounted_sensor():
    ext = Extrinsics(MOUNT)
    # The sensor drives 3 m along its own x (the base's y) and turns 0.3 rad about z.
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.3).as_matrix()
    T[:3, 3] = [3.0, 0.0, 0.0]
    base = ext.odometry(T)
    # The base's own pose: the sensor's start pose maps to the identity, the sensor is where the mount says.
    assert np.allclose(ext.odometry(np.eye(4)), np.eye(4))
    assert np.allclose(base @ ext.T_base_sensor, ext.T_base_sensor @ T)
    straight = np.eye(4)
    straight[0, 3] = 3.0
    assert np.allclose(ext.odometry(straight)[:3, 3], [0.0, 3.0, 0.0])
    assert math.isclose(Rotation.from_matrix(base[:3, :3]).as_euler("xyz")[2], 0.3, abs_tol=1e-9)
    assert Extrinsics([0.0] * 6).identity and not ext.identity


@pytest.mark.parametrize("bad", [[1.0, 2.0], [0.0, 0.0, 0.0, 0.0, 0.0, float("nan")]])
def test_bad_extrinsics_are_a_config_error(bad):
    with pytest.raises(ConfigError, match="base_from_sensor"):
        Extrinsics(bad)


@pytest.mark.ros
def test_node_publishes_the_base_pose_in_odom_lidar(tmp_path):
    pytest.importorskip("rclpy")
    from nav_msgs.msg import Odometry
    from test_node_support import FakePipeline, place_cloud, ros_harness, wait_until

    params = {"database.path": str(tmp_path / "db"), "frames.base": "base_link", "frames.base_from_sensor": MOUNT}
    with ros_harness(params, FakePipeline) as h:
        odom = h.record(Odometry, "/place_node/odometry")
        pub = h.publisher("/points")
        for place, stamp in ((0, 100.0), (5, 100.1)):
            pub.publish(place_cloud(place, stamp))
        assert wait_until(lambda: len(odom) == 2)
        msg = odom.last()
        assert (msg.header.frame_id, msg.child_frame_id) == ("odom_lidar", "base_link")
        p = msg.pose.pose.position
        # The fake pipeline moves the sensor 5 m along its x: the base moves 5 m along its y.
        assert np.allclose([p.x, p.y, p.z], [0.0, 5.0, 0.0], atol=1e-9)


@pytest.mark.ros
def test_node_refuses_extrinsics_without_a_base_frame(tmp_path):
    pytest.importorskip("rclpy")
    from test_node_support import FakePipeline, ros_harness

    with pytest.raises(ConfigError, match=r"frames\.base"):
        with ros_harness({"frames.base_from_sensor": MOUNT}, FakePipeline):
            pass
