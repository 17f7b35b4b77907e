"""Helpers for the ROS tests (no tests here; imported by
test_nodes*.py after their skip checks)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
OUTPUTS = ("flow", "flow_viz", "motion_mask", "tracks", "tracks_markers", "tracks_viz",
           "event_frame")


# Concurrent test runs on one machine (several checkouts) must not see each other's nodes: the
# domain numbers the tests use (70-79) are moved into a block of their own per test process.
_DOMAIN_BLOCK = 10 * (os.getpid() % 20)


# how long a test waits for a freshly started node to subscribe: its start (estimator process,
# kernels from the numba cache) takes seconds, and more than a minute on a loaded shared
# machine (a fresh-clone run at load 10-14 saw four node tests give up at 60 s); the wait ends
# as soon as the node is up, so a generous bound costs nothing when it is
NODE_START_S = 180.0


#: the synthetic driver stream of the node tests, and tracker parameters small enough for it
NODE_W, NODE_H = 240, 180
SMALL = dict(n_events=20_000, rate_hz=30.0, mask_n_wide=2_000, mask_n_narrow=200,
             render_events=5_000, max_tracks=24)
#: ROS time = sensor time + OFFSET_NS for the synthetic driver
OFFSET_NS = 1_700_000_000_000_000_000


def event_publisher(h: "Harness"):
    """A driver-like EventPacket publisher on ``/event_camera/events`` (BEST_EFFORT,
    KEEP_LAST(1000), VOLATILE); (publisher, message class)."""
    from event_camera_msgs.msg import EventPacket
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                     reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.VOLATILE)  # what the drivers offer
    return h.node.create_publisher(EventPacket, "/event_camera/events", qos), EventPacket


def drive(h, pub, cls, stream, seconds, until=None, mutate=None):
    """Publish ``stream``'s 1 ms packets in real time (driver-like) for up to ``seconds`` or
    until ``until()``; ``mutate(k, msg)`` may change or drop (None) packet k. The packets sent."""
    from teto_ros.sim.synthetic import fill_event_packet

    t_end = time.monotonic() + seconds
    t0 = time.monotonic()
    k = 0
    while time.monotonic() < t_end:
        pk = stream.next_packet()
        pk.stamp_ns = pk.t_first_ns + OFFSET_NS
        msg = fill_event_packet(cls(), pk)
        if mutate is not None:
            msg = mutate(k, msg)
        if msg is not None:
            pub.publish(msg)
        k += 1
        if until is not None and k % 20 == 0 and until():
            return k
        lag = t0 + k * 1e-3 - time.monotonic()
        if lag > 0:
            time.sleep(lag)
    return k


def domain_id(domain: int) -> int:
    """The ROS domain this process uses for a test's ``domain`` number (1..200)."""
    return 1 + (int(domain) - 70 + _DOMAIN_BLOCK) % 200


def node_env(domain: int) -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id(domain))
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["OMP_NUM_THREADS"] = "1"
    return env


