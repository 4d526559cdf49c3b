"""The ROS-free core: config, types, geometry, the input guard, odometry, submaps, database, matching,
verification, the pipeline and the runner shared by the node and the replay."""
