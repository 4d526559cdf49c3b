"""The sensor's mounting on the robot: a static `T_base_sensor` applied to odometry and map poses (no tf2 needed).

KISS-ICP's odometry is `T_odomS_sensor`, with the sensor's start pose as origin. REP 105's odometry frame is the
base's start pose, so the published base pose is `T_base_sensor @ T_odomS_sensor @ inv(T_base_sensor)`, and a
pose in KISS-ICP's world moves into that frame by `T_base_sensor @ T`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from spherevlad_ros.errors import ConfigError


class Extrinsics:
    """`base_from_sensor` = [x, y, z, roll, pitch, yaw] (m, rad; the sensor's pose in the base frame)."""

    def __init__(self, base_from_sensor: Sequence[float]):
        values = [float(v) for v in base_from_sensor]
        if len(values) != 6 or not np.all(np.isfinite(values)):
            raise ConfigError(
                f"frames.base_from_sensor must be 6 finite numbers [x, y, z, roll, pitch, yaw], got {values}"
            )
        self.T_base_sensor = np.eye(4)
        self.T_base_sensor[:3, :3] = Rotation.from_euler("xyz", values[3:]).as_matrix()
        self.T_base_sensor[:3, 3] = values[:3]
        self._T_sensor_base = np.linalg.inv(self.T_base_sensor)
        self.identity = not any(values)

    def odometry(self, T_odom_sensor: np.ndarray) -> np.ndarray:
        """The base's pose in the base-origin odometry frame."""
        return self.T_base_sensor @ np.asarray(T_odom_sensor, np.float64) @ self._T_sensor_base

    def world(self, T: np.ndarray) -> np.ndarray:
        """A pose of KISS-ICP's world (submap key poses) in the base-origin odometry frame."""
        return self.T_base_sensor @ np.asarray(T, np.float64)
