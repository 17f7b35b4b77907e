"""``tracker_node``: live event-camera motion estimation (thin rclpy shell around
:class:`teto_ros.motion.pipeline.TrackingPipeline`).

Subscribes to the event topic (BEST_EFFORT, KEEP_LAST(1000), like the drivers) and,
optionally, a camera image for overlays. The subscription callback only decodes and
buffers (cheap, in order); a worker thread runs the estimator (by default in a child
process, :mod:`teto_ros.motion.remote`) on the newest due output (older due outputs are
coalesced and counted as dropped), so the subscription never blocks; a publisher thread
sends each output while the next one is computed. Outputs run on an event-time clock and are
stamped with the ROS time of their event time (sensor time mapped through TimeSync). Everything is
published under ``~/`` (remappable); images are only rendered when someone subscribes. Diagnostics
go to ``/diagnostics`` at 1 Hz. See docs/nodes.md.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
from typing import Any

import rclpy
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from teto_ros import runtime
from teto_ros.contract.diagnostics import DiagnosticsReporter
from teto_ros.contract.downsample import check_downsample, transport_warning
from teto_ros.contract.errors import ConversionError
from teto_ros.contract.event_packet import parse_event_packet_cdr
from teto_ros.contract.messages import image_to_rgb
from teto_ros.contract.output import OutputSink, encode_output
from teto_ros.contract.stamps import stamp_to_ns
from teto_ros.contract.topics import (
    DIAGNOSTICS_QOS,
    DIAGNOSTICS_TOPIC,
    EVENT_PACKET_TYPE,
    EVENT_QOS,
    EVENT_TYPES,
    IMAGE_QOS,
    OUTPUT_QOS,
    OUTPUT_TOPICS,
    QosPreset,
)
from teto_ros.contract.params import (
    NODE_PARAM_SPECS,
    PARAM_SPECS,
    PARAMS,
    ParamSpec,
    PipelineConfig,
    PipelineConfigError,
    validate_value,
)
from teto_ros.motion.pipeline import TrackingPipeline, check_estimator
from teto_ros.nodes.rclpy_factory import RclpyFactory
from teto_ros.nodes.runner import accept_integers_for_doubles, run_node

def qos_profile(preset: QosPreset, depth: int | None = None) -> QoSProfile:
    """The rclpy QoSProfile of a contract preset (KEEP_LAST(depth),
    ``depth`` overriding its own)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST,
                      depth=int(preset.depth if depth is None else depth),
                      reliability=getattr(ReliabilityPolicy, preset.reliability.upper()),
                      durability=getattr(DurabilityPolicy, preset.durability.upper()))


def event_qos(depth: int = EVENT_QOS.depth) -> QoSProfile:
    """Driver-like QoS: BEST_EFFORT, KEEP_LAST(depth), VOLATILE."""
    return qos_profile(EVENT_QOS, depth)


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """The ROS parameter descriptor of a table entry (description, read-only, range, choices)."""
    d = ParameterDescriptor(name=spec.name, description=spec.description, read_only=spec.read_only)
    if spec.choices:
        d.additional_constraints = "one of: " + ", ".join(spec.choices)
    if spec.type is int and (spec.min is not None or spec.max is not None):
        d.integer_range = [IntegerRange(from_value=int(spec.min), to_value=int(spec.max), step=1)]
    elif spec.type is float and (spec.min is not None or spec.max is not None):
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.min),
                                                     to_value=float(spec.max), step=0.0)]
    return d


class _NodeSink(OutputSink):
    """:func:`encode_output` for the node: builds only what someone subscribes to, publishes,
    counts what was sent and records the end-to-end latency after the flow."""

    def __init__(self, node: "TrackerNode") -> None:
        super().__init__(node.factory, images_as_cdr=True)
        self._node = node

    def wants(self, name: str) -> bool:
        return self._node.pubs[name].get_subscription_count() > 0

    def put(self, name: str, t_ns: int, msg: Any) -> None:
        self._node.pubs[name].publish(msg)
        self._node._published[name] += 1

    def flow_sent(self, output: Any) -> None:
        if output.arrival is not None:
            self._node.pipeline.latency["end_to_end"].add(time.perf_counter() - output.arrival)


