"""place_node with the real pipeline on a simulated drive, through real rclpy/DDS in-process.

The drive revisits its start: the node must publish loop closures whose [t_query, t_match] are header stamps of
published clouds taken at the same place (ground truth), then survive save / reset / load and recognise the
first session's places when the revisit is replayed.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("rclpy")

from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from std_msgs.msg import Float64MultiArray, String
from test_node_support import FAST_PIPELINE, frame_cloud, ros_harness, sim_drive, wait_until
from visualization_msgs.msg import MarkerArray

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# A closure is right when the two stamps' ground-truth positions are this close (submaps span +-10 m).
MAX_PLACE_ERROR_M = 10.0


def _position_at(drive, stamp: float) -> np.ndarray:
    stamps = drive.stamps
    i = int(np.argmin(np.abs(stamps - stamp)))
    assert abs(stamps[i] - stamp) < 1e-6, f"{stamp} is not the stamp of a published cloud"
    return drive.positions[i]


def test_simulated_drive_gives_loop_closures_and_survives_save_reset_load(tmp_path):
    drive = sim_drive()
    params = dict(FAST_PIPELINE, **{"database.path": str(tmp_path / "db")})
    with ros_harness(params) as h:
        loops = h.record(Float64MultiArray, "/lio_loop/loop_closure_detection")
        cands = h.record(String, "/place_node/loop_candidates")
        constraints = h.record(Odometry, "/place_node/loop_constraint")
        odom = h.record(Odometry, "/place_node/odometry")
        for frame in drive.frames:
            h.publish(frame_cloud(frame))
        assert h.idle(timeout=240.0)
        stats = h.node.stats()
        assert stats["scans_processed"] == len(drive.frames) and stats["rejected"] == 0
        assert wait_until(lambda: len(loops) == stats["candidates_published"] > 0, 10.0), stats
        assert wait_until(lambda: len(cands) == len(constraints) == len(loops), 10.0)
        assert wait_until(lambda: len(odom) == len(drive.frames), 10.0)

        # Every closure: exactly [t_query, t_match], both header stamps, the same place, the query later.
        first_session = [tuple(m.data) for m in loops.messages]
        for t_query, t_match in first_session:
            assert t_query > t_match
            error = np.linalg.norm(_position_at(drive, t_query) - _position_at(drive, t_match))
            assert error < MAX_PLACE_ERROR_M, (t_query, t_match, error)
        for msg in cands.messages:
            data = json.loads(msg.data)
            assert (data["query_stamp"], data["match_stamp"]) in first_session
            assert 0.0 <= data["fitness"] <= 1.0
        rel = constraints.last().pose.pose.position
        assert np.isfinite([rel.x, rel.y, rel.z]).all()

        poses = h.record(PoseArray, "/place_node/submap_poses", latched=True)
        markers = h.record(MarkerArray, "/place_node/loop_markers", latched=True)
        assert wait_until(lambda: len(poses) > 0 and len(markers) > 0, 10.0)
        assert len(poses.last().poses) == stats["submaps"]

        # Save, forget everything, load: the revisit replayed later must match the first session's submaps.
        assert h.call("/place_node/save_database").success
        assert h.call("/place_node/reset").success
        assert h.node.pipeline.stats()["database_size"] == 0
        loaded = h.call("/place_node/load_database")
        assert loaded.success, loaded.message
        n_before = len(loops)
        offset = 1000.0
        revisit_start = min(i for i, f in enumerate(drive.frames) if f.stamp >= min(t for t, _ in first_session) - 8.0)
        for frame in drive.frames[revisit_start : revisit_start + 20]:
            h.publish(frame_cloud(frame, stamp=frame.stamp + offset))
        assert h.idle(timeout=240.0)
        assert wait_until(lambda: len(loops) > n_before, 10.0), h.node.stats()
        for msg in loops.messages[n_before:]:
            t_query, t_match = msg.data
            assert t_query >= offset and t_match < offset  # matched against the loaded database
            error = np.linalg.norm(_position_at(drive, t_query - offset) - _position_at(drive, t_match))
            assert error < MAX_PLACE_ERROR_M
