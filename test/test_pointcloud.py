"""PointCloud2 <-> numpy: driver layouts, organized / padded / big-endian clouds, bad input, real-scan round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spherevlad_ros.errors import PointCloudError
from spherevlad_ros.io.pointcloud import (
    DATATYPES,
    FLOAT32,
    build_message,
    make_cloud,
    make_cloud_structured,
    read_cloud,
    read_structured,
    sec_to_stamp,
    stamp_to_sec,
)
from spherevlad_ros.io.scan_io import read_kitti_bin, read_pcd_structured

FLAVOURS = ("rclpy", "rosbags")
STAMP = 1_700_000_000.25
RNG = np.random.default_rng(7)


def layout(spec: list[tuple[str, str, int]], itemsize: int) -> np.dtype:
    names, formats, offsets = zip(*spec, strict=True)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})


# Layouts published by the common ROS 2 drivers (names, types, offsets, point_step).
VELODYNE = layout(
    [
        ("x", "<f4", 0),
        ("y", "<f4", 4),
        ("z", "<f4", 8),
        ("intensity", "<f4", 12),
        ("ring", "<u2", 16),
        ("time", "<f4", 18),
    ],
    22,
)
OUSTER = layout(
    [
        ("x", "<f4", 0),
        ("y", "<f4", 4),
        ("z", "<f4", 8),
        ("intensity", "<f4", 16),
        ("t", "<u4", 20),
        ("reflectivity", "<u2", 24),
        ("ring", "<u2", 26),
        ("ambient", "<u2", 28),
        ("range", "<u4", 32),
    ],
    48,
)
LIVOX = layout(
    [
        ("x", "<f4", 0),
        ("y", "<f4", 4),
        ("z", "<f4", 8),
        ("intensity", "<f4", 12),
        ("tag", "u1", 16),
        ("line", "u1", 17),
        ("timestamp", "<f8", 18),
    ],
    26,
)
HESAI = layout(
    [
        ("x", "<f4", 0),
        ("y", "<f4", 4),
        ("z", "<f4", 8),
        ("intensity", "<f4", 12),
        ("timestamp", "<f8", 16),
        ("ring", "<u2", 24),
    ],
    32,
)
NEBULA = layout(
    [
        ("x", "<f4", 0),
        ("y", "<f4", 4),
        ("z", "<f4", 8),
        ("intensity", "u1", 12),
        ("channel", "<u2", 14),
        ("time_stamp", "<u4", 16),
    ],
    20,
)
XYZ_ONLY = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)], 16)


def sweep(dtype: np.dtype, n: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """Random points of `dtype` and their times (seconds after STAMP, one 10 Hz sweep)."""
    points = np.zeros(n, dtype=dtype)
    for name in dtype.names:
        kind = dtype[name].kind
        points[name] = RNG.normal(0, 20, n) if kind == "f" else RNG.integers(0, 200, n)
    return points, np.sort(RNG.uniform(0.0, 0.1, n))


def same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal shape, dtype value and bits (NaN-safe); structured arrays field by field (padding bytes ignored)."""
    if a.dtype.names is not None or b.dtype.names is not None:
        return a.dtype.names == b.dtype.names and all(same(a[n], b[n]) for n in a.dtype.names)
    a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    return a.shape == b.shape and a.dtype.newbyteorder("=") == b.dtype.newbyteorder("=") and a.tobytes() == b.tobytes()


def native(a: np.ndarray) -> np.ndarray:
    return a.astype(a.dtype.newbyteorder("="))


