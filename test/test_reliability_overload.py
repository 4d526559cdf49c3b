"""Overload: the simulated drive at 5x real time and in bursts, best effort like a driver. Memory stays bounded
(bounded queues), every loss is counted in /diagnostics (intake drops, stamp gaps), and the node recovers."""

from __future__ import annotations

import time

import pytest

pytest.importorskip("rclpy")
psutil = pytest.importorskip("psutil")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from test_node_support import FAST_PIPELINE, frame_cloud, ros_harness, sim_drive, wait_until  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _rss_mb() -> float:
    return psutil.Process().memory_info().rss / 2**20


def test_overload_is_counted_bounded_and_recovered_from():
    drive = sim_drive()
    frames = drive.frames
    params = dict(
        FAST_PIPELINE,
        **{
            "input.reliable": False,
            "input.qos_depth": 10,
            "input.queue_size": 4,
            "worker.queue_size": 4,
            "diagnostics.period": 0.2,
        },
    )
    with ros_harness(params) as h:
        diags = h.record(DiagnosticArray, "/diagnostics")
        odom = h.record(Odometry, "/place_node/odometry")
        node = h.node

        def publish(frame):
            h.publish(frame_cloud(frame), reliable=False)

        def settled() -> bool:
            """Nothing arrived for a second and nothing waits: clouds can sit in the middleware's queue a while."""
            before = node.stats()["messages_in"]
            time.sleep(1.0)
            return node.stats()["messages_in"] == before and len(node.runner.queue) == 0

        # 5x real time: the sweeps' own spacing in time, divided by five.
        t0 = time.monotonic()
        for frame in frames[:30]:
            delay = t0 + (frame.stamp - frames[0].stamp) / 5.0 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            publish(frame)
        # Two equal bursts, back to back: memory after the second is no higher than after the first.
        rss = []
        for burst in (frames[30:45], frames[45:60]):
            for frame in burst:
                publish(frame)
            assert wait_until(settled, 120.0)
            node.pipeline.wait_idle(60.0)
            rss.append(_rss_mb())
        stats = node.stats()
        assert stats["intake_queue_max_depth"] <= 4
        lost = stats["intake_dropped"] + stats["frames_missing_estimate"] + (h.published - stats["messages_in"])
        assert lost > 0, stats  # the node could not keep up ...
        assert stats["intake_dropped"] + stats["stamp_gaps"] > 0, stats  # ... and says so
        assert rss[1] - rss[0] < 100.0, rss

        def reported():
            msg = diags.last()
            values = {kv.key: kv.value for kv in msg.status[0].values} if msg else {}
            return values.get("intake_dropped") == str(stats["intake_dropped"]) and "stamp_gaps" in values

        assert wait_until(reported, 10.0)
        print(
            f"\noverload: {h.published} published, {stats['messages_in']} received, {stats['scans_processed']} "
            f"processed, {stats['intake_dropped']} dropped in the node, {stats['stamp_gaps']} stamp gaps "
            f"(~{stats['frames_missing_estimate']} clouds lost before it), intake max depth "
            f"{stats['intake_queue_max_depth']}, RSS after the bursts {rss[0]:.0f} / {rss[1]:.0f} MB"
        )

        # Recovery: at a pace the node can follow, every cloud is processed again, none dropped.
        assert wait_until(settled, 60.0)
        node.pipeline.wait_idle(60.0)
        dropped = node.runner.queue.dropped

        # Odometry of the bursts may still be on its way, so each cloud's own odometry is found by its stamp.
        def odometry_of(stamp: float) -> bool:
            with odom._lock:
                stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in odom.messages]
            return any(abs(s - stamp) < 1e-4 for s in stamps)

        for frame in frames[60:]:
            processed = node.runner.scans_processed
            publish(frame)
            assert wait_until(lambda p=processed: node.runner.scans_processed == p + 1, 60.0), node.stats()
            # Deskewed: the pose holds at the sweep's last point (docs/node.md).
            when = frame.stamp + float(frame.times.max())
            assert wait_until(lambda s=when: odometry_of(s), 10.0), frame.stamp
        assert node.runner.queue.dropped == dropped
        assert len(node.runner.queue) == 0 and node.runner.is_alive()
        level = diags.last().status[0].level
        assert level in (b"\x00", b"\x01", 0, 1)
