"""One bad stamp may not blind the node (issue 17, item 3): rejected clouds never change the stamp state, a single
stamp far ahead of the stream is detected by the clouds that follow and the node recovers by itself, and a jump
of the clock is not reported as millions of lost frames."""

from __future__ import annotations

import pytest

from spherevlad_ros.core.guard import InputGuard, Rejected, StampGuard

FUTURE = 2_145_916_800.0  # 2038-01-01


def _stream(guard: StampGuard, stamps) -> list[str]:
    """Feed stamps through inspect+commit like the runner; the outcome of each ('ok', rejection kind, 'recovered')."""
    out = []
    for stamp in stamps:
        try:
            note = guard.check(stamp)
            out.append("recovered" if note else "ok")
        except Rejected as rej:
            out.append(rej.kind)
    return out


def test_a_rejected_cloud_never_changes_the_stamp_or_frame_state():
    guard = InputGuard()
    for i in range(10):
        guard.commit(guard.check_header(100.0 + 0.1 * i, "lidar"))
    guard.check_header(FUTURE, "lidar")  # judged, then the cloud turned out malformed: never committed
    assert guard.stamps.last_stamp == pytest.approx(100.9)
    guard.commit(guard.check_header(101.0, "lidar"))  # the next good cloud is used


def test_a_first_cloud_rejected_does_not_fix_the_frame():
    guard = InputGuard()
    guard.check_header(5.0, "wrong")  # malformed cloud: not committed
    guard.commit(guard.check_header(5.1, "lidar"))
    assert guard.frames.frame_id == "lidar"


@pytest.mark.parametrize("start", [0, 2, 20])
def test_one_far_future_stamp_is_an_outlier_and_the_stream_recovers(start):
    guard = StampGuard()
    stamps = [100.0 + 0.1 * i for i in range(start)]
    outcome = _stream(guard, [*stamps, FUTURE] + [100.0 + 0.1 * (start + i) for i in range(1, 40)])
    # The outlier is accepted (nothing can tell yet), two clouds behind it are dropped, the third recovers.
    assert outcome[start + 1 : start + 4] == ["stamp_backwards", "stamp_backwards", "recovered"]
    assert set(outcome[start + 4 :]) == {"ok"}
    assert guard.outliers == 1
    assert guard.missing == 0 and guard.gaps == 0 and guard.jumps == 0


def test_a_jump_of_the_clock_is_counted_as_a_jump_not_as_millions_of_lost_frames():
    guard = StampGuard()
    outcome = _stream(guard, [100.0 + 0.1 * i for i in range(20)] + [1e6 + 0.1 * i for i in range(20)])
    assert set(outcome) == {"ok"}
    assert guard.jumps == 1 and guard.missing == 0
    _stream(guard, [1e6 + 3.0 + 0.1 * i for i in range(5)])  # a real gap of ~10 clouds is still estimated
    assert guard.gaps == 1 and 8 <= guard.missing <= 11


def test_a_restarted_bag_still_needs_reset():
    guard = StampGuard()
    outcome = _stream(guard, [100.0 + 0.1 * i for i in range(20)] + [100.0 + 0.1 * i for i in range(10)])
    assert outcome[20:] == ["stamp_backwards"] * 10


def test_nanosec_beyond_one_second_is_a_bad_stamp():
    from spherevlad_ros.io.pointcloud import cloud_header, make_cloud

    msg = make_cloud(__import__("numpy").zeros((10, 3), "float32"), stamp=100.0)
    msg.header.stamp.nanosec = 4_000_000_000
    with pytest.raises(Rejected) as exc:
        cloud_header(msg)
    assert exc.value.kind == "bad_stamp"


def test_through_the_node_a_malformed_future_cloud_and_a_future_outlier_do_not_blind_it():
    pytest.importorskip("rclpy")
    from test_node_support import FakePipeline, place_cloud, ros_harness

    params = {"input.reliable": True, "input.qos_depth": 200, "input.queue_size": 200}
    with ros_harness(params, FakePipeline) as h:
        stamp = 100.0
        for _ in range(10):
            h.publish(place_cloud(0, stamp))
            stamp += 0.1
        bad = place_cloud(0, FUTURE)
        bad.data = bad.data[:10]  # malformed: rejected as bad_cloud
        h.publish(bad)
        for _ in range(5):
            h.publish(place_cloud(0, stamp))
            stamp += 0.1
        assert h.idle(60.0)
        stats = h.node.stats()
        assert stats["scans_processed"] == 15, stats
        assert stats["warnings.bad_cloud"] == 1 and "warnings.stamp_backwards" not in stats

        h.publish(place_cloud(0, FUTURE))  # well-formed, stamped in 2038
        for _ in range(10):
            h.publish(place_cloud(0, stamp))
            stamp += 0.1
        assert h.idle(60.0)
        stats = h.node.stats()
        assert stats["scans_processed"] == 15 + 1 + 8, stats  # two dropped behind the outlier, then recovered
        assert stats["stamp_outliers"] == 1 and stats["warnings.stamp_outlier"] == 1
        assert stats["frames_missing_estimate"] == 0


def test_diagnostics_keep_coming_with_use_sim_time_and_no_clock():
    """Issue 17, item 12: ROS time stands still without /clock; the diagnostics timer runs on the steady clock."""
    pytest.importorskip("rclpy")
    from diagnostic_msgs.msg import DiagnosticArray
    from test_node_support import FakePipeline, ros_harness, wait_until

    with ros_harness({"use_sim_time": True, "diagnostics.period": 0.1}, FakePipeline) as h:
        diags = h.record(DiagnosticArray, "/diagnostics")
        assert h.node.get_parameter("use_sim_time").value is True
        assert wait_until(lambda: len(diags) >= 3, 60.0), "no /diagnostics with use_sim_time and no /clock"
