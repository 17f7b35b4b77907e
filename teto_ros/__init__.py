"""teto_ros: live event-camera motion estimation (TETO) for ROS 2.

The core (events, io, sim, motion, models, train, vfi, eval) never imports rclpy;
only ``teto_ros.nodes`` does.
"""

__version__ = "0.1.0"
