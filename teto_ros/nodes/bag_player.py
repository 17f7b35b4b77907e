"""``bag_player``: play a rosbag2 (sqlite3 / MCAP) or ROS 1 bag with its recorded timing.

Publishes the bag's event topics with driver-like QoS (BEST_EFFORT, KEEP_LAST(1000),
VOLATILE) and its image topics (RELIABLE, KEEP_LAST(10), which best-effort and reliable
subscribers both receive). Messages are published as the stored serialised bytes (no
deserialisation), so playback costs almost nothing per message.

Parameters: ``bag`` (path, required), ``rate`` (time factor, 1.0 = recorded speed),
``loop``, ``start_offset_s`` (skip the first seconds), ``topics`` (comma-separated; empty = every
event and image topic), ``wait_for_subscribers_s`` (wait up to this long for a subscriber
of the first event topic, and for every known subscriber of the played topics to be matched,
before starting, so the first messages are not lost to discovery), ``exit_on_end`` (shut down when
the bag is done, exit code 0), ``paused`` (hold playback; settable at run time, e.g. start with
``-p paused:=true`` and ``ros2 param set /bag_player paused false`` once every subscriber is up:
nothing is lost to discovery and bag time stands still meanwhile), ``publish_clock`` (publish
the bag time on ``/clock`` at ``clock_hz``, like ``ros2 bag play --clock``: nodes started with
``use_sim_time:=true`` then stamp everything, diagnostics included, in bag time). Double
parameters accept integers (``-p rate:=2``).
"""

from __future__ import annotations

import importlib
import sys
import threading
import time
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from teto_ros.io.typestore import is_event_msgtype
from teto_ros.nodes.runner import accept_integers_for_doubles, run_node

_DOUBLES = ("rate", "start_offset_s", "wait_for_subscribers_s", "clock_hz")


class BagPlayerError(ValueError):
    """Bad bag_player parameters (missing bag, unknown topics, ...)."""


def message_class(msgtype: str) -> type:
    """The rclpy message class of a type name.

    Args:
        msgtype: ``pkg/msg/Name`` (or ``pkg/Name``).

    Returns:
        The class.

    Raises:
        BagPlayerError: the type is not importable here (names the import error).
    """
    parts = msgtype.split("/")
    pkg, name = parts[0], parts[-1]
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError) as exc:
        raise BagPlayerError(f"message type {msgtype} is not importable in this ROS environment: "
                             f"{exc}") from exc


