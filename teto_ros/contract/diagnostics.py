"""The tracker's ``/diagnostics``: health policy (levels and messages) and the message."""

from __future__ import annotations

from typing import Any, Iterable, Mapping

from teto_ros.contract.messages import make_header

# pipeline stages whose latency percentiles are reported ("publish": messages built and handed
# to the middleware, recorded by the node; "end_to_end": packet arrival -> flow published)
LATENCY_STAGES = ("decode", "stack", "estimate", "mask", "render", "total", "end_to_end",
                  "publish")

DIAG_OK, DIAG_WARN, DIAG_ERROR, DIAG_STALE = 0, 1, 2, 3


def diagnostic_level(level: int) -> Any:
    """DiagnosticStatus.level as rclpy wants it (the field is a ``byte``; rosbags takes an int).

    Args:
        level: DIAG_OK, DIAG_WARN, DIAG_ERROR or DIAG_STALE.

    Returns:
        The level as one byte.
    """
    return bytes([int(level)])


def make_diagnostics(
    factory: Any,
    t_ns: int,
    name: str,
    hardware_id: str,
    level: int,
    message: str,
    values: Mapping[str, Any] | Iterable[tuple[str, Any]],
) -> Any:
    """A diagnostic_msgs/DiagnosticArray with one status.

    Args:
        factory: a message factory (a ``byte_as_bytes`` attribute that is true makes the level
            a byte, as rclpy wants).
        t_ns: the header stamp in ns.
        name: ``DiagnosticStatus.name``.
        hardware_id: ``DiagnosticStatus.hardware_id``.
        level: DIAG_OK, DIAG_WARN, DIAG_ERROR or DIAG_STALE.
        message: the status message.
        values: key/values (a mapping or pairs); floats are written with 6 significant digits.

    Returns:
        The message.
    """
    items = values.items() if isinstance(values, Mapping) else values
    kvs = [factory("diagnostic_msgs/msg/KeyValue", key=str(k), value=_fmt(v)) for k, v in items]
    status = factory(
        "diagnostic_msgs/msg/DiagnosticStatus",
        level=diagnostic_level(level) if getattr(factory, "byte_as_bytes", False) else int(level),
        name=name, message=message, hardware_id=hardware_id, values=kvs,
    )
    return factory("diagnostic_msgs/msg/DiagnosticArray", header=make_header(factory, t_ns, ""),
                   status=[status])


