"""The node's contract, ROS-free: what ``tracker_node`` and ``teto track`` read and write.

Parameters, topics and QoS presets, header stamps, message builders (objects and CDR),
diagnostics and the EventPacket CDR parser live here, once; ``encode_output`` turns one
pipeline output into the node's messages for either a CDR sink (the live node) or an object
sink (bags). Nothing here imports rclpy: the nodes' message factory is
:class:`teto_ros.nodes.rclpy_factory.RclpyFactory`.
"""
