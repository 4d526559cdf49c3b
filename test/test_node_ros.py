"""place_node through real rclpy/DDS with a fake pipeline: topics, layouts, QoS, services, namespaces, parameters."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from std_msgs.msg import Float64MultiArray, String
from test_node_support import FakePipeline, place_cloud, ros_harness, wait_until
from visualization_msgs.msg import MarkerArray

pytestmark = pytest.mark.ros


def test_loop_closure_reaches_every_output_topic(tmp_path):
    params = {"database.path": str(tmp_path / "db"), "diagnostics.period": 0.2}
    with ros_harness(params, FakePipeline) as h:
        loops = h.record(Float64MultiArray, "/lio_loop/loop_closure_detection")
        cands = h.record(String, "/place_node/loop_candidates")
        constraints = h.record(Odometry, "/place_node/loop_constraint")
        odom = h.record(Odometry, "/place_node/odometry")
        diags = h.record(DiagnosticArray, "/diagnostics")
        pub = h.publisher("/points")
        stamps = [100.0, 100.1, 100.2, 100.3]
        for place, stamp in zip([0, 5, 10, 0], stamps, strict=True):
            pub.publish(place_cloud(place, stamp))
        assert wait_until(lambda: len(loops) == 1 and len(constraints) == 1 and len(odom) == 4)
        assert list(loops.last().data) == [100.3, 100.0]  # exactly [t_query, t_match], header stamps
        cand = json.loads(cands.last().data)
        assert (cand["query_id"], cand["match_id"]) == (3, 0)
        assert cand["query_stamp"] == 100.3 and cand["match_stamp"] == 100.0
        c = constraints.last()
        assert (c.header.frame_id, c.child_frame_id) == ("submap_0", "submap_3")
        assert odom.last().header.frame_id == "odom" and odom.last().child_frame_id == "lidar"
        # Latched outputs reach a subscriber that joins late.
        poses = h.record(PoseArray, "/place_node/submap_poses", latched=True)
        markers = h.record(MarkerArray, "/place_node/loop_markers", latched=True)
        assert wait_until(lambda: len(poses) >= 1 and len(markers) >= 1)
        assert len(poses.last().poses) == 4
        lines = [m for m in markers.last().markers if m.ns == "loops"]
        assert len(lines[0].points) == 2

        def diag_has_counts():
            msg = diags.last()
            if msg is None:
                return False
            values = {kv.key: kv.value for kv in msg.status[0].values}
            return values.get("messages_in") == "4" and values.get("candidates_published") == "1"

        assert wait_until(diag_has_counts)
        values = {kv.key: kv.value for kv in diags.last().status[0].values}
        for key in ("intake_dropped", "stamp_gaps", "intake_queue_depth", "database_size", "device", "encode_ms_last"):
            assert key in values, key
        assert diags.last().status[0].hardware_id == "fake"


def test_save_reset_load_recognises_earlier_places(tmp_path):
    params = {"database.path": str(tmp_path / "db")}
    with ros_harness(params, FakePipeline) as h:
        loops = h.record(Float64MultiArray, "/lio_loop/loop_closure_detection")
        h.publish(place_cloud(1, 10.0))
        h.publish(place_cloud(2, 11.0))
        assert h.idle()
        saved = h.call("/place_node/save_database")
        assert saved.success, saved.message
        assert (tmp_path / "db").is_dir()
        reset = h.call("/place_node/reset")
        assert reset.success and h.node.pipeline.database == []
        h.publish(place_cloud(1, 5.0))  # earlier stamp accepted after a reset (bag restarted)
        assert h.idle()
        assert len(loops) == 0  # the database was forgotten
        loaded = h.call("/place_node/load_database")
        assert loaded.success, loaded.message
        h.publish(place_cloud(2, 12.0))
        assert wait_until(lambda: len(loops) == 1)
        assert list(loops.last().data) == [12.0, 11.0]


def test_failing_services_answer_with_a_reason(tmp_path):
    with ros_harness({"database.path": str(tmp_path / "missing")}, FakePipeline) as h:
        response = h.call("/place_node/load_database")
        assert not response.success and "missing" in response.message


def test_namespace_separates_robots():
    with ros_harness({}, FakePipeline, namespace="robot1") as h:
        loops = h.record(Float64MultiArray, "/robot1/lio_loop/loop_closure_detection")
        pub = h.publisher("/robot1/points")
        for i, place in enumerate([0, 4, 0]):
            pub.publish(place_cloud(place, 1.0 + i))
        assert wait_until(lambda: len(loops) == 1)
        names = {n for n, _ in h.tester.get_topic_names_and_types()}
        assert "/robot1/place_node/loop_candidates" in names and "/robot1/place_node/odometry" in names


def test_best_effort_input_by_default_and_reliable_on_request():
    from rclpy.qos import ReliabilityPolicy

    with ros_harness({}, FakePipeline) as h:
        assert h.node._subscription.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        pub = h.publisher("/points", reliable=False)
        pub.publish(place_cloud(0, 1.0))
        assert wait_until(lambda: h.node.messages_in == 1)
    with ros_harness({"input.reliable": True}, FakePipeline) as h:
        assert h.node._subscription.qos_profile.reliability == ReliabilityPolicy.RELIABLE


@pytest.mark.parametrize(
    ("name", "value", "needle"),
    [
        ("submap.spacing", -1.0, "submap.spacing"),
        ("descriptor.backend", "pointnetvlad", "descriptor.backend"),
        ("input.frame_id_change", "maybe", "input.frame_id_change"),
        ("matching.top_k", 2.5, "matching.top_k"),
    ],
)
def test_bad_parameters_stop_start_up_with_a_clear_error(name, value, needle):
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        with ros_harness({name: value}, FakePipeline):
            pass


def test_effective_parameters_are_declared_with_descriptions():
    with ros_harness({"submap.spacing": 5.0}, FakePipeline) as h:
        node = h.node
        assert node.get_parameter("submap.spacing").value == 5.0
        assert node.pipeline.config.submap.spacing == 5.0
        (desc,) = node.describe_parameters(["submap.spacing"])
        assert desc.description and desc.read_only
        assert desc.floating_point_range[0].from_value > 0
        assert np.isclose(node.get_parameter("odometry.voxel_size").value, 0.0)
        assert node.pipeline.config.odometry.voxel_size == 0.0  # 0 = auto


def test_autosave_on_shutdown_and_load_on_start_continue_the_session(tmp_path):
    params = {"database.path": str(tmp_path / "db"), "database.autosave": True, "database.load_on_start": True}
    with ros_harness(params, FakePipeline) as h:
        for i, place in enumerate([3, 6]):
            h.publish(place_cloud(place, 1.0 + i))
        assert h.idle()
    assert (tmp_path / "db" / "fake.json").exists()  # saved by close(), the Ctrl-C path
    with ros_harness(params, FakePipeline) as h:
        assert len(h.node.pipeline.database) == 2 and h.node.pipeline.next_id == 2
        loops = h.record(Float64MultiArray, "/lio_loop/loop_closure_detection")
        h.publish(place_cloud(6, 50.0))
        assert wait_until(lambda: len(loops) == 1)
        assert list(loops.last().data) == [50.0, 2.0]
