"""place_node with its parameters file, a sensor profile and optional LIO-SAM profile.

ros2 launch spherevlad_ros place_node.launch.py topic:=/velodyne_points profile:=hdl64 namespace:=robot1
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, GroupAction
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node, PushRosNamespace
from launch_ros.substitutions import FindPackageShare

CONFIG = PathJoinSubstitution([FindPackageShare("spherevlad_ros"), "config"])


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument("topic", default_value="/points", description="sensor_msgs/PointCloud2 input"),
        DeclareLaunchArgument("profile", default_value="vlp16", description="sensor profile: vlp16, hdl64, os1_128"),
        DeclareLaunchArgument("backend", default_value="none", description="'lio_sam' adds config/lio_sam.yaml"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="true with `ros2 bag play --clock`"),
        DeclareLaunchArgument("namespace", default_value="", description="robot namespace"),
        DeclareLaunchArgument("database_path", default_value="", description="'' = $ROS_HOME/spherevlad_database"),
        DeclareLaunchArgument("rviz", default_value="false", description="start RViz with rviz/place_node.rviz"),
    ]
    profile = PathJoinSubstitution([CONFIG, [LaunchConfiguration("profile"), ".yaml"]])
    node = Node(
        package="spherevlad_ros",
        executable="place_node",
        name="place_node",
        output="screen",
        parameters=[
            PathJoinSubstitution([CONFIG, "place_node.yaml"]),
            profile,
            {
                "use_sim_time": LaunchConfiguration("use_sim_time"),
                "database.path": LaunchConfiguration("database_path"),
            },
        ],
        remappings=[("points", LaunchConfiguration("topic"))],
        condition=IfCondition(["'", LaunchConfiguration("backend"), "' != 'lio_sam'"]),
    )
    lio_sam = Node(
        package="spherevlad_ros",
        executable="place_node",
        name="place_node",
        output="screen",
        condition=IfCondition(["'", LaunchConfiguration("backend"), "' == 'lio_sam'"]),
        parameters=[
            PathJoinSubstitution([CONFIG, "place_node.yaml"]),
            profile,
            PathJoinSubstitution([CONFIG, "lio_sam.yaml"]),
            {
                "use_sim_time": LaunchConfiguration("use_sim_time"),
                "database.path": LaunchConfiguration("database_path"),
            },
        ],
        remappings=[("points", LaunchConfiguration("topic"))],
    )
    rviz = Node(
        package="rviz2",
        executable="rviz2",
        arguments=["-d", PathJoinSubstitution([FindPackageShare("spherevlad_ros"), "rviz", "place_node.rviz"])],
        condition=IfCondition(LaunchConfiguration("rviz")),
    )
    group = GroupAction([PushRosNamespace(LaunchConfiguration("namespace")), node, lio_sam, rviz])
    return LaunchDescription([*arguments, group])
