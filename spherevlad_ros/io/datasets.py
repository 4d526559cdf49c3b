"""Dataset readers: scans with LiDAR poses, as `Frame`s, for submaps, training and evaluation.

- `KittiDataset`: the KITTI odometry layout (`sequences/NN/velodyne/*.bin`, `calib.txt`, `times.txt`, poses in
  `sequences/NN/poses.txt` or `poses/NN.txt`); KITTI poses are camera poses, converted to the LiDAR frame
  with the calibration: T_world_lidar = inv(Tr) @ P @ Tr.
- `FolderDataset`: a folder of `.bin` / `.pcd` scans plus a pose file in KITTI (12 numbers a line, one per
  scan) or TUM (`stamp tx ty tz qx qy qz qw`, interpolated at the scan stamps) format.
- `BagDataset`: a PointCloud2 topic of a rosbag (ROS 2 MCAP / sqlite3 or ROS 1, through rosbags) with poses
  from a nav_msgs/Odometry topic, a pose file, or KISS-ICP run on the fly.

Every reader is lazy (scans are read when iterated), has `len()`, and a cheap `fingerprint()` (file names,
sizes, modification times, pose source) used as the submap cache key. Unreadable input raises DatasetError.
"""

from __future__ import annotations

import hashlib
import logging
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spherevlad_ros.core.odometry import GuardedOdometry
from spherevlad_ros.errors import DatasetError, PointCloudError
from spherevlad_ros.io import scan_io
from spherevlad_ros.io.bags import bag_info, iter_messages, read_pose_topic
from spherevlad_ros.io.pointcloud import read_cloud
from spherevlad_ros.io.poses import (
    POSE_FORMATS,
    detect_pose_format,
    interpolate_poses,
    numeric_rows,
    pose_source,
    read_kitti_poses,
    read_tum_poses,
)

LOG = logging.getLogger(__name__)

SCAN_SUFFIXES = (".bin", ".pcd")


@dataclass
class Frame:
    """One scan: stamp (s), points (N, 4) float32 x, y, z, intensity in the LiDAR frame, T_world_lidar,
    per-point times (s, relative to the stamp) or None."""

    stamp: float
    points: np.ndarray
    pose: np.ndarray
    times: np.ndarray | None = None


# ---------------------------------------------------------------- scans


def read_scan(path: Path) -> np.ndarray:
    """A `.bin` (KITTI float32 x, y, z, reflectance) or `.pcd` scan as (N, 4) float32; DatasetError if unreadable."""
    try:
        points = scan_io.read_scan(path)
    except (OSError, PointCloudError) as exc:
        raise DatasetError(f"cannot read scan {path}: {exc}") from exc
    points = np.asarray(points, dtype=np.float32)
    return points[np.all(np.isfinite(points[:, :3]), axis=1)]


def _file_fingerprint(h: Any, paths: Sequence[Path]) -> None:
    for p in paths:
        st = p.stat()
        h.update(f"{p.resolve()}|{st.st_size}|{st.st_mtime_ns}\n".encode())


def _stem_stamp(path: Path) -> float | None:
    """A stamp from a file name such as `1617181920.123456.pcd` or `1617181920123456789.bin` (ns)."""
    stem = path.name[: -len(path.suffix)] if path.suffix else path.name
    if not re.fullmatch(r"\d+(\.\d+)?", stem):
        return None
    value = float(stem)
    return value * 1e-9 if value > 1e14 else value


class _ListDataset:
    """Scans listed up front with their stamps and poses."""

    def __init__(self, scans: list[Path], stamps: np.ndarray, poses: np.ndarray, identity: str) -> None:
        self.scans, self.stamps, self.poses = scans, stamps, poses
        self._identity = identity

    def __len__(self) -> int:
        return len(self.scans)

    def __getitem__(self, index: int) -> Frame:
        return Frame(float(self.stamps[index]), read_scan(self.scans[index]), self.poses[index].copy(), None)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def fingerprint(self) -> str:
        h = hashlib.sha256(self._identity.encode())
        _file_fingerprint(h, self.scans)
        h.update(np.ascontiguousarray(self.stamps).tobytes())
        h.update(np.ascontiguousarray(self.poses).tobytes())
        return h.hexdigest()


