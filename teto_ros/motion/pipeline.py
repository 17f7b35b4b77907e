"""The tracking pipeline shared by ``tracker_node`` and ``teto track`` (ROS-free).

    event messages -> StreamDecoder -> TimeSync + EventBuffer -> (event-time clock)
        -> exp_stack -> Estimator.step -> motion mask / renderings -> PipelineOutput

Time: the output clock runs on *event* (sensor) time, so replay at any rate, pauses and
sim time all give the same outputs. Output k is due at ``t0 + k / rate`` (``t0`` = time
of the first event after a (re)start) once an event at or after that time has arrived.
Each output is stamped with the ROS time of its event time (sensor time mapped through
:class:`teto_ros.events.timesync.TimeSync`); the raw sensor time is kept too.

Two ways to drive it:

* offline (``teto track``, tests): ``push_message`` then ``process_due()`` — every due
  output in order, nothing dropped;
* live (the node): a subscription thread calls ``push_message`` (decode on arrival, cheap),
  a worker thread calls ``process_latest()``, which takes only the newest due output and
  counts the older due ones as ``dropped_outputs`` (coalescing under overload) when their
  period held events, else as ``empty_ticks`` (a quiet stretch or garbage time words: no
  output was lost).

Robustness: bad packets are counted by the decoder (``faults``) and never raise; a
geometry change re-initialises buffer, clock and estimator; sensor time jumping backwards
by more than ``backward_reset_ms`` (publisher restart, bag loop) restarts the stream
(``time_resets``); a forward gap longer than ``max_gap_s`` between events re-synchronises the
clock (on the same 1/rate grid) instead of producing a burst of outputs over the gap
(``clock_resyncs``). Either jump must
be confirmed by the next message, otherwise the jumping message is dropped as garbage
(``time_jump_rejected``).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator

import numpy as np

from teto_ros.contract.params import PARAMS, PipelineConfig, PipelineConfigError
from teto_ros.contract.stamps import header_stamp_ns
from teto_ros.events.types import EVENT_DTYPE
from teto_ros.motion.base import Estimator, StackSpec
from teto_ros.motion.clock import EventClock, Tick
from teto_ros.motion.rendering import OVERLAYS, OverlayRenderer, Overlays, TrackTrails
from teto_ros.motion.stats import LATENCY_STAGES, LatencyWindow


@dataclass
class PipelineOutput:
    """Everything computed for one output time."""

    index: int  # output number since the pipeline was created
    t_sensor_ns: int  # event (sensor) time of the output
    t_ros_ns: int  # its ROS time (TimeSync)
    width: int
    height: int
    motion: Any  # teto_ros.motion.base.MotionOutput
    n_events: int  # events in the stack
    mask: np.ndarray | None = None  # (H, W) bool
    # the causal mask describes a slightly earlier time (see docs/nodes.md)
    mask_t_sensor_ns: int = 0
    mask_t_ros_ns: int = 0
    event_frame: np.ndarray | None = None  # (H, W, 3) uint8
    flow_viz: np.ndarray | None = None  # (H, W, 3) uint8
    tracks_viz: np.ndarray | None = None  # (H, W, 3) uint8
    # id -> (K, 2) recent positions (render "history")
    history: dict[int, np.ndarray] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)  # seconds
    arrival: float | None = None  # time.perf_counter() when the message that made it due arrived

    @property
    def flow(self) -> np.ndarray:
        """The step flow (H, W, 2) float32 from the previous output."""
        return self.motion.flow

    @property
    def tracks(self) -> Any:
        """The tracks (:class:`teto_ros.motion.base.TrackSet`) at this output."""
        return self.motion.tracks


# what ``render`` may ask for; "history" = the per-track
# trails snapshot (``PipelineOutput.history``)
RENDERABLE = ("mask", "event_frame", "flow_viz", "tracks_viz", "history")


# ---------------------------------------------------------------------------
# adapters to the event core


#: the most outputs one input message can make due (TrackingPipeline.max_outputs_per_message)
MAX_OUTPUTS_PER_MESSAGE = 1000
#: coalesced ticks checked for events one by one (TrackingPipeline._ticks_with_events)
MAX_DROPPED_CHECKED = 4096


def _geometry(msg: Any) -> tuple[int, int] | None:
    w, h = getattr(msg, "width", None), getattr(msg, "height", None)
    if w is None or h is None:
        return None
    return int(w), int(h)


def make_estimator(config: PipelineConfig, process: bool = False) -> Estimator:
    """The estimator a configuration asks for, with its QueryManager.

    Args:
        config: the pipeline configuration (backend, options, query seeding).
        process: run it in a child process (:class:`teto_ros.motion.remote.ProcessEstimator`).

    Returns:
        The estimator (not reset).

    Raises:
        BackendError: the backend does not exist or cannot be built (bad options:
            :class:`~teto_ros.motion.base.BackendOptionError`).
    """
    from teto_ros.motion.base import get_backend
    from teto_ros.motion.queries import QueryManager

    cfg, qcfg = _estimator_options(config)
    c = config
    if process:
        from teto_ros.motion.remote import ProcessEstimator

        return ProcessEstimator(c.backend, options=cfg, query_cfg=qcfg)
    return get_backend(c.backend, queries=QueryManager(**qcfg), **cfg)


def _estimator_options(c: PipelineConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """The backend options and the QueryManager options of a configuration."""
    qcfg = dict(max_queries=c.max_tracks, seeding=c.seeding, min_confidence=c.min_confidence,
                reseed_every=c.reseed_every,
                min_distance=c.grid_spacing if c.grid_spacing > 0 else None)
    cfg: dict[str, Any] = {}
    if c.backend == "teto":
        cfg.update(checkpoint=c.checkpoint or None, device=c.device, bins=c.bins)
    cfg.update(c.backend_options)
    return cfg, qcfg


def check_estimator(config: PipelineConfig) -> None:
    """Check, without building anything, that :func:`make_estimator` would accept ``config``'s
    backend, checkpoint and options (:func:`~teto_ros.motion.base.check_backend`: the name in
    the registry, the options against the backend's schema, a checkpoint's header).

    Args:
        config: the pipeline configuration.

    Raises:
        BackendError: the reason, one line.
    """
    from teto_ros.motion.base import check_backend

    check_backend(config.backend, _estimator_options(config)[0])


@dataclass(frozen=True)
class _Work:
    """What one output is computed from, taken under the lock (a consistent snapshot)."""

    tick: Tick
    window: np.ndarray  # a copy of the newest events up to the tick (stack, mask, event frame)
    generation: int  # stream generation: the estimator is reset when it changes
    n_held: int  # events in the stack at the tick
    width: int
    height: int
    config: PipelineConfig
    end: int = 0  # stream position after the window's newest event (incremental stacking)


class TrackingPipeline:
    """Buffer -> stacks -> estimator -> mask -> outputs, on an event-time clock (thread-safe).

    Args:
        config: the configuration (defaults: :class:`PipelineConfig`'s).
        estimator: an estimator to use instead of building the configured one (the caller
            owns it: :meth:`close` does not close it).
        width: image width, to start the stream before the first message (with ``height``).
        height: image height.
        estimator_process: run the backend in a child process
            (:class:`teto_ros.motion.remote.ProcessEstimator`; the live node does, so that
            message intake and estimation do not share an interpreter); outputs are the same.
    """

    def __init__(self, config: PipelineConfig | None = None, estimator: Any = None,
                 width: int | None = None, height: int | None = None,
                 estimator_process: bool = False) -> None:
        from teto_ros.events.buffer import EventBuffer
        from teto_ros.events.codecs import StreamDecoder
        from teto_ros.events.timesync import TimeSync

        self._EventBuffer = EventBuffer
        self._StreamDecoder = StreamDecoder
        self._TimeSync = TimeSync
        self.config = (config or PipelineConfig()).validate()
        self._lock = threading.RLock()
        self.estimator_process = bool(estimator_process)
        # replaced estimators, closed by the compute thread when it is done with them
        self._retired: list = []
        self._in_use: Any = None  # the estimator a compute thread is stepping now
        self._estimator = estimator if estimator is not None else self._make_estimator()
        self._own_estimator = estimator is None
        self.decoder = StreamDecoder()
        # the decoder keeps the topic's TimeSync (fed by every message); push_events feeds it too
        self.timesync = getattr(self.decoder, "timesync", None) or TimeSync()
        self.buffer = EventBuffer(self.config.capacity)
        self.width: int | None = None
        self.height: int | None = None
        self._generation = 0  # bumped on every stream (re)start
        # (estimator object id, stream generation) last reset
        self._est_generation: tuple = (None, -1)
        # ((w, h, n, bins, mode), ExpStacker) of the last output
        self._stacker: tuple | None = None
        self.clock = EventClock(self.config.period_ns)
        self._outputs = 0
        self._trails = TrackTrails(self.config.history_length)  # ~/tracks_markers trails
        self._renderer = OverlayRenderer(self.config.history_length)
        self._suspect: tuple | None = None  # a message whose time jump awaits confirmation
        self.latest_image: np.ndarray | None = None  # newest camera frame for overlays (RGB)
        # (ROS stamp ns or None, rgb)
        self._images: collections.deque = collections.deque(maxlen=8)
        self.last_error: str | None = None
        self.last_sensor_ns: int | None = None
        self.last_ros_ns: int | None = None
        # counters
        self.messages = 0
        self.events_in = 0
        self.bytes_in = 0
        self.dropped_outputs = 0  # due outputs with events, coalesced by a lagging worker
        self.empty_ticks = 0  # coalesced ticks whose period held no event (nothing to compute)
        self.idle_skipped = 0  # outputs not computed because nobody subscribed
        self.skipped_outputs = 0  # ticks beyond the per-message cap (max_outputs_per_message)
        self.time_resets = 0
        self.clock_resyncs = 0
        self.geometry_changes = 0
        self.pipeline_faults: collections.Counter = collections.Counter()
        self.latency = {k: LatencyWindow() for k in LATENCY_STAGES}
        # False: outputs carry no accumulated flow (``motion.flow_ref`` None) and the estimator
        # skips composing it; the node sets this (it publishes no flow_ref)
        self.want_flow_ref = True
        if width is not None and height is not None:
            self._start_stream(int(width), int(height))

    # ------------------------------------------------------------------ construction
    def _make_estimator(self) -> Estimator:
        return make_estimator(self.config, process=self.estimator_process)

    def close(self) -> None:
        """Release the estimator's resources (its child process with ``estimator_process``)."""
        with self._lock:
            ests = self._retired + ([self._estimator] if self._own_estimator else [])
            self._retired = []
        for est in ests:
            est.close()

    @property
    def estimator(self) -> Estimator:
        """The current estimator (reconfigure() may replace it)."""
        return self._estimator

    def reconfigure(self, config: PipelineConfig) -> None:
        """Apply a new configuration.

        A change of a ``rebuilds_estimator`` parameter makes a new estimator (the old one is
        closed by the compute thread when it is done with it); a change of a ``restart``
        parameter restarts the stream.

        Args:
            config: the new configuration (validated here).

        Raises:
            PipelineConfigError: a bad value.
            BackendError: the new estimator cannot be built.
        """
        config = config.validate()
        idle = []
        with self._lock:
            old = self.config
            changed = {k for k, v in config.as_dict().items() if old.as_dict()[k] != v}
            if config.backend_options != old.backend_options:
                changed.add("backend_options")
            self.config = config
            self.clock.period_ns = config.period_ns
            self._trails.length = self._renderer.history_length = config.history_length
            if not changed:
                return
            if any(PARAMS[k].restart for k in changed):
                if any(PARAMS[k].rebuilds_estimator for k in changed) and self._own_estimator:
                    self._retired.append(self._estimator)  # may be mid-step in the compute thread
                    self._estimator = self._make_estimator()
                    # one not being stepped now is closed at once (its process and memory go
                    # now, not at the next output: no events, no output, a process per change)
                    idle = [e for e in self._retired if e is not self._in_use]
                    self._retired = [e for e in self._retired if e is self._in_use]
                self.buffer = self._EventBuffer(config.capacity)
                if self.width is not None:
                    self._start_stream(self.width, self.height)
        for e in idle:
            e.close()

    # ------------------------------------------------------------------ input
    def _start_stream(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self.buffer.clear()
        self.clock.restart(self.config.period_ns)
        self._trails.clear()
        self._renderer.clear()
        self._suspect = None
        self._generation += 1

    def _geometry_ok(self, width: int, height: int) -> bool:
        """(Under the lock.) False, counted and explained, for a geometry beyond the limits: a
        bogus 65535x65535 would make every stack and image gigabytes."""
        c = self.config
        if width <= c.max_width and height <= c.max_height:
            return True
        self.pipeline_faults["geometry_too_large"] += 1
        self.last_error = (f"a message claims a {width}x{height} sensor, beyond max_width x "
                           f"max_height ({c.max_width}x{c.max_height}): refused")
        return False

    def push_message(self, msg: Any, arrival: float | None = None) -> int:
        """Decode one event message (EventPacket / EventArray / legacy array) and buffer it.

        Never raises for bad packets: the decoder counts them.

        Args:
            msg: the message (rclpy, rosbags, or a parsed
                :class:`~teto_ros.contract.event_packet.EventPacketView`).
            arrival: when it arrived (``time.perf_counter()``; default now), for latencies.

        Returns:
            The number of CD events added.
        """
        arrival = time.perf_counter() if arrival is None else arrival
        t0 = time.perf_counter()
        with self._lock:
            self.messages += 1
            try:
                self.bytes_in += (len(getattr(msg, "events", b"")) if hasattr(msg, "encoding")
                                  else 0)
            except TypeError:
                pass
            geom = _geometry(msg)
            if geom is not None and not self._geometry_ok(*geom):
                return 0
            try:
                decoded = self.decoder.decode_message(msg)
            except Exception as exc:  # the decoder should never raise; be safe anyway
                self.pipeline_faults[f"decoder_exception:{type(exc).__name__}"] += 1
                return 0
            events = getattr(decoded, "events", None)
            if (geom is not None and geom[0] > 0 and geom[1] > 0
                and geom != (self.width, self.height)):
                if self.width is not None:
                    self.geometry_changes += 1
                self._start_stream(*geom)
            if events is None or len(events) == 0:
                self.latency["decode"].add(time.perf_counter() - t0)
                return 0
            if getattr(self.decoder, "timesync", None) is not self.timesync:
                stamp = header_stamp_ns(msg)
                if stamp is not None:
                    self.timesync.update(stamp, int(events["t"][0]))
            n = self._append(events, arrival)
            self.latency["decode"].add(time.perf_counter() - t0)
            return n

    def push_events(self, events: np.ndarray, width: int, height: int, stamp_ns: int | None = None,
                    arrival: float | None = None) -> int:
        """Buffer already decoded events.

        Args:
            events: EVENT_DTYPE events, in time order.
            width: sensor width (a change restarts the stream).
            height: sensor height.
            stamp_ns: the message's header stamp (ROS time), fed to the TimeSync.
            arrival: when they arrived (``time.perf_counter()``; default now).

        Returns:
            The number of events added (0 while a time jump awaits confirmation).

        Raises:
            PipelineConfigError: ``events`` does not have EVENT_DTYPE.
        """
        if events.dtype != EVENT_DTYPE:
            raise PipelineConfigError("push_events: events must have EVENT_DTYPE, got "
                                      f"{events.dtype}")
        arrival = time.perf_counter() if arrival is None else arrival
        with self._lock:
            if not self._geometry_ok(int(width), int(height)):
                return 0
            if (width, height) != (self.width, self.height):
                if self.width is not None:
                    self.geometry_changes += 1
                self._start_stream(int(width), int(height))
            if len(events) == 0:
                return 0
            if stamp_ns is not None:
                self.timesync.update(int(stamp_ns), int(events["t"][0]))
            return self._append(events, arrival)

    def _append(self, events: np.ndarray, arrival: float) -> int:
        """Buffer one message's events, checking every step between consecutive events.

        A discontinuity inside the message (a step forward beyond ``max_gap_s`` or back beyond
        ``backward_reset_ms``, e.g. a corrupted evt3 time word) splits it: the events before it
        are buffered, the ones after it go through the same confirmation as a message that
        jumps (:meth:`_append_part`). A part with a second discontinuity is garbage (a real
        restart or pause is one step) and is dropped (``time_jump_rejected``).
        """
        t = events["t"]
        if len(t) > 1:
            c = self.config
            d = np.diff(t)
            cut = np.flatnonzero((d > int(c.max_gap_s * 1e9))
                                 | (d < -int(c.backward_reset_ms * 1e6)))
            if cut.size:
                k = int(cut[0]) + 1
                n = self._append_part(events[:k], arrival)
                if cut.size > 1:
                    self.pipeline_faults["time_jump_rejected"] += 1
                    self.pipeline_faults["events_rejected"] += len(events) - k
                    return n
                return n + self._append_part(events[k:], arrival)
        return self._append_part(events, arrival)

    def _append_part(self, events: np.ndarray, arrival: float) -> int:
        """Buffer a continuous run of events, with a one-message confirmation of time jumps.

        A message whose first event is more than ``max_gap_s`` ahead of the newest buffered
        event, or more than ``backward_reset_ms`` behind it, is held back: if the next message
        continues from it, the jump is real (restart / gap) and both are applied; if the next
        message continues the old timeline, the held one was garbage (e.g. corrupt evt3 time
        words) and is dropped (``time_jump_rejected``), so one bad packet cannot reset tracking.
        """
        c = self.config
        t_first, t_end = int(events["t"][0]), int(events["t"][-1])
        t_last = self.buffer.t_last if len(self.buffer) else None
        back_ns, gap_ns = int(c.backward_reset_ms * 1e6), int(c.max_gap_s * 1e9)
        if self._suspect is not None:
            sus_events, sus_end, sus_arrival = self._suspect
            self._suspect = None
            if sus_end - back_ns <= t_first <= sus_end + gap_ns:  # confirmed: the stream jumped
                self._apply(sus_events, sus_arrival, t_last)
                return self._apply(events, arrival, self.buffer.t_last)
            self.pipeline_faults["time_jump_rejected"] += 1
            self.pipeline_faults["events_rejected"] += len(sus_events)
        if t_last is not None and (t_first > t_last + gap_ns or t_first < t_last - back_ns):
            self._suspect = (events, t_end, arrival)
            return 0
        return self._apply(events, arrival, t_last)

    def _apply(self, events: np.ndarray, arrival: float, t_last: int | None) -> int:
        c = self.config
        t_first, t_end = int(events["t"][0]), int(events["t"][-1])
        if t_last is not None and t_first < t_last - int(c.backward_reset_ms * 1e6):
            self.time_resets += 1
            self._start_stream(self.width, self.height)
            t_last = None
        elif t_last is not None and t_first < t_last:
            self.pipeline_faults["time_backwards_small"] += 1
        self.buffer.append(events)
        self.events_in += len(events)
        gap = t_last is not None and t_first - t_last > int(c.max_gap_s * 1e9)  # the stream paused
        t_before = t_last
        t_last = max(t_end, t_last) if t_last is not None else t_end
        if self.clock.advance(t_first, t_last, arrival, gap):
            self.clock_resyncs += 1
        self._cap_due(t_before, t_last)
        return len(events)

    def max_outputs_per_message(self) -> int:
        """How many outputs one message may make due.

        Returns:
            The outputs of a pause up to ``max_gap_s`` at ``rate_hz`` (longer ones
            re-synchronise the clock), at least 8, at most :data:`MAX_OUTPUTS_PER_MESSAGE`.
        """
        c = self.config
        return int(min(MAX_OUTPUTS_PER_MESSAGE, max(8, math.ceil(c.max_gap_s * c.rate_hz) + 1)))

    def _cap_due(self, t_before: int | None, t_last: int) -> None:
        """(Under the lock.) Bound the outputs one message makes due.

        Only the ticks this message reached count (``t_before`` < tick <= ``t_last``): ticks a
        lagging live worker has not taken yet are coalesced by ``process_latest`` as usual.
        When it made more than the cap due, the oldest due ones are skipped until ``cap``
        remain (``skipped_outputs``; ``outputs_capped`` counts the messages).
        """
        clock = self.clock
        n_due = clock.due_count(t_last)
        cap = self.max_outputs_per_message()
        if n_due - clock.due_count(t_before) > cap:
            skip = n_due - cap
            clock.next_tick += skip * clock.period_ns
            self.skipped_outputs += skip
            self.pipeline_faults["outputs_capped"] += 1

    def set_image(self, rgb: np.ndarray | None, stamp_ns: int | None = None) -> None:
        """A camera frame for overlays.

        Overlays use the newest frame stamped at or before the output's ROS time (the newest
        one when no stamps are given).

        Args:
            rgb: (H, W, 3) uint8 RGB, or None to forget every frame.
            stamp_ns: its header stamp (ROS time ns), if known.
        """
        if rgb is None:
            self.latest_image = None
            self._images.clear()
            return
        self.latest_image = rgb
        self._images.append((None if stamp_ns is None else int(stamp_ns), rgb))

    def _image_for(self, t_ros_ns: int) -> np.ndarray | None:
        best = None
        for stamp, img in list(self._images):
            if stamp is None or stamp <= t_ros_ns:
                best = img
        if best is None and self._images:  # every frame is newer: take the oldest
            best = self._images[0][1]
        return best

    # ------------------------------------------------------------------ clock
    def _t_last(self) -> int | None:
        return int(self.buffer.t_last) if len(self.buffer) else None

    def due_count(self) -> int:
        """How many outputs are due now.

        Returns:
            The number of ticks for which events at or after the tick have arrived.
        """
        with self._lock:
            return self.clock.due_count(self._t_last())

    def _take_tick(self, latest: bool) -> _Work | None:
        """Under the lock: choose the output time, advance the clock, copy the events needed."""
        with self._lock:
            tick = self.clock.take(self._t_last(), latest)
            if tick is None:
                return None
            if tick.dropped:
                busy = self._ticks_with_events(tick.t_sensor_ns, tick.dropped)
                self.dropped_outputs += busy
                self.empty_ticks += tick.dropped - busy
            c = self.config
            est = self._estimator
            n_stack = c.n_events
            if est.events_only:  # copy only the newest events the estimator reads
                n_stack = min(c.n_events, max(1, int(est.events_needed(c.n_events, c.bins))))
            need = max(n_stack, 2 * c.mask_n_wide + 1, c.render_events)
            t = tick.t_sensor_ns
            return _Work(tick=tick, window=self.buffer.window_before(t, need, copy=True),
                         generation=self._generation,
                         n_held=min(c.n_events, self.buffer.index_of_time(t)),
                         width=self.width, height=self.height, config=c,
                         end=self.buffer.position(t))

    def _ticks_with_events(self, t_taken: int, n: int) -> int:
        """(Under the lock.) How many of the ``n`` ticks before ``t_taken`` had events in
        their period (``(t - period, t]``): only those are outputs dropped for lack of time.
        Ticks over a stretch without events (a quiet scene, or event time pushed ahead by
        garbage time words) had nothing to compute (``empty_ticks``). Checked for the newest
        :data:`MAX_DROPPED_CHECKED` ticks whose period the buffer still holds (a binary
        search each); older ones count as dropped."""
        period = self.clock.period_ns
        t_held = self.buffer.t_first  # periods starting before it are not held any more
        idx = self.buffer.index_of_time
        hi = idx(t_taken - period)  # events up to the newest dropped tick
        for j in range(1, min(int(n), MAX_DROPPED_CHECKED) + 1):
            t_start = t_taken - (j + 1) * period
            if t_held is None or t_start < t_held:
                break
            lo = idx(t_start)
            n -= hi == lo  # no event in (t_start, t_start + period]
            hi = lo
        return int(n)

    def skip_due(self) -> int:
        """Consume the due outputs without computing them (nobody listens: the node is lazy).

        The estimator restarts at the next computed output.

        Returns:
            How many outputs were skipped.
        """
        with self._lock:
            n = self.clock.skip(self._t_last())
            if n:
                self.idle_skipped += n
                self._generation += 1
                self._trails.clear()
                self._renderer.clear()
            return n

    def iter_due(self, render: Iterable[str] = RENDERABLE) -> Iterator[PipelineOutput]:
        """Offline driving: yield every due output in order, one at a time.

        Args:
            render: what to render besides flow and tracks: names from :data:`RENDERABLE`.

        Yields:
            Each due output, computed when the caller asks for it.
        """
        while True:
            out = self._process(latest=False, render=render)
            if out is None:
                return
            yield out

    def process_due(self, render: Iterable[str] = RENDERABLE) -> list[PipelineOutput]:
        """Offline driving: produce every due output in order (nothing dropped).

        Args:
            render: what to render besides flow and tracks: names from :data:`RENDERABLE`.

        Returns:
            The outputs, oldest first (empty when none is due; see :meth:`iter_due`).
        """
        return list(self.iter_due(render))

    def process_latest(self, render: Iterable[str] = RENDERABLE) -> PipelineOutput | None:
        """Live driving: produce the newest due output; older due ones are dropped (counted).

        Args:
            render: what to render besides flow and tracks: names from :data:`RENDERABLE`.

        Returns:
            The output, or None when none is due (or the estimator failed: ``last_error``).
        """
        return self._process(latest=True, render=render)

    # ------------------------------------------------------------------ compute
    def _process(self, latest: bool, render: Iterable[str]) -> PipelineOutput | None:
        """One output, phase by phase: take a tick (under the lock), then without the lock
        estimate, mask, render, and stamp the output."""
        work = self._take_tick(latest)
        if work is None:
            return None
        render = set(render)
        t_start = time.perf_counter()
        timing: dict[str, float] = {}
        with self._lock:
            est = self._estimator  # reconfigure() may swap it from another thread meanwhile
            self._in_use = est
        try:
            motion = self._estimate(work, timing, est)
        finally:
            with self._lock:
                self._in_use = None
            self._close_retired()
        if motion is None:
            return None
        mask, mask_t = self._motion_mask(work, render, timing)
        history = self._update_trails(motion.tracks, render)
        overlays = self._render(work, motion, render, timing)
        timing["total"] = time.perf_counter() - t_start
        for k, v in timing.items():
            self.latency[k].add(v)
        return self._output(work, motion, mask, mask_t, history, overlays, timing)

    def _close_retired(self) -> None:
        """Close the estimators replaced by reconfigure() that no step is using."""
        if self._retired:
            with self._lock:
                old = [e for e in self._retired if e is not self._in_use]
                self._retired = [e for e in self._retired if e is self._in_use]
            for e in old:
                e.close()

    def _estimate(self, work: _Work, timing: dict[str, float], est: Estimator) -> Any:
        """Stack the events (unless the estimator builds its own input from them) and step the
        estimator; None after an estimator error (counted, kept in ``last_error``)."""
        c, w, h = work.config, work.width, work.height
        if (id(est), work.generation) != self._est_generation:
            est.reset(w, h)
            self._est_generation = (id(est), work.generation)
        est.want_flow_ref = self.want_flow_ref
        window = work.window
        stack_events = window[-c.n_events:] if len(window) > c.n_events else window
        t0 = time.perf_counter()
        # An estimator with ``events_only`` (classical) builds the few stack channels it uses from
        # the events itself, equal to the stack's: the full (H, W, B) stack is not built at all.
        events_only = est.events_only and len(stack_events) > 0
        if events_only:
            stack = None
        else:
            # one reusable stacker per geometry: with the stream position it applies only the
            # events that entered or left each stack since the last output; its output is valid
            # until the next output is computed (estimators do not keep the stack)
            # a new stream: rebuild
            key = (w, h, c.n_events, c.bins, c.stack_mode, work.generation)
            if self._stacker is None or self._stacker[0][:-1] != key[:-1]:
                from teto_ros.events.stack import ExpStacker

                self._stacker = (key, ExpStacker(w, h, n=c.n_events, bins=c.bins,
                                                 mode=c.stack_mode))
            elif self._stacker[0] != key:
                self._stacker[1].restart()
                self._stacker = (key, self._stacker[1])
            stack = self._stacker[1](stack_events, end=work.end)
        timing["stack"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        tick = work.tick.t_sensor_ns
        try:
            if events_only:
                motion = est.step(None, tick, events=stack_events,
                                  stack_spec=StackSpec(c.n_events, c.bins, c.stack_mode))
            else:
                motion = est.step(stack, tick, events=stack_events)
        except Exception as exc:  # count and carry on: the node must stay up
            self.pipeline_faults[f"estimator:{type(exc).__name__}"] += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return None
        timing["estimate"] = time.perf_counter() - t0
        return motion

    def _motion_mask(self, work: _Work, render: set[str], timing: dict[str, float]
                     ) -> tuple[np.ndarray | None, int | None]:
        if not (work.config.mask_enabled and "mask" in render):
            return None, None
        t0 = time.perf_counter()
        mask, mask_t = self._mask(work.window, work.tick.t_sensor_ns, work.width, work.height)
        timing["mask"] = time.perf_counter() - t0
        return mask, mask_t

    def _update_trails(self, tracks: Any, render: set[str]) -> dict[int, np.ndarray]:
        """Advance the trails (markers and tracks_viz); the markers' snapshot if asked for."""
        self._trails.update(tracks)
        self._renderer.observe(tracks, render)
        return self._trails.snapshot() if "history" in render else {}

    def _render(self, work: _Work, motion: Any, render: set[str],
                timing: dict[str, float]) -> Overlays:
        t0 = time.perf_counter()
        tick = work.tick.t_sensor_ns
        overlays = self._renderer.render(
            render, work.window[-work.config.render_events:], motion, work.width, work.height,
            background=lambda: self._image_for(self._to_ros(tick)))
        if render & set(OVERLAYS):
            timing["render"] = time.perf_counter() - t0
        return overlays

    def _output(self, work: _Work, motion: Any, mask: np.ndarray | None, mask_t: int | None,
                history: dict[int, np.ndarray], overlays: Overlays,
                timing: dict[str, float]) -> PipelineOutput:
        """Stamp the output (sensor -> ROS time under the lock) and number it."""
        tick = work.tick.t_sensor_ns
        with self._lock:
            t_ros = self._to_ros(tick)
            mask_ros = self._to_ros(mask_t) if mask_t is not None else t_ros
            self.last_sensor_ns, self.last_ros_ns = tick, t_ros
            index = self._outputs
            self._outputs += 1
        return PipelineOutput(
            index=index, t_sensor_ns=int(tick), t_ros_ns=t_ros, width=work.width,
            height=work.height,
            motion=motion, n_events=int(work.n_held), mask=mask,
            mask_t_sensor_ns=mask_t if mask_t is not None else int(tick), mask_t_ros_ns=mask_ros,
            event_frame=overlays.event_frame, flow_viz=overlays.flow_viz,
            tracks_viz=overlays.tracks_viz,
            history=history, timing=timing, arrival=work.tick.arrival,
        )

    def _to_ros(self, t_sensor_ns: int) -> int:
        """Sensor -> ROS time; identity while no header stamp
        has been seen (push_events without stamps)."""
        if not getattr(self.timesync, "initialized", True):
            return int(t_sensor_ns)
        return int(self.timesync.to_ros(int(t_sensor_ns)))

    def _mask(self, window: np.ndarray, tick: int, w: int,
              h: int) -> tuple[np.ndarray, int | None]:
        """Causal event motion mask from the events before ``tick``: the paper's two-scale mask
        at the delayed centre ``t_c`` whose after-windows are already held (see
        teto_ros.events.mask.motion_mask_causal). Returns (mask, t_c)."""
        from teto_ros.events.mask import motion_mask_causal

        c = self.config
        recent = window[-(c.mask_n_wide * 2 + 1):]
        mask, t_c = motion_mask_causal(recent, w, h, n_wide=c.mask_n_wide,
                                       n_narrow=c.mask_n_narrow)
        return np.asarray(mask, bool), (None if t_c is None else int(t_c))

    # ------------------------------------------------------------------ reporting
    @property
    def outputs(self) -> int:
        """Outputs produced since the pipeline was made."""
        return self._outputs

    def faults(self) -> dict[str, int]:
        """Decoder faults by kind plus pipeline faults.

        Returns:
            Fault name -> count.
        """
        out: dict[str, int] = {}
        dec = getattr(self.decoder, "faults", None)
        if dec:
            out.update({str(k): int(v) for k, v in dict(dec).items()})
        for k, v in self.pipeline_faults.items():
            out[k] = out.get(k, 0) + int(v)
        return out

    @property
    def next_due_sensor_ns(self) -> int | None:
        """Event time at which the next output becomes due (None before the first events)."""
        with self._lock:
            return self.clock.next_tick

    @property
    def lost_messages(self) -> int:
        """Event messages lost (sequence gaps seen by the decoder)."""
        return int(self.decoder.lost_messages)

    def stats(self) -> dict[str, Any]:
        """The pipeline's state, as ``/diagnostics`` reports it.

        See :func:`teto_ros.contract.diagnostics.tracker_diagnostics`.

        Returns:
            Counters, geometry, backend, last output times and ``latency_<stage>``
            percentiles (ms) per stage.
        """
        with self._lock:
            s: dict[str, Any] = {
                "messages": self.messages,
                "events_in": self.events_in,
                "bytes_in": self.bytes_in,
                "outputs": self._outputs,
                "dropped_outputs": self.dropped_outputs,
                "empty_ticks": self.empty_ticks,
                "idle_skipped_outputs": self.idle_skipped,
                "skipped_outputs": self.skipped_outputs,
                "lost_messages": self.lost_messages,
                "faults_total": int(sum(self.faults().values())),
                "faults": self.faults(),
                "time_resets": self.time_resets,
                "clock_resyncs": self.clock_resyncs,
                "geometry_changes": self.geometry_changes,
                "width": self.width,
                "height": self.height,
                "backend": getattr(self._estimator, "name", self.config.backend),
                "last_sensor_time_ns": self.last_sensor_ns,
                "last_ros_time_ns": self.last_ros_ns,
            }
        for k, lw in self.latency.items():
            s[f"latency_{k}"] = lw.summary_ms()
        return s
