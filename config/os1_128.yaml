# Ouster OS1-128 (128 beams x 1024/2048 columns, up to 262k points at 10 Hz, ~120 m): overrides of
# config/place_node.yaml. Ouster drivers publish per-point time as `t` (uint32 ns), read automatically.
# place_node --ros-args --params-file config/place_node.yaml --params-file config/os1_128.yaml -r points:=/ouster/points
/**:
  ros__parameters:
    # Loop-closure gates (verification.min_constraint / max_ambiguity, consistency.*): place_node.yaml's defaults,
    # which favour precision (docs/node.md, "Loop-closure gates"). A robot whose odometry drifts more than 5 % of
    # the distance between two visits raises consistency.odometry_drift; `consistency.mode: off` publishes every
    # verified closure at once.
    odometry:
      max_range: 120.0
      # Ouster clouds are organized and contain zero points for missing returns; drop those and the robot body.
      min_range: 0.8
      # KISS-ICP map voxel (auto would be max_range / 100). 1.5 m, with clouds thinned to 60k points
      # (odometry.max_points), registers a 10 Hz sweep in under half the time of the auto voxel with the same
      # drift (figures: bench/pipeline.py, docs/node.md).
      voxel_size: 1.5
    submap:
      window: 20.0
      # A dense sensor fills the 64 x 64 panorama with few sweeps: 12 per 20 m (the training submaps hold
      # about 10) keep merging a submap to a fraction of what 40 cost, off the scan thread.
      max_scans: 12
    input:
      # 2048-column mode produces 262144 points per cloud.
      max_points: 300000
