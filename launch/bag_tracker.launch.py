"""Launch bag_player on a bag plus tracker_node on its events (parameters from the installed YAML).

    ros2 launch teto_ros bag_tracker.launch.py bag:=/path/to/bag [rate:=1.0] [loop:=false]
        [dds_profile:=/path/to/fastdds.xml]

Both nodes get ``dds_profile`` (default: the installed config/fastdds_shm.xml) as
FASTDDS_DEFAULT_PROFILES_FILE; see docs/nodes.md.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    share = get_package_share_directory("teto_ros")
    return LaunchDescription([
        DeclareLaunchArgument("bag", description="bag to play (rosbag2 dir, .db3, .mcap, ROS 1 .bag)"),
        DeclareLaunchArgument("rate", default_value="1.0", description="playback time factor"),
        DeclareLaunchArgument("loop", default_value="false", description="loop the bag"),
        DeclareLaunchArgument("tracker_params", default_value=os.path.join(share, "config", "tracker.yaml")),
        DeclareLaunchArgument("player_params", default_value=os.path.join(share, "config", "bag_player.yaml")),
        DeclareLaunchArgument("dds_profile", default_value=os.path.join(share, "config", "fastdds_shm.xml"),
                              description="Fast DDS XML profile of both nodes (large messages over shared memory)"),
        Node(
            package="teto_ros",
            executable="bag_player",
            name="bag_player",
            output="screen",
            additional_env={"FASTDDS_DEFAULT_PROFILES_FILE": LaunchConfiguration("dds_profile")},
            parameters=[LaunchConfiguration("player_params"),
                        {"bag": LaunchConfiguration("bag"),
                         "rate": LaunchConfiguration("rate"),
                         "loop": LaunchConfiguration("loop")}],
        ),
        Node(
            package="teto_ros",
            executable="tracker_node",
            name="tracker_node",
            output="screen",
            additional_env={"FASTDDS_DEFAULT_PROFILES_FILE": LaunchConfiguration("dds_profile")},
            parameters=[LaunchConfiguration("tracker_params")],
        ),
    ])
