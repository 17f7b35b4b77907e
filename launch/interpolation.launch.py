"""Launch interpolation_node with parameters from the installed config/interpolation.yaml.

    ros2 launch teto_ros interpolation.launch.py [params_file:=/path/to.yaml] [factor:=8]
        [images:=/camera/image_raw] [events:=/event_camera/events] [bag:=/path/to/bag]

With ``bag`` set the node reads the bag (offline mode) and exits when done; without it,
it interpolates the live image and event topics.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description():
    """The launch description ``ros2 launch`` runs (module docstring)."""
    share = get_package_share_directory("teto_ros")
    args = [
        DeclareLaunchArgument("params_file",
                              default_value=os.path.join(share, "config", "interpolation.yaml"),
                              description="interpolation_node parameter file"),
        DeclareLaunchArgument("factor", default_value="4", description="interpolation factor K"),
        DeclareLaunchArgument("images", default_value="/camera/image_raw",
                              description="image topic"),
        DeclareLaunchArgument("events", default_value="/event_camera/events",
                              description="event topic"),
        DeclareLaunchArgument("bag", default_value="", description="offline mode: bag to read"),
    ]
    node = Node(
        package="teto_ros",
        executable="interpolation_node",
        name="interpolation_node",
        output="screen",
        emulate_tty=True,
        parameters=[LaunchConfiguration("params_file"),
                    {"factor": LaunchConfiguration("factor"),
                     "image_topic": LaunchConfiguration("images"),
                     "event_topic": LaunchConfiguration("events"),
                     "bag": LaunchConfiguration("bag")}],
    )
    return LaunchDescription([*args, node])
