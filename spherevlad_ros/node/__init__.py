"""ROS 2 adapter: the rclpy `place_node` on top of the ROS-free pipeline."""
