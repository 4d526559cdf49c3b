"""place_node as its own process: params files, large clouds across processes (FastDDS profile), clean SIGINT."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from test_node_support import Recorder, process_tester, wait_until  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = Path(__file__).resolve().parent.parent
PROFILE = REPO / "config" / "fastdds_shm.xml"
N_CLOUDS = 20
N_POINTS = 120_000  # a KITTI HDL-64 cloud: ~2 MB as x, y, z, intensity, time

PUBLISHER = textwrap.dedent(
    f"""
    import time, numpy as np, rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2
    from spherevlad_ros.io.pointcloud import make_cloud
    rclpy.init()
    node = rclpy.create_node("big_cloud_player")
    pub = node.create_publisher(PointCloud2, "/points", qos_profile_sensor_data)
    deadline = time.monotonic() + 60
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    rng = np.random.default_rng(0)
    az = rng.uniform(-np.pi, np.pi, {N_POINTS})
    r = rng.uniform(5, 40, {N_POINTS})
    xyz = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-2, 5, {N_POINTS})], 1).astype(np.float32)
    times = np.linspace(0.0, 0.1, {N_POINTS})
    for k in range({N_CLOUDS}):
        msg = make_cloud(xyz + np.float32(0.2 * k), intensity=r.astype(np.float32), times=times, stamp=100 + 0.1 * k)
        pub.publish(msg)
        time.sleep(0.1)
    time.sleep(1.0)
    print("published", {N_CLOUDS}, len(msg.data), flush=True)
    node.destroy_node()
    rclpy.shutdown()
    """
)


def _node_command() -> list[str]:
    script = Path(sys.executable).with_name("place_node")
    return [str(script)] if script.exists() else [sys.executable, "-m", "spherevlad_ros.node.place_node"]


def _env() -> dict[str, str]:
    env = dict(os.environ, FASTRTPS_DEFAULT_PROFILES_FILE=str(PROFILE), PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


class _Output:
    """Collects a process's merged output on a thread so a full pipe never blocks it."""

    def __init__(self, proc: subprocess.Popen):
        self.text = ""
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.text += line


def test_console_script_help_exits_zero():
    out = subprocess.run([*_node_command(), "--help"], capture_output=True, text=True, timeout=60, env=_env())
    assert out.returncode == 0 and "place_node" in out.stdout


def test_node_process_takes_params_files_receives_large_clouds_and_stops_cleanly_on_sigint(tmp_path):
    db = tmp_path / "db"
    overrides = tmp_path / "test.yaml"
    overrides.write_text(
        textwrap.dedent(
            f"""
            /**:
              ros__parameters:
                descriptor:
                  backend: "scancontext"
                database:
                  path: "{db}"
                  autosave: true
                diagnostics:
                  period: 0.2
                odometry:
                  # Every cloud is counted and converted but skipped before KISS-ICP, which holds the GIL for its
                  # whole registration: this test measures the transport, not the processing speed.
                  min_points: 10000000
            """
        )
    )
    cmd = [
        *_node_command(),
        "--ros-args",
        "--params-file",
        str(REPO / "config" / "place_node.yaml"),
        "--params-file",
        str(REPO / "config" / "hdl64.yaml"),
        "--params-file",
        str(overrides),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env())
    out = _Output(proc)
    with process_tester("process_tester", proc) as tester:
        diags = Recorder(tester, DiagnosticArray, "/diagnostics")
        assert wait_until(lambda: "ready: listening on /points" in out.text or proc.poll() is not None, 90.0)
        assert proc.poll() is None, out.text
        assert "odometry.min_range = 2.5" in out.text  # the sensor profile overrode the default (logged)
        assert "descriptor.backend = 'scancontext'" in out.text
        player = subprocess.run(
            [sys.executable, "-c", PUBLISHER], capture_output=True, text=True, timeout=120, env=_env()
        )
        assert player.returncode == 0, player.stderr
        assert "published" in player.stdout

        def received() -> int:
            last = None
            for msg in list(diags.messages):
                if msg.status and msg.status[0].name.startswith("/place_node"):
                    last = {kv.key: kv.value for kv in msg.status[0].values}
            return int(last["messages_in"]) if last else -1

        # Best-effort subscription across processes: with the 64 MB shared-memory segment every cloud arrives.
        assert wait_until(lambda: received() == N_CLOUDS, 30.0), (received(), out.text[-3000:])
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
        time.sleep(0.2)
        assert code == 0, out.text[-3000:]
        assert "autosaved the database" in out.text
        assert (db / "meta.json").exists()
        assert "Traceback" not in out.text