def read_kitti_calib_tr(path: Path) -> np.ndarray:
    """The 4x4 `Tr` (LiDAR -> camera 0) of a KITTI calib.txt."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith("Tr:"):
                values = np.array([float(v) for v in line[3:].split()])
                if values.size != 12 or not np.all(np.isfinite(values)):
                    raise DatasetError(f"{path}: Tr must hold 12 finite numbers")
                Tr = np.eye(4)
                Tr[:3, :4] = values.reshape(3, 4)
                return Tr
    except (OSError, ValueError) as exc:
        raise DatasetError(f"cannot read calibration {path}: {exc}") from exc
    raise DatasetError(f"{path} has no 'Tr:' line")


class KittiDataset(_ListDataset):
    """One sequence of the KITTI odometry layout, poses in the LiDAR frame.

    `root` may be the dataset folder (holding `sequences/`), the `sequences/` folder, or the sequence folder
    itself. Without `calib.txt` the poses are taken as LiDAR poses already (a logged warning).
    """

    def __init__(self, root: str | Path, sequence: str | int = "00") -> None:
        root = Path(root)
        seq = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
        candidates = [root / "sequences" / seq, root / seq, root]
        seq_dir = next((c for c in candidates if (c / "velodyne").is_dir()), None)
        if seq_dir is None:
            raise DatasetError(f"no KITTI sequence {seq} under {root} (looked for {', '.join(map(str, candidates))})")
        scans = sorted((seq_dir / "velodyne").glob("*.bin"))
        if not scans:
            raise DatasetError(f"{seq_dir / 'velodyne'} holds no .bin scans")
        pose_file = next(
            (p for p in (seq_dir / "poses.txt", seq_dir.parent.parent / "poses" / f"{seq}.txt") if p.exists()), None
        )
        if pose_file is None:
            raise DatasetError(f"no poses for sequence {seq} ({seq_dir / 'poses.txt'} or poses/{seq}.txt)")
        poses = read_kitti_poses(pose_file)
        if len(poses) < len(scans):
            raise DatasetError(f"{pose_file} has {len(poses)} poses for {len(scans)} scans")
        poses = poses[: len(scans)]
        calib = seq_dir / "calib.txt"
        if calib.exists():
            Tr = read_kitti_calib_tr(calib)
            poses = np.linalg.inv(Tr) @ poses @ Tr
        else:
            LOG.warning("%s has no calib.txt: poses taken as LiDAR poses", seq_dir)
        times_file = seq_dir / "times.txt"
        if times_file.exists():
            stamps = numeric_rows(times_file, 1)[:, 0]
            if len(stamps) < len(scans):
                raise DatasetError(f"{times_file} has {len(stamps)} stamps for {len(scans)} scans")
            stamps = stamps[: len(scans)]
        else:
            stamps = 0.1 * np.arange(len(scans))
        self.sequence_dir = seq_dir
        identity = f"kitti|{seq_dir.resolve()}|{pose_file.read_bytes().hex()[:4096]}"
        super().__init__(scans, stamps, poses, identity)


class FolderDataset(_ListDataset):
    """A folder of `.bin` / `.pcd` scans (sorted by name) plus a pose file of LiDAR poses.

    fmt "kitti": one pose per scan in order; stamps from `times.txt` beside the scans, else from the file
    names, else 0.1 s apart. fmt "tum": poses interpolated at the stamps in the file names (seconds, or
    nanoseconds when larger than 1e14), or paired by order when the names carry no stamps. "auto" picks the
    format from the number of columns.
    """

    def __init__(self, scans_dir: str | Path, pose_file: str | Path, fmt: str = "auto") -> None:
        scans_dir = Path(scans_dir)
        if not scans_dir.is_dir():
            raise DatasetError(f"scan folder {scans_dir} does not exist")
        scans = sorted(p for p in scans_dir.iterdir() if p.suffix in SCAN_SUFFIXES)
        if not scans:
            raise DatasetError(f"{scans_dir} holds no {'/'.join(SCAN_SUFFIXES)} scans")
        if not Path(pose_file).is_file():
            raise DatasetError(f"pose file {pose_file} does not exist")
        scan_stamps = self._scan_stamps(scans_dir, scans)
        kept, stamps, poses = pose_source(Path(pose_file), fmt, scan_stamps, len(scans))
        identity = f"folder|{scans_dir.resolve()}|{Path(pose_file).resolve()}|{fmt}"
        super().__init__([scans[i] for i in kept], np.asarray(stamps, np.float64), poses, identity)

    @staticmethod
    def _scan_stamps(scans_dir: Path, scans: list[Path]) -> np.ndarray | None:
        for times in (scans_dir / "times.txt", scans_dir.parent / "times.txt"):
            if times.exists():
                stamps = numeric_rows(times, 1)[:, 0]
                if len(stamps) == len(scans):
                    return stamps
                LOG.warning("%s has %d stamps for %d scans: ignored", times, len(stamps), len(scans))
        named = [_stem_stamp(p) for p in scans]
        if all(s is not None for s in named):
            stamps = np.array(named, dtype=np.float64)
            # Plain indices (000000.bin, 000001.bin, ...) are not stamps.
            if not np.array_equal(stamps, np.arange(len(scans))) and np.all(np.diff(stamps) > 0):
                return stamps
        return None


# ---------------------------------------------------------------- rosbags


class BagDataset:
    """PointCloud2 messages of one topic of a rosbag, with LiDAR poses from `poses`:

    - a topic name of the bag (nav_msgs/Odometry, or geometry_msgs/PoseStamped / PoseWithCovarianceStamped; its
      pose, times `extrinsic` T_child_lidar, interpolated at each cloud's header stamp),
    - a pose file path (KITTI or TUM format; TUM interpolated at the header stamps, KITTI paired by order),
    - "kiss-icp" (the default): KISS-ICP odometry run on the fly (the pipeline's guarded wrapper); frames it
      cannot register are skipped and counted in `.skipped`.
    """

    def __init__(
        self,
        bag: str | Path,
        topic: str,
        poses: str | Path | None = "kiss-icp",
        *,
        pose_format: str = "auto",
        extrinsic: np.ndarray | None = None,
        odometry: Any = None,
    ) -> None:
        self.bag = Path(bag)
        self.topic = topic
        self.poses = "kiss-icp" if poses is None else poses
        self.pose_format = pose_format
        self.extrinsic = np.eye(4) if extrinsic is None else np.asarray(extrinsic, np.float64)
        self.odometry_config = odometry
        self.skipped = 0
        info = bag_info(self.bag, topic)
        self._count = info.count
        if isinstance(self.poses, str) and self.poses in info.pose_topics:
            self._pose_stamps, self._pose_table = read_pose_topic(self.bag, self.poses, self.extrinsic)
        elif self.poses != "kiss-icp":
            self._load_pose_file(Path(self.poses))

    def _load_pose_file(self, path: Path) -> None:
        if not path.is_file():
            raise DatasetError(f"pose source {str(path)!r} is neither a topic of the bag nor a pose file")
        fmt = detect_pose_format(path) if self.pose_format == "auto" else self.pose_format
        if fmt == "tum":
            self._pose_stamps, self._pose_table = read_tum_poses(path)
        elif fmt == "kitti":
            self._order_poses = read_kitti_poses(path)
            if len(self._order_poses) != self._count:
                raise DatasetError(
                    f"{path} has {len(self._order_poses)} poses for {self._count} clouds (KITTI format pairs by order)"
                )
        else:
            raise DatasetError(f"pose format must be one of {POSE_FORMATS}, got {fmt!r}")

    def __len__(self) -> int:
        """Cloud messages on the topic (frames without a pose are skipped when iterating)."""
        return self._count

    def fingerprint(self) -> str:
        h = hashlib.sha256(f"bag|{self.topic}|{self.poses}|{self.pose_format}".encode())
        h.update(self.extrinsic.tobytes())
        files = sorted(self.bag.rglob("*")) if self.bag.is_dir() else [self.bag]
        _file_fingerprint(h, [p for p in files if p.is_file()])
        if self.poses != "kiss-icp" and Path(str(self.poses)).is_file():
            _file_fingerprint(h, [Path(str(self.poses))])
        return h.hexdigest()

    def _clouds(self) -> Iterator[tuple[int, float, np.ndarray, np.ndarray | None]]:
        """(message index, header stamp, (N, 4) points, per-point times) of each readable cloud."""
        for index, msg in iter_messages(self.bag, self.topic):
            try:
                if msg is None:
                    raise PointCloudError("message cannot be decoded")
                cloud = read_cloud(msg)
            except PointCloudError as exc:
                self.skipped += 1
                LOG.warning("bag %s: unreadable cloud skipped (%s)", self.bag, exc)
                continue
            inten = cloud.intensity if cloud.intensity is not None else np.zeros(len(cloud.xyz), np.float32)
            points = np.c_[cloud.xyz, inten].astype(np.float32)
            yield index, float(cloud.stamp), points, cloud.times

    def __iter__(self) -> Iterator[Frame]:
        self.skipped = 0
        if self.poses == "kiss-icp":
            yield from self._iter_kiss_icp()
            return
        for index, stamp, points, times in self._clouds():
            if hasattr(self, "_order_poses"):
                pose = self._order_poses[index]
            else:
                pose = interpolate_poses(self._pose_stamps, self._pose_table, np.array([stamp]))[0]
            if not np.all(np.isfinite(pose)):
                self.skipped += 1
                continue
            yield Frame(stamp, points, pose.copy(), times)
        self._warn_skipped()

    def _iter_kiss_icp(self) -> Iterator[Frame]:
        odometry = GuardedOdometry(self.odometry_config)
        for _, stamp, points, times in self._clouds():
            pose, _warning = odometry.register(points[:, :3], times)
            if pose is None:
                self.skipped += 1
                continue
            yield Frame(stamp, points, np.asarray(pose, np.float64), times)
        self._warn_skipped()

    def _warn_skipped(self) -> None:
        if self.skipped:
            LOG.warning("bag %s: %d of %d clouds skipped (no pose / unreadable)", self.bag, self.skipped, len(self))


def open_dataset(spec: dict[str, Any]) -> KittiDataset | FolderDataset | BagDataset:
    """A dataset from a small dict, e.g. {"kitti": root, "sequence": "00"}, {"folder": d, "poses": f},
    {"bag": b, "topic": "/points", "poses": "/odom"} (used by the command line and training configs)."""
    if "kitti" in spec:
        return KittiDataset(spec["kitti"], spec.get("sequence", "00"))
    if "folder" in spec:
        return FolderDataset(spec["folder"], spec["poses"], spec.get("format", "auto"))
    if "bag" in spec:
        return BagDataset(spec["bag"], spec.get("topic", "/points"), spec.get("poses", "kiss-icp"))
    raise DatasetError(f"dataset spec needs one of 'kitti', 'folder', 'bag': {spec}")