# ---------------------------------------------------------------------------------------------------------------
# make_cloud / read_cloud


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("time_field", ["time", "t", "timestamp"])
def test_make_read_round_trip(flavour: str, time_field: str) -> None:
    xyz = RNG.normal(0, 30, (1000, 3)).astype(np.float32)
    intensity = RNG.random(1000).astype(np.float32)
    times = np.sort(RNG.uniform(0, 0.1, 1000))
    msg = make_cloud(xyz, intensity=intensity, times=times, stamp=STAMP, flavour=flavour, time_field=time_field)
    assert msg.header.frame_id == "lidar" and stamp_to_sec(msg.header.stamp) == STAMP
    cloud = read_cloud(msg)
    assert cloud.xyz.dtype == np.float32 and cloud.xyz.flags.c_contiguous
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.intensity, intensity)
    assert cloud.time_field == time_field and cloud.times.dtype == np.float64
    # float32 seconds / integer ns / float64 absolute epoch seconds: each convention's own resolution.
    np.testing.assert_allclose(cloud.times, times, atol={"time": 1e-8, "t": 1e-9, "timestamp": 3e-7}[time_field])
    assert cloud.stamp == STAMP and cloud.num_removed == 0 and not cloud.warnings


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_make_cloud_without_extras_and_organized(flavour: str) -> None:
    xyz = RNG.normal(0, 5, (4, 50, 3)).astype(np.float32)
    msg = make_cloud(xyz, flavour=flavour, frame_id="os_lidar")
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (4, 50, 12, 600)
    cloud = read_cloud(msg)
    np.testing.assert_array_equal(cloud.xyz, xyz.reshape(-1, 3))
    assert cloud.intensity is None and cloud.times is None and cloud.time_field is None
    assert cloud.frame_id == "os_lidar" and set(cloud.fields) == {"x", "y", "z"}


def test_make_cloud_does_not_alias_input() -> None:
    points, _ = sweep(VELODYNE, 10)
    for flavour in FLAVOURS:
        msg = make_cloud_structured(points, flavour=flavour)
        before = read_cloud(msg).xyz.copy()
        points["x"] += 1.0
        np.testing.assert_array_equal(read_cloud(msg).xyz, before)


# ---------------------------------------------------------------------------------------------------------------
# Driver conventions for per-point time


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize(
    ("driver", "dtype", "field", "encode", "atol"),
    [
        ("velodyne", VELODYNE, "time", lambda t: t, 1e-8),  # float32 seconds after the stamp
        ("ouster", OUSTER, "t", lambda t: np.rint(t * 1e9), 1e-9),  # uint32 ns after the stamp
        ("livox_ns", LIVOX, "timestamp", lambda t: (STAMP + t) * 1e9, 1e-6),  # float64 absolute ns
        ("livox_rel", LIVOX, "timestamp", lambda t: t, 1e-12),  # float64 seconds after the stamp
        ("hesai", HESAI, "timestamp", lambda t: STAMP + t, 3e-7),  # float64 absolute seconds
        ("nebula", NEBULA, "time_stamp", lambda t: np.rint(t * 1e9), 1e-9),  # uint32 ns after the stamp
    ],
)
def test_driver_time_conventions(flavour, driver, dtype, field, encode, atol) -> None:
    points, times = sweep(dtype)
    points[field] = encode(times)
    cloud = read_cloud(make_cloud_structured(points, stamp=STAMP, flavour=flavour))
    assert cloud.time_field == field, driver
    np.testing.assert_allclose(cloud.times, times, rtol=0, atol=atol)
    np.testing.assert_array_equal(cloud.intensity, points["intensity"].astype(np.float32))
    for name in dtype.names:
        assert same(cloud.fields[name], points[name]), name
    assert not cloud.warnings


def test_no_time_field() -> None:
    points, _ = sweep(XYZ_ONLY)
    cloud = read_cloud(make_cloud_structured(points))
    assert cloud.times is None and cloud.time_field is None and cloud.intensity is None


def test_absolute_times_off_the_stamp_are_made_relative_with_a_warning() -> None:
    points, times = sweep(HESAI)
    points["timestamp"] = STAMP + 100.0 + times  # driver clock and header stamp disagree
    cloud = read_cloud(make_cloud_structured(points, stamp=STAMP))
    np.testing.assert_allclose(cloud.times, times - times[0], atol=3e-7)
    assert "do not match the header stamp" in cloud.warnings[0]


