"""Streaming frame interpolation: images and events in, the higher-rate frame sequence out.

The ROS-free core shared by ``teto interpolate`` and ``interpolation_node``. Feed it images
(with their header stamps, the *image clock*) and decoded events (sensor time) in any
interleaving; it cuts the stream into intervals between consecutive images and emits, in
time order, every input frame unchanged at its own stamp and ``factor - 1`` new frames
between each pair at ``s0 + i (s1 - s0) // factor`` (image clock, integer ns).

The image clock is mapped to the events' clock by ``to_sensor(stamp_ns)`` (for a bag: the
event topic's :class:`~teto_ros.events.timesync.TimeSync`), evaluated when an interval is
processed; one offset per interval, so the targets keep their exact spacing.

Two modes:

- offline (``wait_context=True``): an interval is processed once ``context_events`` events
  after its closing frame have arrived (or at :meth:`finish`), so the event images and masks
  at the closing frame are complete;
- live (``wait_context=False``): an interval is processed as soon as its closing frame
  arrives and the events up to it are in (an event at or after the closing frame's time has
  arrived; events and images come on separate topics, in no guaranteed order), or when
  :meth:`process_ready` is forced (the caller's wait for late events ran out) or a later
  image has arrived.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from teto_ros.events.types import EVENT_DTYPE
from teto_ros.vfi.base import Interpolator, Interval, VfiError

__all__ = ["OutputFrame", "InterpolationPipeline", "NODE_PARAMS"]

# interpolation_node's parameters (ROS-free, so config/interpolation.yaml is checked without ROS):
# name -> (default, description)
NODE_PARAMS: dict[str, tuple[Any, str]] = {
    "bag": ("", "offline mode: the bag to read (empty: live mode)"),
    "out_bag": ("", "offline mode: also write the frames to this bag (.mcap file or directory)"),
    "video": ("", "offline mode: also write the frames as H.264 MP4 (empty: none)"),
    "side_by_side": (False, "video: the input beside the interpolated frames"),
    "factor": (4, "K: output frames per input frame interval (1..64)"),
    "backend": ("splat", "interpolation backend: splat, blend, frame_flow, nearest, diffusion"),
    "backend_options": ("{}", "backend options as a JSON object"),
    "image_topic": ("/camera/image_raw", "input images (live; offline when the bag has several)"),
    "event_topic": ("/event_camera/events", "input events (live; offline when several)"),
    "event_type": ("event_camera_msgs/msg/EventPacket", "live event message type"),
    "frame_id": ("", "frame_id of the outputs (empty: the input images')"),
    "max_pending": (4, "live: images waiting for interpolation before the oldest is dropped"),
    "event_wait_s": (
        0.2,
        "live: how long an interval waits after its closing image for the events up to it",
    ),
    "diagnostics_period_s": (1.0, "period of /diagnostics (s)"),
}


@dataclass
class OutputFrame:
    """One frame of the output sequence.

    Attributes:
        image: the frame, in the input's encoding / channel order.
        stamp_ns: its stamp in the image clock.
        interpolated: False for an input frame (unchanged), True for a new one.
        index: index of the input frame that opens the interval it belongs to.
    """

    image: np.ndarray
    stamp_ns: int
    interpolated: bool
    index: int


class InterpolationPipeline:
    """Cut images + events into intervals and interpolate each (module docstring).

    Args:
        interpolator: the backend (:func:`teto_ros.vfi.base.make_interpolator`).
        factor: K >= 1, output frames per input frame interval.
        to_sensor: image-clock stamp (ns) -> events' clock (ns); raises until known.
        context_events: events kept / awaited on each side of an interval.
        wait_context: offline mode (see the module docstring).
    """

    def __init__(
        self,
        interpolator: Interpolator,
        factor: int,
        to_sensor: Callable[[int], int] | None = None,
        context_events: int = 20_000,
        wait_context: bool = True,
    ) -> None:
        if int(factor) < 1:
            raise VfiError(f"interpolation factor must be >= 1, got {factor}")
        self.interpolator = interpolator
        self.factor = int(factor)
        self.to_sensor = to_sensor or (lambda s: int(s))
        self.context = int(context_events)
        self.wait_context = bool(wait_context)
        self.geometry: tuple[int, int] | None = None  # events' (width, height)
        self._frames: deque = deque()  # (index, image, stamp_ns) not yet closed
        self._chunks: list[np.ndarray] = []
        self._events = np.zeros(0, EVENT_DTYPE)
        self._n_frames = 0
        self._first_shape = None
        self._last_stamp: int | None = None
        self.intervals_done = 0
        self.frames_out = 0

    # ------------------------------------------------------------------ input
    def push_events(
        self, events: np.ndarray, width: int | None = None, height: int | None = None
    ) -> None:
        """Add decoded events (sensor time, in stream order) and the sensor geometry."""
        if width and height:
            self.geometry = (int(width), int(height))
        if events is not None and len(events):
            self._chunks.append(np.asarray(events, EVENT_DTYPE))
            if not self._frames and sum(c.shape[0] for c in self._chunks) > 4 * self.context:
                self._events = self._merge()[-self.context :]  # no image yet: keep the context

    def push_frame(self, image: np.ndarray, stamp_ns: int, where: str = "") -> list[OutputFrame]:
        """Add an image with its stamp; returns the first frame's output at once (the first
        image is published unchanged as soon as it arrives).

        Raises :class:`VfiError` for a frame of another size than the first one or a stamp
        that does not increase (``where`` is added to the message, e.g. the topic).
        """
        image = np.asarray(image)
        stamp_ns = int(stamp_ns)
        at = f"{where}image {self._n_frames} (stamp {stamp_ns} ns)"
        if self._first_shape is None:
            self._first_shape = image.shape
        elif image.shape != self._first_shape:
            raise VfiError(
                f"{at}: size {image.shape[1]}x{image.shape[0]} "
                f"({image.shape}) differs from the first image's {self._first_shape}"
            )
        if self._last_stamp is not None and stamp_ns <= self._last_stamp:
            raise VfiError(
                f"{at}: image stamps must increase; the previous image is at {self._last_stamp} ns"
            )
        self._last_stamp = stamp_ns
        self._frames.append((self._n_frames, image, stamp_ns))
        self._n_frames += 1
        if self._n_frames == 1:
            self.frames_out += 1
            return [OutputFrame(image, stamp_ns, False, 0)]
        return []

    # ------------------------------------------------------------------ output
    def _merge(self) -> np.ndarray:
        if self._chunks:
            self._events = np.concatenate([self._events, *self._chunks])
            self._chunks = []
        return self._events

    @property
    def pending(self) -> bool:
        """Whether an interval's closing frame is in but the interval is not processed."""
        return len(self._frames) >= 2

    def process_ready(self, force: bool = False) -> list[OutputFrame]:
        """Process every interval whose closing frame and events (offline: and context)
        are in; live, ``force`` processes them with the events that are in."""
        out: list[OutputFrame] = []
        while len(self._frames) >= 2:
            res = self._try_interval(final=False, force=force)
            if res is None:
                break
            out.extend(res)
        return out

    def finish(self) -> list[OutputFrame]:
        """Process the remaining intervals (end of the stream).

        Raises :class:`VfiError` when fewer than two images were given.
        """
        if self._n_frames < 2:
            raise VfiError(f"only {self._n_frames} image(s): interpolation needs at least two")
        out: list[OutputFrame] = []
        while len(self._frames) >= 2:
            out.extend(self._try_interval(final=True))
        return out

    def _try_interval(self, final: bool, force: bool = False):
        (i0, f0, s0), (_, f1, s1) = self._frames[0], self._frames[1]
        try:
            t0 = int(self.to_sensor(s0))
        except Exception:
            if not final:
                return None  # the clock is not known yet (no event message so far)
            raise VfiError(
                f"image {i0} (stamp {s0} ns): no events to map the image stamps to the event clock"
            ) from None
        t1 = t0 + (s1 - s0)
        ev = self._merge()
        t = ev["t"]
        a = int(np.searchsorted(t, t0, side="left"))
        b = int(np.searchsorted(t, t1, side="right"))
        if not final and self.wait_context and ev.shape[0] - b < self.context:
            return None  # offline: wait for the context after the closing frame
        if not (final or force or self.wait_context or len(self._frames) > 2):
            if ev.shape[0] == 0 or int(t[-1]) < t1:
                return None  # live: the events up to the closing frame are not all in
        if self.geometry is None:
            h, w = f0.shape[:2]
        else:
            w, h = self.geometry
        interval = Interval(
            f0,
            f1,
            t0,
            t1,
            ev[a:b],
            w,
            h,
            events_before=ev[max(0, a - self.context) : a],
            events_after=ev[b : b + self.context],
        )
        stamps = [s0 + (i * (s1 - s0)) // self.factor for i in range(1, self.factor)]
        frames = self.interpolator.interpolate(interval, [t0 + (s - s0) for s in stamps])
        out = [OutputFrame(f, s, True, i0) for f, s in zip(frames, stamps)]
        out.append(OutputFrame(f1, s1, False, i0 + 1))
        self._frames.popleft()
        a1 = int(np.searchsorted(t, t1, side="left"))
        self._events = ev[max(0, a1 - self.context) :]  # the next interval and its context
        self.intervals_done += 1
        self.frames_out += len(out)
        return out
