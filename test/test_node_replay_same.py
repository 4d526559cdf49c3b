"""The same bag through the node (over rclpy) and through the offline replay: the same submaps and closures.

The bag holds a simulated drive that revisits its start, plus what the input guard must handle: the same
cloud twice (repeated stamp), a cloud 3 s in the past, a cloud from another frame_id and a 2-million-point
cloud. Both paths construct the same `ScanRunner` and `InputGuard`, so they must agree exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from test_node_support import FAST_PIPELINE, ros_harness, sim_drive

from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.io.pointcloud import make_cloud
from spherevlad_ros.replay import replay

pytestmark = [pytest.mark.ros, pytest.mark.slow]

HAZARDS = {"stamp_repeated", "stamp_backwards", "frame_id_changed", "cloud_decimated"}


def _clouds(drive) -> list[dict]:
    """Keyword arguments of make_cloud for every message of the bag, in bag order."""
    out = []
    frames = drive.frames
    for i, f in enumerate(frames):
        cloud = {"xyz": f.points[:, :3], "intensity": f.points[:, 3], "times": f.times, "stamp": f.stamp}
        if i == 20:  # a 2-million-point cloud: the same sweep, densified with 1 cm jitter
            rng = np.random.default_rng(0)
            xyz = np.resize(f.points[:, :3], (2_000_000, 3)) + rng.normal(scale=0.01, size=(2_000_000, 3))
            cloud.update(xyz=xyz.astype(np.float32), intensity=np.resize(f.points[:, 3], 2_000_000))
            cloud["times"] = np.resize(f.times, 2_000_000)
        out.append({**cloud, "frame_id": "lidar"})
        if i == 5:
            out.append(dict(out[-1]))  # the same cloud again
        if i == 10:
            out.append({**out[-1], "stamp": f.stamp - 3.0})
        if i == 15:
            out.append({**out[-1], "stamp": 0.5 * (f.stamp + frames[i + 1].stamp), "frame_id": "other_lidar"})
    return out


def _write_bag(path, clouds: list[dict]) -> None:
    typestore = get_typestore(Stores.ROS2_JAZZY)
    kind = "sensor_msgs/msg/PointCloud2"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/points", kind, typestore=typestore)
        for n, cloud in enumerate(clouds):
            msg = make_cloud(flavour="rosbags", **cloud)
            writer.write(conn, 1_000_000_000 + n * 100_000_000, typestore.serialize_cdr(msg, kind))


def test_node_and_replay_agree_on_the_same_bag(tmp_path):
    clouds = _clouds(sim_drive())
    bag = tmp_path / "bag"
    _write_bag(bag, clouds)
    pipeline_params = {k: v for k, v in FAST_PIPELINE.items() if not k.startswith("input.")}
    config = PipelineConfig.from_dict(pipeline_params)
    offline = replay(bag, "/points", config, progress=False, plot=False)
    assert config == PipelineConfig.from_dict(pipeline_params), "the replay must not change the caller's config"

    with ros_harness(FAST_PIPELINE) as h:
        for cloud in clouds:
            h.publish(make_cloud(**cloud))
        assert h.idle(timeout=300.0)
        h.node.pipeline.flush()
        assert h.node.pipeline.wait_idle(120.0)
        live_submaps = h.node.pipeline.submap_poses()
        live = h.node.pipeline.candidates()
        counts = h.node.warnings.counts()

    assert HAZARDS <= set(counts), counts
    assert (
        {k: counts[k] for k in HAZARDS}
        == {k: offline.stats[f"input.{k}"] for k in HAZARDS}
        == dict.fromkeys(HAZARDS, 1)
    )
    assert [(i, s) for i, s, _ in live_submaps] == [(i, s) for i, s, _, _ in offline.submaps]
    for (_, _, live_pose), (_, _, pose, _) in zip(live_submaps, offline.submaps, strict=True):
        assert np.allclose(live_pose, pose, atol=1e-6)
    assert offline.candidates, "the drive revisits its start: the replay must find closures"
    assert [(c.query_id, c.match_id) for c in live] == [(c.query_id, c.match_id) for c in offline.candidates]
    for a, b in zip(live, offline.candidates, strict=True):
        assert np.allclose(a.relative_pose, b.relative_pose, atol=1e-6)