def test_unbelievable_times_are_dropped_with_a_warning() -> None:
    points, _ = sweep(VELODYNE)
    points["time"][0] = np.nan
    cloud = read_cloud(make_cloud_structured(points, stamp=STAMP))
    assert cloud.times is None and cloud.time_field is None and "not all finite" in cloud.warnings[0]
    points, _ = sweep(HESAI)
    points["timestamp"] = np.linspace(STAMP, STAMP + 60.0, points.size)
    cloud = read_cloud(make_cloud_structured(points, stamp=STAMP))
    assert cloud.times is None and "> 10.0 s; times dropped" in cloud.warnings[0]


# ---------------------------------------------------------------------------------------------------------------
# Layout: NaN/Inf, organized, padded, big-endian, zero copy


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_nonfinite_points_are_removed_keeping_times_aligned(flavour: str) -> None:
    points, times = sweep(VELODYNE, 1000)
    points["time"] = times
    points["x"][::7] = np.nan
    points["z"][3::11] = np.inf
    points["y"][5::13] = -np.inf
    points["x"][1], points["y"][1], points["z"][1] = 3e38, 3e38, -3e38  # finite, though their sum overflows
    points["x"][2], points["y"][2], points["z"][2] = np.inf, -np.inf, 0.0  # non-finite, though inf - inf is NaN
    bad = ~(np.isfinite(points["x"]) & np.isfinite(points["y"]) & np.isfinite(points["z"]))
    cloud = read_cloud(make_cloud_structured(points, stamp=STAMP, flavour=flavour))
    good = points[~bad]
    assert cloud.num_removed == bad.sum() and cloud.xyz.shape == (good.size, 3)
    np.testing.assert_array_equal(cloud.xyz, np.stack([good["x"], good["y"], good["z"]], 1))
    np.testing.assert_allclose(cloud.times, times[~bad], atol=1e-8)
    np.testing.assert_array_equal(cloud.fields["ring"], good["ring"])
    raw = read_cloud(make_cloud_structured(points, flavour=flavour), remove_nonfinite=False)
    assert raw.xyz.shape == (1000, 3) and np.isnan(raw.xyz[0, 0]) and raw.num_removed == 0


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("bigendian", [False, True])
@pytest.mark.parametrize("row_padding", [0, 6])
def test_organized_padded_bigendian(flavour: str, bigendian: bool, row_padding: int) -> None:
    dtype = OUSTER.newbyteorder(">") if bigendian else OUSTER
    grid, times = sweep(dtype, 64 * 32)
    grid["t"] = np.rint(times * 1e9)
    grid = grid.reshape(64, 32)
    grid["x"][5, 7] = np.nan
    msg = make_cloud_structured(grid, stamp=STAMP, flavour=flavour, row_padding=row_padding)
    assert (msg.height, msg.width, bool(msg.is_bigendian)) == (64, 32, bigendian)
    assert msg.row_step == 32 * 48 + row_padding
    flat = grid.reshape(-1)
    keep = np.isfinite(flat["x"])
    cloud = read_cloud(msg)
    np.testing.assert_array_equal(cloud.xyz, np.stack([flat[a][keep] for a in "xyz"], 1).astype(np.float32))
    np.testing.assert_allclose(cloud.times, times[keep], atol=1e-9)
    for name in dtype.names:
        assert cloud.fields[name].dtype.isnative
        np.testing.assert_array_equal(cloud.fields[name], flat[name][keep])
    assert same(read_structured(msg), native(grid))


def test_reads_are_zero_copy_where_the_layout_allows() -> None:
    points, times = sweep(VELODYNE)
    points["time"] = times
    for flavour in FLAVOURS:
        msg = make_cloud_structured(points, flavour=flavour)
        buf = np.frombuffer(msg.data, dtype=np.uint8)
        cloud = read_cloud(msg)
        assert all(np.shares_memory(a, buf) for a in cloud.fields.values())
        assert not np.shares_memory(cloud.xyz, buf)


