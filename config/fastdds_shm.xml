<?xml version="1.0" encoding="UTF-8" ?>
<!--
  FastDDS profile for large point clouds between processes on one machine (spherevlad_ros).

  The default shared-memory segment of FastDDS (512 KB) cannot hold a 2-3 MB LiDAR cloud; a best-effort
  subscriber then loses most clouds (measured with the pip FastDDS: 1 of 20 KITTI clouds received). This
  profile gives each participant a 64 MB shared-memory segment, keeping UDPv4 for discovery and for peers on
  other machines. Use it in every process of the graph (driver, bag player, place_node):

      export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix spherevlad_ros)/share/spherevlad_ros/config/fastdds_shm.xml

  (or the path of this file in a source checkout). RMW_IMPLEMENTATION must be rmw_fastrtps_cpp (the default).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>spherevlad_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>spherevlad_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="spherevlad_large_clouds" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>spherevlad_shm</transport_id>
        <transport_id>spherevlad_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
