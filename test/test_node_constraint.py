"""~/loop_constraint is all a pose-graph backend needs: its typed fields round-trip into a GTSAM between factor."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")

from scipy.spatial.transform import Rotation

from spherevlad_ros.core.types import LoopCandidate
from spherevlad_ros.node.messages import constraint_from_msg, constraint_msg


def _candidate() -> LoopCandidate:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.01, -0.02, 2.9]).as_matrix()
    T[:3, 3] = [1.5, -0.4, 0.05]
    cov = np.diag([0.04, 0.09, 0.01, 1e-4, 1e-4, 4e-4])
    cov[0, 1] = cov[1, 0] = 0.01
    return LoopCandidate(7, 2, 130.5, 95.2, 0.3, 0.9, 0.2, T, cov, 2.9, np.eye(4), np.eye(4))


def test_constraint_round_trips_ids_pose_and_covariance():
    c = _candidate()
    msg = constraint_msg(c, "submap_")
    match, query, T, cov = constraint_from_msg(msg, "submap_")
    assert (match, query) == (2, 7)
    assert np.allclose(T, c.relative_pose) and np.allclose(cov, c.covariance)
    with pytest.raises(ValueError, match="is not key_<id>"):
        constraint_from_msg(msg, "key_")


def test_gtsam_backend_closes_a_drifted_loop_from_the_message():
    pytest.importorskip("gtsam")
    from spherevlad_ros.evaluation.pose_graph import LoopConstraint, optimise_pose_graph

    # A square of 4 submaps, 10 m sides; odometry drifts 1 m in x by the last one, which revisits the first.
    truth = []
    for x, y in [(0, 0), (10, 0), (10, 10), (0, 10), (0, 0)]:
        T = np.eye(4)
        T[:2, 3] = (x, y)
        truth.append(T)
    odometry = [T.copy() for T in truth]
    for k, T in enumerate(odometry):
        T[0, 3] += 0.25 * k
    c = _candidate()
    c.query_id, c.match_id, c.relative_pose = 4, 0, np.eye(4)
    match, query, T, cov = constraint_from_msg(constraint_msg(c, "submap_"), "submap_")
    optimised = optimise_pose_graph(odometry, [LoopConstraint(match, query, T, cov)])
    assert np.linalg.norm(optimised[4, :3, 3] - optimised[0, :3, 3]) < 0.2