def test_count_greater_than_one_and_unnamed_fields() -> None:
    dtype = np.dtype(
        {
            "names": ["x", "y", "z", "normal"],
            "formats": ["<f4", "<f4", "<f4", ("<f4", (3,))],
            "offsets": [0, 4, 8, 16],
            "itemsize": 32,
        }
    )
    points = np.zeros(20, dtype=dtype)
    points["x"] = np.arange(20)
    points["normal"] = RNG.random((20, 3))
    msg = make_cloud_structured(points)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields][-1] == ("normal", 16, FLOAT32, 3)
    cloud = read_cloud(msg)
    # pointcloud2.read_points splits a field with count > 1 into name_0, name_1, ... (sensor_msgs_py's convention)
    for k in range(3):
        np.testing.assert_array_equal(cloud.fields[f"normal_{k}"], points["normal"][:, k])
    msg.fields[3].name = ""
    assert "unnamed_field_3_0" in read_cloud(msg).fields


def test_stamp_conversion() -> None:
    for flavour in FLAVOURS:
        for t in (0.0, 1.5, STAMP, 1_700_000_000.999999999, -0.25):
            stamp = sec_to_stamp(t, flavour)
            assert 0 <= stamp.nanosec < 1_000_000_000
            assert math.isclose(stamp_to_sec(stamp), t, abs_tol=2.5e-7)  # float64 resolution at 1.7e9 s
        assert (sec_to_stamp(STAMP, flavour).sec, sec_to_stamp(STAMP, flavour).nanosec) == (1_700_000_000, 250_000_000)
        assert (sec_to_stamp(-0.25, flavour).sec, sec_to_stamp(-0.25, flavour).nanosec) == (-1, 750_000_000)
        assert (sec_to_stamp(2.0000000004, flavour).sec, sec_to_stamp(2.0000000004, flavour).nanosec) == (2, 0)
        assert (sec_to_stamp(2.9999999996, flavour).sec, sec_to_stamp(2.9999999996, flavour).nanosec) == (3, 0)
    with pytest.raises(ValueError, match="flavour"):
        sec_to_stamp(1.0, "ros1")


# ---------------------------------------------------------------------------------------------------------------
# Random layouts, every byte order, padding and count


@st.composite
def layouts(draw) -> tuple[np.ndarray, int, bool]:
    names = ["x", "y", "z"] + [f"f{i}" for i in range(draw(st.integers(0, 4)))]
    names = draw(st.permutations(names))
    order = ">" if draw(st.booleans()) else "<"
    spec, offset = [], 0
    for name in names:
        base = np.dtype(DATATYPES[draw(st.sampled_from(sorted(DATATYPES)))]).newbyteorder(order)
        count = 1 if name in "xyz" else draw(st.integers(1, 2))
        offset += draw(st.integers(0, 3))
        spec.append((name, base if count == 1 else (base, (count,)), offset))
        offset += base.itemsize * count
    dtype = layout(spec, offset + draw(st.integers(0, 5)))
    shape = (draw(st.integers(1, 3)), draw(st.integers(1, 12)))
    raw = draw(st.binary(min_size=dtype.itemsize * shape[0] * shape[1], max_size=dtype.itemsize * shape[0] * shape[1]))
    return np.frombuffer(raw, dtype=dtype).reshape(shape), draw(st.integers(0, 9)), draw(st.sampled_from(FLAVOURS))


@settings(max_examples=60, deadline=None)
@given(layouts())
def test_random_layouts_match_reference(case: tuple[np.ndarray, int, bool]) -> None:
    grid, row_padding, flavour = case
    msg = make_cloud_structured(grid, flavour=flavour, row_padding=row_padding)
    cloud = read_cloud(msg, remove_nonfinite=False)
    flat = grid.reshape(-1)
    with np.errstate(over="ignore"):  # float64 / int coordinates beyond float32 range become inf, as in read_cloud
        expected = np.stack([flat[a] for a in "xyz"], 1).astype(np.float32)
        # NaN payload bits carry no meaning (a float64 round trip may quiet a signalling NaN).
        assert cloud.xyz.dtype == np.float32 and np.array_equal(cloud.xyz, expected, equal_nan=True)
    for name in grid.dtype.names:
        if grid.dtype[name].shape == ():
            assert same(cloud.fields[name], native(flat[name])), name
        else:  # split into name_0, name_1, ... as sensor_msgs_py does
            for k in range(grid.dtype[name].shape[0]):
                assert same(cloud.fields[f"{name}_{k}"], native(flat[name][:, k])), name
    finite = read_cloud(msg) if np.isfinite(cloud.xyz).all(1).any() else None
    if finite is not None:
        assert same(finite.xyz, cloud.xyz[np.isfinite(cloud.xyz).all(1)])


