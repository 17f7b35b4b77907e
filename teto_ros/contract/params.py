"""The tracker's parameters: one table for the pipeline and the node (ROS-free).

Each parameter has a type, a default, a range (inclusive) or choices, a description and
flags: ``restart`` (a change at run time restarts the stream), ``rebuilds_estimator`` (a
change makes a new estimator) and ``read_only`` (the node refuses changes at run time).
``tracker_node`` declares its ROS parameters from :data:`PARAM_SPECS` and
:data:`NODE_PARAM_SPECS` (descriptors with the ranges), ``config/tracker.yaml`` lists the
same names (checked by the tests), and :class:`PipelineConfig` is built from
:data:`PARAM_SPECS` (its fields and defaults are the table's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, make_dataclass
from dataclasses import fields as dc_fields
from typing import Any, Mapping

import numpy as np

from teto_ros.contract.topics import EVENT_TYPES

class PipelineConfigError(ValueError):
    """A pipeline parameter is out of range or of the wrong type."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: type, default, range (inclusive) or choices, and a description.

    The node declares its ROS parameters from this table (with descriptors and ranges),
    ``config/tracker.yaml`` lists the same names, and :meth:`PipelineConfig.validate`
    enforces the same rules.
    """

    name: str
    type: type
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    step: float | None = None
    choices: tuple[str, ...] | None = None
    restart: bool = True  # changing it at run time re-initialises the pipeline
    rebuilds_estimator: bool = False  # changing it at run time makes a new estimator
    read_only: bool = False  # the node refuses changes at run time


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("backend", str, "classical",
              "motion backend: 'classical' (weight-free) or 'teto' (needs a checkpoint)",
              choices=("classical", "teto"), rebuilds_estimator=True),
    ParamSpec("backend_options", str, "{}",
              "backend-specific options as a JSON object, e.g. '{\"preset\": \"accurate\"}' for "
              "the classical backend's more accurate, slower setting (docs/motion.md); '{}' = "
              "the backend's defaults", rebuilds_estimator=True),
    ParamSpec("checkpoint", str, "", "path of the TETO checkpoint (backend 'teto'); empty = none",
              rebuilds_estimator=True),
    ParamSpec("device", str, "auto", "torch device for learned backends: auto, cpu, cuda, cuda:N",
              rebuilds_estimator=True),
    ParamSpec("n_events", int, 300_000,
              "N: number of most recent events per stack (paper: 300000)",
              min=1_000, max=10_000_000, step=1),
    ParamSpec("bins", int, 10,
              "B: temporal bins with exponentially growing event counts (paper: 10)",
              min=1, max=16, step=1),
    ParamSpec("stack_mode", str, "sum",
              "per-bin accumulation: 'sum' of polarities or 'latest' polarity",
              choices=("sum", "latest")),
    ParamSpec("rate_hz", float, 30.0, "output rate in event time (Hz)", min=0.5, max=1000.0),
    ParamSpec("buffer_events", int, 0, "rolling buffer capacity in events; 0 = automatic (2 N)",
              min=0, max=100_000_000, step=1),
    ParamSpec("max_tracks", int, 256, "maximum number of tracked query points", min=0, max=20_000,
              step=1, rebuilds_estimator=True),
    ParamSpec("seeding", str, "grid", "automatic query seeding: grid, corners or none",
              choices=("grid", "corners", "none"), rebuilds_estimator=True),
    ParamSpec("grid_spacing", float, 0.0,
              "seed spacing / minimum distance between tracks in px; 0 = from max_tracks",
              min=0.0, max=1000.0, rebuilds_estimator=True),
    ParamSpec("reseed_every", int, 1, "re-seed dead tracks every this many outputs", min=1,
              max=10_000, step=1, rebuilds_estimator=True),
    ParamSpec("min_confidence", float, 0.3,
              "a seeded track whose confidence stays below this dies",
              min=0.0, max=1.0, rebuilds_estimator=True),
    ParamSpec("mask_enabled", bool, True, "compute the event motion mask", restart=False),
    ParamSpec("mask_n_wide", int, 10_000, "motion mask wide window (events; paper: 10000)",
              min=10, max=10_000_000, step=1),
    ParamSpec("mask_n_narrow", int, 1_000, "motion mask narrow window (events; paper: 1000)",
              min=1, max=10_000_000, step=1),
    ParamSpec("render_events", int, 30_000, "events shown in ~/event_frame (most recent)",
              min=100, max=10_000_000, step=1, restart=False),
    ParamSpec("history_length", int, 10, "outputs kept per track for trails in overlays/markers",
              min=0, max=1000, step=1, restart=False),
    ParamSpec("max_gap_s", float, 1.0,
              "event-time gap after which the output clock re-synchronises (s)",
              min=0.01, max=3600.0),
    ParamSpec("backward_reset_ms", float, 10.0,
              "sensor time going back more than this restarts the stream (ms)",
              min=0.0, max=1e6),
    ParamSpec("max_width", int, 4096,
              "messages claiming a wider sensor are refused (fault geometry_too_large)",
              min=1, max=65535, step=1),
    ParamSpec("max_height", int, 4096,
              "messages claiming a taller sensor are refused (fault geometry_too_large)",
              min=1, max=65535, step=1),
)
PARAMS: dict[str, ParamSpec] = {p.name: p for p in PARAM_SPECS}

# node-level parameters (not part of the pipeline); the node checks the ones without a range
NODE_PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("event_topic", str, "/event_camera/events", "event topic to subscribe to",
              read_only=True),
    ParamSpec("event_type", str, "event_camera_msgs/msg/EventPacket",
              "event message type: " + ", ".join(EVENT_TYPES), read_only=True),
    ParamSpec("image_topic", str, "",
              "optional sensor_msgs/Image topic used as overlay background; empty = none",
              read_only=True),
    ParamSpec("event_qos_depth", int, 1000,
              "KEEP_LAST depth of the BEST_EFFORT event subscription",
              read_only=True),
    ParamSpec("frame_id", str, "",
              "frame_id of the outputs; empty = the event messages' frame_id"),
    ParamSpec("marker_scale", float, 0.001, "metres per pixel in ~/tracks_markers"),
    ParamSpec("image_downsample", int, 1,
              "publish the image topics (~/flow, ~/flow_viz, ~/motion_mask, ~/event_frame, "
              "~/tracks_viz) at 1/f of the sensor resolution, f = 1, 2 or 4 (f^2 fewer bytes; "
              "~/flow in pixels of the smaller image; tracks stay in sensor pixels): large images "
              "over an untuned DDS transport are fragmented and lost (docs/nodes.md)"),
    ParamSpec("diagnostics_period_s", float, 1.0, "period of /diagnostics", read_only=True),
    ParamSpec("output_qos_depth", int, 5, "KEEP_LAST depth of the RELIABLE output publishers",
              read_only=True),
    ParamSpec("drain_max", int, 500,
              "event messages taken per callback straight from the subscription queue (0 = one "
              "message per callback through the executor)", read_only=True),
    ParamSpec("intake_hold_ms", float, 50.0,
              "the event callback keeps taking messages (polling the subscription every "
              "intake_poll_ms) for up to this long before it returns to the executor; 0 = return "
              "as soon as the queue is empty. Going back through rclpy's executor for every 1 ms "
              "packet costs more CPU (and GIL) than handling the packet", read_only=True),
    ParamSpec("estimator_process", bool, True,
              "run the motion estimator in its own process (teto_ros.motion.remote): the event "
              "intake and the estimator then do not share one Python interpreter (docs/nodes.md); "
              "outputs are the same. false = a thread", read_only=True),
    ParamSpec("intake_poll_ms", float, 2.0,
              "while holding (intake_hold_ms), how often the empty subscription queue is polled "
              "(ms); each poll wakes the interpreter, so shorter costs CPU for at most this much "
              "latency", read_only=True),
    ParamSpec("raw_intake", bool, True,
              "event_camera_msgs/EventPacket only: take the serialised CDR bytes and parse them "
              "directly (no rclpy message object, payload not copied); false = typed rclpy "
              "messages. Unparsable bytes fall back to rclpy deserialisation (counted as fault "
              "cdr_fallback)",
              read_only=True),
    ParamSpec("gil_switch_interval_ms", float, 0.0,
              "Python thread switch interval (sys.setswitchinterval) in ms; 0 = Python's default "
              "(5 ms). Shorter lets the estimation worker get the GIL back sooner after each "
              "native call (OpenCV, numba, numpy) while the intake thread is "
              "busy", read_only=True),
    ParamSpec("cv_threads", int, -1,
              "OpenCV worker threads (cv2.setNumThreads) of this process and of the estimator "
              "process; -1 = OpenCV's default (one per core)", read_only=True),
    ParamSpec("keep_freed_memory", bool, True,
              "glibc malloc keeps freed memory for reuse (mallopt M_MMAP_THRESHOLD 32 MB, "
              "M_TRIM_THRESHOLD 512 MB, also exported to the estimator process) instead of "
              "returning it to the kernel, so the multi-MB buffers of every output are not "
              "page-faulted in again each time; false = glibc's defaults", read_only=True),
    ParamSpec("executor_threads", int, 1,
              "callback threads: 1 = SingleThreadedExecutor (estimation has its own worker thread "
              "anyway), >1 = MultiThreadedExecutor", read_only=True),
)
NODE_PARAMS: dict[str, ParamSpec] = {p.name: p for p in NODE_PARAM_SPECS}


def validate_value(name: str, value: Any) -> Any:
    """Check one pipeline parameter against its :data:`PARAM_SPECS` entry.

    Args:
        name: the parameter name.
        value: the value (bools are not accepted as numbers).

    Returns:
        The value converted to the parameter's type.

    Raises:
        PipelineConfigError: an unknown name, a wrong type, a non-finite float, a value
            outside the range or the choices, or ``backend_options`` that is not a JSON object.
    """
    spec = PARAMS.get(name)
    if spec is None:
        raise PipelineConfigError(
            f"unknown tracker parameter {name!r}; known: {', '.join(PARAMS)}")
    if spec.type is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise PipelineConfigError(f"parameter {name!r} must be a bool, got {value!r}")
        return bool(value)
    if spec.type is int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise PipelineConfigError(f"parameter {name!r} must be an integer, got {value!r}")
        value = int(value)
    elif spec.type is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise PipelineConfigError(f"parameter {name!r} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise PipelineConfigError(f"parameter {name!r} must be finite, got {value!r}")
    elif spec.type is str:
        if not isinstance(value, str):
            raise PipelineConfigError(f"parameter {name!r} must be a string, got {value!r}")
        if name == "backend_options":
            parse_backend_options(value)
        if spec.choices and value not in spec.choices:
            raise PipelineConfigError(f"parameter {name!r} must be one of {list(spec.choices)}, "
                                      f"got {value!r}")
    if spec.min is not None and value < spec.min:
        raise PipelineConfigError(f"parameter {name!r} = {value} is below its minimum {spec.min}")
    if spec.max is not None and value > spec.max:
        raise PipelineConfigError(f"parameter {name!r} = {value} is above its maximum {spec.max}")
    return value


def parse_backend_options(text: str) -> dict:
    """Parse the ``backend_options`` parameter.

    Args:
        text: a JSON object ("" counts as ``{}``).

    Returns:
        The options dict.

    Raises:
        PipelineConfigError: not valid JSON, or not an object.
    """
    import json

    try:
        value = json.loads(text or "{}")
    except ValueError as exc:
        raise PipelineConfigError(f"parameter 'backend_options' is not valid JSON ({exc}): "
                                  f"{text!r}") from None
    if not isinstance(value, dict):
        raise PipelineConfigError("parameter 'backend_options' must be a JSON object, got "
                                  f"{text!r}")
    return value


class _PipelineConfigMethods:
    """What :class:`PipelineConfig` adds to its fields (made from :data:`PARAM_SPECS`)."""

    def validate(self) -> "PipelineConfig":
        """Check every field against the table and the cross-field rules.

        Returns:
            ``self``, with each value converted to its declared type.

        Raises:
            PipelineConfigError: a value out of range, of the wrong type, or inconsistent.
        """
        for f in dc_fields(self):
            if f.name == "backend_options":
                if not isinstance(self.backend_options, dict):
                    raise PipelineConfigError("backend_options must be a mapping")
                continue
            setattr(self, f.name, validate_value(f.name, getattr(self, f.name)))
        if self.mask_n_narrow > self.mask_n_wide:
            raise PipelineConfigError(
                f"mask_n_narrow ({self.mask_n_narrow}) must not exceed mask_n_wide "
                f"({self.mask_n_wide})"
            )
        if self.buffer_events and self.buffer_events < self.n_events:
            raise PipelineConfigError(f"buffer_events ({self.buffer_events}) must be 0 or >= "
                                      f"n_events ({self.n_events})")
        return self

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any] | None = None,
                     **overrides: Any) -> "PipelineConfig":
        """Build from a mapping of pipeline parameters; unknown keys are errors.

        Args:
            values: e.g. the pipeline part of the ``ros__parameters`` of config/tracker.yaml
                (``backend_options`` as a JSON string or a dict).
            overrides: further values, applied last.

        Returns:
            A validated :class:`PipelineConfig`.

        Raises:
            PipelineConfigError: an unknown key or a bad value.
        """
        merged = dict(values or {})
        merged.update(overrides)
        if isinstance(merged.get("backend_options"), str):  # the ROS / YAML form: a JSON object
            merged["backend_options"] = parse_backend_options(merged["backend_options"])
        known = {f.name for f in dc_fields(cls)}
        unknown = sorted(set(merged) - known)
        if unknown:
            raise PipelineConfigError(f"unknown tracker parameter(s) {unknown}; known: "
                                      f"{', '.join(sorted(known))}")
        return cls(**merged).validate()

    def as_dict(self) -> dict[str, Any]:
        """The ROS parameters (every field but ``backend_options``) by name."""
        return {f.name: getattr(self, f.name) for f in dc_fields(self)
                if f.name != "backend_options"}

    @property
    def capacity(self) -> int:
        """Rolling buffer capacity in events (``buffer_events``, or 2 x the largest window)."""
        return (int(self.buffer_events) if self.buffer_events
                else int(2 * max(self.n_events, self.mask_n_wide * 2)))

    @property
    def period_ns(self) -> int:
        """Output period in ns of event time."""
        return int(round(1e9 / self.rate_hz))


# fields and defaults from the table, in its order; backend_options is held parsed (a dict of
# extra keyword arguments for the backend constructor), the others as their declared type
PipelineConfig = make_dataclass(
    "PipelineConfig",
    [(s.name, s.type, field(default=s.default)) for s in PARAM_SPECS
     if s.name != "backend_options"]
    + [("backend_options", dict, field(default_factory=dict))],
    bases=(_PipelineConfigMethods,),
)
PipelineConfig.__module__ = __name__  # (make_dataclass's module= needs Python 3.12) for pickling
PipelineConfig.__doc__ = """The pipeline's configuration: one field per :data:`PARAM_SPECS` entry
(same name, type and default), ``backend_options`` as a dict. Build with
:meth:`from_mapping` (validated)."""
