"""LIO-SAM's external loop input (spherevlad_ros/evaluation/lio_sam.py plays its mapOptmization.cpp rules) takes
every closure we publish with config/lio_sam.yaml; the default profile's recent closures it would drop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_pipeline_support import loop_drive, write_bag

from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.pacing import Pacer, paced_times
from spherevlad_ros.evaluation.lio_sam import LioSamParams, keyframe_stamps, play_loop_input
from spherevlad_ros.replay import replay

PROFILE = Path(__file__).resolve().parent.parent / "config" / "lio_sam.yaml"
FAST = {
    "descriptor.backend": "scancontext",
    "odometry.deskew": False,
    "odometry.max_threads": 1,
}


def _pairs(candidates, interval: float, latency: float = 0.3):
    """(arrival, t_cur, t_prev) as the node publishes them: ready `latency` after the query, then paced."""
    ready = [c.query_stamp + latency for c in candidates]
    return [(t, c.query_stamp, c.match_stamp) for t, c in zip(paced_times(ready, interval), candidates, strict=True)]


def test_every_closure_of_the_lio_sam_profile_is_accepted(tmp_path):
    # 35 s a lap (2 m and 0.7 s per cloud): revisits are older than LIO-SAM's 30 s.
    frames = loop_drive(laps=2.2, step=2.0, dt=0.7, density=0.08)
    bag = write_bag(tmp_path / "drive", frames, "mcap")
    config = PipelineConfig.from_file(PROFILE, FAST)
    assert config.matching.exclude_recent_s >= LioSamParams().time_diff
    result = replay(bag, "/points", config, progress=False, plot=False)
    assert len(result.candidates) >= 5
    keys = keyframe_stamps([f.stamp for f in frames], [f.pose for f in frames], LioSamParams())
    outcome = play_loop_input(_pairs(result.candidates, 1.0), keys)
    assert len(outcome.accepted) == len(result.candidates), dict(outcome.discarded)
    assert len({cur for cur, _ in outcome.accepted}) == len(outcome.accepted)


def test_lio_sam_rules_on_hand_made_pairs():
    keys = np.arange(0.0, 200.0, 0.5)
    # The default profile's 10 s: LIO-SAM drops a pair 10-30 s apart.
    outcome = play_loop_input([(100.0, 100.0, 85.0), (102.0, 102.0, 60.0)], keys)
    assert outcome.discarded["time_diff"] == 1 and len(outcome.accepted) == 1
    # t_cur goes to the first keyframe at or after it, t_prev to the last at or before it.
    assert outcome.accepted == [(int(np.searchsorted(keys, 102.0)), int(np.searchsorted(keys, 60.0, "right")) - 1)]
    # Eight pairs within 80 ms: depth 1 and the 5-pair buffer lose most; paced one a second, none.
    burst = [(150.0 + 0.01 * k, 140.0 + k, 50.0 + k) for k in range(8)]
    assert len(play_loop_input(burst, keys).accepted) < 8
    paced = [(t, c, p) for t, (_, c, p) in zip(paced_times([b[0] for b in burst], 1.0), burst, strict=True)]
    assert len(play_loop_input(paced, keys).accepted) == 8
    # Two pairs for one current keyframe: the second is dropped; keyframes made later do not count.
    twice = play_loop_input([(120.0, 120.0, 10.0), (122.0, 120.0, 20.0), (125.0, 190.0, 40.0)], keys)
    assert twice.discarded["keyframe_has_loop"] == 1
    assert twice.accepted[-1][0] == int(np.flatnonzero(keys <= 125.0)[-1])


def test_keyframes_every_metre_or_turn():
    poses = []
    for i in range(20):
        T = np.eye(4)
        T[0, 3] = 0.25 * i
        poses.append(T)
    assert len(keyframe_stamps(np.arange(20.0), poses, LioSamParams())) == 5


@pytest.mark.parametrize("interval", [0.0, 1.0])
def test_pacer_keeps_order_and_spacing(interval):
    sent: list[tuple[float, int]] = []
    clock = [0.0]
    pacer = Pacer(interval, lambda item: sent.append((clock[0], item)))
    for k in range(4):
        pacer.offer(k, clock[0])
    while clock[0] < 5.0:
        clock[0] += 0.1
        pacer.poll(clock[0])
    assert [item for _, item in sent] == [0, 1, 2, 3]
    gaps = np.diff([t for t, _ in sent])
    assert np.all(gaps >= interval - 1e-9)


@pytest.mark.ros
def test_node_paces_lio_sam_pairs(tmp_path):
    pytest.importorskip("rclpy")
    import time

    from std_msgs.msg import Float64MultiArray
    from test_node_support import FakePipeline, place_cloud, ros_harness, wait_until

    # The intake queue holds the whole burst, so slow processing cannot drop its first cloud (and with it a pair).
    params = {"database.path": str(tmp_path / "db"), "lio_loop.min_interval": 0.5, "input.queue_size": 10}
    with ros_harness(params, FakePipeline) as h:
        arrivals: list[float] = []
        loops = h.record(Float64MultiArray, "/lio_loop/loop_closure_detection")
        h.tester.create_subscription(
            Float64MultiArray, "/lio_loop/loop_closure_detection", lambda m: arrivals.append(time.monotonic()), 10
        )
        pub = h.publisher("/points")
        for place, stamp in zip([0, 5, 10, 0, 5], [100.0, 100.1, 100.2, 100.3, 100.4], strict=True):
            pub.publish(place_cloud(place, stamp))
        assert wait_until(lambda: len(loops) == 2 and len(arrivals) == 2)
        assert [list(m.data) for m in loops.messages] == [[100.3, 100.0], [100.4, 100.1]]
        assert arrivals[1] - arrivals[0] >= 0.4
