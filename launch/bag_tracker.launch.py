"""Launch bag_player on a bag plus tracker_node on its events (parameters from the installed YAML).

    ros2 launch teto_ros bag_tracker.launch.py bag:=/path/to/bag [rate:=1.0] [loop:=false]
        [use_sim_time:=false] [dds_profile:=/path/to/fastdds.xml]

Both nodes get ``dds_profile`` (default: the installed config/fastdds_shm.xml) as
FASTDDS_DEFAULT_PROFILES_FILE; see docs/nodes.md. ``rate`` accepts ``2`` as well as ``2.0``;
``use_sim_time:=true`` makes bag_player publish the bag time on ``/clock`` and tracker_node
run on it (its diagnostics then carry bag time like its outputs).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def _node(executable, parameters):
    """A teto_ros node named as its executable, on the shared DDS profile."""
    return Node(
        package="teto_ros",
        executable=executable,
        name=executable,
        output="screen",
        additional_env={"FASTDDS_DEFAULT_PROFILES_FILE": LaunchConfiguration("dds_profile")},
        parameters=parameters,
    )


def generate_launch_description():
    """The launch description ``ros2 launch`` runs (module docstring)."""
    share = get_package_share_directory("teto_ros")
    config = os.path.join(share, "config")
    sim_time = ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)
    return LaunchDescription([
        DeclareLaunchArgument(
            "bag", description="bag to play (rosbag2 dir, .db3, .mcap, ROS 1 .bag)"),
        DeclareLaunchArgument(
            "rate", default_value="1.0",
            description="playback time factor, 0.01 .. 1000 (1 = recorded speed)"),
        DeclareLaunchArgument(
            "loop", default_value="false", choices=["true", "false"],
            description="play the bag again when done"),
        DeclareLaunchArgument(
            "use_sim_time", default_value="false", choices=["true", "false"],
            description="bag_player publishes /clock; tracker_node runs on it"),
        DeclareLaunchArgument(
            "tracker_params", default_value=os.path.join(config, "tracker.yaml"),
            description="tracker_node parameter file (YAML)"),
        DeclareLaunchArgument(
            "player_params", default_value=os.path.join(config, "bag_player.yaml"),
            description="bag_player parameter file (YAML)"),
        DeclareLaunchArgument(
            "dds_profile", default_value=os.path.join(config, "fastdds_shm.xml"),
            description="Fast DDS XML profile of both nodes (large messages over shared memory)"),
        _node("bag_player", [
            LaunchConfiguration("player_params"),
            {"bag": LaunchConfiguration("bag"),
             "rate": ParameterValue(LaunchConfiguration("rate"), value_type=float),
             "loop": ParameterValue(LaunchConfiguration("loop"), value_type=bool),
             "publish_clock": sim_time}]),
        _node("tracker_node", [LaunchConfiguration("tracker_params"), {"use_sim_time": sim_time}]),
    ])
