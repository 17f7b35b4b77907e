"""Weight-free interpolation backends: ``splat`` (events), ``frame_flow``, ``blend``, ``nearest``.

``splat`` (the default), per interval and target time t (tau = (t - t0) / (t1 - t0)):

1. **Event flow** from each boundary frame to t (:func:`teto_ros.vfi.flow.event_flows`:
   the motion core on the events, no linear-motion assumption), plus the whole-interval
   flows 0 -> 1 and 1 -> 0.
2. **Importance** of each source pixel, ``Z = -(alpha * photometric + beta * flow)`` with the
   photometric error ``|I0(p) - I1(p + F01(p))|`` (mean over channels, on [0, 1]) and the
   forward-backward flow error ``|F01(p) + F10(p + F01(p))|`` (px); and the same for frame 1.
   Source pixels that are occluded in the other frame or whose flow is wrong lose.
3. **Softmax splatting** of both frames to t (:func:`~teto_ros.vfi.splat_kernels.forward_splat`
   with weights ``exp(Z)`` times the temporal proximity ``1 - tau`` / ``tau``), normalised by
   the summed weights: blending by temporal proximity and coverage in one sum.
4. **Event gating** (the event-camera principle: no event at a pixel = its brightness did not
   change by a contrast step). Per pixel and target, were there events within
   ``ACTIVITY_PX`` in ``[t0, t]`` and in ``(t, t1]``? With a still camera (step 5's test) a
   pixel that did not change before t did not move before t: its flow 0 -> t is set to zero
   before splatting (likewise 1 -> t; ``hold``); with a moving camera flat regions move
   without events, and the flow is kept.
   After splatting, where no event fired before t the pixel must still look like I0(p)
   (after t: like I1(p)); a splatted value further than the ``TOLERANCE`` (about one
   contrast step) from it is replaced by it. This resolves occlusions around moving
   objects, where the event flow (smooth across motion boundaries) is least reliable, and
   fills the holes the splatting leaves.
5. **Event motion mask** (the two-scale construction, :func:`~teto_ros.vfi.flow.motion_masks`)
   at t0 and at t1, dilated: the places that independently moving objects cover in either
   frame, where the splat mixes an object with the background it passes over (photometric
   consistency cannot tell which is in front at t). With a still camera (fewer than
   ``STILL_ACTIVE`` of the pixels outside the masks saw an event in the interval: the
   mask's motion is then independent of the ego-motion) the check there is strict (no
   relative tolerance, only ``TOLERANCE[1]`` levels): where the events say a frame is still
   valid (a disoccluded or not yet covered background pixel), its value comes from the frame
   where it is visible. With a moving camera the mask covers the ego-motion's edges too, and
   is not used.

``frame_flow`` is the frame-only baseline: the same splatting with a flow between the two
frames alone (OpenCV DIS, MEDIUM preset with variational refinement, on the grey frames)
under the linear-motion assumption ``F0t = tau F01``, ``F1t = (1 - tau) F10``, holes filled by
the blend. ``blend`` is the linear cross-fade, ``nearest`` repeats the nearest input frame.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import cv2
import numpy as np

from teto_ros.vfi.base import (
    Interpolator,
    Interval,
    VfiError,
    check_targets,
    register_interpolator,
)
from teto_ros.vfi.ego import KEEP_FIELD_PX, EgoMotion, ego_motion
from teto_ros.vfi.flow import MAX_STEPS, VFI_FIELD_DOWN, event_flows, motion_masks
from teto_ros.vfi.splat_kernels import forward_splat, importance, splat_frame
from teto_ros.vfi.splat_kernels import load as load_kernels

__all__ = [
    "SplatInterpolator",
    "dynamic_region",
    "FrameFlowInterpolator",
    "BlendInterpolator",
    "NearestInterpolator",
    "splat_compose",
    "importance_weights",
    "event_activity",
    "default_threads",
]

# importance Z = -(ALPHA * photometric error on [0, 1] + BETA * fb flow error in px)
ALPHA = 20.0
BETA = 1.0
Z_MIN = -12.0  # exp(-12) ~ 6e-6: a bad pixel still fills a hole nobody else covers
HOLE_EPS = 1e-8  # summed splat weight below this is a hole
MASK_DILATE_PX = 2  # the motion masks, grown by this much (at 640 px wide)
STILL_ACTIVE = 0.2  # below this fraction of event-active pixels outside the masks: still camera
ACTIVITY_PX = 2  # an event within this radius counts as a change of the pixel
# a splatted value within anchor (1 +- 0.2) +- 4 levels of the frame that the events call valid
# is kept: the simulator's and common sensors' contrast threshold is ~0.2 in log intensity
TOLERANCE = (0.2, 4.0)
MAX_THREADS = 4  # threads of one interval's work at most (default_threads)


def default_threads() -> int:
    """Threads of a splat interpolator: the CPUs this process may use, at most
    ``MAX_THREADS``."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(MAX_THREADS, n))


