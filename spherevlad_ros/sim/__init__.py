"""Synthetic LiDAR: procedural towns, real sensor beam layouts, revisiting drives, KITTI and rosbag2 output."""
