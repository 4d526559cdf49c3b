# LIO-SAM (ROS 2 branch) as the SLAM backend: pass after place_node.yaml and a sensor profile.
# place_node --ros-args --params-file config/place_node.yaml --params-file config/vlp16.yaml \
#   --params-file config/lio_sam.yaml -r points:=/points
# LIO-SAM's mapOptmization.cpp discards a pair closer in time than historyKeyframeSearchTimeDiff (30 s by
# default), keeps the newest 5 pairs of a best-effort, depth-1 subscription and takes one a second
# (loopClosureFrequency). test/test_lio_sam.py plays those rules on our output. Change both values together
# when LIO-SAM's params.yaml changes them.
/**:
  ros__parameters:
    matching:
      # >= historyKeyframeSearchTimeDiff: no pair LIO-SAM would discard for being too recent.
      exclude_recent_s: 30.0
    lio_loop:
      # >= 1 / loopClosureFrequency: no pair overwritten in the depth-1 queue or pushed out of the 5-pair buffer.
      min_interval: 1.0