def driver_qos() -> QoSProfile:
    """The QoS event-camera drivers publish with: BEST_EFFORT, KEEP_LAST(1000), VOLATILE."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def image_qos() -> QoSProfile:
    """The QoS of played image topics: RELIABLE, KEEP_LAST(10), VOLATILE."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class BagPlayer(Node):
    """The ``bag_player`` node (module docstring: parameters and behaviour).

    Args:
        **kwargs: rclpy ``Node`` keyword arguments (``parameter_overrides``, ...).
    """
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("bag_player", **kwargs)
        accept_integers_for_doubles(self, _DOUBLES)
        pos = FloatingPointRange(from_value=0.01, to_value=1000.0, step=0.0)
        self.declare_parameter("bag", "", ParameterDescriptor(
            description="bag to play (dir, .db3, .mcap, .bag)",
                                                              read_only=True))
        self.declare_parameter("rate", 1.0, ParameterDescriptor(description="playback time factor",
                                                                floating_point_range=[pos],
                                                                read_only=True))
        self.declare_parameter("loop", False,
                               ParameterDescriptor(description="play again when done",
                                                   read_only=True))
        self.declare_parameter("start_offset_s", 0.0, ParameterDescriptor(
            description="skip this many seconds from the start of the bag", read_only=True,
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1e7, step=0.0)]))
        self.declare_parameter("topics", "", ParameterDescriptor(
            description="comma-separated topics to play; empty = every event and image topic",
            read_only=True))
        self.declare_parameter("wait_for_subscribers_s", 5.0, ParameterDescriptor(
            description="wait up to this long for an event-topic subscriber (and for the known "
            "subscribers of every played topic to match) before playing", read_only=True,
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=3600.0, step=0.0)]))
        self.declare_parameter("exit_on_end", True, ParameterDescriptor(
            description="shut down when the bag is done (ignored with loop)", read_only=True))
        self.declare_parameter("paused", False, ParameterDescriptor(
            description="hold playback (settable at run time: ros2 param set ... paused false)"))
        self.declare_parameter("publish_clock", False, ParameterDescriptor(
            description="publish the bag time on /clock (for use_sim_time)", read_only=True))
        self.declare_parameter("clock_hz", 100.0, ParameterDescriptor(
            description="/clock publication rate in Hz of wall time", read_only=True,
            floating_point_range=[FloatingPointRange(from_value=1.0, to_value=1000.0, step=0.0)]))
        from teto_ros.io.bags import open_bag

        path = self.get_parameter("bag").value
        if not path:
            raise BagPlayerError("parameter 'bag' is empty: give the bag to play (-p bag:=PATH)")
        self.reader = open_bag(path)
        wanted = [t.strip() for t in str(self.get_parameter("topics").value).split(",")
                  if t.strip()]
        if wanted:
            for t in wanted:
                self.reader.topic(t)  # raises naming the known topics
            infos = [self.reader.topic(t) for t in wanted]
        else:
            infos = [t for t in self.reader.topics
                     if is_event_msgtype(t.msgtype) or t.msgtype in ("sensor_msgs/msg/Image",
                                                                     "sensor_msgs/msg/CompressedImage")]
        if not infos:
            raise BagPlayerError(f"{path}: nothing to play (topics: "
                                 f"{[t.name for t in self.reader.topics]})")
        self.pubs = {}
        for info in infos:
            qos = driver_qos() if is_event_msgtype(info.msgtype) else image_qos()
            self.pubs[info.name] = (self.create_publisher(message_class(info.msgtype), info.name,
                                                          qos), info.msgtype)
        self.event_topics = [i.name for i in infos if is_event_msgtype(i.msgtype)]
        self.rate = float(self.get_parameter("rate").value)
        self.loop = bool(self.get_parameter("loop").value)
        self.offset_ns = int(float(self.get_parameter("start_offset_s").value) * 1e9)
        self.published = {name: 0 for name in self.pubs}
        self.loops = 0
        self._clock_pub = None
        self._clock_period = 1.0 / float(self.get_parameter("clock_hz").value)
        self._clock_next = 0.0
        if bool(self.get_parameter("publish_clock").value):
            from rosgraph_msgs.msg import Clock

            self._clock_msg = Clock()
            self._clock_pub = self.create_publisher(Clock, "/clock", QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.VOLATILE))
        self.done = threading.Event()
        self._stop = threading.Event()
        self._running = threading.Event()  # set = not paused
        if not bool(self.get_parameter("paused").value):
            self._running.set()
        self._t_bag_now = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self._thread = threading.Thread(target=self._play, name="bag_player", daemon=True)
        self.get_logger().info(
            f"playing {path} at rate {self.rate}: "
            + ", ".join(f"{i.name} [{i.msgtype}] {i.count}" for i in infos)
        )
        self._thread.start()

    def _on_set_parameters(self, params) -> SetParametersResult:
        for p in params:
            if p.name == "paused" and p.type_ != Parameter.Type.BOOL:
                return SetParametersResult(successful=False,
                                           reason=f"paused must be a bool, got {p.value!r}")
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params) -> None:
        for p in params:
            if p.name == "paused":
                if p.value:
                    self._running.clear()
                else:
                    self._running.set()
                self.get_logger().info("paused" if p.value else "playing")

    def _hold(self) -> float:
        """Block while paused (bag time stands still on /clock); the seconds spent."""
        if self._running.is_set():
            return 0.0
        t0 = time.monotonic()
        while not self._running.wait(self._clock_period) and not self._stop.is_set():
            if self._clock_pub is not None and self._t_bag_now is not None:
                self._publish_clock(self._t_bag_now)
        return time.monotonic() - t0

    def _wait_for_subscribers(self) -> None:
        limit = float(self.get_parameter("wait_for_subscribers_s").value)
        if limit <= 0 or not self.event_topics:
            return
        t_end = time.monotonic() + limit
        pub = self.pubs[self.event_topics[0]][0]
        while time.monotonic() < t_end and not self._stop.is_set():
            if pub.get_subscription_count() > 0:
                break
            time.sleep(0.05)
        # then, within the same limit, until every subscription the graph knows of on any of
        # the played topics (e.g. an image viewer) is matched to our publisher: otherwise the
        # first seconds of such a topic are lost to discovery on a busy machine
        while time.monotonic() < t_end and not self._stop.is_set():
            if all(pub.get_subscription_count() >= self.count_subscribers(name)
                   for name, (pub, _) in self.pubs.items()):
                break
            time.sleep(0.05)
        time.sleep(0.1)  # let the other side finish matching

    def _play(self) -> None:
        try:
            self._hold()
            self._wait_for_subscribers()
            while not self._stop.is_set():
                self._play_once()
                if not self.loop:
                    break
                self.loops += 1
        except Exception as exc:
            if rclpy.ok():
                self.get_logger().error(f"playback failed: {type(exc).__name__}: {exc}")
        finally:
            self.done.set()

    def _play_once(self) -> None:
        start = self.reader.start_ns + self.offset_ns
        convert = self.reader.is_ros1
        t_bag0 = None
        t_wall0 = time.monotonic()
        for topic, msgtype, t_log, data in self.reader.raw_messages(
                list(self.pubs), start_ns=start):
            if self._stop.is_set():
                return
            if t_bag0 is None:
                t_bag0 = t_log
                t_wall0 = time.monotonic()
            t_wall0 += self._hold()
            target = t_wall0 + (t_log - t_bag0) / 1e9 / self.rate
            if self._wait_until(target, t_wall0, t_bag0):
                return
            if convert:
                data = self.reader.typestore.ros1_to_cdr(data, msgtype)
            self._t_bag_now = t_log
            self.pubs[topic][0].publish(bytes(data))
            self.published[topic] += 1
        total = sum(self.published.values())
        self.get_logger().info(f"bag done: {total} messages published " + str(self.published))

    def _wait_until(self, target: float, t_wall0: float, t_bag0: int) -> bool:
        """Sleep until wall time ``target``, publishing /clock meanwhile; True when stopped."""
        while True:
            now = time.monotonic()
            if self._clock_pub is not None and now >= self._clock_next:
                self._publish_clock(t_bag0 + int((min(now, target) - t_wall0) * self.rate * 1e9))
                self._clock_next = now + self._clock_period
            delay = target - now
            if delay <= 0:
                return False
            if self._clock_pub is not None:
                delay = min(delay, max(self._clock_next - now, 0.0))
            if self._stop.wait(delay):
                return True

    def _publish_clock(self, t_ns: int) -> None:
        m = self._clock_msg
        m.clock.sec, m.clock.nanosec = divmod(max(int(t_ns), 0), 1_000_000_000)
        self._clock_pub.publish(m)

    def shutdown(self) -> None:
        self._stop.set()
        self._running.set()
        self._thread.join(timeout=5.0)
        self.reader.close()


def main(argv: list[str] | None = None) -> int:
    """Run ``bag_player`` until the bag ends (``exit_on_end``) or a stop signal.

    Args:
        argv: the command line, ROS arguments included (None: ``sys.argv``).

    Returns:
        The exit code: 0 on a clean stop, 2 for bad parameters (one line on stderr).
    """
    def spin(node) -> None:
        if not rclpy.ok():  # a stop signal came while the node was being built
            return
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
            if (node.done.is_set() and bool(node.get_parameter("exit_on_end").value)
                and not node.loop):
                time.sleep(0.2)  # let the last best-effort samples leave
                break

    return run_node("bag_player", argv, BagPlayer, spin, close=lambda n: n.shutdown(),
                    user_errors=(ValueError, FileNotFoundError))

if __name__ == "__main__":
    sys.exit(main(sys.argv))