@settings(max_examples=150, deadline=None)
@given(
    fields=st.lists(
        st.tuples(
            st.sampled_from(["x", "y", "z", "i", ""]), st.integers(-2, 40), st.integers(-1, 10), st.integers(-1, 3)
        ),
        max_size=5,
    ),
    height=st.integers(-1, 3),
    width=st.integers(-1, 5),
    point_step=st.integers(-1, 24),
    row_step=st.integers(-1, 130),
    size=st.integers(0, 300),
    bigendian=st.booleans(),
)
def test_garbage_messages_raise_pointcloud_error_or_read(
    fields, height, width, point_step, row_step, size, bigendian
) -> None:
    """Whatever the header claims, reading gives a PointCloudError or consistent arrays, never another exception."""
    msg = build_message(
        "rosbags",
        stamp=0.0,
        frame_id="f",
        height=max(height, 0),
        width=max(width, 0),
        fields=[(n, max(o, 0), max(d, 0), max(c, 0)) for n, o, d, c in fields],
        is_bigendian=bigendian,
        point_step=max(point_step, 0),
        row_step=max(row_step, 0),
        data=bytes(RNG.integers(0, 256, size, dtype=np.uint8)),
        is_dense=False,
    )
    try:
        cloud = read_cloud(msg)
    except PointCloudError:
        return
    assert cloud.xyz.shape[0] == len(cloud.fields["x"]) > 0 and np.isfinite(cloud.xyz).all()


# ---------------------------------------------------------------------------------------------------------------
# Bad input


def raw_message(**overrides):
    parts = {
        "stamp": 0.0,
        "frame_id": "lidar",
        "height": 1,
        "width": 4,
        "fields": [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)],
        "is_bigendian": False,
        "point_step": 12,
        "row_step": 48,
        "data": bytes(48),
        "is_dense": True,
    }
    parts.update(overrides)
    return build_message(parts.pop("flavour", "rclpy"), **parts)


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"fields": [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1)]}, "no 'z' field"),
        ({"fields": [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("zz", 8, FLOAT32, 1)]}, "no 'z' field"),
        ({"fields": [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, 9, 1)]}, "unknown datatype 9"),
        ({"fields": [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, 0, 1)]}, "unknown datatype 0"),
        ({"fields": [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 0)]}, "count 0"),
        (
            {"fields": [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1), ("y", 8, FLOAT32, 1)]},
            "Duplicate field names",
        ),
        (
            {"point_step": 8, "row_step": 32, "data": bytes(32)},
            "point_step 8 is smaller than the fields: 'z' ends at byte 12",
        ),
        ({"fields": [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, 8, 1)]}, "smaller than the fields"),
        ({"point_step": 0, "row_step": 0, "data": b""}, "point_step 0 is not positive"),
        ({"data": bytes(47)}, "data length \\(47\\) does not match"),
        ({"data": bytes(60)}, "data length \\(60\\) does not match"),
        ({"height": 2}, "data length \\(48\\) does not match row_step \\* height \\(96\\)"),
        ({"row_step": 40, "data": bytes(40)}, "row_step \\(40\\) is smaller than packed row size \\(48\\)"),
        ({"width": 0, "row_step": 0, "data": b""}, "zero points"),
        ({"height": 0, "data": b""}, "zero points"),
        ({"data": np.full(12, np.nan, dtype=np.float32).tobytes()}, "no finite point"),
    ],
)
def test_bad_messages(flavour: str, overrides: dict, message: str) -> None:
    msg = raw_message(flavour=flavour, **overrides)
    with pytest.raises(PointCloudError, match=message):
        read_cloud(msg)


