"""Dataset readers: KITTI layout and calibration, folder + KITTI/TUM pose files, rosbags with each pose source."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spherevlad_ros.errors import DatasetError
from spherevlad_ros.io.datasets import BagDataset, FolderDataset, Frame, KittiDataset, interpolate_poses, open_dataset
from spherevlad_ros.io.scan_io import write_kitti_bin


def pose(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = [x, y, 0.0]
    return T


def kitti_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in T[:3, :4].ravel())


def scan(i: int, n: int = 50) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.normal(size=(n, 4)).astype(np.float32)


TR = np.array(
    [[0.0, -1.0, 0.0, 0.01], [0.0, 0.0, -1.0, -0.05], [1.0, 0.0, 0.0, -0.3], [0.0, 0.0, 0.0, 1.0]]
)  # LiDAR -> camera: x forward becomes camera z


def make_kitti(root: Path, seq: str = "00", n: int = 4, calib: bool = True, official_layout: bool = False) -> list:
    seq_dir = root / "sequences" / seq
    (seq_dir / "velodyne").mkdir(parents=True)
    lidar_poses = [pose(1.5 * i, 0.1 * i, 0.05 * i) for i in range(n)]
    cam_poses = [TR @ T @ np.linalg.inv(TR) for T in lidar_poses]
    for i in range(n):
        write_kitti_bin(seq_dir / "velodyne" / f"{i:06d}.bin", scan(i))
    text = "\n".join(kitti_line(T) for T in cam_poses) + "\n"
    if official_layout:
        (root / "poses").mkdir()
        (root / "poses" / f"{seq}.txt").write_text(text)
    else:
        (seq_dir / "poses.txt").write_text(text)
    (seq_dir / "times.txt").write_text("\n".join(f"{0.1 * i:.6e}" for i in range(n)) + "\n")
    if calib:
        (seq_dir / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + kitti_line(TR) + "\n")
    return lidar_poses


@pytest.mark.parametrize("official_layout", [False, True])
def test_kitti_layout_poses_in_lidar_frame(tmp_path, official_layout):
    lidar_poses = make_kitti(tmp_path, official_layout=official_layout)
    for root in (tmp_path, tmp_path / "sequences", tmp_path / "sequences" / "00"):
        ds = KittiDataset(root, 0)
        assert len(ds) == 4
        frames = list(ds)
        assert all(isinstance(f, Frame) for f in frames)
        for i, f in enumerate(frames):
            np.testing.assert_allclose(f.pose, lidar_poses[i], atol=1e-7)
            np.testing.assert_array_equal(f.points, scan(i))
            assert f.stamp == pytest.approx(0.1 * i)
    assert len(ds.fingerprint()) == 64


def test_kitti_errors(tmp_path):
    with pytest.raises(DatasetError, match="no KITTI sequence"):
        KittiDataset(tmp_path, "00")
    make_kitti(tmp_path, n=3)
    (tmp_path / "sequences" / "00" / "poses.txt").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match="expected 12 numbers"):
        KittiDataset(tmp_path, "00")
    (tmp_path / "sequences" / "00" / "poses.txt").write_text(kitti_line(np.eye(4)) + "\n")
    with pytest.raises(DatasetError, match="1 poses for 3 scans"):
        KittiDataset(tmp_path, "00")


def test_kitti_truncated_scan_is_dataset_error(tmp_path):
    make_kitti(tmp_path, n=2)
    (tmp_path / "sequences" / "00" / "velodyne" / "000001.bin").write_bytes(b"\0" * 10)
    ds = KittiDataset(tmp_path, "00")
    ds[0]
    with pytest.raises(DatasetError, match="cannot read scan"):
        ds[1]


def test_real_kitti_mini(kitti_root):
    ds = KittiDataset(kitti_root, "00")
    assert len(ds) == 10
    f = ds[0]
    assert f.points.shape[1] == 4 and f.points.dtype == np.float32 and len(f.points) > 100000
    # LiDAR frame: the car drives along the LiDAR x axis, the z axis stays up.
    motion = ds.poses[-1, :3, 3] - ds.poses[0, :3, 3]
    assert motion[0] > 4.0 and abs(motion[2]) < 0.5 and abs(motion[1]) < 1.0
    assert ds.poses[5, 2, 2] > 0.99


def test_folder_kitti_format_by_order(tmp_path):
    (tmp_path / "scans").mkdir()
    poses = [pose(i, 0, 0.1 * i) for i in range(3)]
    for i in range(3):
        write_kitti_bin(tmp_path / "scans" / f"{i:06d}.bin", scan(i))
    (tmp_path / "poses.txt").write_text("\n".join(kitti_line(T) for T in poses))
    ds = FolderDataset(tmp_path / "scans", tmp_path / "poses.txt")
    frames = list(ds)
    assert len(frames) == 3
    np.testing.assert_allclose(frames[2].pose, poses[2], atol=1e-8)
    assert frames[1].stamp == pytest.approx(0.1)
    (tmp_path / "poses.txt").write_text(kitti_line(poses[0]))
    with pytest.raises(DatasetError, match="pairs by order"):
        FolderDataset(tmp_path / "scans", tmp_path / "poses.txt", fmt="kitti")


def test_folder_tum_interpolated_at_name_stamps(tmp_path):
    (tmp_path / "scans").mkdir()
    stamps = [100.05, 100.15, 100.25, 105.0]  # the last one lies outside the poses: skipped
    for i, s in enumerate(stamps):
        write_kitti_bin(tmp_path / "scans" / f"{s:.2f}.bin", scan(i))
    lines = ["# stamp tx ty tz qx qy qz qw"]
    for k in range(4):
        q = Rotation.from_euler("z", 0.2 * k).as_quat()
        lines.append(f"{100.0 + 0.1 * k} {2.0 * k} 0 0 {q[0]} {q[1]} {q[2]} {q[3]}")
    (tmp_path / "traj.tum").write_text("\n".join(lines) + "\n")
    ds = FolderDataset(tmp_path / "scans", tmp_path / "traj.tum", fmt="tum")
    assert len(ds) == 3
    f = ds[0]
    assert f.stamp == pytest.approx(100.05)
    np.testing.assert_allclose(f.pose[:3, 3], [1.0, 0, 0], atol=1e-9)
    yaw = Rotation.from_matrix(f.pose[:3, :3]).as_euler("zyx")[0]
    assert yaw == pytest.approx(0.1, abs=1e-9)


def test_folder_tum_by_order_and_errors(tmp_path):
    (tmp_path / "scans").mkdir()
    for i in range(2):
        write_kitti_bin(tmp_path / "scans" / f"scan_{i}.bin", scan(i))
    (tmp_path / "t.txt").write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    ds = FolderDataset(tmp_path / "scans", tmp_path / "t.txt")
    assert [f.stamp for f in ds] == [1.0, 2.0]
    (tmp_path / "t.txt").write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 nan 0 0 0 1\n")
    with pytest.raises(DatasetError, match="non-finite"):
        FolderDataset(tmp_path / "scans", tmp_path / "t.txt")
    (tmp_path / "t.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(DatasetError, match="neither KITTI"):
        FolderDataset(tmp_path / "scans", tmp_path / "t.txt")
    with pytest.raises(DatasetError, match="does not exist"):
        FolderDataset(tmp_path / "nope", tmp_path / "t.txt")
    with pytest.raises(DatasetError, match="does not exist"):
        FolderDataset(tmp_path / "scans", tmp_path / "none.txt")


def test_interpolate_poses_outside_is_nan():
    out = interpolate_poses(np.array([0.0, 1.0]), np.stack([pose(0), pose(2)]), np.array([0.5, 3.0]))
    np.testing.assert_allclose(out[0, :3, 3], [1, 0, 0])
    assert np.isnan(out[1]).all()


# ---------------------------------------------------------------- rosbags


def write_bag(path: Path, storage: str = "mcap", n: int = 5, odom: bool = True) -> list[np.ndarray]:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from spherevlad_ros.io.pointcloud import make_cloud, sec_to_stamp

    ts = get_typestore(Stores.ROS2_JAZZY)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    Odometry = ts.types["nav_msgs/msg/Odometry"]
    msgs = ts.types
    truth = []
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        cc = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        oc = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts) if odom else None
        for k in range(2 * n + 1):  # odometry at 20 Hz, clouds at 10 Hz offset by 25 ms
            t = 10.0 + 0.05 * k
            if oc is not None:
                q = Rotation.from_euler("z", 0.1 * k).as_quat()
                header = msgs["std_msgs/msg/Header"](stamp=sec_to_stamp(t, "rosbags"), frame_id="odom")
                p = msgs["geometry_msgs/msg/Pose"](
                    position=msgs["geometry_msgs/msg/Point"](x=1.0 * k, y=0.0, z=0.0),
                    orientation=msgs["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                )
                cov = np.zeros(36)
                odom_msg = Odometry(
                    header=header,
                    child_frame_id="lidar",
                    pose=msgs["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=cov),
                    twist=msgs["geometry_msgs/msg/TwistWithCovariance"](
                        twist=msgs["geometry_msgs/msg/Twist"](
                            linear=msgs["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                            angular=msgs["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                        ),
                        covariance=cov,
                    ),
                )
                writer.write(oc, int(t * 1e9), ts.serialize_cdr(odom_msg, "nav_msgs/msg/Odometry"))
            if k % 2 == 1 and len(truth) < n:
                stamp = t - 0.025
                xyz = scan(len(truth))[:, :3]
                cloud = make_cloud(xyz, intensity=np.ones(len(xyz), np.float32), stamp=stamp, flavour="rosbags")
                writer.write(cc, int(stamp * 1e9), ts.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))
                truth.append(stamp)
    return truth


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_with_odometry_topic(tmp_path, storage):
    stamps = write_bag(tmp_path / "bag", storage)
    ds = BagDataset(tmp_path / "bag", "/points", poses="/odom")
    assert len(ds) == 5
    frames = list(ds)
    assert [f.stamp for f in frames] == pytest.approx(stamps)
    # Cloud k sits halfway between odometry messages 2k and 2k+1 (x = 2k + 0.5).
    for k, f in enumerate(frames):
        np.testing.assert_allclose(f.pose[:3, 3], [2 * k + 0.5, 0, 0], atol=1e-6)
        assert f.points.shape == (50, 4) and np.all(f.points[:, 3] == 1.0)
    assert ds.fingerprint() == BagDataset(tmp_path / "bag", "/points", poses="/odom").fingerprint()


def test_bag_with_pose_file_and_errors(tmp_path):
    stamps = write_bag(tmp_path / "bag", odom=False)
    lines = [f"{s} {i} 0 0 0 0 0 1" for i, s in enumerate(stamps)]
    (tmp_path / "gt.tum").write_text("\n".join(lines))
    frames = list(BagDataset(tmp_path / "bag", "/points", poses=tmp_path / "gt.tum"))
    assert [f.pose[0, 3] for f in frames] == pytest.approx(range(5))
    (tmp_path / "gt.kitti").write_text("\n".join(kitti_line(pose(2.0 * i)) for i in range(5)))
    frames = list(BagDataset(tmp_path / "bag", "/points", poses=str(tmp_path / "gt.kitti")))
    assert frames[3].pose[0, 3] == pytest.approx(6.0)
    with pytest.raises(DatasetError, match="no topic"):
        BagDataset(tmp_path / "bag", "/lidar", poses="/odom")
    with pytest.raises(DatasetError, match="neither a topic"):
        BagDataset(tmp_path / "bag", "/points", poses="/odom")
    with pytest.raises(DatasetError, match="does not exist"):
        BagDataset(tmp_path / "missing", "/points")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "metadata.yaml").write_text("not: a bag")
    with pytest.raises(DatasetError, match="cannot open bag"):
        BagDataset(tmp_path / "junk", "/points")


def test_bag_with_kiss_icp_on_the_fly(tmp_path):
    """A corridor scene seen from a sensor moving 0.5 m a frame: KISS-ICP recovers the motion."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from spherevlad_ros.io.pointcloud import make_cloud

    rng = np.random.default_rng(0)
    walls = np.vstack(
        [
            np.c_[
                rng.uniform(-40, 60, 6000), np.full(6000, s * 6.0) + rng.normal(0, 0.01, 6000), rng.uniform(-1, 4, 6000)
            ]
            for s in (-1, 1)
        ]
    )
    boxes = np.vstack(
        [
            np.c_[rng.uniform(-0.5, 0.5, (300, 2)) + np.array([x, 3.0 * (-1) ** i]), rng.uniform(-1, 2, 300)]
            for i, x in enumerate(range(-30, 60, 7))
        ]
    )
    ground = np.c_[rng.uniform(-40, 60, 6000), rng.uniform(-6, 6, 6000), np.full(6000, -1.0)]
    world = np.vstack([walls, boxes, ground]).astype(np.float32)
    ts = get_typestore(Stores.ROS2_JAZZY)
    with Writer(tmp_path / "bag", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        cc = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        for k in range(8):
            local = world - np.array([0.5 * k, 0, 0], np.float32)
            local = local[np.linalg.norm(local, axis=1) < 30]
            cloud = make_cloud(local, stamp=1.0 + 0.1 * k, flavour="rosbags")
            writer.write(cc, int((1.0 + 0.1 * k) * 1e9), ts.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))
    ds = open_dataset({"bag": tmp_path / "bag", "topic": "/points"})
    frames = list(ds)
    assert len(frames) + ds.skipped == 8 and len(frames) >= 7
    np.testing.assert_allclose(frames[-1].pose[:3, 3], [0.5 * 7, 0, 0], atol=0.2)