class TrackerNode(Node):
    """The ``tracker_node`` node (module docstring; parameters: the contract table,
    :data:`teto_ros.contract.params.PARAM_SPECS` and ``NODE_PARAM_SPECS``).

    Args:
        **kwargs: rclpy ``Node`` keyword arguments (``parameter_overrides``, ...).
    """
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("tracker_node", **kwargs)
        # ---- parameters (descriptors with ranges; refused values raise at declaration)
        values = {}
        # -p rate_hz:=30 (an integer) sets the double (rclpy alone refuses it)
        accept_integers_for_doubles(self, [s.name for s in PARAM_SPECS + NODE_PARAM_SPECS
                                           if s.type is float])
        for spec in PARAM_SPECS:
            values[spec.name] = self.declare_parameter(spec.name, spec.default,
                                                       _descriptor(spec)).value
        for spec in NODE_PARAM_SPECS:
            # descriptions and read-only flags only: the node checks the values
            self.declare_parameter(spec.name, spec.default, ParameterDescriptor(
                name=spec.name, description=spec.description, read_only=spec.read_only))
        # cross-field checks; raises PipelineConfigError
        self.config = PipelineConfig.from_mapping(values)
        _check_process_tuning(self)
        try:
            check_downsample(self.get_parameter("image_downsample").value)
        except ValueError as exc:
            raise PipelineConfigError(str(exc)) from None
        event_type = self.get_parameter("event_type").value
        if event_type not in EVENT_TYPES:
            raise PipelineConfigError("parameter 'event_type' must be one of "
                                      f"{list(EVENT_TYPES)}, got {event_type!r}")
        self._event_type = event_type

    def start(self) -> None:
        """Build the pipeline (its estimator process), subscriptions, publishers and threads;
        after :func:`tune_process`, whose settings the estimator process inherits."""
        event_type = self._event_type
        self.pipeline = TrackingPipeline(self.config,
                                         estimator_process=bool(
                                             self.get_parameter("estimator_process").value))
        # no topic carries the accumulated flow: do not compose it
        self.pipeline.want_flow_ref = False
        self.factory = RclpyFactory()
        self._frame_id = ""
        self._stop = threading.Event()
        self._due = threading.Event()
        self.add_on_set_parameters_callback(self._on_set_parameters)  # validates
        self.add_post_set_parameters_callback(self._after_set_parameters)  # applies

        # ---- subscriptions
        self._events_group = MutuallyExclusiveCallbackGroup()
        self._misc_group = MutuallyExclusiveCallbackGroup()
        mod, cls = EVENT_TYPES[event_type]
        msg_cls = getattr(__import__(mod, fromlist=[cls]), cls)
        depth = int(self.get_parameter("event_qos_depth").value)
        self._event_cls = msg_cls
        self._drain_max = int(self.get_parameter("drain_max").value)
        self._raw = (bool(self.get_parameter("raw_intake").value)
                     and event_type == EVENT_PACKET_TYPE)
        self._intake_callbacks = 0  # event callbacks run by the executor
        self._intake_taken = 0  # messages taken inside them (drained / polled)
        self._hold_s = float(self.get_parameter("intake_hold_ms").value) / 1000.0
        if not 0.0 <= self._hold_s <= 1.0:
            raise PipelineConfigError("parameter 'intake_hold_ms' must be in [0, 1000], got "
                                      f"{self._hold_s * 1e3}")
        self._poll_s = float(self.get_parameter("intake_poll_ms").value) / 1000.0
        if not 0.00001 <= self._poll_s <= 0.1:
            raise PipelineConfigError("parameter 'intake_poll_ms' must be in [0.01, 100], got "
                                      f"{self._poll_s * 1e3}")
        self._events_sub = self.create_subscription(msg_cls,
                                                    self.get_parameter("event_topic").value,
                                                    self._on_events_raw if self._raw
                                                    else self._on_events,
                                                    event_qos(depth),
                                                    callback_group=self._events_group,
                                                    raw=self._raw)
        image_topic = self.get_parameter("image_topic").value
        if image_topic:
            from sensor_msgs.msg import Image

            self.create_subscription(Image, image_topic, self._on_image,
                                     qos_profile(IMAGE_QOS),
                                     callback_group=self._misc_group)

        # ---- publishers
        from diagnostic_msgs.msg import DiagnosticArray

        out_depth = int(self.get_parameter("output_qos_depth").value)
        out_qos = qos_profile(OUTPUT_QOS, out_depth)
        self.pubs = {
            t.name: self.create_publisher(self.factory.cls(t.msgtype), f"~/{t.name}", out_qos)
            for t in OUTPUT_TOPICS
        }
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                              qos_profile(DIAGNOSTICS_QOS))
        self._diag_t = time.monotonic()
        self._diag = DiagnosticsReporter(f"{self.get_name()}: tracking")
        self._published = {t.name: 0 for t in OUTPUT_TOPICS}
        # images as CDR bytes (one copy of the pixels, no rclpy message object); ~/tracks_markers
        # too where the builder matches the installed Marker definition, message objects otherwise
        self._sink = _NodeSink(self)
        self._warned_geometry: tuple[int, int, int] | None = None  # (w, h, f) of the last check
        self._warned_publishers = False  # warned about several event publishers (till back to 1)
        if not self._sink.markers_as_cdr:
            self.get_logger().warning("~/tracks_markers: the installed visualization_msgs/Marker "
                                      "differs from the CDR builder's layout; publishing message "
                                      "objects (slower)")
        # on the steady clock: under use_sim_time a looped bag sends /clock back every loop, and
        # a timer on that clock never came round again (one /diagnostics in 5 min)
        self.create_timer(float(self.get_parameter("diagnostics_period_s").value),
                          self._publish_diagnostics,
                          callback_group=self._misc_group,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))

        # computed outputs waiting to be published
        self._pubq: queue.Queue = queue.Queue(maxsize=1)
        self._publisher = threading.Thread(target=self._publish_loop, name="tracker_publisher",
                                           daemon=True)
        self._publisher.start()
        self._worker = threading.Thread(target=self._work, name="tracker_worker", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"tracker_node: backend {self.config.backend}, N={self.config.n_events} "
            f"B={self.config.bins} rate {self.config.rate_hz} Hz, events from "
            f"{self.get_parameter('event_topic').value} [{event_type}]"
        )

    # ------------------------------------------------------------------ callbacks
    def _on_events(self, msg: Any) -> None:
        arrival = time.perf_counter()
        if not self._frame_id:
            try:
                self._frame_id = str(msg.header.frame_id)
            except AttributeError:
                pass
        self.pipeline.push_message(msg, arrival=arrival)
        self._drain(False, self.pipeline.push_message)

    def _drain(self, raw: bool, push) -> None:
        """Take what else is queued without going back through the executor, and keep polling for
        up to ``intake_hold_ms``: rclpy's per-callback overhead limits a callback-per-message
        subscriber far below what taking the queued messages directly reaches (docs/benchmarks.md,
        design measurements). Bounded per callback by ``drain_max`` messages."""
        n = 0
        self._intake_callbacks += 1
        t_end = time.perf_counter() + self._hold_s
        while n < self._drain_max:
            try:
                handle = self._events_sub.handle
                with handle:
                    # (its __enter__ returns None in this rclpy: call take on the handle itself)
                    got = handle.take_message(self._event_cls, raw)
            except Exception as exc:
                # API not available / subscription destroyed: fall back to callbacks
                self._drain_max = 0
                self.get_logger().warning(f"event drain disabled (one message per callback): "
                                          f"{type(exc).__name__}: {exc}")
                break
            if got is None:
                if self.pipeline.due_count() > 0:
                    self._due.set()
                if self._stop.is_set() or time.perf_counter() >= t_end:
                    break
                time.sleep(self._poll_s)
                continue
            push(got[0], arrival=time.perf_counter())
            n += 1
            self._intake_taken += 1
            if not self._due.is_set() and self.pipeline.due_count() > 0:
                self._due.set()  # wake the worker now, not at the end of the callback
        if self.pipeline.due_count() > 0:
            self._due.set()

    def _push_raw(self, raw: bytes, arrival: float | None = None) -> None:
        try:
            msg = parse_event_packet_cdr(raw)
        except ConversionError:
            # not what the parser expects (another CDR variant?): let rclpy deserialise it
            from rclpy.serialization import deserialize_message

            self.pipeline.pipeline_faults["cdr_fallback"] += 1
            try:
                msg = deserialize_message(raw, self._event_cls)
            except Exception:
                self.pipeline.pipeline_faults["bad_cdr"] += 1
                return
        if not self._frame_id:
            self._frame_id = str(msg.header.frame_id)
        self.pipeline.push_message(msg, arrival=arrival)

    def _on_events_raw(self, raw: bytes) -> None:
        """Raw intake (``raw_intake``): serialised bytes in, parsed without a message object."""
        self._push_raw(raw, time.perf_counter())
        self._drain(True, self._push_raw)

    def _on_image(self, msg: Any) -> None:
        try:
            self.pipeline.set_image(image_to_rgb(msg), stamp_to_ns(msg.header.stamp))
        except ConversionError as exc:
            self.pipeline.pipeline_faults["bad_image"] += 1
            self.get_logger().warning(f"image on {self.get_parameter('image_topic').value}: {exc}",
                                      throttle_duration_sec=5.0)

    def _config_with(self, params) -> PipelineConfig | None:
        """The pipeline configuration with the pipeline parameters among ``params`` changed
        (None when there are none); raises PipelineConfigError / ValueError for bad values."""
        changes = {p.name: validate_value(p.name, p.value) for p in params if p.name in PARAMS}
        if not changes:
            return None
        keep = ({} if "backend_options" in changes
                else {"backend_options": self.config.backend_options})
        return PipelineConfig.from_mapping({**self.config.as_dict(), **changes}, **keep)

    def _on_set_parameters(self, params) -> SetParametersResult:
        """Validate a parameter change (nothing is applied here: see _after_set_parameters)."""
        for p in params:
            if p.name == "marker_scale" and not (isinstance(p.value, float) and p.value > 0):
                return SetParametersResult(successful=False,
                                           reason="parameter 'marker_scale' must be a float > 0")
            if p.name == "image_downsample":
                try:
                    check_downsample(p.value)
                except ValueError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        try:
            new = self._config_with(params)
            c = self.config
            if new is not None and (new.backend, new.checkpoint, new.backend_options) != (
                    c.backend, c.checkpoint, c.backend_options):
                # a new estimator must build (bad options, missing weights): refused, not
                # half-applied; checked against the backend's option schema, nothing is built
                check_estimator(new)
        except (PipelineConfigError, ValueError) as exc:  # BackendError is a ValueError
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params) -> None:
        """Apply an accepted change to the pipeline (node parameters are read where used)."""
        try:
            new = self._config_with(params)
            if new is not None:
                self.pipeline.reconfigure(new)
                self.config = new
        except Exception as exc:  # validated before: only a failure to build can land here
            self.pipeline.last_error = f"{type(exc).__name__}: {exc}"
            self.get_logger().error(f"parameter change not applied: {type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------ worker
    def _wanted(self) -> set[str]:
        want = set()
        for name in ("motion_mask", "event_frame", "flow_viz", "tracks_viz", "tracks_markers"):
            if self.pubs[name].get_subscription_count() > 0:
                want.add({"motion_mask": "mask", "tracks_markers": "history"}.get(name, name))
        return want

    def _work(self) -> None:
        try:  # the ~/flow_viz kernel compiled or loaded before the first output, not during it
            from teto_ros.motion import flowviz

            flowviz.warm()
        except Exception as exc:
            # rendering then compiles on first use; nothing else depends on it
            self.get_logger().warning(f"flow_viz kernel warm-up failed: {type(exc).__name__}: "
                                      f"{exc}")
        while not self._stop.is_set():
            if not self._due.wait(0.05):
                continue
            self._due.clear()
            try:
                listened = any(pub.get_subscription_count() > 0 for pub in self.pubs.values())
            except Exception:  # RCLError: a stop signal shut the context down; teardown follows
                if not rclpy.ok() or self._stop.is_set():
                    return
                raise
            if not listened:
                self.pipeline.skip_due()  # lazy: nobody listens, compute nothing
                continue
            while not self._stop.is_set():
                try:
                    out = self.pipeline.process_latest(render=self._wanted())
                except Exception as exc:  # never let the worker die
                    if not rclpy.ok() or self._stop.is_set():
                        return  # the context went away under it (a stop signal): not a fault
                    self.pipeline.pipeline_faults[f"worker:{type(exc).__name__}"] += 1
                    self.get_logger().error(f"output failed: {type(exc).__name__}: {exc}",
                                            throttle_duration_sec=5.0)
                    break
                if out is None:
                    break
                # hand over to the publisher thread: the next output is computed while this one is
                # serialised and sent (blocks while the previous one is still being published)
                while not self._stop.is_set():
                    try:
                        self._pubq.put(out, timeout=0.1)
                        break
                    except queue.Full:
                        continue

    def _publish_loop(self) -> None:
        while True:
            out = self._pubq.get()
            if out is None:
                return
            try:
                t0 = time.perf_counter()
                self._publish(out)
                self.pipeline.latency["publish"].add(time.perf_counter() - t0)
            except Exception as exc:
                if not rclpy.ok():
                    return
                self.pipeline.pipeline_faults[f"publish:{type(exc).__name__}"] += 1
                self.get_logger().error(f"publish failed: {type(exc).__name__}: {exc}",
                                        throttle_duration_sec=5.0)

    def _publish(self, out) -> None:
        sink = self._sink
        sink.frame_id = self.get_parameter("frame_id").value or self._frame_id
        sink.marker_scale = float(self.get_parameter("marker_scale").value)
        sink.downsample = int(self.get_parameter("image_downsample").value)
        self._check_transport(out.width, out.height, sink.downsample)
        encode_output(out, sink)

    def _check_transport(self, width: int, height: int, factor: int) -> None:
        """Once per geometry and factor (the first output of a stream): one warning line when
        ``~/flow`` is too large for the DDS transport in use (:func:`transport_warning`)."""
        key = (int(width), int(height), int(factor))
        if key == self._warned_geometry:
            return
        self._warned_geometry = key
        line = transport_warning(*key)
        if line is not None:
            self.get_logger().warning(line)

    # ------------------------------------------------------------------ diagnostics
    def diagnostics_values(self) -> tuple[int, str, list[tuple[str, Any]]]:
        now = time.monotonic()
        dt = now - self._diag_t
        self._diag_t = now
        stats = self.pipeline.stats()
        stats["event_publishers"] = n_pub = self.count_publishers(self._events_sub.topic_name)
        if n_pub > 1 and not self._warned_publishers:
            self._warned_publishers = True
            self.get_logger().warning(
                f"{n_pub} publishers on {self._events_sub.topic_name}: their packets interleave "
                "(events mix; seq switches count as lost_messages / seq_reset): one event "
                "stream per topic")
        elif n_pub <= 1:
            self._warned_publishers = False
        level, message, vals = self._diag.values(stats, dt, self._published,
                                                 self.pipeline.last_error)
        vals = (list(vals) + [("intake_callbacks", self._intake_callbacks),
                              ("intake_taken", self._intake_taken)])
        return level, message, vals

    def _publish_diagnostics(self) -> None:
        level, message, vals = self.diagnostics_values()
        now = self.get_clock().now().nanoseconds
        self.diag_pub.publish(self._diag.message(self.factory, now,
                                                 self._frame_id or "event_camera",
                                                 level, message, vals))

    def shutdown(self) -> None:
        self._stop.set()
        self._due.set()
        self._worker.join(timeout=5.0)
        try:  # the output being handed over is published, then the publisher stops
            self._pubq.put(None, timeout=5.0)
        except queue.Full:
            pass
        self._publisher.join(timeout=5.0)
        self.pipeline.close()


def _check_process_tuning(node: Node) -> None:
    """Refuse bad process-tuning parameters at start (PipelineConfigError)."""
    gil_ms = float(node.get_parameter("gil_switch_interval_ms").value)
    if not (gil_ms == 0.0 or 0.01 <= gil_ms <= 100.0):
        raise PipelineConfigError("parameter 'gil_switch_interval_ms' must be 0 or in [0.01, "
                                  f"100], got {gil_ms}")
    cv_threads = int(node.get_parameter("cv_threads").value)
    if cv_threads < -1 or cv_threads > 256:
        raise PipelineConfigError("parameter 'cv_threads' must be -1 or in [0, 256], got "
                                  f"{cv_threads}")


def tune_process(node: Node) -> None:
    """Process-wide settings from the node's parameters: the thread switch interval, OpenCV
    threads (also for the estimator process, through the environment) and glibc malloc
    retention (before the estimator process starts, which inherits it)."""
    gil_ms = float(node.get_parameter("gil_switch_interval_ms").value)
    if gil_ms > 0:
        sys.setswitchinterval(gil_ms / 1000.0)
    cv_threads = int(node.get_parameter("cv_threads").value)
    if cv_threads >= 0:
        import cv2

        cv2.setNumThreads(cv_threads)
        os.environ[runtime.CV_THREADS_ENV] = str(cv_threads)  # for the estimator process
    if bool(node.get_parameter("keep_freed_memory").value):
        applied, line = runtime.keep_freed_memory()
        (node.get_logger().info if applied else node.get_logger().warning)(line)


def make_tracker_node(**kwargs: Any) -> TrackerNode:
    """The node with its parameters checked, the process tuned, then started."""
    node = TrackerNode(**kwargs)
    try:
        tune_process(node)
        node.start()
    except BaseException:
        node.destroy_node()
        raise
    return node


def main(argv: list[str] | None = None) -> int:
    """Run ``tracker_node`` until a stop signal (process tuning first, then the node).

    Args:
        argv: the command line, ROS arguments included (None: ``sys.argv``).

    Returns:
        The exit code: 0 on a clean stop, 2 for invalid parameters or backend (one line on
        stderr).
    """
    def spin(node) -> None:
        if not rclpy.ok():  # a stop signal came while the node was being built
            return
        threads = int(node.get_parameter("executor_threads").value)
        executor = (MultiThreadedExecutor(num_threads=threads) if threads > 1
                    else SingleThreadedExecutor())
        executor.add_node(node)
        executor.spin()

    # invalid parameters / backend: one clear line, exit 2
    return run_node("tracker_node", argv, make_tracker_node, spin, close=lambda n: n.shutdown(),
                    user_errors=(PipelineConfigError, ValueError))

if __name__ == "__main__":
    sys.exit(main(sys.argv))
