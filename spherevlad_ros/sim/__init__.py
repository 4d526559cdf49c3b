"""Synthetic LiDAR: procedural towns, real sensor beam layouts, revisiting drives, KITTI and rosbag2 output.

`simulate_drive(preset, sensor, seed, length, revisit)` is the entry point; `render_scan` re-renders a world
from any pose; `write_kitti` / `write_rosbag` save a drive.
"""

from .drive import DriveStyle
from .render import render_scan
from .sensors import SENSORS, SensorModel, get_sensor
from .simulation import SimDrive, SimFrame, simulate_drive
from .world import PRESETS, World, generate_world
from .writers import write_kitti, write_rosbag

__all__ = [
    "PRESETS",
    "SENSORS",
    "DriveStyle",
    "SensorModel",
    "SimDrive",
    "SimFrame",
    "World",
    "generate_world",
    "get_sensor",
    "render_scan",
    "simulate_drive",
    "write_kitti",
    "write_rosbag",
]
