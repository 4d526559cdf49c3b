"""sensor_msgs/PointCloud2 <-> numpy for rclpy and rosbags messages (duck typed), with per-point time detection.

The layouts go through the pinned `pointcloud2` package (read_points, dtype_from_fields, create_cloud). Ours
around it, each for a reason given where it is: the field checks that turn a malformed cloud into a
PointCloudError (the library raises KeyError or numpy's errors there), removal of Inf as well as NaN points,
the drivers' per-point time conventions, row padding, and messages of the rclpy / rosbags flavour (the library
builds its own dataclass). pypcd4's from_msg/to_msg ignore row_step padding, byte order and organized layout;
we use pypcd4 for PCD files.

Reading is zero-copy for little-endian clouds without row padding (read_points then returns a view of the
message buffer); only x/y/z (as a contiguous float32 (N, 3) array), intensity and times are converted. Fields
with count > 1 come as `name_0, name_1, ...` (sensor_msgs_py's convention). Nothing here imports rclpy or
rosbags until a message of that flavour is built.
"""

from __future__ import annotations

import array
import math
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
import pointcloud2

from spherevlad_ros.core.guard import IntakeNote, Rejected
from spherevlad_ros.core.types import Scan
from spherevlad_ros.errors import PointCloudError

# sensor_msgs/PointField datatypes.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPES: dict[int, np.dtype] = {
    INT8: np.dtype(np.int8),
    UINT8: np.dtype(np.uint8),
    INT16: np.dtype(np.int16),
    UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32),
    UINT32: np.dtype(np.uint32),
    FLOAT32: np.dtype(np.float32),
    FLOAT64: np.dtype(np.float64),
}
DTYPE_TO_DATATYPE: dict[str, int] = {dt.kind + str(dt.itemsize): code for code, dt in DATATYPES.items()}

# Per-point time fields in order of preference: Velodyne / Nebula / Ouster / Livox / Hesai / Robosense drivers.
TIME_FIELDS = ("time", "t", "timestamp", "time_stamp", "offset_time", "ts")
INTENSITY_FIELDS = ("intensity", "reflectance", "reflectivity", "i")
# Per-point times further than this from the header stamp are not believed (a 10 Hz sweep spans 0.1 s).
MAX_TIME_SPAN_S = 10.0
FLAVOURS = ("rclpy", "rosbags")


@dataclass
class CloudArrays:
    """The points of one PointCloud2 message after removal of non-finite points.

    `times` are float64 seconds relative to the header stamp (None when the cloud has no usable time field);
    `fields` maps every raw field name to its values at the kept points (a lazy, read-only mapping: views into
    the message buffer where the layout allows, otherwise selected on first access);
    `warnings` says why per-point times were re-referenced or dropped.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    times: np.ndarray | None
    time_field: str | None
    fields: Mapping[str, np.ndarray]
    stamp: float = 0.0
    frame_id: str = ""
    num_removed: int = 0
    warnings: list[str] = field(default_factory=list)


def stamp_to_sec(header_stamp: Any) -> float:
    """builtin_interfaces/Time (any flavour, `sec` + `nanosec`) -> float64 seconds."""
    return float(header_stamp.sec) + float(header_stamp.nanosec) * 1e-9


def _split_stamp(t: float) -> tuple[int, int]:
    if not math.isfinite(t):
        raise PointCloudError(f"stamp {t} is not finite")
    sec = math.floor(t)
    nanosec = round((t - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), int(nanosec)


def sec_to_stamp(t: float, flavour: str = "rclpy") -> Any:
    """float64 seconds -> builtin_interfaces/Time message of the given flavour ("rclpy" or "rosbags")."""
    sec, nanosec = _split_stamp(t)
    if _check_flavour(flavour) == "rclpy":
        from builtin_interfaces.msg import Time

        return Time(sec=sec, nanosec=nanosec)
    return _rosbags_types()["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


# ---------------------------------------------------------------------------------------------------------------
# Reading: pointcloud2.read_points, with the checks it leaves out done first


def _check_fields(fields: Any, point_step: int) -> None:
    """What dtype_from_fields leaves to a KeyError or numpy's itemsize error: each field fits a known layout."""
    names = []
    for i, f in enumerate(fields):
        name = str(f.name) or f"unnamed_field_{i}"
        datatype, offset, count = int(f.datatype), int(f.offset), int(f.count)
        if datatype not in DATATYPES:
            raise PointCloudError(f"field '{name}' has unknown datatype {datatype} (PointField knows 1..8)")
        if count < 1:
            raise PointCloudError(f"field '{name}' has count {count}; it must be at least 1")
        if offset < 0:
            raise PointCloudError(f"field '{name}' has negative offset {offset}")
        end = offset + DATATYPES[datatype].itemsize * count
        if end > point_step:
            raise PointCloudError(f"point_step {point_step} is smaller than the fields: '{name}' ends at byte {end}")
        names.append(name)
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise PointCloudError(f"cloud has no '{axis}' field (fields: {names})")


