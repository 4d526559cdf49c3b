"""place_node as a process under faults that are process-level (issue 17, items 4, 5, 6, 9, 10): repeated signals
during the autosave, a failing autosave, bad ROS arguments, a FIFO in the database, and a storm of service calls
from 30 clients while clouds stream."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from test_node_process import _env, _node_command, _Output  # noqa: E402
from test_node_support import Recorder, process_tester, wait_until  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# Clouds are counted and converted, then skipped before KISS-ICP: these tests are about the node, not its speed.
BASE = ["-p", "descriptor.backend:=scancontext", "-p", "odometry.min_points:=10000000", "-p", "diagnostics.period:=0.2"]


def start(tmp_path: Path, *params: str) -> tuple[subprocess.Popen, _Output]:
    args = [*_node_command(), "--ros-args", *BASE]
    for p in params:
        args += ["-p", p]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env())
    out = _Output(proc)
    assert wait_until(lambda: "ready: listening" in out.text or proc.poll() is not None, 120.0), out.text
    assert proc.poll() is None, out.text
    return proc, out


def diag_count(recorder: Recorder) -> int:
    return sum(1 for m in list(recorder.messages) if m.status and m.status[0].name.startswith("/place_node"))


@pytest.mark.parametrize("first, second", [(signal.SIGTERM, signal.SIGTERM), (signal.SIGINT, signal.SIGTERM)])
def test_repeated_signals_during_shutdown_do_not_interrupt_the_autosave(tmp_path, first, second):
    db = tmp_path / "db"
    proc, out = start(tmp_path, f"database.path:={db}", "database.autosave:=true")
    proc.send_signal(first)
    # systemd / launch repeat their signals: keep sending until the process is gone.
    sent = 0
    while proc.poll() is None and sent < 2000:
        proc.send_signal(second)
        sent += 1
        time.sleep(0.005)
    code = proc.wait(timeout=120)
    time.sleep(0.2)
    assert code == 0, out.text[-3000:]
    assert "autosaved the database" in out.text and (db / "meta.json").exists()
    assert "Traceback" not in out.text
    assert sent > 0 and "ignored: shutting down" in out.text


def test_signals_while_submaps_are_encoded_finish_the_encoding_and_the_autosave(tmp_path):
    """Held before issue 17 (keep it so): SIGTERM, then SIGINT, while SphereVLAD++ encodes submaps of a real drive."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from test_node_support import FAST_PIPELINE, frame_cloud, sim_drive

    from spherevlad_ros.core.database import DescriptorDatabase

    db = tmp_path / "db"
    args = [*_node_command(), "--ros-args", "-p", "diagnostics.period:=0.2", "-p", "submap.spacing:=1.0"]
    for key, value in {**FAST_PIPELINE, "descriptor.backend": "spherevlad++"}.items():
        args += ["-p", f"{key}:={str(value).lower() if isinstance(value, bool) else value}"]
    args += ["-p", f"database.path:={db}", "-p", "database.autosave:=true"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env())
    out = _Output(proc)
    assert wait_until(lambda: "ready: listening" in out.text or proc.poll() is not None, 120.0), out.text
    with process_tester("encode_signal_tester", proc) as tester:
        diags = Recorder(tester, DiagnosticArray, "/diagnostics")
        pub = tester.create_publisher(
            PointCloud2, "/points", QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        )
        assert wait_until(lambda: pub.get_subscription_count() > 0 or proc.poll() is not None, 30.0)

        def encoded() -> int:
            for msg in reversed(list(diags.messages)):
                if msg.status and msg.status[0].name.startswith("/place_node"):
                    return int({kv.key: kv.value for kv in msg.status[0].values}.get("database_size", 0))
            return 0

        drive = sim_drive()
        for k in range(24):
            pub.publish(frame_cloud(drive.scan(k)))
        assert wait_until(lambda: encoded() >= 1 or proc.poll() is not None, 120.0), out.text[-3000:]
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=180)
    time.sleep(0.2)
    assert code == 0, out.text[-3000:]
    assert "autosaved the database" in out.text and "Traceback" not in out.text
    assert len(DescriptorDatabase.load(db)) >= 1


def test_a_failed_autosave_exits_non_zero(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    proc, out = start(tmp_path, f"database.path:={blocker / 'db'}", "database.autosave:=true")
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(timeout=120)
    time.sleep(0.2)
    assert code == 1, out.text[-3000:]
    assert "autosave failed" in out.text and "Traceback" not in out.text


@pytest.mark.parametrize(
    "args, needle",
    [
        (["-p", "x"], "expected -p name:=value"),
        (["--params-file", "/nonexistent/params.yaml"], "does not exist"),
        (["--params-file", "BAD_YAML"], "Couldn't parse params file"),
    ],
)
def test_bad_ros_arguments_give_one_line_and_exit_2(tmp_path, args, needle):
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [b\n")
    args = [str(bad) if a == "BAD_YAML" else a for a in args]
    res = subprocess.run(
        [*_node_command(), "--ros-args", *args], capture_output=True, text=True, timeout=120, env=_env()
    )
    assert res.returncode == 2, res.stderr
    lines = [line for line in (res.stdout + res.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0] and "cannot start" in lines[0], lines


def test_every_call_of_a_30_client_service_storm_is_answered_while_clouds_stream(tmp_path):
    import numpy as np
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger

    from spherevlad_ros.io.pointcloud import make_cloud

    db = tmp_path / "db"
    db.mkdir()
    os.mkfifo(db / "meta.json")  # item 6: a FIFO must not hang the load (and with it the executor)
    proc, out = start(tmp_path, f"database.path:={db}", "input.reliable:=true")
    with process_tester("storm_tester", proc) as tester:
        diags = Recorder(tester, DiagnosticArray, "/diagnostics")
        pub = tester.create_publisher(
            PointCloud2, "/points", QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        )
        deep = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

        def client(name: str):
            c = tester.create_client(Trigger, f"/place_node/{name}", qos_profile=deep)
            assert c.wait_for_service(timeout_sec=60.0), name
            return c

        load = client("load_database")
        future = load.call_async(Trigger.Request())
        assert wait_until(future.done, 60.0), "load on a FIFO was not answered"
        assert not future.result().success and "FIFO" in future.result().message, future.result().message
        seen = diag_count(diags)
        assert wait_until(lambda: diag_count(diags) > seen + 2, 60.0), "diagnostics stopped"
        (db / "meta.json").unlink()

        rng = np.random.default_rng(0)
        stamp = [100.0]

        def stream(n: int) -> None:
            for _ in range(n):
                pub.publish(make_cloud(rng.normal(size=(500, 3)).astype(np.float32) * 10, stamp=stamp[0]))
                stamp[0] += 0.1

        for burst in (["save_database"] * 30, ["save_database", "load_database", "reset"] * 10):
            clients = [client(name) for name in burst]
            stream(5)
            futures = [c.call_async(Trigger.Request()) for c in clients]
            stream(5)
            assert wait_until(lambda fs=futures: all(f.done() for f in fs), 180.0), (
                f"{sum(not f.done() for f in futures)} of {len(futures)} calls unanswered",
                out.text[-2000:],
            )
            answers = [f.result() for f in futures]
            assert all(a.success or a.message.startswith("busy") or "failed" in a.message for a in answers), [
                a.message for a in answers
            ]
            assert any(a.success for a in answers)
            for c in clients:
                tester.destroy_client(c)
        seen = diag_count(diags)
        assert wait_until(lambda: diag_count(diags) > seen + 2, 60.0), "diagnostics stopped after the storm"
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=120) == 0, out.text[-3000:]
        assert "Traceback" not in out.text