def test_bad_make_cloud_arguments() -> None:
    with pytest.raises(PointCloudError, match="xyz must be"):
        make_cloud(np.zeros((5, 2), np.float32))
    with pytest.raises(PointCloudError, match="intensity has shape"):
        make_cloud(np.zeros((5, 3), np.float32), intensity=np.zeros(4))
    with pytest.raises(PointCloudError, match="'t'"):
        make_cloud(np.zeros((2, 3), np.float32), times=np.array([-0.01, 0.0]), time_field="t")
    with pytest.raises(ValueError, match="time_field"):
        make_cloud(np.zeros((2, 3), np.float32), times=np.zeros(2), time_field="stamp")
    with pytest.raises(ValueError, match="flavour"):
        make_cloud(np.zeros((2, 3), np.float32), flavour="ros1")
    with pytest.raises(PointCloudError, match="structured"):
        make_cloud_structured(np.zeros((5, 3), np.float32))
    with pytest.raises(PointCloudError, match="non-empty"):
        make_cloud_structured(np.zeros(0, dtype=VELODYNE))
    with pytest.raises(PointCloudError, match="cannot represent"):
        make_cloud_structured(np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("n", "<i8")]))
    with pytest.raises(PointCloudError, match="mix byte orders"):
        make_cloud_structured(np.zeros(2, dtype=[("x", "<f4"), ("y", ">f4"), ("z", "<f4")]))


# ---------------------------------------------------------------------------------------------------------------
# Real scans: every sensor PCD and KITTI scans, exact through rclpy and rosbags messages and their serialisations


def serialised_round_trips(msg, flavour: str):
    """The message itself and the message after its flavour's wire serialisation."""
    yield msg
    if flavour == "rclpy":
        from rclpy.serialization import deserialize_message, serialize_message
        from sensor_msgs.msg import PointCloud2

        yield deserialize_message(serialize_message(msg), PointCloud2)
    else:
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_JAZZY)
        name = "sensor_msgs/msg/PointCloud2"
        yield store.deserialize_cdr(store.serialize_cdr(msg, name), name)


def check_exact(points: np.ndarray, flavour: str) -> None:
    finite = np.isfinite(points["x"]) & np.isfinite(points["y"]) & np.isfinite(points["z"])
    xyz = np.stack([points[a][finite] for a in "xyz"], 1).astype(np.float32)
    for msg in serialised_round_trips(make_cloud_structured(points, stamp=STAMP, flavour=flavour), flavour):
        assert same(read_structured(msg).reshape(-1), points)
        cloud = read_cloud(msg)
        assert same(cloud.xyz, xyz) and cloud.stamp == STAMP
        for name in points.dtype.names:
            assert same(cloud.fields[name], points[name][finite]), name
    intensity = points["intensity"][finite] if "intensity" in points.dtype.names else None
    for msg in serialised_round_trips(make_cloud(xyz, intensity=intensity, flavour=flavour), flavour):
        cloud = read_cloud(msg)
        assert same(cloud.xyz, xyz)
        assert intensity is None or same(cloud.intensity, intensity.astype(np.float32))


SENSORS = [
    "hesai_40p",
    "hesai_64",
    "hesai_at128",
    "hesai_ot128",
    "hesai_qt128",
    "hesai_qt64",
    "hesai_xt16",
    "hesai_xt32",
    "hesai_xt32m",
    "velodyne_vlp16",
    "velodyne_vlp32",
    "velodyne_vls128",
]


@pytest.mark.shared
@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("sensor", SENSORS)
def test_sensor_scans_round_trip_exactly(sensors_dir, sensor: str, flavour: str) -> None:
    check_exact(read_pcd_structured(sensors_dir / f"{sensor}.pcd"), flavour)


def test_all_sensor_files_are_covered(sensors_dir) -> None:
    assert sorted(p.stem for p in sensors_dir.glob("*.pcd")) == SENSORS


@pytest.mark.shared
@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("sequence", ["00", "05"])
def test_kitti_scans_round_trip_exactly(kitti_root, sequence: str, flavour: str) -> None:
    for scan in sorted((kitti_root / sequence / "velodyne").glob("*.bin"))[:2]:
        xyzi = read_kitti_bin(scan)
        points = np.zeros(len(xyzi), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
        for k, name in enumerate(points.dtype.names):
            points[name] = xyzi[:, k]
        check_exact(points, flavour)
