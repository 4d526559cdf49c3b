"""Shared helpers of the node tests: an in-process ROS harness and a tiny fake pipeline (no tests here).

The harness runs the node under test and a tester node in their own rclpy Context (own DDS participant, the
domain and loopback-only discovery set by conftest), spun by a multi-threaded executor on a background thread.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from spherevlad_ros.core.types import LoopCandidate  # noqa: E402
from spherevlad_ros.node.place_node import PlaceNode  # noqa: E402


def wait_until(predicate: Callable[[], bool], timeout: float = 20.0, period: float = 0.02) -> bool:
    """Poll `predicate` until it is true or `timeout` seconds passed; returns its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())


class Recorder:
    """Subscribes the tester node to a topic and keeps every message (thread-safe list)."""

    def __init__(self, node: Any, msg_type: Any, topic: str, qos: Any = None):
        self.messages: list[Any] = []
        self._lock = threading.Lock()
        qos = qos or QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.sub = node.create_subscription(msg_type, topic, self._cb, qos)

    def _cb(self, msg: Any) -> None:
        with self._lock:
            self.messages.append(msg)

    def __len__(self) -> int:
        with self._lock:
            return len(self.messages)

    def last(self) -> Any:
        with self._lock:
            return self.messages[-1] if self.messages else None


@dataclass
class Harness:
    context: Any
    node: PlaceNode
    tester: Any
    executor: Any
    publishers: dict[str, Any] = field(default_factory=dict)
    published: int = 0

    def publish(self, msg: Any, topic: str = "/points", reliable: bool = True) -> None:
        """Publish a cloud and count it (idle() waits for every counted cloud to arrive)."""
        self.publisher(topic, reliable).publish(msg)
        self.published += 1

    def publisher(self, topic: str = "/points", reliable: bool = True) -> Any:
        from sensor_msgs.msg import PointCloud2

        key = f"{topic}:{reliable}"
        if key not in self.publishers:
            qos = QoSProfile(
                depth=50, reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
            )
            self.publishers[key] = self.tester.create_publisher(PointCloud2, topic, qos)
            wait_until(lambda: self.publishers[key].get_subscription_count() > 0, 10.0)
        return self.publishers[key]

    def record(self, msg_type: Any, topic: str, latched: bool = False) -> Recorder:
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        if latched:
            qos = QoSProfile(
                depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
            )
        return Recorder(self.tester, msg_type, topic, qos)

    def call(self, service: str, timeout: float = 30.0) -> Any:
        """Call a std_srvs/Trigger service of the node and return the response."""
        from std_srvs.srv import Trigger

        client = self.tester.create_client(Trigger, service)
        assert client.wait_for_service(timeout_sec=10.0), f"service {service} not available"
        future = client.call_async(Trigger.Request())
        assert wait_until(future.done, timeout), f"service {service} did not answer"
        self.tester.destroy_client(client)
        return future.result()

    def idle(self, timeout: float = 30.0) -> bool:
        """Wait until every received cloud went through the pipeline and the encoder is idle."""
        node = self.node

        def done() -> bool:
            stats = node.stats()
            handled = stats["scans_processed"] + stats["rejected"] + stats["intake_dropped"]
            arrived = stats["messages_in"] >= self.published
            return arrived and len(node.runner.queue) == 0 and handled >= stats["messages_in"]

        ok = wait_until(done, timeout)
        with node._lock:
            node.pipeline.wait_idle(timeout)
        return ok


@contextlib.contextmanager
def ros_harness(
    params: dict[str, Any] | None = None,
    pipeline_factory: Callable[..., Any] | None = None,
    namespace: str | None = None,
) -> Iterator[Harness]:
    """A PlaceNode with `params` (dotted names) and a tester node, spinning until the block ends."""
    context = rclpy.Context()
    rclpy.init(context=context)
    node = tester = executor = None
    thread = None
    try:
        overrides = [Parameter(k, value=v) for k, v in (params or {}).items()]
        node = PlaceNode(
            context=context, parameter_overrides=overrides, pipeline_factory=pipeline_factory, namespace=namespace
        )
        tester = rclpy.create_node("tester", context=context)
        executor = MultiThreadedExecutor(num_threads=3, context=context)
        executor.add_node(node)
        executor.add_node(tester)
        thread = threading.Thread(target=executor.spin, daemon=True)
        thread.start()
        yield Harness(context, node, tester, executor)
    finally:
        if node is not None:
            node.close()
        if executor is not None:
            executor.shutdown(timeout_sec=5.0)
        if thread is not None:
            thread.join(timeout=5.0)
        for n in (node, tester):
            if n is not None:
                n.destroy_node()
        rclpy.try_shutdown(context=context)


@contextlib.contextmanager
def process_tester(name: str, proc: subprocess.Popen) -> Iterator[Any]:
    """A tester node spinning in its own context beside a node process; the process is killed if still running."""
    context = rclpy.Context()
    rclpy.init(context=context)
    tester = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(tester)
    threading.Thread(target=executor.spin, daemon=True).start()
    try:
        yield tester
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        executor.shutdown()
        tester.destroy_node()
        rclpy.try_shutdown(context=context)


# --------------------------------------------------------------------------------------------------- fake pipeline


def FakeCandidate(query_id: int, match_id: int, query_stamp: float, match_stamp: float, **kw: Any) -> LoopCandidate:
    """A LoopCandidate with plausible defaults for what the fake pipeline does not compute."""
    values = dict(descriptor_distance=0.1, fitness=0.9, rmse=0.2, yaw=0.0, relative_pose=np.eye(4))
    values.update(covariance=np.eye(6) * 0.01, query_pose=np.eye(4), match_pose=np.eye(4))
    return LoopCandidate(query_id, match_id, query_stamp, match_stamp, **{**values, **kw})