def start_node(module: str, domain: int, params: dict | None = None,
               env: dict | None = None) -> subprocess.Popen:
    """Start ``teto_ros.nodes.MODULE`` on the test's domain; ``env`` changes its environment
    (a value None removes the variable)."""
    # through the executables' entry point: the stop handlers are in place before the imports
    args = [sys.executable, "-m", "teto_ros.nodes.entry", module, "--ros-args"]
    for k, v in (params or {}).items():
        if isinstance(v, bool):
            v = "true" if v else "false"
        args += ["-p", f"{k}:={v}"]
    full = node_env(domain)
    for k, v in (env or {}).items():
        if v is None:
            full.pop(k, None)
        else:
            full[k] = v
    return subprocess.Popen(args, env=full, cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def stop_node(proc: subprocess.Popen, sig, timeout: float = 10.0) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        return -999, out
    return proc.returncode, out


class Harness:
    """An rclpy context on its own domain with a node spinning in a background thread."""

    def __init__(self, domain: int, name: str = "test_harness") -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id(domain),
                   signal_handler_options=rclpy.SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[str, list] = defaultdict(list)
        self.lock = threading.Lock()
        self._stop = False
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                if self._stop:
                    return
                raise

    def subscribe(self, topic: str, msg_cls, reliable: bool = True, depth: int = 50) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE if reliable
                         else ReliabilityPolicy.BEST_EFFORT)

        def cb(msg, topic=topic):
            with self.lock:
                self.received[topic].append((time.monotonic(), msg))

        self.node.create_subscription(msg_cls, topic, cb, qos)

    def subscribe_outputs(self, ns: str = "/tracker_node") -> list[str]:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import Image, PointCloud2
        from visualization_msgs.msg import MarkerArray

        types = {"tracks": PointCloud2, "tracks_markers": MarkerArray}
        topics = []
        for name in OUTPUTS:
            t = f"{ns}/{name}"
            self.subscribe(t, types.get(name, Image))
            topics.append(t)
        self.subscribe("/diagnostics", DiagnosticArray, depth=10)
        return topics

    def count(self, topic: str) -> int:
        with self.lock:
            return len(self.received.get(topic, []))

    def msgs(self, topic: str) -> list:
        with self.lock:
            return [m for _, m in self.received.get(topic, [])]

    def wait_for(self, cond, timeout: float, step: float = 0.05) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if cond():
                return True
            time.sleep(step)
        return cond()

    def stop(self, proc, sig=None) -> tuple[int, str]:
        """End a test with a node: stop it (:func:`stop_node`, SIGINT by default), then this
        harness; returns the node's ``(returncode, output)``."""
        import signal

        try:
            return stop_node(proc, signal.SIGINT if sig is None else sig)
        finally:
            self.close()

    def assert_images(self, topic: str, n: int, size: tuple[int, int]) -> None:
        """At least ``n`` images arrived on ``topic``, the last one ``size`` = (W, H)."""
        assert self.count(topic) >= n, f"{self.count(topic)} images on {topic}, expected >= {n}"
        last = self.msgs(topic)[-1]
        assert (last.width, last.height) == tuple(size)

    def publish_paced(self, pub, next_msg, period_s: float, until, timeout: float = 8.0) -> int:
        """Publish ``next_msg()`` on ``pub`` every ``period_s`` of wall time (a sensor's pace)
        until ``until()`` holds or ``timeout`` s have passed; returns how many were sent."""
        t0, k = time.monotonic(), 0
        while time.monotonic() - t0 < timeout and not until():
            pub.publish(next_msg())
            k += 1
            time.sleep(max(0.0, t0 + k * period_s - time.monotonic()))
        return k

    def set_parameter(self, node: str, name: str, value, timeout: float = 30.0):
        """Set one parameter of the node named ``node`` (e.g. ``/bag_player``) over its
        ``set_parameters`` service; the service's ``SetParametersResult``."""
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        if isinstance(value, bool):
            pv = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
        elif isinstance(value, int):
            pv = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
        elif isinstance(value, float):
            pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        else:
            pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(value))
        cli = self.node.create_client(SetParameters, f"{node}/set_parameters")
        try:
            assert cli.wait_for_service(timeout_sec=timeout), f"no {node}/set_parameters"
            fut = cli.call_async(SetParameters.Request(parameters=[Parameter(name=name,
                                                                             value=pv)]))
            assert self.wait_for(fut.done, timeout), f"{node}/set_parameters did not answer"
            return fut.result().results[0]
        finally:
            self.node.destroy_client(cli)

    def diag_values(self) -> dict[str, str]:
        for d in reversed(self.msgs("/diagnostics")):
            for st in d.status:
                if "tracking" in st.name:
                    return {kv.key: kv.value for kv in st.values}
        return {}

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2.0)
        try:
            self.node.destroy_node()
        finally:
            self.rclpy.try_shutdown(context=self.context)
