# Velodyne HDL-64E (64 beams, ~120k points at 10 Hz, KITTI's sensor): overrides of config/place_node.yaml.
# place_node --ros-args --params-file config/place_node.yaml --params-file config/hdl64.yaml -r points:=/velodyne_points
/**:
  ros__parameters:
    odometry:
      # KITTI's useful range.
      max_range: 80.0
      # The car roof and body reflect within ~2.5 m of a roof-mounted HDL-64.
      min_range: 2.5
    submap:
      window: 20.0
      max_scans: 40