def test_ros1_bag_with_pose_file(tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    stamps = [5.0, 5.1, 5.2]
    with Writer(tmp_path / "drive.bag") as writer:
        conn = writer.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        for i, stamp in enumerate(stamps):
            xyz = scan(i)[:, :3]
            data = np.c_[xyz, np.full(len(xyz), 7.0, np.float32)].astype("<f4")
            fields = [
                T["sensor_msgs/msg/PointField"](name=n, offset=4 * k, datatype=7, count=1)
                for k, n in enumerate(("x", "y", "z", "intensity"))
            ]
            msg = T["sensor_msgs/msg/PointCloud2"](
                header=T["std_msgs/msg/Header"](
                    seq=i,
                    stamp=T["builtin_interfaces/msg/Time"](sec=int(stamp), nanosec=round(stamp % 1 * 1e9)),
                    frame_id="velodyne",
                ),
                height=1,
                width=len(xyz),
                fields=fields,
                is_bigendian=False,
                point_step=16,
                row_step=16 * len(xyz),
                data=np.frombuffer(data.tobytes(), np.uint8),
                is_dense=True,
            )
            writer.write(conn, int(stamp * 1e9), ts.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    (tmp_path / "gt.txt").write_text("\n".join(f"{s} {3.0 * i} 0 0 0 0 0 1" for i, s in enumerate(stamps)))
    frames = list(BagDataset(tmp_path / "drive.bag", "/velodyne_points", poses=tmp_path / "gt.txt"))
    assert [f.pose[0, 3] for f in frames] == pytest.approx([0.0, 3.0, 6.0])
    np.testing.assert_allclose(frames[1].points[:, :3], scan(1)[:, :3])
    assert np.all(frames[2].points[:, 3] == 7.0)
