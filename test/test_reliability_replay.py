"""`spherevlad replay` on a topic of the wrong type and on a sqlite3 bag damaged part-way (issue 17, item 13):
one clear line, no traceback; for damage, the clouds read before it are kept (outputs written) and it says so."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from spherevlad_ros.cli import main as cli_main
from spherevlad_ros.io.pointcloud import make_cloud

N = 60
FAST = ["--set", "descriptor.backend=scancontext", "--set", "odometry.min_points=10000000", "--no-progress"]


def sqlite_bag(path: Path) -> Path:
    """N clouds of 3000 points on /points and a std_msgs/String topic, in a sqlite3 rosbag2."""
    types = get_typestore(Stores.ROS2_JAZZY)
    rng = np.random.default_rng(0)
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        clouds = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=types)
        chatter = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=types)
        for i in range(N):
            stamp = 100.0 + 0.1 * i
            xyz = rng.normal(size=(3000, 3)).astype(np.float32) * 10
            msg = make_cloud(xyz, stamp=stamp, frame_id="lidar", flavour="rosbags")
            writer.write(clouds, round(stamp * 1e9), types.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
            text = types.types["std_msgs/msg/String"](data="hello")
            writer.write(chatter, round(stamp * 1e9), types.serialize_cdr(text, "std_msgs/msg/String"))
    return path


def test_a_topic_of_the_wrong_type_is_one_line(tmp_path, capsys):
    bag = sqlite_bag(tmp_path / "bag")
    assert cli_main(["replay", str(bag), "--topic", "/chatter", "--out", str(tmp_path / "out"), *FAST]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "std_msgs/msg/String, not sensor_msgs/msg/PointCloud2" in err[0], err


def test_a_corrupt_sqlite3_bag_keeps_what_was_read_and_says_so(tmp_path, capsys):
    bag = sqlite_bag(tmp_path / "bag")
    db3 = next(bag.glob("*.db3"))
    with open(db3, "r+b") as f:
        f.seek(int(os.path.getsize(db3) * 0.6) // 4096 * 4096)  # one whole sqlite page
        f.write(np.random.default_rng(1).bytes(4096))
    out = tmp_path / "out"
    code = cli_main(["replay", str(bag), "--topic", "/points", "--out", str(out), *FAST])
    captured = capsys.readouterr()
    errors = [line for line in captured.err.splitlines() if line.startswith("error:")]
    assert code == 1 and len(errors) == 1 and "is corrupt after" in errors[0], captured.err[-2000:]
    assert "Traceback" not in captured.err
    summary = json.loads((out / "summary.json").read_text())
    assert 0 < summary["scans"] < N and summary["corrupt"].startswith(f"bag {bag} is corrupt")
