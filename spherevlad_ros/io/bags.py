"""The one bag reader: rosbag2 (MCAP or sqlite3) and ROS 1 bags through rosbags' AnyReader.

Used by `BagDataset` (training and evaluation) and by the offline replay. A bag that cannot be opened, a
missing topic or a pose topic without usable poses raises DatasetError naming the bag and the topic.
"""

from __future__ import annotations

import collections
import logging
import sqlite3
import struct
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

import apsw
import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Rosbag1Error
from rosbags.rosbag2 import ReaderError as Rosbag2Error
from rosbags.rosbag2.storage_mcap import McapReader, read_sized, read_string
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

from spherevlad_ros.errors import DatasetError
from spherevlad_ros.io.pointcloud import stamp_to_sec
from spherevlad_ros.io.poses import trajectory_from_tq

LOG = logging.getLogger(__name__)

_OPEN_ERRORS = (AnyReaderError, Rosbag1Error, Rosbag2Error, TypesysError, OSError, KeyError, ValueError)
DECODE_ERRORS = (SerdeError, TypesysError, KeyError, ValueError, TypeError, AssertionError)
"""What deserialising one damaged message raises (rosbags' own types, or the decoder's on short buffers)."""
READ_ERRORS = (
    apsw.Error,
    sqlite3.Error,
    AnyReaderError,
    Rosbag1Error,
    Rosbag2Error,
    OSError,
    EOFError,
    struct.error,
    KeyError,
    ValueError,
)
"""What reading a bag whose storage is damaged part-way raises (sqlite3 through apsw, MCAP, ROS 1 chunks)."""
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
MCAP_MAGIC = b"\x89MCAP0\r\n"


class TruncatedBagError(Exception):
    """Raised at the end of a truncated MCAP's complete records (BagCorruptError's cause)."""


class BagCorruptError(DatasetError):
    """The bag's storage is damaged after `read` messages of the topic; those were delivered before."""

    def __init__(self, bag: Path, topic: str, read: int, cause: BaseException):
        if isinstance(cause, TruncatedBagError):
            super().__init__(f"bag {bag} ends after {read} messages of {topic}: {cause}")
        else:
            super().__init__(
                f"bag {bag} is corrupt after {read} messages of {topic}: {type(cause).__name__}: {str(cause)[:200]}"
            )
        self.read = read
        self.unreadable = 0


POSE_TYPES = ("/Odometry", "/PoseStamped", "/PoseWithCovarianceStamped")


@dataclass
class BagInfo:
    """A bag's topic of clouds: message count and the pose topics it also holds (ground-truth candidates)."""

    bag: Path
    topic: str
    count: int = 0
    pose_topics: list[str] = field(default_factory=list)
    msgtypes: list[str] = field(default_factory=list)
    """The topic's message types (one per connection)."""

    def require_clouds(self) -> None:
        """DatasetError unless the topic carries sensor_msgs/PointCloud2."""
        wrong = sorted({t for t in self.msgtypes if t != CLOUD_TYPE})
        if wrong:
            raise DatasetError(f"topic {self.topic} of {self.bag} carries {', '.join(wrong)}, not {CLOUD_TYPE}")


def _complete(data: bytes | BinaryIO, start: int, size: int) -> int:
    """Where the last complete MCAP record (op: 1 byte, length: 8 bytes, body) from `start` ends."""
    end = start
    while end + 9 <= size:
        if isinstance(data, bytes):
            length = struct.unpack_from("<Q", data, end + 1)[0]
        else:
            data.seek(end + 1)
            length = struct.unpack("<Q", data.read(8))[0]
        if end + 9 + length > size:
            break
        end += 9 + length
    return end


def _open_chunk_records(bio: BinaryIO, start: int) -> bytes:
    """The complete records inside an uncompressed chunk record that the end of the file cut off."""
    bio.seek(start)
    if bio.read(1) != b"\x06":
        return b""
    bio.seek(start + 9 + 28)  # op, length, message start / end time, uncompressed size, crc
    try:
        if read_string(bio):  # compressed: a cut-off stream cannot be decompressed
            return b""
    except (Rosbag2Error, UnicodeDecodeError, struct.error):  # cut off inside the chunk's header
        return b""
    bio.seek(8, 1)  # compressed size
    data = bio.read()
    return data[: _complete(data, 0, len(data))]


