"""The DDS side of the live benchmark (``python -m teto_ros.bench.live``).

:mod:`teto_ros.bench.live` (ROS-free) starts the processes, paces the traffic, times and
reports; everything that talks rclpy is here:

- :func:`make_traffic`: synthetic packets as ``event_camera_msgs/EventPacket`` objects, or
  serialised once to CDR bytes (like a C++ driver's buffers: per packet only the header stamp
  is patched in);
- :class:`TrafficPublisher`: a node publishing them on ``/event_camera/events`` with driver
  QoS (BEST_EFFORT, KEEP_LAST(1000)), spun in a thread, and the graph checks the bench waits
  on;
- :func:`receive`: the client, run as a process of its own
  (``python -m teto_ros.nodes.live_harness --receive TOPIC --domain N --out PATH``): it
  records (receive time, stamp) of every output and the node's diagnostics, then writes them
  as JSON.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import rclpy
from event_camera_msgs.msg import EventPacket
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from teto_ros.contract.cdr import patch_stamp_cdr, stamp_from_cdr
from teto_ros.contract.stamps import split_ns, stamp_to_ns

EVENTS_TOPIC = "/event_camera/events"
#: what a camera driver offers: best effort, a deep history
DRIVER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)


def _start(domain: int, name: str):
    ctx = rclpy.Context()
    rclpy.init(args=[], context=ctx, domain_id=domain,
               signal_handler_options=rclpy.SignalHandlerOptions.NO)
    node = rclpy.create_node(name, context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    return ctx, node, ex


def make_traffic(packets, typed: bool) -> list:
    """The messages to publish for ``packets`` (:class:`~teto_ros.sim.synthetic.SyntheticStream`
    packets).

    Args:
        packets: the synthetic packets.
        typed: True: rclpy message objects; False: their CDR bytes (``bytearray``, the stamp
            patched per publication).

    Returns:
        One message per packet.
    """
    from rclpy.serialization import serialize_message

    from teto_ros.sim.synthetic import fill_event_packet

    msgs = [fill_event_packet(EventPacket(), pk) for pk in packets]
    if typed:
        return msgs
    return [bytearray(serialize_message(m)) for m in msgs]


class TrafficPublisher:
    """A node on ``domain`` that publishes EventPacket traffic (spun in a daemon thread).

    Args:
        domain: the ROS domain id.
    """

    def __init__(self, domain: int) -> None:
        self._ctx, self.node, self._ex = _start(domain, "teto_live_bench")
        self._pub = self.node.create_publisher(EventPacket, EVENTS_TOPIC, DRIVER_QOS)
        self._stop = threading.Event()
        self._spinner = threading.Thread(target=self._spin, daemon=True)
        self._spinner.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self._ctx.ok():
            self._ex.spin_once(timeout_sec=0.05)

    def events_matched(self) -> bool:
        """True once the tracker subscribes to the events (seen by both ends)."""
        return (self._pub.get_subscription_count() > 0
                and self.node.count_subscribers(EVENTS_TOPIC) > 0)

    def output_matched(self, topic: str) -> bool:
        """True once ``/tracker_node/TOPIC`` has a publisher and a subscriber."""
        name = f"/tracker_node/{topic}"
        return self.node.count_publishers(name) > 0 and self.node.count_subscribers(name) > 0

    def publish(self, msg, stamp_ns: int) -> None:
        """Publish one message of :func:`make_traffic`, its header stamped ``stamp_ns``."""
        if isinstance(msg, bytearray):
            patch_stamp_cdr(msg, stamp_ns)
            self._pub.publish(bytes(msg))
        else:
            msg.header.stamp.sec, msg.header.stamp.nanosec = split_ns(stamp_ns)
            self._pub.publish(msg)

    def close(self) -> None:
        """Stop spinning and shut the node's context down."""
        self._stop.set()
        self._spinner.join(timeout=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self._ctx)


def receive(topic: str, domain: int, out_path: str, typed: bool = False) -> int:
    """The client process: subscribe to ``/tracker_node/TOPIC`` and ``/diagnostics``, record
    (receive time, stamp) per output until SIGINT/SIGTERM, then write them as JSON.

    A process of its own, like a real consumer: sharing the traffic generator's interpreter
    (GIL) would delay its callbacks and inflate the latencies.

    Args:
        topic: ``flow`` (an Image) or ``tracks`` (a PointCloud2).
        domain: the ROS domain id.
        out_path: the JSON file written (``{"outputs": [[recv_ns, stamp_ns], ...],
            "diagnostics": [...]}``).
        typed: deserialise every output (else a raw subscription: only the stamp is read).

    Returns:
        0.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import Image, PointCloud2

    from teto_ros.io.atomic import atomic_file

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ctx, node, ex = _start(domain, "teto_live_bench_client")
    flows: list[tuple[int, int]] = []
    diags: list[dict] = []

    def on_out(msg):
        now = time.time_ns()
        flows.append((now, stamp_to_ns(msg.header.stamp) if typed else stamp_from_cdr(msg)))

    def on_diag(msg):
        for st in msg.status:
            if "tracking" in st.name:
                rec = {kv.key: kv.value for kv in st.values}
                rec["_received_ns"] = time.time_ns()
                diags.append(rec)

    out_cls = {"flow": Image, "tracks": PointCloud2}[topic]
    node.create_subscription(out_cls, f"/tracker_node/{topic}", on_out,
                             QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
                             raw=not typed)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    while not stop.is_set() and ctx.ok():
        ex.spin_once(timeout_sec=0.05)
    with atomic_file(out_path, "w") as fh:
        json.dump({"outputs": flows, "diagnostics": diags}, fh)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)
    return 0


def receiver_argv(topic: str, domain: int, out_path: str, typed: bool) -> list[str]:
    """The command line of the client process (:func:`receive`)."""
    return ([sys.executable, "-m", "teto_ros.nodes.live_harness", "--receive", topic,
             "--domain", str(domain), "--out", out_path] + (["--typed"] if typed else []))


def main(argv: list[str] | None = None) -> int:
    """``python -m teto_ros.nodes.live_harness --receive TOPIC --domain N --out PATH``."""
    ap = argparse.ArgumentParser(prog="python -m teto_ros.nodes.live_harness",
                                 description="the live benchmark's client process")
    ap.add_argument("--receive", metavar="TOPIC", required=True, choices=("flow", "tracks"))
    ap.add_argument("--domain", type=int, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--typed", action="store_true")
    args = ap.parse_args(argv)
    return receive(args.receive, args.domain, args.out, typed=args.typed)


if __name__ == "__main__":
    sys.exit(main())
