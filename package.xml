<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>spherevlad_ros</name>
  <version>0.1.0</version>
  <description>
    SphereVLAD++ LiDAR place recognition and loop-closure detection for ROS 2: spherical projection of
    KISS-ICP submaps, spherical (S2/SO(3)) convolutions, self-attention and NetVLAD, with a descriptor
    database and geometrically verified loop-closure candidates for a SLAM backend.
  </description>
  <maintainer email="maintainers@spherevlad-ros.invalid">spherevlad_ros maintainers</maintainer>
  <license>MIT</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-psutil</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!--
    pip-only dependencies (no rosdep keys): torch, kiss-icp, rosbags, pointcloud2, small_gicp, threadpoolctl, trimesh/embreex (simulator),
    faiss-cpu (large-map index), gtsam (pose-graph example); requirements-system-ros.txt installs them.
    They are declared in setup.py (install_requires / extras) and installed, pinned, by the Makefile
    from requirements.lock.
  -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