def _read_points(msg: Any) -> np.ndarray:
    """All points of the message as a flat structured array (native byte order), after layout checks.

    A view of the message buffer for little-endian clouds without row padding; fields with count > 1 come as
    `name_0, name_1, ...` (sensor_msgs_py's convention).
    """
    height, width, point_step = int(msg.height), int(msg.width), int(msg.point_step)
    if height < 0 or width < 0:
        raise PointCloudError(f"negative cloud size {height}x{width}")
    if height * width == 0:
        raise PointCloudError(f"cloud has zero points (height={height}, width={width})")
    if point_step <= 0:
        raise PointCloudError(f"point_step {point_step} is not positive")
    _check_fields(msg.fields, point_step)
    try:
        return pointcloud2.read_points(msg)
    except ValueError as exc:  # row_step, data length, duplicate names
        raise PointCloudError(str(exc)) from exc


def _xyz(points: np.ndarray) -> np.ndarray:
    """Contiguous float32 (N, 3) from the flat structured points; one strided copy when x,y,z are packed floats."""
    dt = points.dtype
    (tx, ox), (ty, oy), (tz, oz) = (dt.fields[a][:2] for a in ("x", "y", "z"))
    n = points.size
    if tx == ty == tz and tx.kind == "f" and oy == ox + tx.itemsize and oz == oy + tx.itemsize:
        raw = points.view(np.uint8)
        if tx == np.float32:
            # Copying 12-byte void records is ~2x faster than a strided float copy for unaligned point_steps.
            triples = np.ndarray(shape=(n,), dtype="V12", buffer=raw, offset=ox, strides=points.strides)
            return np.ascontiguousarray(triples).view(np.float32).reshape(n, 3)
        view = np.ndarray(shape=(n, 3), dtype=tx, buffer=raw, offset=ox, strides=(*points.strides, tx.itemsize))
        with np.errstate(over="ignore"):
            return np.ascontiguousarray(view, dtype=np.float32)
    out = np.empty((n, 3), dtype=np.float32)
    with np.errstate(over="ignore"):  # float64 beyond float32 range becomes inf and is removed as non-finite
        for k, axis in enumerate(("x", "y", "z")):
            out[:, k] = points[axis]
    return out


class CloudFields(Mapping[str, np.ndarray]):
    """Raw fields of the kept points, each selected on first access.

    Lazy because copying whole records of a cloud with NaN points costs more than the rest of read_cloud
    (and churns the allocator); most callers need only x/y/z, intensity and time.
    """

    def __init__(self, points: np.ndarray, keep: np.ndarray | None) -> None:
        self._points, self._keep = points, keep
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._cache:
            if name not in self._points.dtype.names:
                raise KeyError(name)
            a = self._points[name]
            self._cache[name] = a if self._keep is None else a[self._keep]
        return self._cache[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._points.dtype.names)

    def __len__(self) -> int:
        return len(self._points.dtype.names)

    def __repr__(self) -> str:
        return f"CloudFields({list(self)})"