def _as_float(frame: np.ndarray) -> np.ndarray:
    f = frame.astype(np.float32)
    return f[:, :, None] if f.ndim == 2 else f


def _to_frame(img: np.ndarray, like: np.ndarray) -> np.ndarray:
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return out[:, :, 0] if like.ndim == 2 else out


def importance_weights(
    i0: np.ndarray,
    i1: np.ndarray,
    f01: np.ndarray,
    f10: np.ndarray,
    alpha: float = ALPHA,
    beta: float = BETA,
) -> tuple[np.ndarray, np.ndarray]:
    """Softmax-splatting weights ``exp(Z)`` of the pixels of both frames
    (:func:`~teto_ros.vfi.splat_kernels.importance`).

    Args:
        i0: frame 0, (H, W, C) float32 on [0, 255].
        i1: frame 1, same shape.
        f01: flow frame 0 -> frame 1, (H, W, 2).
        f10: flow frame 1 -> frame 0.
        alpha: weight of the photometric error (on [0, 1]).
        beta: weight of the forward-backward flow error (px).

    Returns:
        ``(w0, w1)``, (H, W) float32 in ``[exp(Z_MIN), 1]``.
    """
    return (
        importance(i0, i1, f01, f10, alpha, beta, Z_MIN),
        importance(i1, i0, f10, f01, alpha, beta, Z_MIN),
    )


