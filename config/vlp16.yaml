# Velodyne VLP-16 / Puck (16 beams, ~29k points at 10 Hz, 100 m): overrides of config/place_node.yaml.
# place_node --ros-args --params-file config/place_node.yaml --params-file config/vlp16.yaml -r points:=/velodyne_points
/**:
  ros__parameters:
    # Loop-closure gates (verification.min_constraint / max_ambiguity, consistency.*): place_node.yaml's defaults,
    # which favour precision (docs/node.md, "Loop-closure gates"). A robot whose odometry drifts more than 5 % of
    # the distance between two visits raises consistency.odometry_drift; `consistency.mode: off` publishes every
    # verified closure at once.
    odometry:
      # The sensor's rated range; farther returns are rare and noisy.
      max_range: 100.0
      # Returns from the robot body within 0.5 m are dropped.
      min_range: 0.5
    submap:
      # 16 beams are sparse: accumulate more trajectory per submap so the panorama is filled.
      window: 30.0
      max_scans: 60
