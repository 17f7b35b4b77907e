"""Launch tracker_node alone, with parameters from the installed config/tracker.yaml.

    ros2 launch teto_ros tracker.launch.py [params_file:=/path/to/tracker.yaml]
        [events:=/my/events] [use_sim_time:=false] [dds_profile:=/path/to/fastdds.xml]

``dds_profile`` (default: the installed config/fastdds_shm.xml, shared memory with a 64 MB
segment) becomes tracker_node's FASTDDS_DEFAULT_PROFILES_FILE; see docs/nodes.md.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description():
    """The launch description ``ros2 launch`` runs (module docstring)."""
    share = get_package_share_directory("teto_ros")
    default_params = os.path.join(share, "config", "tracker.yaml")
    return LaunchDescription([
        DeclareLaunchArgument(
            "dds_profile", default_value=os.path.join(share, "config", "fastdds_shm.xml"),
            description="Fast DDS XML profile of tracker_node (large images over shared memory)"),
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="tracker_node parameter file"),
        DeclareLaunchArgument("events", default_value="/event_camera/events",
                              description="event topic to track"),
        DeclareLaunchArgument("use_sim_time", default_value="false", choices=["true", "false"],
                              description="run on /clock (a bag player's time)"),
        Node(
            package="teto_ros",
            executable="tracker_node",
            name="tracker_node",
            output="screen",
            emulate_tty=True,
            additional_env={"FASTDDS_DEFAULT_PROFILES_FILE": LaunchConfiguration("dds_profile")},
            parameters=[LaunchConfiguration("params_file"),
                        {"event_topic": LaunchConfiguration("events"),
                         "use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"),
                                                        value_type=bool)}],
        ),
    ])
