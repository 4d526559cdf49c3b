"""Property-based fuzzing of PointCloud2 messages through place_node's real subscription (hypothesis).

Two generators: arbitrary layouts (random fields, offsets, datatypes, counts, point/row steps, endianness,
truncated or oversized data) and well-formed layouts with hostile values (NaN/Inf, 1e30 coordinates, constant,
non-finite, negative, decreasing or huge per-point times in every time-field convention). Every message is
published over DDS to a node running the real pipeline (KISS-ICP included); the property: the node handles each
one (processed or rejected with a counted warning), its processing thread stays alive, and it still produces
odometry for normal clouds afterwards.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")
hypothesis = pytest.importorskip("hypothesis")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from test_node_support import FAST_PIPELINE, frame_cloud, ros_harness, sim_drive, wait_until  # noqa: E402

from spherevlad_ros.io.pointcloud import TIME_FIELDS, make_cloud_structured  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

MAX_EXAMPLES = 150
RAN = {"examples": 0, "processed": 0, "rejected": 0}
NAMES = ["x", "y", "z", "intensity", "time", "t", "timestamp", "ring", "", "x"]


@pytest.fixture(scope="module")
def harness():
    params = dict(FAST_PIPELINE, **{"odometry.min_points": 5, "warnings.period": 60.0})
    with ros_harness(params) as h:
        yield h
    print(f"\nfuzz: {RAN['examples']} generated PointCloud2 messages ran through the node: {RAN}")


@st.composite
def arbitrary_layout(draw):
    """Any PointCloud2 the message type can carry: fields, steps, sizes and data need not agree."""
    fields = draw(
        st.lists(
            st.tuples(
                st.sampled_from(NAMES) | st.text(max_size=4),
                st.integers(0, 72),
                st.integers(0, 12),
                st.integers(0, 4),
            ),
            max_size=7,
        )
    )
    point_step = draw(st.integers(0, 72))
    width, height = draw(st.integers(0, 300)), draw(st.integers(0, 3))
    row_step = draw(st.sampled_from([width * point_step, width * point_step + 3]) | st.integers(0, 30000))
    size = height * row_step
    mode = draw(st.sampled_from(["exact", "truncated", "extra", "empty"]))
    n = {"exact": size, "truncated": max(0, size - draw(st.integers(1, 97))), "extra": size + 13, "empty": 0}[mode]
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return {
        "fields": fields,
        "point_step": point_step,
        "width": width,
        "height": height,
        "row_step": row_step,
        "bigendian": draw(st.booleans()),
        "data": rng.bytes(n),
    }


@st.composite
def hostile_values(draw):
    """Well-formed x, y, z (+ intensity, + a per-point time field) whose values are hostile."""
    n = draw(st.integers(1, 3000))
    order = draw(st.sampled_from(["<", ">"]))
    coord = draw(st.sampled_from(["f4", "f8"]))
    layout = [("x", order + coord), ("y", order + coord), ("z", order + coord), ("intensity", order + "f4")]
    time_name = draw(st.sampled_from([None, *TIME_FIELDS]))
    time_type = draw(st.sampled_from(["f4", "f8", "u4", "i4", "u2"]))
    if time_name is not None:
        layout.append((time_name, order + time_type))
    arr = np.zeros(n, dtype=layout)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = draw(st.sampled_from([1e-3, 1.0, 30.0, 200.0, 1e5, 1e30]))
    xyz = rng.normal(scale=scale, size=(n, 3))
    special = draw(st.sampled_from(["none", "nan_some", "inf_some", "nan_all", "inf_all", "zeros", "one_point"]))
    if special == "nan_some":
        xyz[rng.random(n) < 0.3] = np.nan
    elif special == "inf_some":
        xyz[rng.random(n) < 0.3, 0] = np.inf
    elif special == "nan_all":
        xyz[:] = np.nan
    elif special == "inf_all":
        xyz[:] = -np.inf
    elif special == "zeros":
        xyz[:] = 0.0
    elif special == "one_point":
        xyz[1:] = xyz[0]
    with np.errstate(over="ignore", invalid="ignore"):
        for k, axis in enumerate("xyz"):
            arr[axis] = xyz[:, k]
        arr["intensity"] = rng.random(n)
        if time_name is not None:
            mode = draw(st.sampled_from(["linear", "constant", "zero", "random", "decreasing", "nan", "huge", "neg"]))
            t = {
                "linear": np.linspace(0, 0.1, n),
                "constant": np.full(n, draw(st.floats(0, 1e9, allow_nan=False))),
                "zero": np.zeros(n),
                "random": rng.random(n) * draw(st.sampled_from([1e-6, 0.1, 10.0, 1e12])),
                "decreasing": np.linspace(0.1, 0, n),
                "nan": np.where(rng.random(n) < 0.5, np.nan, 0.05),
                "huge": np.full(n, 1.7e18) + rng.random(n) * 1e8,
                "neg": -rng.random(n),
            }[mode]
            if time_type[0] in "ui":
                t = np.nan_to_num(t, nan=0.0, posinf=0.0, neginf=0.0)
                t = np.clip(
                    t * (1e9 if mode in ("linear", "random", "decreasing") else 1.0), 0, np.iinfo(time_type).max
                )
            arr[time_name] = t
    return arr


def _raw_message(spec, stamp, frame_id):
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    msg = PointCloud2()
    msg.header = Header(stamp=Time(sec=int(stamp), nanosec=int((stamp % 1) * 1e9)), frame_id=frame_id)
    msg.height, msg.width = spec["height"], spec["width"]
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in spec["fields"]]
    msg.is_bigendian = spec["bigendian"]
    msg.point_step, msg.row_step = spec["point_step"], spec["row_step"]
    msg.data = spec["data"]
    msg.is_dense = False
    return msg


def _send_and_check(h, msg):
    node = h.node
    before_processed, before_rejected = node.runner.scans_processed, node.runner.rejected
    h.publish(msg)
    assert h.idle(timeout=60.0), node.stats()
    assert node.runner.is_alive()
    RAN["examples"] += 1
    RAN["processed"] += node.runner.scans_processed - before_processed
    RAN["rejected"] += node.runner.rejected - before_rejected


STAMP = {"t": 1000.0}


def _next_stamp(data) -> float:
    """Mostly increasing stamps (so clouds reach the pipeline), sometimes repeated or backwards."""
    kind = data.draw(st.sampled_from(["next"] * 8 + ["repeat", "back"]))
    if kind == "next":
        STAMP["t"] += 0.1
        return STAMP["t"]
    return STAMP["t"] if kind == "repeat" else STAMP["t"] - 5.0


@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large],
)
@given(data=st.data())
def test_fuzzed_clouds_never_take_the_node_down(harness, data):
    stamp = _next_stamp(data)
    frame_id = data.draw(st.sampled_from(["lidar"] * 9 + ["other_frame"]))
    if data.draw(st.booleans()):
        msg = _raw_message(data.draw(arbitrary_layout()), stamp, frame_id)
    else:
        msg = make_cloud_structured(data.draw(hostile_values()), stamp=stamp, frame_id=frame_id)
    _send_and_check(harness, msg)


def test_after_fuzzing_the_node_still_works(harness):
    """Runs after the fuzz test (same module fixture): counters add up and normal clouds give odometry."""
    h = harness
    stats = h.node.stats()
    assert stats["scans_processed"] + stats["rejected"] + stats["intake_dropped"] == stats["messages_in"]
    assert RAN["examples"] >= 100, RAN
    assert RAN["rejected"] > 0 and RAN["processed"] > 0, RAN
    assert any(k.startswith("warnings.") for k in stats)
    assert h.call("/place_node/reset").success
    odom = h.record(Odometry, "/place_node/odometry")
    for frame in sim_drive().frames[:5]:
        h.publish(frame_cloud(frame, frame_id="lidar"))
    assert h.idle(60.0)
    assert wait_until(lambda: len(odom) == 5, 10.0), h.node.stats()