def tracker_diagnostics(
    stats: Mapping[str, Any],
    prev: Mapping[str, Any] | None,
    dt_s: float,
    published: Mapping[str, int] | None = None,
    last_error: str | None = None,
) -> tuple[int, str, list[tuple[str, Any]], dict[str, Any]]:
    """The tracker's diagnostic status (ROS-free, shared by the node and ``teto track``).

    Warns when messages were lost, outputs dropped or faults counted since ``prev``; a stream
    restart (sequence and time going back together) is reported but does not warn. Warns
    while more than one publisher sends on the event topic (``stats["event_publishers"]``,
    counted by the node): their ``seq`` numbers interleave, and every switch from one to the
    other reads as a gap (``lost_messages``, up to the distance between the two numberings)
    or a ``seq_reset``, so those counts then exceed what was sent and are no loss count.

    Args:
        stats: :meth:`TrackingPipeline.stats`, plus ``event_publishers`` where known.
        prev: the ``new prev`` this function returned last time (None at first).
        dt_s: seconds since that report (for ``events_per_s``).
        published: messages sent per output topic, if counted.
        last_error: the pipeline's last error, if any.

    Returns:
        ``(level, message, key/values, new prev)``.
    """
    prev = prev or {"events_in": 0, "lost_messages": 0, "dropped_outputs": 0, "faults_total": 0}
    level, msgs = DIAG_OK, []
    # a seq reset together with a time reset is a restart of the stream (a looped bag, a
    # driver restart): reported (time_resets, fault_seq_reset), not a reason to warn
    seq_resets = int(dict(stats.get("faults", {})).get("seq_reset", 0))
    time_resets = int(stats.get("time_resets", 0))
    restarts = min(seq_resets, time_resets) - min(int(prev.get("seq_resets", 0)),
                                                  int(prev.get("time_resets", 0)))
    for key, what in (("lost_messages", "event messages lost"),
                      ("dropped_outputs", "outputs dropped (overload)"),
                      ("faults_total", "faults")):
        d = int(stats[key]) - int(prev[key])
        if key == "faults_total":
            d -= max(restarts, 0)
        if d > 0:
            level = DIAG_WARN
            msgs.append(f"{d} {what}")
    if restarts > 0:
        msgs.append(f"stream restarted ({restarts}x: seq and time went back)")
    publishers = stats.get("event_publishers")
    if publishers is not None and int(publishers) > 1:
        level = DIAG_WARN
        msgs.append(f"{int(publishers)} publishers on the event topic: their seq numbers "
                    "interleave, lost_messages and seq_reset count the switches (not losses)")
    if stats["messages"] == 0:
        msgs.append("no events yet")
    offset = None
    if stats.get("last_sensor_time_ns") is not None and stats.get("last_ros_time_ns") is not None:
        offset = int(stats["last_ros_time_ns"]) - int(stats["last_sensor_time_ns"])
    vals: list[tuple[str, Any]] = [
        ("events_per_s", (int(stats["events_in"]) - int(prev["events_in"])) / max(dt_s, 1e-9)),
        ("events_in", stats["events_in"]),
        ("messages", stats["messages"]),
        ("lost_messages", stats["lost_messages"]),
        ("outputs", stats["outputs"]),
        ("dropped_outputs", stats["dropped_outputs"]),
        ("empty_ticks", stats.get("empty_ticks", 0)),
        ("idle_skipped_outputs", stats.get("idle_skipped_outputs", 0)),
        ("faults", stats["faults_total"]),
        ("time_resets", stats["time_resets"]),
        ("clock_resyncs", stats["clock_resyncs"]),
        ("geometry_changes", stats["geometry_changes"]),
        ("width", stats["width"]),
        ("height", stats["height"]),
        ("backend", stats["backend"]),
        ("last_output_sensor_time_ns", stats.get("last_sensor_time_ns")),
        ("last_output_ros_time_ns", stats.get("last_ros_time_ns")),
        ("sensor_to_ros_offset_ns", offset),
    ]
    if publishers is not None:
        vals.append(("event_publishers", int(publishers)))
    for k, v in sorted(dict(stats.get("faults", {})).items()):
        vals.append((f"fault_{k}", v))
    for stage in LATENCY_STAGES:
        lat = stats.get(f"latency_{stage}")
        if lat:
            vals.append((f"{stage}_latency_p50_ms", lat["p50_ms"]))
            vals.append((f"{stage}_latency_p95_ms", lat["p95_ms"]))
    for k, v in (published or {}).items():
        vals.append((f"published_{k}", v))
    if last_error:
        vals.append(("last_error", last_error))
    new_prev = {k: stats[k] for k in ("events_in", "lost_messages", "dropped_outputs",
                                      "faults_total")}
    new_prev["seq_resets"] = seq_resets
    new_prev["time_resets"] = time_resets
    return level, "; ".join(msgs) or "ok", vals, new_prev


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


class DiagnosticsReporter:
    """The tracker's ``/diagnostics`` over time (the node and ``teto track`` alike): keeps
    the counts of the previous report, so each report says what went wrong since the last.

    Args:
        name: ``DiagnosticStatus.name`` (e.g. ``"tracker_node: tracking"``).
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self._prev: dict[str, Any] | None = None

    def values(self, stats: Mapping[str, Any], dt_s: float,
               published: Mapping[str, int] | None = None,
               last_error: str | None = None) -> tuple[int, str, list[tuple[str, Any]]]:
        """Level, message and key/values of a report now (see :func:`tracker_diagnostics`).

        Args:
            stats: :meth:`TrackingPipeline.stats`.
            dt_s: seconds since the previous report (for ``events_per_s``).
            published: messages sent per output topic, if counted.
            last_error: the pipeline's last error, if any.

        Returns:
            ``(level, message, values)``.
        """
        level, message, vals, self._prev = tracker_diagnostics(
            stats, self._prev, dt_s, published, last_error)
        return level, message, vals

    def message(self, factory: Any, t_ns: int, hardware_id: str, level: int, message: str,
                values: Iterable[tuple[str, Any]]) -> Any:
        """The DiagnosticArray of one report (from :meth:`values`), stamped ``t_ns``.

        Args:
            factory: the message factory.
            t_ns: header stamp (ns).
            hardware_id: ``DiagnosticStatus.hardware_id`` (the camera's frame id).
            level: ``DIAG_*`` level.
            message: the status message.
            values: key/value pairs.

        Returns:
            A diagnostic_msgs/DiagnosticArray of ``factory``.
        """
        return make_diagnostics(factory, t_ns, self.name, hardware_id, level, message, values)
