"""SphereVLAD++ LiDAR place recognition for ROS 2.

The core (projection, spherical CNN, model, submaps, database, matching, training, evaluation) imports no
ROS package; the rclpy node (`spherevlad_ros.node`), the rosbag replay and the CLI are thin adapters on it.
"""

__version__ = "0.1.0"
