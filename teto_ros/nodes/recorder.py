"""``python -m teto_ros.nodes.recorder``: a small ``ros2 bag record`` for the demo.

Subscribes (serialised, no deserialisation) to the given topics as soon as they appear in
the ROS graph and writes them into a rosbag2 MCAP with :class:`teto_ros.io.bags.BagWriter`
(atomic: the bag appears when the recorder stops on SIGINT/SIGTERM or after
``duration_s``). Log times are the receive times (ns since epoch), as rosbag2 does.

Parameters: ``out`` (bag directory to write), ``topics`` (comma-separated; default: every
tracker_node output plus /diagnostics), ``duration_s`` (0 = until stopped), ``reliable``
(subscribe RELIABLE, default true; best-effort otherwise), ``ready_file`` (written once every
topic is subscribed, so a script can start the data flow then).
"""

from __future__ import annotations

import importlib
import os
import sys
import time
from typing import Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from teto_ros.contract.topics import OUTPUT_TOPICS
from teto_ros.nodes.runner import run_node

DEFAULT_TOPICS = [f"/tracker_node/{t.name}" for t in OUTPUT_TOPICS] + ["/diagnostics"]


def _cls(msgtype: str) -> type:
    parts = msgtype.split("/")
    return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[-1])


class Recorder(Node):
    """The ``teto_recorder`` node (module docstring: parameters).

    Args:
        **kwargs: rclpy ``Node`` keyword arguments.
    """
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("teto_recorder", **kwargs)
        from teto_ros.io.bags import BagWriter

        out = self.declare_parameter("out", "").value
        topics = self.declare_parameter("topics", ",".join(DEFAULT_TOPICS)).value
        self.duration_s = float(self.declare_parameter("duration_s", 0.0).value)
        reliable = bool(self.declare_parameter("reliable", True).value)
        self.ready_file = str(self.declare_parameter("ready_file", "").value)
        if not out:
            raise ValueError("recorder: parameter 'out' (bag path to write) is empty")
        self.wanted = [t.strip() for t in str(topics).split(",") if t.strip()]
        self.writer = BagWriter(out, overwrite=True)
        self.qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE if reliable
                              else ReliabilityPolicy.BEST_EFFORT)
        self.subs: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.t_start = time.monotonic()
        self.done = False
        self.create_timer(0.2, self._discover)
        self._discover()

    def _discover(self) -> None:
        if self.duration_s > 0 and time.monotonic() - self.t_start > self.duration_s:
            self.done = True
        missing = [t for t in self.wanted if t not in self.subs]
        if not missing:
            if self.ready_file and not os.path.exists(self.ready_file):
                with open(self.ready_file, "w") as fh:
                    # tells scripts that every topic is subscribed
                    fh.write(",".join(self.subs) + "\n")
            return
        graph = dict(self.get_topic_names_and_types())
        for topic in missing:
            types = graph.get(topic)
            if not types:
                continue
            msgtype = types[0]
            try:
                cls = _cls(msgtype)
            except (ImportError, AttributeError):
                self.get_logger().warning(f"cannot record {topic}: type {msgtype} is not "
                                          "importable")
                self.subs[topic] = None
                continue
            self.writer.add_topic(topic, msgtype, qos="reliable")
            self.counts[topic] = 0
            self.subs[topic] = self.create_subscription(
                cls, topic, lambda data, topic=topic: self._on_msg(topic, data), self.qos, raw=True
            )

    def _on_msg(self, topic: str, data: bytes) -> None:
        self.writer.write(topic, time.time_ns(), data)
        self.counts[topic] += 1

    def close(self) -> None:
        path = self.writer.close()
        print(f"recorder: wrote {path}: " + ", ".join(f"{k} {v}" for k, v in self.counts.items()),
              flush=True)


def main(argv: list[str] | None = None) -> int:
    """Record until ``duration_s`` passes or a stop signal, then close the bag.

    Args:
        argv: the command line, ROS arguments included (None: ``sys.argv``).

    Returns:
        The exit code (0 on a clean stop).
    """
    def spin(node) -> None:
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        while rclpy.ok() and not node.done:
            ex.spin_once(timeout_sec=0.1)

    def close(node) -> None:
        try:
            node.close()
        except Exception as exc:
            raise RuntimeError(f"could not write the bag: {exc}") from exc

    return run_node("recorder", argv, Recorder, spin, close=close)

if __name__ == "__main__":
    sys.exit(main(sys.argv))