def _normalise_times(t: np.ndarray, kind: str, stamp: float, warnings: list[str], name: str) -> np.ndarray | None:
    """Per-point times -> float64 seconds relative to the header stamp.

    `t` is the field's values as a float64 array of our own (changed in place), `kind` its numpy kind.
    Integer fields are nanoseconds (Ouster `t`, Nebula `time_stamp`, Livox `offset_time`); float fields are
    seconds (Velodyne `time`, Hesai / Livox `timestamp`), or ns / us / ms when their magnitude says they are
    absolute in those units. Absolute times are made relative to the header stamp.
    """
    lo, hi = float(t.min()), float(t.max())
    if not (math.isfinite(lo) and math.isfinite(hi)):
        warnings.append(f"per-point times in '{name}' are not all finite; times dropped")
        return None
    if kind in "iu":
        scale = 1e-9
    else:
        mag = max(abs(lo), abs(hi))
        # An absolute epoch time (~1.7e9 s) written in ns, us or ms.
        scale = 1e-9 if mag > 1e17 else 1e-6 if mag > 1e14 else 1e-3 if mag > 1e11 else 1.0
    if scale != 1.0:
        t *= scale
        lo, hi = lo * scale, hi * scale
    if hi - lo > MAX_TIME_SPAN_S:
        warnings.append(f"per-point times in '{name}' span {hi - lo:.3g} s > {MAX_TIME_SPAN_S} s; times dropped")
        return None
    if max(abs(lo), abs(hi)) > MAX_TIME_SPAN_S:  # absolute times
        if abs(lo - stamp) <= MAX_TIME_SPAN_S and abs(hi - stamp) <= MAX_TIME_SPAN_S:
            t -= stamp
        else:
            warnings.append(
                f"absolute per-point times in '{name}' ({lo:.6f}..{hi:.6f} s) do not match the header stamp "
                f"{stamp:.6f}; made relative to the earliest point"
            )
            t -= lo
    return t


def _first_field(dtype: np.dtype, candidates: tuple[str, ...]) -> str | None:
    """The first of `candidates` the cloud has."""
    return next((c for c in candidates if c in dtype.names), None)


def _finite_rows(xyz: np.ndarray) -> np.ndarray:
    """Rows of (N, 3) float32 with all three coordinates finite.

    Row-wise reductions over 3 columns are slow in numpy; a NaN/Inf makes the row sum non-finite, and the few
    rows whose sum is non-finite are checked exactly (the sum of huge finite values can overflow).
    """
    with np.errstate(over="ignore", invalid="ignore"):
        total = xyz[:, 0] + xyz[:, 1]
        total += xyz[:, 2]
    keep = np.isfinite(total)
    suspects = np.flatnonzero(~keep)
    keep[suspects[np.isfinite(xyz[suspects]).all(axis=1)]] = True
    return keep


def read_cloud(msg: Any, *, remove_nonfinite: bool = True) -> CloudArrays:
    """Read an rclpy or rosbags sensor_msgs/PointCloud2 into arrays; raises PointCloudError on a bad message.

    Organized clouds are flattened row-major. With `remove_nonfinite`, points whose x, y or z is NaN/Inf are
    dropped from every array (times stay aligned); a cloud with no finite point is an error.
    """
    points = _read_points(msg)
    stamp = stamp_to_sec(msg.header.stamp)
    xyz = _xyz(points)
    intensity_name = _first_field(points.dtype, INTENSITY_FIELDS)
    time_field = _first_field(points.dtype, TIME_FIELDS)
    keep: np.ndarray | None = None
    kept = points.size
    if remove_nonfinite and not np.isfinite(xyz).all():
        keep = _finite_rows(xyz)
        kept = int(np.count_nonzero(keep))
        if kept == 0:
            raise PointCloudError(f"cloud has no finite point (all {xyz.shape[0]} have NaN/Inf in x, y or z)")
    if keep is not None:
        # Boolean indexing of 12-byte void rows is several times faster than np.compress or float indexing.
        xyz = xyz.view("V12").reshape(-1)[keep].view(np.float32).reshape(kept, 3)

    def column(name: str | None, dtype: type) -> np.ndarray | None:
        """The kept values of a field, as a new array of our own."""
        if name is None:
            return None
        if keep is None:
            return points[name].astype(dtype)
        return points[name][keep].astype(dtype, copy=False)

    intensity = column(intensity_name, np.float32)
    times = column(time_field, np.float64)
    fields = CloudFields(points, keep)
    warnings: list[str] = []
    if times is not None:
        times = _normalise_times(times, points.dtype[time_field].kind, stamp, warnings, time_field)
    return CloudArrays(
        xyz=xyz,
        intensity=intensity,
        times=times,
        time_field=time_field if times is not None else None,
        fields=fields,
        stamp=stamp,
        frame_id=str(msg.header.frame_id),
        num_removed=points.size - kept,
        warnings=warnings,
    )


def read_structured(msg: Any) -> np.ndarray:
    """All fields of a PointCloud2 as a structured array of shape (height, width), native byte order (a copy).

    Fields with count > 1 come as `name_0, name_1, ...`, as pointcloud2.read_points gives them.
    """
    return _read_points(msg).reshape(int(msg.height), int(msg.width)).copy()


# ---------------------------------------------------------------------------------------------------------------
# Building


def _check_flavour(flavour: str) -> str:
    if flavour not in FLAVOURS:
        raise ValueError(f"flavour must be one of {FLAVOURS}, not {flavour!r}")
    return flavour


