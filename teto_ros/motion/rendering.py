"""What the pipeline renders for the overlay topics, and the per-track trails (ROS-free).

``event_frame`` (the newest events), ``flow_viz`` (the flow colour wheel, rendered at most
320 px wide and upscaled nearest-neighbour) and ``tracks_viz`` (tracks with their trails over
the camera image or the event frame); :class:`TrackTrails` keeps each track's recent
positions for ``~/tracks_markers``.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

# the overlay images a caller may ask for (besides "mask" and "history")
OVERLAYS = ("event_frame", "flow_viz", "tracks_viz")
FLOW_VIZ_MAX_WIDTH = 320  # the colour wheel is computed at most this wide, then upscaled


@dataclass
class Overlays:
    """The rendered overlay images, (H, W, 3) uint8 RGB each, None when not rendered."""

    event_frame: np.ndarray | None = None
    flow_viz: np.ndarray | None = None
    tracks_viz: np.ndarray | None = None


class TrackTrails:
    """Recent positions of each live track (``history_length`` outputs), for the markers.

    Args:
        length: outputs kept per track; 0 keeps none.
    """

    def __init__(self, length: int) -> None:
        self.length = int(length)
        self._history: dict[int, collections.deque] = {}

    def clear(self) -> None:
        """Forget every trail (a new stream)."""
        self._history.clear()

    def update(self, tracks: Any) -> None:
        """Add the visible tracks' positions; tracks that are gone lose their trail.

        Args:
            tracks: a :class:`teto_ros.motion.base.TrackSet`.
        """
        k = self.length
        if k <= 0:
            self._history.clear()
            return
        ids = np.asarray(tracks.ids).tolist()
        live = set(ids)
        for dead in [i for i in self._history if i not in live]:
            del self._history[dead]
        for i, (x, y), v in zip(ids, np.asarray(tracks.xy).tolist(),
                                np.asarray(tracks.visible).tolist()):
            d = self._history.get(i)
            if d is None:
                d = self._history[i] = collections.deque(maxlen=k)
            if v:
                d.append((x, y))

    def snapshot(self) -> dict[int, np.ndarray]:
        """``{id: (K, 2) float32 xy}`` of every trail (a copy)."""
        return {k: np.asarray(v, np.float32) for k, v in self._history.items()}


class OverlayRenderer:
    """Renders the overlays of one output; keeps the trail history ``tracks_viz`` draws.

    Args:
        history_length: outputs of trail drawn in ``tracks_viz`` (at least 2).
    """

    def __init__(self, history_length: int) -> None:
        self.history_length = int(history_length)
        self._track_history = None  # flowviz.TrackHistory, made when tracks_viz is first asked for

    def clear(self) -> None:
        """Forget the drawn trails (a new stream)."""
        self._track_history = None

    def observe(self, tracks: Any, render: set[str]) -> None:
        """Record this output's tracks for the drawn trails (from the first ``tracks_viz`` on)."""
        if "tracks_viz" in render or self._track_history is not None:
            if self._track_history is None:
                from teto_ros.motion.flowviz import TrackHistory

                self._track_history = TrackHistory(max(2, self.history_length))
            self._track_history.push(tracks)

    def render(self, render: set[str], events: np.ndarray, motion: Any, width: int, height: int,
               background: Callable[[], np.ndarray | None]) -> Overlays:
        """Render what ``render`` asks for.

        Args:
            render: names from :data:`OVERLAYS` (others are ignored).
            events: the newest events to show in the event frame (EVENT_DTYPE).
            motion: the estimator's :class:`teto_ros.motion.base.MotionOutput`.
            width: image width in pixels.
            height: image height in pixels.
            background: gives the camera image for ``tracks_viz`` (None: the event frame is used).

        Returns:
            :class:`Overlays`; ``event_frame`` is rendered for ``tracks_viz`` too but returned
            only when asked for.
        """
        out = Overlays()
        event_frame = None
        if "event_frame" in render or "tracks_viz" in render:
            from teto_ros.events.render import event_frame_rgb

            event_frame = event_frame_rgb(events, width, height)
        if "flow_viz" in render:
            out.flow_viz = flow_viz(motion.flow, width, height)
        if "tracks_viz" in render:
            from teto_ros.motion.flowviz import draw_tracks

            base = background()
            if base is None or base.shape[:2] != (height, width):
                base = event_frame
            out.tracks_viz = draw_tracks(base, motion.tracks, history=self._track_history)
        if "event_frame" in render:
            out.event_frame = event_frame
        return out


def flow_viz(flow: np.ndarray, width: int, height: int) -> np.ndarray:
    """The flow colour wheel image (H, W, 3) uint8, computed at most
    :data:`FLOW_VIZ_MAX_WIDTH` wide and upscaled nearest-neighbour (several times cheaper at
    camera sizes)."""
    from teto_ros.motion.flowviz import flow_to_rgb

    step = max(1, width // FLOW_VIZ_MAX_WIDTH)
    if step == 1:
        return flow_to_rgb(flow)
    import cv2

    small = flow_to_rgb(np.ascontiguousarray(flow[::step, ::step]))
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_NEAREST)