def splat_compose(
    i0: np.ndarray,
    i1: np.ndarray,
    tau: float,
    f0t: np.ndarray,
    f1t: np.ndarray,
    w0: np.ndarray | None = None,
    w1: np.ndarray | None = None,
    fill: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Softmax-splat both frames to normalised time ``tau`` and blend them.

    Args:
        i0: frame 0, (H, W, C) float32.
        i1: frame 1, same shape.
        tau: target time on [0, 1].
        f0t: flow frame 0 -> t, (H, W, 2).
        f1t: flow frame 1 -> t.
        w0: importance weights of frame 0's pixels (None: 1).
        w1: importance weights of frame 1's pixels.
        fill: (H, W, C) values for the holes (None: the linear blend).

    Returns:
        ``(image, hole)``: the (H, W, C) float32 frame and the (H, W) bool hole mask.
    """
    h, w = i0.shape[:2]
    ones = np.ones((h, w), np.float32)
    w0 = ones if w0 is None else w0
    w1 = ones if w1 is None else w1
    acc = np.zeros(i0.shape, np.float32)
    wsum = np.zeros((h, w), np.float32)
    forward_splat(i0, f0t, (1.0 - tau) * w0, out=(acc, wsum))
    forward_splat(i1, f1t, tau * w1, out=(acc, wsum))
    hole = wsum < HOLE_EPS
    out = acc / np.maximum(wsum, HOLE_EPS)[:, :, None]
    if hole.any():
        if fill is None:
            fill = (1.0 - tau) * i0 + tau * i1
        out[hole] = fill[hole]
    return out, hole


def _splat_frame(
    i0, i1, tau, f0t, f1t, w0, w1, before=None, after=None, strict=None, tolerance=(0.0, 0.0),
    scratch=None, hold=True, models=None, follow=None,
) -> np.ndarray:
    """Softmax splatting of both frames + hole filling + the event check, one uint8 frame."""
    return splat_frame(
        i0, i1, tau, f0t, f1t, w0, w1, before, after, strict, tolerance[0], tolerance[1], HOLE_EPS,
        scratch, hold, models, follow,
    )


def _keep_px(width: int) -> float:
    """:data:`teto_ros.vfi.ego.KEEP_FIELD_PX` DIS field pixels in sensor pixels (the classical
    backend's processing width is at most 640, its field ``VFI_FIELD_DOWN`` times smaller)."""
    return KEEP_FIELD_PX * VFI_FIELD_DOWN * width / min(width, 640)


def event_activity(
    interval: Interval, targets_ns: np.ndarray, radius: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Which pixels had events before and after each target time (within ``radius`` px).

    From each pixel's first and last event time in the interval, spread over the disc of
    ``radius`` (the earliest first time by erosion, the latest last time by dilation): an
    event within the disc in ``[t0, t]`` iff the spread first time is ``<= t``, in ``(t, t1]``
    iff the spread last time is ``> t``.

    Args:
        interval: the interval (only its own events, ``[t0, t1]``, count).
        targets_ns: (K,) target times.
        radius: neighbourhood radius (px).

    Returns:
        ``(before, after)``, (K, H, W) bool: events in ``[t0, t]`` / in ``(t, t1]``.
    """
    w, h = interval.width, interval.height
    ev = interval.events
    rel = np.asarray(targets_ns, np.int64) - interval.t0_ns
    k = len(rel)
    if ev.size == 0:
        return np.zeros((k, h, w), bool), np.zeros((k, h, w), bool)
    pix = ev["y"].astype(np.int64) * w + ev["x"]
    t = (ev["t"] - np.int64(interval.t0_ns)).astype(np.float64)  # exact below 2**53 ns
    first = np.full(w * h, np.inf)
    last = np.full(w * h, -np.inf)
    np.minimum.at(first, pix, t)
    np.maximum.at(last, pix, t)
    if radius > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        first = cv2.erode(first.reshape(h, w), kernel)
        last = cv2.dilate(last.reshape(h, w), kernel)
    first, last = first.reshape(h, w), last.reshape(h, w)
    rel = rel.astype(np.float64)[:, None, None]
    return first[None] <= rel, last[None] > rel


def dynamic_region(interval: Interval) -> np.ndarray | None:
    """Where splat's event check is strict (module docstring, step 5).

    Args:
        interval: the interval (its context events complete the masks' windows).

    Returns:
        (H, W) bool: the event motion masks at t0 and t1, dilated by ``MASK_DILATE_PX``
        (scaled to the width), when the camera is still (fewer than ``STILL_ACTIVE`` of the
        pixels outside them had an event in ``[t0, t1]``); None otherwise.
    """
    m0, m1 = motion_masks(interval, [interval.t0_ns, interval.t1_ns])
    r = max(1, round(MASK_DILATE_PX * interval.width / 640))
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    region = cv2.dilate((m0 | m1).astype(np.uint8), ker) > 0
    rest = ~region
    if not rest.any():
        return None
    w = interval.width
    active = np.zeros(w * interval.height, bool)
    ev = interval.events
    active[ev["y"].astype(np.int64) * w + ev["x"]] = True
    still = float(active.reshape(region.shape)[rest].mean()) < STILL_ACTIVE
    return region if still else None


def _boundary_frame(interval: Interval, t: int) -> np.ndarray | None:
    if t == interval.t0_ns:
        return interval.frame0.copy()
    if t == interval.t1_ns:
        return interval.frame1.copy()
    return None


def _per_target(interval: Interval, targets_ns, inner_frames) -> list[np.ndarray]:
    """The frames at ``targets_ns``: the boundary frames themselves at t0 and t1, and
    ``inner_frames(taus)`` (a list, one frame per inner target, in the input's layout) at
    the inner targets. Checks the targets."""
    t = check_targets(interval, targets_ns)
    taus = interval.tau(t).tolist()
    frames = [_boundary_frame(interval, int(x)) for x in t.tolist()]
    inner = [i for i, f in enumerate(frames) if f is None]
    if inner:
        for i, f in zip(inner, inner_frames([taus[i] for i in inner], t[inner])):
            frames[i] = f
    return frames


def _layout(img: np.ndarray, interval: Interval) -> np.ndarray:
    return img[:, :, 0] if interval.mono else img


@register_interpolator("splat")
class SplatInterpolator(Interpolator):
    """Event-flow softmax splatting with event gating (module docstring).

    Args:
        flow_backend: motion backend of the event flow (``classical``, ``teto``).
        flow_options: its options (dict), e.g. ``{"refine_iters": 1}``.
        window_events: events per event image (None: from the image size).
        max_steps: event images per direction and interval at most (None: one per target;
            :func:`~teto_ros.vfi.flow.event_flows`).
        alpha: photometric weight of the importance.
        beta: flow-consistency weight of the importance.
        gate: ``"check"`` (event gating of the output and of the flow, steps 4-5) or
            ``"none"`` (plain softmax splatting of the event flow).
        activity_px: radius (px) of the neighbourhood in which an event counts for a pixel.
        tolerance: ``(ratio, abs)``: a splatted value within ``anchor (1 +- ratio) +- abs``
            of the frame that the events say is still valid is kept (a change smaller than
            about one contrast step fires no event).
        use_mask: a strict event check inside the dilated event motion masks at t0 and t1
            when the camera is still (step 5).
        ego: with a moving camera, the ego-compensated motion mask and the fitted background
            motion (step 5, :mod:`teto_ros.vfi.ego`): the pixels away from the mask move by
            the fitted map.
        threads: threads of one interval's work (the two flow directions, the two
            importance maps, the targets' splats side by side; numba and OpenCV release the
            GIL); None: :func:`default_threads`. The frames do not depend on it.
        hold: when a pixel without events before (after) t keeps its place in the splat of
            frame 0 (1): ``"still"`` (only with a still camera, step 4), ``"always"`` or
            ``"never"``; the check of step 4 applies in every case.
    """

    name = "splat"

    def __init__(
        self,
        flow_backend: str = "classical",
        flow_options: dict | None = None,
        window_events: int | None = None,
        max_steps: int | None = MAX_STEPS,
        alpha: float = ALPHA,
        beta: float = BETA,
        gate: str = "check",
        activity_px: int = ACTIVITY_PX,
        tolerance: tuple[float, float] = TOLERANCE,
        use_mask: bool = True,
        hold: str = "still",
        ego: bool = True,
        threads: int | None = None,
    ) -> None:
        if gate not in ("check", "none"):
            raise VfiError(f"splat: gate must be 'check' or 'none', got {gate!r}")
        if hold not in ("still", "always", "never"):
            raise VfiError(f"splat: hold must be 'still', 'always' or 'never', got {hold!r}")
        if int(activity_px) < 0:
            raise VfiError(f"splat: activity_px must be >= 0, got {activity_px}")
        self.flow_backend = str(flow_backend)
        self.flow_options = dict(flow_options or {})
        self.window_events = window_events
        if max_steps is not None and int(max_steps) < 2:
            raise VfiError(f"splat: max_steps must be >= 2 or None, got {max_steps}")
        self.max_steps = None if max_steps is None else int(max_steps)
        self.alpha, self.beta = float(alpha), float(beta)
        self.gate, self.use_mask, self.hold = gate, bool(use_mask), hold
        self.ego = bool(ego)
        if threads is not None and int(threads) < 1:
            raise VfiError(f"splat: threads must be >= 1 or None, got {threads}")
        self.threads = default_threads() if threads is None else int(threads)
        self._pool: ThreadPoolExecutor | None = None
        self.last_ego: EgoMotion | None = None  # the last interval's compensation (or None)
        self.activity_px = int(activity_px)
        self.tolerance = (float(tolerance[0]), float(tolerance[1]))
        self.last_timing: dict[str, float] = {"flow": 0.0, "weights": 0.0, "splat": 0.0}

    def interpolate(self, interval: Interval, targets_ns: Sequence[int]) -> list[np.ndarray]:
        """Frames at ``targets_ns`` (see :meth:`Interpolator.interpolate`)."""
        self.last_timing = {"flow": 0.0, "weights": 0.0, "splat": 0.0}
        return _per_target(interval, targets_ns, lambda taus, tk: self._frames(interval, tk))

    def _frames(self, interval: Interval, tk: np.ndarray) -> list[np.ndarray]:
        pool = self._executor()
        k = len(tk)
        # 2. (side by side with step 1) event activity on each side of t: a pixel that did
        # not change before t still looks as it did at t0 (and likewise after t); with a
        # still camera it also did not move
        masks = _submit(pool, self._gating, interval, tk)
        # 1. event flow to each target, and between the frames
        c0 = time.perf_counter()
        f0t, f1t, f01, f10 = event_flows(
            interval,
            tk,
            backend=self.flow_backend,
            window_events=self.window_events,
            return_full=True,
            max_steps=self.max_steps,
            pool=pool,
            **self.flow_options,
        )
        c1 = time.perf_counter()
        i0, i1 = _as_float(interval.frame0), _as_float(interval.frame1)
        # 3. importance of every source pixel (side by side with the ego-motion fit)
        w1 = _submit(pool, importance, i1, i0, f10, f01, self.alpha, self.beta, Z_MIN)
        w0 = importance(i0, i1, f01, f10, self.alpha, self.beta, Z_MIN)
        before, after, strict, hold, still = masks.result()
        # with a moving camera: the background away from the ego-compensated motion mask
        # moves by the fitted dominant motion
        ego = None
        if self.ego and still is None:
            ego = ego_motion(i0, i1, f0t, f1t, f01, f10, _keep_px(interval.width))
        self.last_ego = ego
        w1 = w1.result()
        c2 = time.perf_counter()
        # 4. softmax splatting of both frames, blended by proximity and coverage; 5. where
        # the events say a boundary frame is still / already valid, a splatted value more
        # than a contrast step away from it is replaced by it (not inside the mask)
        tol = self.tolerance if self.gate == "check" else (0.0, 0.0)
        follow = None if ego is None else (ego.follow0, ego.follow1)
        taus = interval.tau(tk).tolist()
        out: list = [None] * k

        def run(js):
            scratch = (np.empty(i0.shape, np.float32), np.empty(i0.shape[:2], np.float32))
            for j in js:
                out[j] = _layout(
                    _splat_frame(
                        i0, i1, taus[j], f0t[j], f1t[j], w0, w1, before[j], after[j], strict,
                        tol, scratch, hold,
                        None if ego is None else (ego.models0[j], ego.models1[j]), follow,
                    ),
                    interval,
                )

        n = 1 if pool is None else min(self.threads, k)
        jobs = [_submit(pool, run, range(i, k, n)) for i in range(1, n)]
        run(range(0, k, n))
        for job in jobs:
            job.result()
        c3 = time.perf_counter()
        self.last_timing = {"flow": c1 - c0, "weights": c2 - c1, "splat": c3 - c2}
        return out

    def _gating(self, interval: Interval, tk: np.ndarray):
        """``(before, after, strict, hold, still)`` of steps 2 and 5 (see :meth:`_frames`)."""
        k = len(tk)
        before = after = [None] * k
        strict = None
        hold = False
        still = None
        if self.ego or (self.gate == "check" and (self.use_mask or self.hold == "still")):
            still = dynamic_region(interval)  # None unless the camera is still
        if self.gate == "check":
            before, after = event_activity(interval, tk, self.activity_px)
            strict = still if self.use_mask else None
            hold = self.hold == "always" or (self.hold == "still" and still is not None)
        return before, after, strict, hold, still

    def _executor(self):
        """The thread pool of ``threads - 1`` workers (None with one thread)."""
        if self.threads <= 1:
            return None
        if self._pool is None:
            load_kernels()  # built once, before two threads ask for them
            self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="splat")
        return self._pool

    def close(self) -> None:
        """Stop the worker threads."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


class _Done:
    """A finished job (what :func:`_submit` gives without a pool)."""

    def __init__(self, value) -> None:
        self._value = value

    def result(self):
        return self._value


def _submit(pool, fn, *args):
    """``pool.submit(fn, *args)``, or ``fn(*args)`` now when there is no pool."""
    return _Done(fn(*args)) if pool is None else pool.submit(fn, *args)


def frame_flow(frame_a: np.ndarray, frame_b: np.ndarray) -> np.ndarray:
    """Dense flow from ``frame_a`` to ``frame_b`` from the frames alone (OpenCV DIS, MEDIUM
    preset with variational refinement, on the grey images).

    Args:
        frame_a: (H, W, 3) or (H, W) uint8.
        frame_b: same shape.

    Returns:
        (H, W, 2) float32.
    """

    def grey(f):
        return f if f.ndim == 2 else cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)

    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    return dis.calc(grey(frame_a), grey(frame_b), None)


@register_interpolator("frame_flow")
class FrameFlowInterpolator(Interpolator):
    """Frame-only baseline: softmax splatting with linear motion along the frames' own flow.

    Args:
        alpha: photometric weight of the importance.
        beta: flow-consistency weight of the importance.
    """

    name = "frame_flow"

    def __init__(self, alpha: float = ALPHA, beta: float = BETA) -> None:
        self.alpha, self.beta = float(alpha), float(beta)

    def interpolate(self, interval: Interval, targets_ns: Sequence[int]) -> list[np.ndarray]:
        """Frames at ``targets_ns`` (see :meth:`Interpolator.interpolate`)."""

        def frames(taus, tk):
            f01 = frame_flow(interval.frame0, interval.frame1)
            f10 = frame_flow(interval.frame1, interval.frame0)
            i0, i1 = _as_float(interval.frame0), _as_float(interval.frame1)
            w0, w1 = importance_weights(i0, i1, f01, f10, self.alpha, self.beta)
            return [
                _layout(_splat_frame(i0, i1, a, a * f01, (1.0 - a) * f10, w0, w1), interval)
                for a in taus
            ]

        return _per_target(interval, targets_ns, frames)


@register_interpolator("blend")
class BlendInterpolator(Interpolator):
    """Linear cross-fade ``(1 - tau) I0 + tau I1`` (the trivial baseline)."""

    name = "blend"

    def interpolate(self, interval: Interval, targets_ns: Sequence[int]) -> list[np.ndarray]:
        """Frames at ``targets_ns`` (see :meth:`Interpolator.interpolate`)."""
        i0, i1 = _as_float(interval.frame0), _as_float(interval.frame1)
        return _per_target(
            interval,
            targets_ns,
            lambda taus, tk: [_to_frame((1.0 - a) * i0 + a * i1, interval.frame0) for a in taus],
        )


@register_interpolator("nearest")
class NearestInterpolator(Interpolator):
    """The nearest input frame (frame 0 up to and including the midpoint)."""

    name = "nearest"

    def interpolate(self, interval: Interval, targets_ns: Sequence[int]) -> list[np.ndarray]:
        """Frames at ``targets_ns`` (see :meth:`Interpolator.interpolate`)."""
        f0, f1 = interval.frame0, interval.frame1
        return _per_target(
            interval, targets_ns, lambda taus, tk: [(f0 if a <= 0.5 else f1).copy() for a in taus]
        )