@lru_cache(maxsize=1)
def _rosbags_types() -> dict[str, Any]:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY).types


def _is_bigendian(dtype: np.dtype) -> bool:
    """Whether a structured dtype's fields are big-endian; fields_from_dtype drops byte order and raises a bare
    KeyError on a dtype PointField cannot hold, so both are checked here."""
    if dtype.names is None:
        raise PointCloudError("points must be a structured array")
    orders = set()
    for name in dtype.names:
        sub = dtype.fields[name][0]
        base = sub.subdtype[0] if sub.subdtype else sub
        if base.kind + str(base.itemsize) not in DTYPE_TO_DATATYPE:
            raise PointCloudError(f"field '{name}' has dtype {base}, which PointField cannot represent")
        if base.itemsize > 1:
            orders.add(">" if base.byteorder == ">" or (base.byteorder == "=" and sys.byteorder == "big") else "<")
    if len(orders) > 1:
        raise PointCloudError("fields mix byte orders")
    return orders == {">"}


def build_message(
    flavour: str,
    *,
    stamp: float,
    frame_id: str,
    height: int,
    width: int,
    fields: list[tuple[str, int, int, int]],
    is_bigendian: bool,
    point_step: int,
    row_step: int,
    data: bytes | np.ndarray,
    is_dense: bool,
) -> Any:
    """A PointCloud2 message of the given flavour from its raw parts (no checks: tests use it for bad input)."""
    stamp_msg = sec_to_stamp(stamp, flavour)
    if flavour == "rclpy":
        from sensor_msgs.msg import PointCloud2, PointField
        from std_msgs.msg import Header

        header = Header(stamp=stamp_msg, frame_id=frame_id)
        pfs = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields]
        raw = array.array("B")  # the type rclpy stores uint8[] in; one copy of the bytes
        raw.frombytes(data if isinstance(data, bytes) else memoryview(np.ascontiguousarray(data)).cast("B"))
    else:
        types = _rosbags_types()
        header = types["std_msgs/msg/Header"](stamp=stamp_msg, frame_id=frame_id)
        pf = types["sensor_msgs/msg/PointField"]
        pfs = [pf(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields]
        # A copy, so that the message never aliases the caller's array.
        raw = np.frombuffer(data, dtype=np.uint8).copy() if isinstance(data, bytes) else np.array(data).view(np.uint8)
        raw = raw.reshape(-1)
        PointCloud2 = types["sensor_msgs/msg/PointCloud2"]
    return PointCloud2(
        header=header,
        height=height,
        width=width,
        fields=pfs,
        is_bigendian=is_bigendian,
        point_step=point_step,
        row_step=row_step,
        data=raw,
        is_dense=is_dense,
    )


def make_cloud_structured(
    points: np.ndarray,
    *,
    stamp: float = 0.0,
    frame_id: str = "lidar",
    flavour: str = "rclpy",
    row_padding: int = 0,
) -> Any:
    """PointCloud2 carrying every field of a structured array, byte for byte.

    `points` is (N,) or organized (H, W); its dtype gives offsets, point_step (itemsize, so padding between
    points is kept) and byte order (all '>' fields make a big-endian cloud). `row_padding` bytes end each row.
    """
    if points.ndim not in (1, 2) or points.size == 0:
        raise PointCloudError(f"points must be a non-empty (N,) or (H, W) structured array, got shape {points.shape}")
    bigendian = _is_bigendian(points.dtype)
    fields = pointcloud2.fields_from_dtype(points.dtype)
    point_step = points.dtype.itemsize
    # The bytes as they are, labelled in pointcloud2's native-order layout (the message's flag gives the order).
    packed_dtype = pointcloud2.dtype_from_fields(fields, point_step=point_step)
    cloud = pointcloud2.create_cloud(None, fields, np.ascontiguousarray(points).view(packed_dtype), step=point_step)
    height, width = cloud.height, cloud.width
    data: bytes | np.ndarray = cloud.data
    if row_padding:  # create_cloud packs rows
        padded = np.zeros((height, cloud.row_step + row_padding), dtype=np.uint8)
        padded[:, : cloud.row_step] = np.frombuffer(data, dtype=np.uint8).reshape(height, cloud.row_step)
        data = padded
    rows = points.reshape(1, -1) if points.ndim == 1 else points
    dense = all(
        np.isfinite(rows[a]).all() for a in ("x", "y", "z") if a in points.dtype.names and rows[a].dtype.kind == "f"
    )
    return build_message(
        flavour,
        stamp=stamp,
        frame_id=frame_id,
        height=height,
        width=width,
        fields=[(f.name, f.offset, f.datatype, f.count) for f in cloud.fields],
        is_bigendian=bigendian,
        point_step=point_step,
        row_step=cloud.row_step + row_padding,
        data=data,
        is_dense=bool(dense),
    )


def make_cloud(
    xyz: np.ndarray,
    *,
    intensity: np.ndarray | None = None,
    times: np.ndarray | None = None,
    stamp: float = 0.0,
    frame_id: str = "lidar",
    flavour: str = "rclpy",
    time_field: str = "time",
) -> Any:
    """PointCloud2 from (N, 3) or organized (H, W, 3) points, optional intensity and per-point times.

    `times` are seconds relative to `stamp`, written in the convention of `time_field`: "time" float32 relative
    seconds (Velodyne), "t" uint32 nanoseconds (Ouster), "timestamp" float64 absolute seconds (Hesai).
    """
    xyz = np.asarray(xyz)
    if xyz.ndim not in (2, 3) or xyz.shape[-1] != 3:
        raise PointCloudError(f"xyz must be (N, 3) or (H, W, 3), got shape {xyz.shape}")
    shape = xyz.shape[:-1]
    layout: list[tuple[str, Any]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if intensity is not None:
        layout.append(("intensity", "<f4"))
    if times is not None:
        conventions = {"time": "<f4", "t": "<u4", "timestamp": "<f8"}
        if time_field not in conventions:
            raise ValueError(f"time_field must be one of {sorted(conventions)}, not {time_field!r}")
        layout.append((time_field, conventions[time_field]))
    points = np.empty(shape, dtype=np.dtype(layout))
    points["x"], points["y"], points["z"] = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    for name, values in (("intensity", intensity), (time_field, times)):
        if values is None:
            continue
        values = np.asarray(values)
        if values.shape != shape:
            raise PointCloudError(f"{name} has shape {values.shape}, points have {shape}")
        if name == "t":
            if (values < 0).any():
                raise PointCloudError("times must be >= 0 for the Ouster 't' (uint32 ns) convention")
            values = np.rint(np.asarray(values, dtype=np.float64) * 1e9)
        elif name == "timestamp":
            values = np.asarray(values, dtype=np.float64) + stamp
        points[name] = values
    return make_cloud_structured(points, stamp=stamp, frame_id=frame_id, flavour=flavour)


def cloud_header(msg: Any) -> tuple[float, str]:
    """(stamp in seconds, frame_id) of a PointCloud2; raises Rejected("bad_cloud") when the header is unusable."""
    try:
        nanosec = int(msg.header.stamp.nanosec)
        if not 0 <= nanosec < 1_000_000_000:
            raise Rejected("bad_stamp", f"header stamp nanosec {nanosec} is outside 0 .. 999999999")
        return stamp_to_sec(msg.header.stamp), str(msg.header.frame_id)
    except (AttributeError, TypeError, ValueError, OverflowError) as exc:
        raise Rejected("bad_cloud", f"unusable header: {type(exc).__name__}: {exc}") from exc


def message_to_scan(msg: Any) -> tuple[Scan, list[IntakeNote]]:
    """A PointCloud2 as a pipeline Scan (non-finite points removed), with notes on what was changed.

    Raises Rejected("bad_cloud" | "empty_cloud", ...) for clouds that cannot be used.
    """
    try:
        cloud = read_cloud(msg, remove_nonfinite=True)
    except PointCloudError as exc:
        kind = "empty_cloud" if "zero points" in str(exc) or "no finite point" in str(exc) else "bad_cloud"
        raise Rejected(kind, f"unusable PointCloud2: {exc}") from exc
    except (AttributeError, TypeError, ValueError, OverflowError, MemoryError) as exc:
        raise Rejected("bad_cloud", f"unusable PointCloud2: {type(exc).__name__}: {exc}") from exc
    notes = [IntakeNote("point_times", text) for text in cloud.warnings]
    if cloud.num_removed:
        notes.insert(0, IntakeNote("nonfinite_points", f"{cloud.num_removed} points with NaN/Inf coordinates removed"))
    xyz = np.ascontiguousarray(cloud.xyz, dtype=np.float32)
    return Scan(stamp=cloud.stamp, points=xyz, times=cloud.times, frame_id=cloud.frame_id), notes
