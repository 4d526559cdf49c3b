"""ROS-free place-recognition pipeline: guarded odometry, submaps, database, matching, verification."""
