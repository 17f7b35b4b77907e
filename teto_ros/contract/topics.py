"""The node's topics: what it subscribes to and what it publishes (names, types)."""

from __future__ import annotations

from dataclasses import dataclass

EVENT_PACKET_TYPE = "event_camera_msgs/msg/EventPacket"


@dataclass
class OutputTopic:
    """One published output: relative topic name and message type."""

    name: str
    msgtype: str


# every output the tracker publishes (relative to the node's private namespace)
OUTPUT_TOPICS: tuple[OutputTopic, ...] = (
    OutputTopic("flow", "sensor_msgs/msg/Image"),
    OutputTopic("flow_viz", "sensor_msgs/msg/Image"),
    OutputTopic("motion_mask", "sensor_msgs/msg/Image"),
    OutputTopic("tracks", "sensor_msgs/msg/PointCloud2"),
    OutputTopic("tracks_markers", "visualization_msgs/msg/MarkerArray"),
    OutputTopic("tracks_viz", "sensor_msgs/msg/Image"),
    OutputTopic("event_frame", "sensor_msgs/msg/Image"),
)


# event message types the node can subscribe to: msgtype -> (Python message module, class)
EVENT_TYPES: dict[str, tuple[str, str]] = {
    EVENT_PACKET_TYPE: ("event_camera_msgs.msg", "EventPacket"),
    "event_array_msgs/msg/EventArray": ("event_array_msgs.msg", "EventArray"),
    "dvs_msgs/msg/EventArray": ("dvs_msgs.msg", "EventArray"),
    "prophesee_event_msgs/msg/EventArray": ("prophesee_event_msgs.msg", "EventArray"),
}

DIAGNOSTICS_TOPIC = "/diagnostics"


@dataclass(frozen=True)
class QosPreset:
    """A QoS profile as plain data (the node turns it into an rclpy QoSProfile, a bag
    writer into its offered QoS): KEEP_LAST(depth) with a reliability and durability."""

    reliability: str  # "best_effort" | "reliable"
    depth: int
    durability: str = "volatile"


# events like the drivers publish them; the depth is the node's event_qos_depth parameter
EVENT_QOS = QosPreset("best_effort", 1000)
# the optional camera image for overlays
IMAGE_QOS = QosPreset("best_effort", 5)
# every output topic; the depth is the node's output_qos_depth parameter
OUTPUT_QOS = QosPreset("reliable", 5)
DIAGNOSTICS_QOS = QosPreset("reliable", 10)
