"""``interpolation_node``: camera frames at K times their rate from the events between them.

A thin rclpy shell around :class:`teto_ros.vfi.pipeline.InterpolationPipeline` (the core
that ``teto interpolate`` runs). Publishes ``~/image`` (``sensor_msgs/Image``, the input's
encoding): every input frame unchanged at its own stamp and ``factor - 1`` new frames between
each pair at ``t0 + i (t1 - t0) // factor`` (the images' clock), and ``/diagnostics``.

- **offline** (parameter ``bag`` set): reads the bag (topics found by type, else
  ``image_topic`` / ``event_topic``), publishes the frames as they are made, optionally
  writes ``out_bag`` (the ``teto interpolate`` layout) and ``video`` (H.264), then exits.
- **live** (``bag`` empty): subscribes ``image_topic`` and ``event_topic`` (BEST_EFFORT,
  KEEP_LAST like the drivers) and publishes each interval's frames as soon as its closing
  frame and the events up to it have arrived (at most ``event_wait_s`` after the frame:
  then with the events that are in); backend ``splat`` by default. Intervals that arrive
  while one is being computed wait in a queue of ``max_pending`` images; older ones are
  dropped and counted.

Parameters: ``config/interpolation.yaml``, ``docs/vfi.md``.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import time
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from teto_ros.contract import diagnostics as diag
from teto_ros.contract import messages as msgs
from teto_ros.contract.stamps import stamp_to_ns
from teto_ros.nodes.rclpy_factory import RclpyFactory
from teto_ros.nodes.runner import run_node
from teto_ros.vfi.pipeline import NODE_PARAMS as PARAMS


def _image_qos() -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


class InterpolationNode(Node):
    """The node (module docstring); work happens in a worker thread."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("interpolation_node", **kwargs)
        from teto_ros.vfi.base import VfiError

        p = {}
        for name, (default, desc) in PARAMS.items():
            p[name] = self.declare_parameter(
                name, default, ParameterDescriptor(description=desc, read_only=True)
            ).value
        self.p = p
        if not 1 <= int(p["factor"]) <= 64:
            raise VfiError(f"interpolation_node: factor must be in 1..64, got {p['factor']}")
        try:
            self.options = json.loads(p["backend_options"] or "{}")
        except json.JSONDecodeError as exc:
            raise VfiError(f"interpolation_node: backend_options is not JSON: {exc}") from None
        if not isinstance(self.options, dict):
            raise VfiError("interpolation_node: backend_options must be a JSON object")
        self.factory = RclpyFactory()
        self.pub = self.create_publisher(
            self.factory.cls("sensor_msgs/msg/Image"), "~/image", _image_qos()
        )
        self.diag_pub = self.create_publisher(
            self.factory.cls("diagnostic_msgs/msg/DiagnosticArray"), "/diagnostics", 10
        )
        self.stats = {
            "images_in": 0,
            "frames_out": 0,
            "intervals": 0,
            "dropped_images": 0,
            "faults": 0,
            "events_in": 0,
        }
        self.latency: list[float] = []
        self.last_error = ""
        self.done = threading.Event()
        self.rc = 0
        self.summary: dict | None = None
        self._stop = threading.Event()
        # on the steady clock, as tracker_node's (sim time goes back when a bag loops)
        self.create_timer(float(p["diagnostics_period_s"]), self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        if p["bag"]:
            self._worker = threading.Thread(target=self._run_bag, daemon=True)
        else:
            self._setup_live()
            self._worker = threading.Thread(target=self._run_live, daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ output
    def _publish(self, frame, encoding: str, frame_id: str) -> None:
        fid = self.p["frame_id"] or frame_id
        self.pub.publish(
            msgs.make_image(
                self.factory, msgs.image_fields(frame.image, encoding), frame.stamp_ns, fid
            )
        )
        self.stats["frames_out"] += 1

    # ------------------------------------------------------------------ offline
    def _run_bag(self) -> None:
        from teto_ros.commands.interpolate import run_interpolate

        try:
            self.summary = run_interpolate(
                self.p["bag"],
                self.p["out_bag"] or None,
                int(self.p["factor"]),
                video=self.p["video"] or None,
                side_by_side=bool(self.p["side_by_side"]),
                backend=self.p["backend"],
                backend_options=self.options,
                images_topic=self._bag_topic("image"),
                events_topic=self._bag_topic("event"),
                progress=False,
                on_frame=self._publish,
            )
            self.stats["intervals"] = self.summary["intervals"]
            self.stats["images_in"] = self.summary["input_frames"]
            self.stats["events_in"] = self.summary["events_in"]
            self.get_logger().info(
                f"{self.summary['input_frames']} -> {self.summary['output_frames']} frames "
                f"(x{self.summary['factor']}, {self.summary['backend']}) from {self.p['bag']}"
            )
        except (ValueError, FileNotFoundError) as exc:
            self.last_error = str(exc)
            self.get_logger().error(str(exc))
            self.rc = 2
        finally:
            self.done.set()

    def _bag_topic(self, kind: str) -> str | None:
        """The image/event topic for the bag: by type when unique, else the parameter."""
        from teto_ros.datasets import open_source

        with open_source(self.p["bag"]) as r:
            if kind == "image":
                n = sum(t.msgtype == "sensor_msgs/msg/Image" for t in r.topics)
            else:
                n = len(r.event_topics)
        return None if n <= 1 else self.p[f"{kind}_topic"]

    # ------------------------------------------------------------------ live
    def _setup_live(self) -> None:
        from teto_ros.contract.topics import EVENT_TYPES
        from teto_ros.events.codecs import StreamDecoder
        from teto_ros.nodes.tracker_node import event_qos
        from teto_ros.vfi.base import VfiError, make_interpolator
        from teto_ros.vfi.pipeline import InterpolationPipeline

        et = self.p["event_type"]
        if et not in EVENT_TYPES:
            raise VfiError(
                f"interpolation_node: event_type {et!r} is not one of {', '.join(EVENT_TYPES)}"
            )
        self.decoder = StreamDecoder()
        self.interp = make_interpolator(self.p["backend"], **self.options)
        self.pipe = InterpolationPipeline(
            self.interp,
            int(self.p["factor"]),
            to_sensor=self.decoder.timesync.to_sensor,
            wait_context=False,
        )
        self._lock = threading.Lock()
        self._images: queue.Queue = queue.Queue(maxsize=max(1, int(self.p["max_pending"])))
        self._frame_id = ""
        self._encoding = None
        self.create_subscription(
            self.factory.cls(et), self.p["event_topic"], self._on_events, event_qos()
        )
        self.create_subscription(
            self.factory.cls("sensor_msgs/msg/Image"),
            self.p["image_topic"],
            self._on_image,
            _image_qos(),
        )

    def _on_events(self, msg: Any) -> None:
        d = self.decoder.decode_message(msg)
        with self._lock:
            self.pipe.push_events(d.events, self.decoder.width, self.decoder.height)
        self.stats["events_in"] += int(len(d.events))

    def _on_image(self, msg: Any) -> None:
        self.stats["images_in"] += 1
        try:
            self._images.put_nowait(msg)
        except queue.Full:  # overload: drop the oldest waiting image, keep the newest
            try:
                self._images.get_nowait()
                self.stats["dropped_images"] += 1
            except queue.Empty:
                pass
            self._images.put_nowait(msg)

    def _run_live(self) -> None:
        from teto_ros.vfi.video import to_rgb

        wait_s = max(0.0, float(self.p["event_wait_s"]))
        closed_at = None  # when the pending interval's closing image was taken
        while not self._stop.is_set():
            try:
                msg = self._images.get(timeout=0.02 if closed_at is not None else 0.1)
            except queue.Empty:
                msg = None
            if msg is None:  # no new image: an interval waiting for its events may be due
                if closed_at is not None:
                    force = time.perf_counter() - closed_at > wait_s
                    closed_at = self._process(force, closed_at)
                continue
            try:
                if msg.encoding not in ("rgb8", "bgr8", "mono8"):
                    raise ValueError(f"image encoding {msg.encoding!r} is not rgb8, bgr8 or mono8")
                img = msgs.image_to_array(msg)
                to_rgb(img, msg.encoding)
                if self._encoding is None:
                    self._encoding, self._frame_id = msg.encoding, str(msg.header.frame_id)
                with self._lock:
                    out = self.pipe.push_frame(img, stamp_to_ns(msg.header.stamp))
                self._emit(out)
                closed_at = self._process(False, time.perf_counter())
            except Exception as exc:  # a bad frame is counted and skipped; the node goes on
                closed_at = None
                self._fault(exc)

    def _process(self, force: bool, closed_at: float) -> float | None:
        """Process the intervals that are ready (all of them when ``force``) and publish
        their frames; returns ``closed_at`` while an interval still waits, else None."""
        try:
            with self._lock:
                out = self.pipe.process_ready(force=force)
                waiting = self.pipe.pending
            if out:  # latency: from taking the closing image to the frames' publication
                self.latency.append(time.perf_counter() - closed_at)
                self.latency = self.latency[-100:]
                self.stats["intervals"] += sum(not f.interpolated for f in out)
            self._emit(out)
            return closed_at if waiting else None
        except Exception as exc:  # a bad interval is counted and skipped; the node goes on
            self._fault(exc)
            return None

    def _emit(self, out) -> None:
        for f in out:
            self._publish(f, self._encoding, self._frame_id)

    def _fault(self, exc: Exception) -> None:
        self.stats["faults"] += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        self.get_logger().warning(self.last_error, throttle_duration_sec=5.0)
        if hasattr(self, "pipe"):
            self._reset_pipeline()

    def _reset_pipeline(self) -> None:
        from teto_ros.vfi.pipeline import InterpolationPipeline

        with self._lock:
            self.pipe = InterpolationPipeline(
                self.interp,
                int(self.p["factor"]),
                to_sensor=self.decoder.timesync.to_sensor,
                wait_context=False,
            )

    # ------------------------------------------------------------------ diagnostics
    def diagnostics_values(self) -> tuple[int, str, list[tuple[str, Any]]]:
        """(level, message, key/values) of the node's diagnostic status."""
        lat = np.asarray(self.latency) * 1e3 if self.latency else None
        level, msg = diag.DIAG_OK, "ok"
        if self.stats["faults"] or self.stats["dropped_images"]:
            level = diag.DIAG_WARN
            msg = f"{self.stats['faults']} faults, {self.stats['dropped_images']} images dropped"
        if self.last_error and self.rc:
            level, msg = diag.DIAG_ERROR, self.last_error
        vals = [(k, v) for k, v in self.stats.items()]
        vals += [
            ("mode", "bag" if self.p["bag"] else "live"),
            ("backend", self.p["backend"]),
            ("factor", int(self.p["factor"])),
            ("interval_latency_p50_ms", None if lat is None else float(np.percentile(lat, 50))),
            ("interval_latency_p95_ms", None if lat is None else float(np.percentile(lat, 95))),
            ("last_error", self.last_error),
        ]
        return level, msg, vals

    def _publish_diagnostics(self) -> None:
        level, message, vals = self.diagnostics_values()
        now = self.get_clock().now().nanoseconds
        self.diag_pub.publish(
            diag.make_diagnostics(
                self.factory,
                now,
                f"{self.get_name()}: interpolation",
                "camera",
                level,
                message,
                vals,
            )
        )

    def shutdown(self) -> None:
        """Stop the worker."""
        self._stop.set()
        self._worker.join(timeout=5.0)


def main(argv: list[str] | None = None) -> int:
    """Entry point (``ros2 run teto_ros interpolation_node``)."""
    holder: dict = {}

    def make():
        holder["node"] = InterpolationNode()
        return holder["node"]

    def spin(node) -> None:
        from rclpy.executors import SingleThreadedExecutor

        ex = SingleThreadedExecutor()
        ex.add_node(node)
        while rclpy.ok() and not (node.p["bag"] and node.done.is_set()):
            ex.spin_once(timeout_sec=0.1)
        if node.p["bag"]:
            node._publish_diagnostics()

    rc = run_node("interpolation_node", argv, make, spin, close=lambda n: n.shutdown())
    node = holder.get("node")
    return rc or (node.rc if node is not None else 0)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
