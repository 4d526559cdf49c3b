# Velodyne HDL-64E (64 beams, ~120k points at 10 Hz, KITTI's sensor): overrides of config/place_node.yaml.
# place_node --ros-args --params-file config/place_node.yaml --params-file config/hdl64.yaml -r points:=/velodyne_points
/**:
  ros__parameters:
    # Loop-closure gates (verification.min_constraint / max_ambiguity, consistency.*): place_node.yaml's defaults,
    # which favour precision (docs/node.md, "Loop-closure gates"). A robot whose odometry drifts more than 5 % of
    # the distance between two visits raises consistency.odometry_drift; `consistency.mode: off` publishes every
    # verified closure at once.
    odometry:
      # KITTI's useful range.
      max_range: 80.0
      # The car roof and body reflect within ~2.5 m of a roof-mounted HDL-64.
      min_range: 2.5
      # KISS-ICP map voxel (auto would be max_range / 100). 1.5 m, with clouds thinned to 60k points
      # (odometry.max_points), registers a 10 Hz sweep in under half the time of the auto voxel with the same
      # drift (figures: bench/pipeline.py, docs/node.md).
      voxel_size: 1.5
    submap:
      window: 20.0
      # A dense sensor fills the 64 x 64 panorama with few sweeps: 12 per 20 m (the training submaps hold
      # about 10) keep merging a submap to a fraction of what 40 cost, off the scan thread.
      max_scans: 12
