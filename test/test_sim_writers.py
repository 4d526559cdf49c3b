"""KITTI layout and rosbag2 output: the bag plays back through AnyReader and its clouds equal the KITTI scans."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from spherevlad_ros.cli import main as cli_main
from spherevlad_ros.io.datasets import KittiDataset
from spherevlad_ros.io.pointcloud import read_cloud
from spherevlad_ros.io.scan_io import read_kitti_bin
from spherevlad_ros.sim import simulate_drive, write_kitti, write_rosbag

KW = {"seed": 4, "length": 15.0, "revisit": "none", "scan_spacing": 1.0, "world_size": 200.0}


@pytest.fixture(scope="module")
def drive():
    return simulate_drive("suburban", "vlp16", **KW)


@pytest.fixture(scope="module")
def kitti_dir(drive, tmp_path_factory):
    return write_kitti(drive, tmp_path_factory.mktemp("kitti") / "sequences" / "00")


def test_kitti_layout_reads_back(drive, kitti_dir):
    names = sorted(p.name for p in (kitti_dir / "velodyne").iterdir())
    assert names == [f"{k:06d}.bin" for k in range(len(drive.frames))]
    for k, frame in enumerate(drive.frames):
        assert np.array_equal(read_kitti_bin(kitti_dir / "velodyne" / names[k]), frame.points)
        t = np.fromfile(kitti_dir / "velodyne_times" / names[k], dtype="<f4")
        assert np.allclose(t, frame.times, atol=1e-7)
    ds = KittiDataset(kitti_dir.parent.parent, "00")
    assert len(ds) == len(drive.frames)
    for f, frame in zip(ds, drive.frames, strict=True):
        assert np.allclose(f.pose, frame.pose, atol=1e-6)
        assert np.array_equal(f.points, frame.points)
    meta = json.loads((kitti_dir / "sim.json").read_text())
    assert meta["sensor"] == "vlp16" and meta["frames"] == len(drive.frames)


def test_kitti_output_is_byte_identical_for_the_same_seed(drive, kitti_dir, tmp_path):
    again = simulate_drive("suburban", "vlp16", **KW)
    other = write_kitti(again, tmp_path / "again")
    files = sorted(p.relative_to(kitti_dir) for p in kitti_dir.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file())
    for rel in files:
        assert (kitti_dir / rel).read_bytes() == (other / rel).read_bytes(), rel


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_plays_back_and_equals_kitti(drive, kitti_dir, tmp_path, storage):
    bag = write_rosbag(drive, tmp_path / f"bag_{storage}", storage=storage)
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {
            "/points": "sensor_msgs/msg/PointCloud2",
            "/ground_truth/odom": "nav_msgs/msg/Odometry",
            "/imu": "sensor_msgs/msg/Imu",
        }
        clouds = [c for c in reader.connections if c.topic == "/points"]
        k = 0
        for conn, _t, raw in reader.messages(connections=clouds):
            msg = reader.deserialize(raw, conn.msgtype)
            assert {f.name for f in msg.fields} >= {"x", "y", "z", "intensity", "ring", "time"}
            ring = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(-1, msg.point_step)[:, 16:18]
            assert np.array_equal(ring.copy().view("<u2").ravel(), drive.frames[k].rings)
            cloud = read_cloud(msg)
            scan = read_kitti_bin(kitti_dir / "velodyne" / f"{k:06d}.bin")
            assert np.array_equal(cloud.xyz, scan[:, :3])
            assert np.array_equal(cloud.intensity, scan[:, 3])
            assert np.allclose(cloud.times, drive.frames[k].times, atol=1e-6)
            k += 1
        assert k == len(drive.frames)
        odoms = [c for c in reader.connections if c.topic == "/ground_truth/odom"]
        positions = []
        for conn, _t, raw in reader.messages(connections=odoms):
            m = reader.deserialize(raw, conn.msgtype)
            positions.append([m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z])
            assert m.twist.twist.linear.x > 0.5  # driving forward
        assert np.allclose(positions, drive.positions, atol=1e-9)
        imus = [c for c in reader.connections if c.topic == "/imu"]
        stamps, gyro_z, acc_z = [], [], []
        for conn, _t, raw in reader.messages(connections=imus):
            m = reader.deserialize(raw, conn.msgtype)
            stamps.append(m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec)
            gyro_z.append(m.angular_velocity.z)
            acc_z.append(m.linear_acceleration.z)
        assert np.allclose(np.diff(stamps), 0.01, atol=1e-6)  # 100 Hz
        assert abs(np.median(acc_z) - 9.81) < 0.3  # gravity, seen by an IMU at rest or cruising
        # The yaw rate integrates to the ground-truth heading change.
        yaw = np.unwrap(np.arctan2(drive.poses[:, 1, 0], drive.poses[:, 0, 0]))
        assert abs(np.sum(gyro_z) * 0.01 - (yaw[-1] - yaw[0])) < 0.05 + 0.1 * abs(yaw[-1] - yaw[0])


def test_bag_refuses_to_overwrite(drive, tmp_path):
    (tmp_path / "exists").mkdir()
    with pytest.raises(FileExistsError):
        write_rosbag(drive, tmp_path / "exists")
    with pytest.raises(ValueError, match="storage"):
        write_rosbag(drive, tmp_path / "x", storage="bag")


def test_frames_are_streamed_not_kept(tmp_path):
    from spherevlad_ros.sim.writers import write_drive

    d = simulate_drive("suburban", "vlp16", **KW)
    written = write_drive(d, kitti=tmp_path / "k", bags={"mcap": tmp_path / "b"})
    assert [p.name for p in written] == ["k", "b"]
    assert d._frames is None  # rendered one at a time, none kept
    assert len(list((tmp_path / "k" / "velodyne").iterdir())) == len(d)


def test_the_cli_holds_at_most_two_frames_at_once(tmp_path, monkeypatch):
    """Issue 17, item 15: `spherevlad simulate` streams each sweep to the writers instead of keeping the drive."""
    import weakref

    from spherevlad_ros.sim import simulation

    refs: list[weakref.ref] = []
    most = [0]

    class Counted(simulation.SimFrame):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            refs.append(weakref.ref(self))
            most[0] = max(most[0], sum(r() is not None for r in refs))

    monkeypatch.setattr(simulation, "SimFrame", Counted)
    rc = cli_main(["simulate", "--sensor", "vlp16", "--length", "12", "--world-size", "150", "--revisit", "none",
                   "--format", "kitti,mcap", "--out", str(tmp_path / "o"), "--no-progress"])  # fmt: skip
    scans = list((tmp_path / "o").rglob("velodyne/*.bin"))
    assert rc == 0 and len(scans) >= 8, (rc, len(scans))
    assert 1 <= most[0] <= 2, f"{most[0]} of {len(scans)} frames were in memory at once"


def test_cli_refuses_absurd_lengths_and_unwritable_output_before_simulating(tmp_path, capsys):
    rc = cli_main(["simulate", "--length", "1e9", "--out", str(tmp_path / "x"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "at most" in err and len(err.strip().splitlines()) == 1
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    rc = cli_main(["simulate", "--sensor", "vlp16", "--length", "5", "--world-size", "150", "--revisit", "none",
                   "--out", str(blocker / "sub"), "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "not writable" in err and "Traceback" not in err
    assert "simulating" not in err


def test_cli_default_is_one_bag_with_a_realistic_start(tmp_path, capsys):
    out = tmp_path / "one"
    rc = cli_main(["simulate", "--preset", "village", "--sensor", "vlp16", "--length", "5", "--revisit", "none",
                   "--world-size", "150", "--out", str(out), "--no-progress"])  # fmt: skip
    assert rc == 0
    captured = capsys.readouterr()
    assert "GB" in captured.err  # the size, said before writing
    assert sorted(p.name for p in out.iterdir()) == ["bag_mcap"]
    with AnyReader([out / "bag_mcap"]) as reader:
        first = min(t for _c, t, _r in reader.messages())
    assert first > 1.6e18  # nanoseconds: 2024, not 1970


def test_cli_simulate_writes_all_formats(tmp_path, capsys):
    out = tmp_path / "sim"
    rc = cli_main(
        ["simulate", "--preset", "campus", "--sensor", "vlp16", "--length", "8", "--revisit", "none",
         "--world-size", "150", "--format", "kitti,mcap,sqlite3", "--out", str(out), "--no-progress"]
    )  # fmt: skip
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] > 0
    assert (out / "sequences" / "00" / "poses.txt").exists()
    assert (out / "bag_mcap" / "metadata.yaml").exists() and (out / "bag_sqlite3" / "metadata.yaml").exists()
    assert cli_main(["simulate", "--format", "zip", "--out", str(out), "--no-progress"]) == 2