@dataclass
class FakeSubmap:
    id: int
    stamp: float
    pose: np.ndarray


@dataclass
class FakeResult:
    pose: np.ndarray | None
    accepted: bool
    warning: str | None
    new_submap_ids: list[int]
    pose_stamp: float | None = None


class FakePipeline:
    """Stands in for PlaceRecognitionPipeline: one submap per scan, "place" = round(mean x of the points).

    A scan whose place was seen before (in the database) yields a candidate to the earliest submap of that place,
    reported from a worker thread like the real pipeline. Saves/loads its database as JSON.
    """

    def __init__(self, config: Any, on_candidate: Any = None, on_submap: Any = None, logger: Any = None):
        self.config = config
        self.on_candidate = on_candidate
        self.on_submap = on_submap
        self.database: list[tuple[int, float, int]] = []  # (id, stamp, place)
        self.next_id = 0
        self.frames_in = 0
        self.scans: list[Any] = []
        self._threads: list[threading.Thread] = []
        self.closed = False
        self.delay = 0.0

    def process_scan(self, scan: Any) -> FakeResult:
        self.frames_in += 1
        self.scans.append(scan)
        if self.delay:
            time.sleep(self.delay)
        place = round(float(np.mean(scan.points[:, 0])))
        pose = np.eye(4)
        pose[0, 3] = place
        sid = self.next_id
        self.next_id += 1
        match = next((e for e in self.database if e[2] == place), None)
        if not self.config.matching.localisation_only:
            self.database.append((sid, scan.stamp, place))
        if self.on_submap is not None:
            self.on_submap(FakeSubmap(sid, scan.stamp, pose))
        if match is not None and self.on_candidate is not None:
            cand = FakeCandidate(sid, match[0], scan.stamp, match[1], query_pose=pose, match_pose=pose)
            t = threading.Thread(target=self.on_candidate, args=(cand,))
            t.start()
            self._threads.append(t)
        return FakeResult(pose, True, None, [sid])

    def wait_idle(self, timeout: float | None = None) -> bool:
        for t in self._threads:
            t.join(timeout)
        self._threads = [t for t in self._threads if t.is_alive()]
        return not self._threads

    def stats(self) -> dict[str, Any]:
        return {
            "frames_in": self.frames_in,
            "frames_dropped": 0,
            "queue_depth": 0,
            "encode_ms_last": 0.0,
            "database_size": len(self.database),
            "device": "fake",
        }

    def submap_poses(self) -> list[tuple[int, float, np.ndarray]]:
        out = []
        for sid, stamp, place in self.database:
            pose = np.eye(4)
            pose[0, 3] = place
            out.append((sid, stamp, pose))
        return out

    def save_database(self, path: str) -> None:
        Path(path).mkdir(parents=True, exist_ok=True)
        (Path(path) / "fake.json").write_text(json.dumps({"database": self.database, "next_id": self.next_id}))

    def load_database(self, path: str, localisation_only: bool = False) -> None:
        data = json.loads((Path(path) / "fake.json").read_text())
        self.database = [tuple(e) for e in data["database"]]
        self.next_id = data["next_id"]

    def reset(self) -> None:
        self.database = []
        self.next_id = 0

    def close(self) -> None:
        self.wait_idle(5.0)
        self.closed = True


def place_cloud(place: float, stamp: float, n: int = 200, frame_id: str = "lidar", seed: int = 0) -> Any:
    """A PointCloud2 whose FakePipeline "place" is `place` (mean x)."""
    from spherevlad_ros.io.pointcloud import make_cloud

    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    xyz[:, 0] += place - xyz[:, 0].mean()
    return make_cloud(xyz, stamp=stamp, frame_id=frame_id)


# --------------------------------------------------------------------------------------------------- simulated drive

# A short drive that revisits its start in the same direction: small enough for CI (65 VLP-16 clouds of ~20k
# points), long enough for loop closures after the 30 m exclusion.
DRIVE = {"preset": "urban", "sensor": "vlp16", "seed": 0, "length": 150.0, "revisit": "same", "scan_spacing": 2.0}
# Pipeline settings that keep the real pipeline fast in tests: Scan Context, coarse KISS-ICP voxels.
FAST_PIPELINE = {
    "descriptor.backend": "scancontext",
    "odometry.voxel_size": 2.0,
    "odometry.max_threads": 1,
    "matching.exclude_recent_s": 5.0,
    "matching.exclude_recent_m": 30.0,
    "worker.queue_size": 200,
    # Sweeps 2 m apart with 2 m voxels: KISS-ICP drifts tens of metres over this drive, so the closures are
    # right but the odometry gate (a few percent of drift) would drop them all.
    "consistency.odometry_drift": -1.0,
    "input.reliable": True,
    "input.qos_depth": 200,
    "input.queue_size": 200,
}


_DRIVE_CACHE: dict[str, Any] = {}


def sim_drive() -> Any:
    """The simulated drive of DRIVE (made once per test process)."""
    if "drive" not in _DRIVE_CACHE:
        from spherevlad_ros.sim.simulation import simulate_drive

        _DRIVE_CACHE["drive"] = simulate_drive(**DRIVE)
    return _DRIVE_CACHE["drive"]


def frame_cloud(frame: Any, stamp: float | None = None, frame_id: str = "velodyne") -> Any:
    """PointCloud2 of a simulated frame (x, y, z, intensity, Velodyne-style relative `time`)."""
    from spherevlad_ros.io.pointcloud import make_cloud

    return make_cloud(
        frame.points[:, :3],
        intensity=frame.points[:, 3],
        times=frame.times,
        stamp=frame.stamp if stamp is None else stamp,
        frame_id=frame_id,
    )
