"""Launch tracker_node alone, with parameters from the installed config/tracker.yaml.

    ros2 launch teto_ros tracker.launch.py [params_file:=/path/to/tracker.yaml] [events:=/my/events]
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("teto_ros"), "config", "tracker.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="tracker_node parameter file"),
        DeclareLaunchArgument("events", default_value="/event_camera/events",
                              description="event topic to track"),
        Node(
            package="teto_ros",
            executable="tracker_node",
            name="tracker_node",
            output="screen",
            emulate_tty=True,
            parameters=[LaunchConfiguration("params_file"),
                        {"event_topic": LaunchConfiguration("events")}],
        ),
    ])
