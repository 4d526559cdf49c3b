"""Targeted hostile input through place_node's real subscription: each case is a counted, rate-limited warning and
the node carries on (the next normal cloud still gives odometry).

The cases that make KISS-ICP 1.3.0 abort the whole process (constant / non-finite / out-of-order per-point times
with deskewing on) run against a node in its own process, so a regression shows as a dead process (exit 134)
instead of killing the test run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from nav_msgs.msg import Odometry  # noqa: E402
from test_node_support import FAST_PIPELINE, frame_cloud, ros_harness, sim_drive, wait_until  # noqa: E402

from spherevlad_ros.io.pointcloud import make_cloud  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = Path(__file__).resolve().parent.parent


class Feed:
    """Publishes hostile clouds between normal frames of the simulated drive, with increasing stamps."""

    def __init__(self, harness):
        self.h = harness
        self.frames = iter(sim_drive().frames)
        self.stamp = 0.0
        self.logged: list[str] = []
        log = harness.node.warnings._log
        harness.node.warnings._log = lambda text: (self.logged.append(text), log(text))
        self.odom = harness.record(Odometry, "/place_node/odometry")

    def next_stamp(self) -> float:
        self.stamp += 0.1
        return round(self.stamp, 3)

    def good(self) -> None:
        """A normal cloud must still be processed and give odometry."""
        frame = next(self.frames)
        n = len(self.odom)
        self.h.publish(frame_cloud(frame, stamp=self.next_stamp(), frame_id="velodyne"))
        assert self.h.idle(60.0)
        assert wait_until(lambda: len(self.odom) == n + 1, 10.0), self.h.node.stats()

    def bad(self, msg, kind: str) -> None:
        before = self.h.node.warnings.counts().get(kind, 0)
        self.h.publish(msg)
        assert self.h.idle(60.0)
        assert self.h.node.runner.is_alive()
        counts = self.h.node.warnings.counts()
        assert counts.get(kind, 0) == before + 1, (kind, counts)


@pytest.fixture(scope="module")
def feed():
    params = dict(FAST_PIPELINE, **{"warnings.period": 30.0, "input.max_points": 200_000})
    with ros_harness(params) as h:
        f = Feed(h)
        for _ in range(3):  # a map to register against
            f.good()
        yield f


def _xyz(n: int, scale: float = 10.0) -> np.ndarray:
    return np.random.default_rng(n).normal(scale=scale, size=(n, 3)).astype(np.float32)


def _empty_cloud(stamp: float):
    msg = make_cloud(_xyz(1), stamp=stamp, frame_id="velodyne")
    msg.width, msg.row_step, msg.data = 0, 0, b""
    return msg


def test_empty_cloud(feed):
    feed.bad(_empty_cloud(feed.next_stamp()), "empty_cloud")
    feed.good()


def test_one_point_cloud(feed):
    feed.bad(
        make_cloud(_xyz(1), times=np.zeros(1), stamp=feed.next_stamp(), frame_id="velodyne"), "pipeline.too_few_points"
    )
    feed.good()


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_all_points_non_finite(feed, value):
    xyz = np.full((1000, 3), value, np.float32)
    feed.bad(make_cloud(xyz, stamp=feed.next_stamp(), frame_id="velodyne"), "empty_cloud")
    feed.good()


def test_every_point_beyond_range(feed):
    xyz = _xyz(5000)
    xyz[:, 0] += 5000.0  # far beyond odometry.max_range
    feed.bad(make_cloud(xyz, stamp=feed.next_stamp(), frame_id="velodyne"), "pipeline.too_few_points")
    feed.good()


def test_two_million_points(feed):
    xyz = _xyz(2_000_000, scale=30.0)
    msg = make_cloud(xyz, times=np.linspace(0, 0.1, len(xyz)), stamp=feed.next_stamp(), frame_id="velodyne")
    feed.bad(msg, "cloud_decimated")  # decimated to input.max_points, then processed
    feed.good()


def test_repeated_and_backwards_stamps_and_the_same_cloud_twice(feed):
    frame = sim_drive().frames[40]
    stamp = feed.next_stamp()
    cloud = frame_cloud(frame, stamp=stamp, frame_id="velodyne")
    feed.h.publish(cloud)
    assert feed.h.idle(60.0)
    feed.bad(cloud, "stamp_repeated")  # the same message again
    feed.bad(frame_cloud(frame, stamp=stamp - 3.0, frame_id="velodyne"), "stamp_backwards")
    feed.good()


def test_changing_frame_id_is_dropped(feed):
    frame = sim_drive().frames[41]
    feed.bad(frame_cloud(frame, stamp=feed.next_stamp(), frame_id="another_lidar"), "frame_id_changed")
    feed.good()


def test_warnings_are_rate_limited_but_all_counted(feed):
    before = feed.h.node.warnings.counts().get("empty_cloud", 0)
    lines_before = sum("[empty_cloud]" in t for t in feed.logged)
    for _ in range(20):
        feed.h.publish(_empty_cloud(feed.next_stamp()))
    assert feed.h.idle(60.0)
    assert feed.h.node.warnings.counts()["empty_cloud"] == before + 20
    assert sum("[empty_cloud]" in t for t in feed.logged) - lines_before <= 1  # warnings.period = 30 s
    feed.good()
