"""A real scan published over rclpy reaches a subscriber bit for bit (in-process, isolated context and domain)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from spherevlad_ros.io.pointcloud import make_cloud_structured, read_cloud, read_structured
from spherevlad_ros.io.scan_io import read_pcd_structured

pytestmark = [pytest.mark.ros, pytest.mark.shared]

rclpy = pytest.importorskip("rclpy")


@pytest.fixture
def context():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


def test_real_scan_survives_publish_subscribe(context, sensors_dir) -> None:
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    points = read_pcd_structured(sensors_dir / "velodyne_vlp16.pcd")  # 10 fields, 14831 points
    sent = make_cloud_structured(points, stamp=1_700_000_000.5, frame_id="velodyne", flavour="rclpy")
    qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
    received: list[PointCloud2] = []
    talker = rclpy.create_node("cloud_talker", context=context)
    listener = rclpy.create_node("cloud_listener", context=context)
    executor = SingleThreadedExecutor(context=context)
    try:
        publisher = talker.create_publisher(PointCloud2, "points", qos)
        listener.create_subscription(PointCloud2, "points", received.append, qos)
        executor.add_node(talker)
        executor.add_node(listener)
        deadline = time.monotonic() + 30.0
        while not received and time.monotonic() < deadline:
            if publisher.get_subscription_count() > 0:
                publisher.publish(sent)
            executor.spin_once(timeout_sec=0.2)
    finally:
        executor.shutdown()
        talker.destroy_node()
        listener.destroy_node()
    assert received, "no PointCloud2 arrived within 30 s"
    msg = received[0]
    assert msg.header.frame_id == "velodyne" and (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1700000000, 5e8)
    got = read_structured(msg).reshape(-1)
    for name in points.dtype.names:
        np.testing.assert_array_equal(got[name], points[name])
    cloud = read_cloud(msg)
    np.testing.assert_array_equal(cloud.xyz, np.stack([points[a] for a in "xyz"], 1))
    np.testing.assert_array_equal(cloud.intensity, points["intensity"].astype(np.float32))
    assert cloud.time_field == "time_stamp"
    np.testing.assert_allclose(cloud.times, points["time_stamp"] * 1e-9, rtol=0, atol=1e-15)