class TruncatedMcap:
    """The complete records of an MCAP file that ends early (a recording cut off: no summary, no footer).

    rosbags refuses such a file at open ("File end magic is invalid.") but reads MCAP files without a summary
    by scanning them, so this finds where the last complete record ends and hands the rest to rosbags' McapReader
    scan; the complete records of a cut-off uncompressed last chunk are scanned after it (a compressed one is
    lost). Duck-types the AnyReader calls used here.
    """

    def __init__(self, mcap: Path) -> None:
        self.path = mcap
        self._reader = McapReader(mcap)
        self._reader.bio = bio = mcap.open("rb")
        try:
            self.size = mcap.stat().st_size
            if bio.read(8) != MCAP_MAGIC or bio.read(1) != b"\x01":
                raise Rosbag2Error("File magic is invalid.")
            if read_string(BytesIO(read_sized(bio))) != "ros2":
                raise Rosbag2Error("Profile is not ros2.")
            self._reader.data_start = bio.tell()
            self._reader.data_end = end = _complete(bio, bio.tell(), self.size)
            self._reader.meta_scan()
            tail = _open_chunk_records(bio, end)
        except BaseException:
            bio.close()
            raise
        self.lost = self.size - end - (len(tail) and len(tail) + 9 + 28 + 4 + 8)
        self._tail = McapReader(mcap)
        self._tail.bio = BytesIO(tail)
        self._tail.data_end = len(tail)
        self._tail.schemas, self._tail.channels = self._reader.schemas, self._reader.channels
        self._tail.connections = list(self._reader.connections)
        self._tail.meta_scan()
        counts = collections.Counter(self._reader.statistics.channel_message_counts)
        counts.update(self._tail.statistics.channel_message_counts)
        self.connections = [c._replace(msgcount=counts.get(c.id, 0)) for c in self._tail.connections]
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        for conn in self.connections:
            if conn.msgtype not in self._typestore.fielddefs and conn.msgdef.data:
                with suppress(*DECODE_ERRORS):
                    self._typestore.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))

    @property
    def problem(self) -> str:
        return (
            f"{self.path.name} ends early (truncated recording; {self.lost} of its {self.size} bytes, after the last "
            f"complete record, are lost); to index what it holds: `mcap recover {self.path.name} -o FIXED.mcap` "
            f"(mcap CLI), FIXED.mcap over {self.path.name}, then `ros2 bag reindex {self.path.parent}`"
        )

    def messages(self, connections: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
        ids = {c.id for c in self._reader.connections}
        yield from self._reader.messages([c for c in connections if c.id in ids])
        yield from self._tail.messages_scan(connections)

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self._typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        self._reader.close()


def _salvage(bag: Path, exc: Exception) -> TruncatedMcap | None:
    """A TruncatedMcap for a one-file rosbag2 folder whose MCAP file ends early; None otherwise."""
    files = sorted(bag.glob("*.mcap")) if bag.is_dir() and (bag / "metadata.yaml").is_file() else []
    if "end magic" not in str(exc) or len(files) != 1:
        return None
    try:
        reader = TruncatedMcap(files[0])
    except (*READ_ERRORS, *DECODE_ERRORS) as err:
        LOG.debug("cannot read what %s holds: %s", files[0], err)
        return None
    if not reader.connections:  # cut off before its first channel
        reader.close()
        return None
    return reader


@contextmanager
def open_bag(bag: str | Path) -> Iterator[Any]:
    """An open AnyReader (ROS 2 Jazzy types for bags without their own definitions), or a TruncatedMcap for a
    one-file MCAP bag cut off part-way; closed on exit."""
    bag = Path(bag)
    if not bag.exists():
        raise DatasetError(f"bag {bag} does not exist")
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except _OPEN_ERRORS as exc:
        reader = _salvage(bag, exc)
        if reader is None:
            raise DatasetError(_open_problem(bag, exc)) from exc
        LOG.info("bag %s: %s; reading the complete records", bag, reader.problem)
    try:
        yield reader
    finally:
        reader.close()


def _open_problem(bag: Path, exc: Exception) -> str:
    """One line saying why `bag` cannot be opened and, where there is one, how to recover."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if bag.is_file():
        with bag.open("rb") as f:
            head = f.read(13)
        if head != b"#ROSBAG V2.0\n":
            hint = "; give the rosbag2 folder that holds it" if bag.suffix in (".mcap", ".db3") else ""
            return f"cannot open bag {bag}: not a ROS 1 bag (no '#ROSBAG V2.0' header) nor a rosbag2 folder{hint}"
        return f"cannot open bag {bag}: damaged ROS 1 bag ({text}); `rosbag reindex` may recover it"
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        files = sorted(p.name for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
        hint = f" (it holds {', '.join(files[:3])}: `ros2 bag reindex {bag}` writes one)" if files else ""
        return f"cannot open bag folder {bag}: no metadata.yaml, so it is not a rosbag2 bag{hint}"
    if "end magic" in text:
        return (
            f"cannot open bag folder {bag}: an MCAP file ends early (truncated recording: {text}); "
            f"`mcap recover FILE -o FIXED.mcap` (the mcap CLI) rewrites what it holds, then `ros2 bag reindex {bag}`"
        )
    if "magic" in text:
        return f"cannot open bag folder {bag}: a storage file is not MCAP or is damaged ({text})"
    return f"cannot open bag {bag}: {text}"


def _connections(reader: Any, bag: Path, topic: str) -> list[Any]:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        topics = sorted({c.topic for c in reader.connections})
        raise DatasetError(f"bag {bag} has no topic {topic!r}; topics: {topics}")
    return conns


def bag_info(bag: str | Path, topic: str) -> BagInfo:
    """Check the bag has `topic` and count its messages; list its pose topics (Odometry, PoseStamped, ...)."""
    info = BagInfo(Path(bag), topic)
    with open_bag(info.bag) as reader:
        conns = _connections(reader, info.bag, topic)
        info.count = sum(c.msgcount for c in conns)
        info.msgtypes = [c.msgtype for c in conns]
        info.pose_topics = sorted({c.topic for c in reader.connections if c.msgtype.endswith(POSE_TYPES)})
    return info


def iter_messages(bag: str | Path, topic: str) -> Iterator[tuple[int, Any | None]]:
    """(index, deserialised message) of `topic` in bag order; a damaged message is logged and yields None (the
    caller counts it; the index still advances, so poses paired by order stay paired). Storage damaged part-way
    raises BagCorruptError after the messages before it were yielded."""
    bag = Path(bag)
    with open_bag(bag) as reader:
        stream = reader.messages(connections=_connections(reader, bag, topic))
        index = 0
        while True:
            try:
                conn, _, raw = next(stream)
            except StopIteration:
                if isinstance(reader, TruncatedMcap):
                    raise BagCorruptError(bag, topic, index, TruncatedBagError(reader.problem)) from None
                return
            except READ_ERRORS as exc:
                raise BagCorruptError(bag, topic, index, exc) from exc
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except DECODE_ERRORS as exc:
                LOG.warning("bag %s: message %d of %s cannot be decoded (%s)", bag, index, topic, exc)
                msg = None
            yield index, msg
            index += 1


def read_pose_topic(bag: str | Path, topic: str, extrinsic: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, T_world_child @ extrinsic) of a nav_msgs/Odometry, PoseStamped or PoseWithCovarianceStamped
    topic, sorted, repeated stamps dropped; non-finite or zero-quaternion poses are skipped (logged)."""
    stamps, t, q = [], [], []
    bad = 0
    for _, msg in iter_messages(bag, topic):
        if msg is None:
            bad += 1
            continue
        # nav_msgs/Odometry and PoseWithCovarianceStamped nest pose.pose; PoseStamped has pose directly.
        pose = getattr(msg, "pose", None)
        pose = getattr(pose, "pose", pose)
        if pose is None or not hasattr(pose, "position") or not hasattr(msg, "header"):
            raise DatasetError(f"topic {topic} of {bag} carries no stamped pose")
        tq = [pose.position.x, pose.position.y, pose.position.z]
        tq += [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]
        if not np.all(np.isfinite(tq)) or np.linalg.norm(tq[3:]) < 1e-9:
            bad += 1
            continue
        stamps.append(stamp_to_sec(msg.header.stamp))
        t.append(tq[:3])
        q.append(tq[3:])
    if bad:
        LOG.warning("pose topic %s: %d messages with non-finite or zero-quaternion poses ignored", topic, bad)
    if not stamps:
        raise DatasetError(f"pose topic {topic} of {bag} holds no usable pose")
    st, poses = trajectory_from_tq(stamps, t, q)
    return st, poses if extrinsic is None else poses @ np.asarray(extrinsic, np.float64)
