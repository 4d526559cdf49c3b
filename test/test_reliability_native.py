"""Inputs that make KISS-ICP 1.3.0 abort the whole process (SIGABRT, "SO3::exp failed! omega: -nan") unless
guarded, sent through the real subscription of a place_node running in its own process: a regression shows as a
dead process (exit 134) instead of killing the test run.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from test_node_support import FAST_PIPELINE, Recorder, frame_cloud, process_tester, sim_drive, wait_until  # noqa: E402

from spherevlad_ros.io.pointcloud import make_cloud  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = Path(__file__).resolve().parent.parent

# Times that abort KISS-ICP 1.3.0 with deskewing on (SIGABRT, "SO3::exp failed! omega: -nan") unless guarded.
ABORTING_TIMES = {
    "all_zero": lambda n: np.zeros(n),
    "constant": lambda n: np.full(n, 0.05),
    "nan": lambda n: np.where(np.arange(n) % 2 == 0, np.nan, 0.05),
    "out_of_order": lambda n: np.random.default_rng(1).permutation(np.linspace(0.0, 0.1, n))[::-1].copy(),
    "huge_span": lambda n: np.linspace(0.0, 1e6, n),
}


def test_inputs_that_abort_kiss_icp_do_not_kill_the_node_process(tmp_path):
    """A node process (KISS-ICP deskewing on, the default) receives each aborting per-point time pattern between
    normal frames, keeps running, counts the warnings, and stops cleanly on SIGINT."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", FASTRTPS_DEFAULT_PROFILES_FILE=str(REPO / "config/fastdds_shm.xml"))
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    args = ["--ros-args", "-p", "diagnostics.period:=0.2"]
    for key, value in FAST_PIPELINE.items():
        args += ["-p", f"{key}:={str(value).lower() if isinstance(value, bool) else value}"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "spherevlad_ros.node.place_node", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    output: list[str] = []
    reader = threading.Thread(target=lambda: output.extend(proc.stdout), daemon=True)
    reader.start()
    with process_tester("abort_tester", proc) as tester:
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        diags = Recorder(tester, DiagnosticArray, "/diagnostics")
        odom = Recorder(tester, Odometry, "/place_node/odometry")
        pub = tester.create_publisher(
            PointCloud2, "/points", QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        )
        ready = lambda: any("ready: listening" in line for line in output) or proc.poll() is not None  # noqa: E731
        assert wait_until(ready, 90.0)
        assert wait_until(lambda: pub.get_subscription_count() > 0 or proc.poll() is not None, 30.0)
        assert proc.poll() is None, "".join(output)
        frames = sim_drive().frames
        sent = 0
        for k, (name, make_times) in enumerate(ABORTING_TIMES.items()):
            good, bad = frames[2 * k], frames[2 * k + 1]
            pub.publish(frame_cloud(good))
            times = make_times(len(bad.points))
            pub.publish(
                make_cloud(bad.points[:, :3], times=times, stamp=bad.stamp, frame_id="velodyne", time_field="timestamp")
            )
            sent += 2
            assert wait_until(lambda s=sent: len(odom) >= s or proc.poll() is not None, 60.0), (name, len(odom))
            assert proc.poll() is None, f"node died on {name} times: exit {proc.returncode}\n" + "".join(output)[-3000:]

        def values():
            for msg in reversed(list(diags.messages)):
                if msg.status and msg.status[0].name.startswith("/place_node"):
                    return {kv.key: kv.value for kv in msg.status[0].values}
            return {}

        assert wait_until(lambda: values().get("scans_processed") == str(sent), 20.0), values()
        warned = {k: v for k, v in values().items() if k.startswith("warnings.") and v != "0"}
        assert warned, values()  # each pattern was noticed (deskew off for that frame) and counted
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0, "".join(output)[-3000:]
