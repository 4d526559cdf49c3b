"""place_node pieces without DDS: parameter table, documented params file, message builders, intake checks, CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from spherevlad_ros.core.config import InputConfig, PipelineConfig
from spherevlad_ros.core.guard import FrameGuard, InputGuard, Rejected, StampGuard
from spherevlad_ros.core.ratelimit import WarningCounter
from spherevlad_ros.core.runner import IntakeQueue
from spherevlad_ros.core.types import LoopCandidate
from spherevlad_ros.io.pointcloud import message_to_scan
from spherevlad_ros.node import params

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config"


def test_every_pipeline_key_is_a_documented_parameter():
    names = [s.name for s in params.all_params()]
    assert len(names) == len(set(names))
    assert set(PipelineConfig().to_flat()) <= set(names)
    for spec in params.all_params():
        assert spec.description.strip(), spec.name
        if isinstance(spec.default, (int, float)) and not isinstance(spec.default, bool):
            assert spec.low is not None and spec.low <= spec.default <= spec.high, spec.name


def test_params_file_is_current_and_loads_as_the_defaults():
    text = (CONFIG / "place_node.yaml").read_text()
    assert text == params.render_yaml(), "regenerate: python -m spherevlad_ros.node.params --write"
    values = yaml.safe_load(text)["/**"]["ros__parameters"]
    flat = {f"{sec}.{key}": v for sec, group in values.items() for key, v in group.items()}
    for spec in params.all_params():
        assert type(flat[spec.name]) is type(spec.default), spec.name  # ROS rejects an int for a float parameter
        assert flat[spec.name] == spec.default
    # The pipeline accepts the file's pipeline part as is.
    PipelineConfig.from_dict({k: v for k, v in flat.items() if k.split(".")[0] in PipelineConfig().to_dict()})


@pytest.mark.parametrize("profile", ["vlp16", "hdl64", "os1_128", "lio_sam"])
def test_sensor_profiles_only_name_known_parameters(profile):
    values = yaml.safe_load((CONFIG / f"{profile}.yaml").read_text())["/**"]["ros__parameters"]
    known = {s.name: s for s in params.all_params()}
    flat = {f"{sec}.{key}": v for sec, group in values.items() for key, v in group.items()}
    assert flat
    for name, value in flat.items():
        assert name in known, name
        assert type(value) is type(known[name].default), name
        spec = known[name]
        if spec.low is not None:
            assert spec.low <= value <= spec.high, name
    PipelineConfig.from_file(CONFIG / f"{profile}.yaml")  # validated against the same field metadata


def test_fastdds_profile_enlarges_shared_memory_segment():
    import xml.etree.ElementTree as ET

    root = ET.parse(CONFIG / "fastdds_shm.xml").getroot()
    sizes = [int(e.text) for e in root.iter() if e.tag.endswith("segment_size")]
    assert sizes and max(sizes) >= 64 * 1024 * 1024


def test_yaml_scalars_keep_their_types():
    assert params.yaml_scalar(1e-6) == "0.000001"
    assert params.yaml_scalar(3.0) == "3.0"
    assert params.yaml_scalar(1e7) == "10000000.0"
    assert params.yaml_scalar(True) == "true"
    assert params.yaml_scalar(5) == "5"
    assert params.yaml_scalar('a"b') == '"a\\"b"'


def test_warning_counter_counts_everything_and_logs_once_per_period():
    logged: list[str] = []
    now = [0.0]
    counter = WarningCounter(logged.append, period=5.0, clock=lambda: now[0])
    for _ in range(100):
        counter.warn("bad_cloud", "broken")
    counter.warn("empty_cloud", "empty")
    assert counter.counts() == {"bad_cloud": 100, "empty_cloud": 1}
    assert len(logged) == 2
    now[0] = 6.0
    assert counter.warn("bad_cloud", "broken")
    assert "99 more since the last report" in logged[-1] and "101 so far" in logged[-1]


def test_stamp_guard_rejects_repeats_and_backwards_and_counts_gaps():
    guard = StampGuard(gap_factor=1.8)
    for i in range(10):
        guard.check(i * 0.1)
    with pytest.raises(Rejected) as rep:
        guard.check(0.9)
    assert rep.value.kind == "stamp_repeated"
    with pytest.raises(Rejected) as back:
        guard.check(0.5)
    assert back.value.kind == "stamp_backwards"
    guard.check(1.5)  # 0.9 -> 1.5: five clouds missing
    assert guard.gaps == 1 and guard.missing == 5
    with pytest.raises(Rejected):
        guard.check(math.nan)
    guard.reset()
    guard.check(0.0)  # a restarted bag is accepted after reset


def test_frame_guard_policies():
    drop = FrameGuard("drop")
    assert drop.check("lidar") is None and drop.check("lidar") is None
    with pytest.raises(Rejected) as exc:
        drop.check("other")
    assert exc.value.kind == "frame_id_changed"
    accept = FrameGuard("accept")
    accept.check("lidar")
    assert accept.check("other").kind == "frame_id_changed"


def test_message_to_scan_removes_nonfinite_and_decimates():
    from spherevlad_ros.io.pointcloud import make_cloud

    xyz = np.random.default_rng(0).normal(size=(5000, 3)).astype(np.float32)
    xyz[:10] = np.nan
    times = np.linspace(0, 0.1, 5000)
    scan, notes = message_to_scan(make_cloud(xyz, times=times, stamp=12.5, frame_id="velo"))
    scan, limited = InputGuard(InputConfig(max_points=1000)).limit(scan)
    kinds = {n.kind for n in [*notes, limited]}
    assert kinds == {"nonfinite_points", "cloud_decimated"}
    assert scan.points.shape[0] <= 1000 and scan.points.dtype == np.float32
    assert np.isfinite(scan.points).all()
    assert scan.times is not None and scan.times.shape[0] == scan.points.shape[0]
    assert scan.stamp == pytest.approx(12.5) and scan.frame_id == "velo"


def test_message_to_scan_rejects_unreadable_clouds():
    from spherevlad_ros.io.pointcloud import make_cloud

    good = make_cloud(np.ones((10, 3), np.float32))
    good.data = good.data[:-7]  # truncated buffer
    with pytest.raises(Rejected) as exc:
        message_to_scan(good)
    assert exc.value.kind == "bad_cloud"
    nan = make_cloud(np.full((10, 3), np.nan, np.float32))
    with pytest.raises(Rejected) as exc:
        message_to_scan(nan)
    assert exc.value.kind == "empty_cloud"
    with pytest.raises(Rejected):
        message_to_scan(SimpleNamespace(header=None))


def test_intake_queue_drops_the_oldest_when_full():
    q = IntakeQueue(2)
    assert q.put("a") is None and q.put("b") is None
    assert q.put("c") == "a"
    assert q.dropped == 1 and len(q) == 2
    assert q.get() == "b" and q.get() == "c" and q.get() is None


def test_messages_from_a_candidate():
    pytest.importorskip("rclpy")
    from spherevlad_ros.node import messages

    yaw = 0.7
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:3, 3] = [1.0, 2.0, 3.0]
    cov = np.diag([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    cand = LoopCandidate(
        query_id=7,
        match_id=2,
        query_stamp=1700000123.25,
        match_stamp=1700000001.5,
        descriptor_distance=0.3,
        fitness=0.8,
        rmse=float("nan"),
        yaw=yaw,
        relative_pose=T,
        covariance=cov,
        query_pose=np.eye(4),
        match_pose=np.eye(4),
    )
    loop = messages.loop_closure_msg(cand)
    assert list(loop.data) == [1700000123.25, 1700000001.5]
    data = json.loads(messages.candidate_msg(cand).data)
    assert data["query_id"] == 7 and data["match_id"] == 2 and data["rmse"] is None
    assert np.allclose(np.reshape(data["relative_pose"], (4, 4)), T)
    odo = messages.constraint_msg(cand, "submap_")
    assert odo.header.frame_id == "submap_2" and odo.child_frame_id == "submap_7"
    assert odo.header.stamp.sec == 1700000123 and odo.header.stamp.nanosec == 250_000_000
    q = odo.pose.pose.orientation
    assert q.z == pytest.approx(math.sin(yaw / 2)) and q.w == pytest.approx(math.cos(yaw / 2))
    assert np.allclose(np.reshape(odo.pose.covariance, (6, 6)), cov)


@pytest.mark.parametrize("angle", [0.0, 1.0, math.pi, -2.5])
def test_quaternion_of_rotations_about_each_axis(angle):
    from scipy.spatial.transform import Rotation

    from spherevlad_ros.core.geometry import quaternion_xyzw

    for axis in "xyz":
        R = Rotation.from_euler(axis, angle).as_matrix()
        q = np.array(quaternion_xyzw(R))
        ref = Rotation.from_matrix(R).as_quat()
        assert np.allclose(q, ref, atol=1e-9) or np.allclose(q, -ref, atol=1e-9)


def test_help_exits_zero_without_ros():
    out = subprocess.run(
        [sys.executable, "-m", "spherevlad_ros.node.place_node", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert out.returncode == 0, out.stderr
    assert "loop_closure_detection" in out.stdout
    from spherevlad_ros.node.place_node import main

    assert main(["--help"]) == 0


def test_docs_parameter_table_is_current():
    text = (REPO / "docs" / "node.md").read_text()
    begin = text.index("<!-- BEGIN PARAMETERS")
    table = text[text.index("\n", begin) + 1 : text.index("<!-- END PARAMETERS -->")]
    assert table == params.render_markdown(), "regenerate: python -m spherevlad_ros.node.params --write"


def test_pipeline_log_warnings_are_rate_limited():
    from spherevlad_ros.node.place_node import _python_logger

    lines: list[tuple[str, str]] = []
    ros = SimpleNamespace(
        warning=lambda t: lines.append(("warn", t)),
        error=lambda t: lines.append(("error", t)),
        info=lambda t: lines.append(("info", t)),
        debug=lambda t: lines.append(("debug", t)),
    )
    log = _python_logger(ros, "unit", period=60.0)
    for i in range(100):
        log.warning("encoding queue full: dropped submap %d", i)
    log.info("hello %s", "world")
    assert [kind for kind, _ in lines] == ["warn", "info"]
    assert "dropped submap 0" in lines[0][1] and lines[1][1] == "hello world"
