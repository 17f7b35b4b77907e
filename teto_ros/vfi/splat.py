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
   ``ACTIVITY_PX`` in ``[t0, t]`` and in ``(t, t1]``? A pixel that did not change before t did
   not move before t: its flow 0 -> t is set to zero before splatting (likewise 1 -> t).
   After splatting, where no event fired before t the pixel must still look like I0(p)
   (after t: like I1(p)); a splatted value further than the ``TOLERANCE`` (about one
   contrast step) from it is replaced by it. Inside the event motion mask at t (the
   two-scale construction, dilated), where edges are moving at t, the splatted value is
   kept. This resolves occlusions around moving objects, where the event flow (smooth
   across motion boundaries) is least reliable, and fills the holes the splatting leaves.

``frame_flow`` is the frame-only baseline: the same splatting with a flow between the two
frames alone (OpenCV DIS, MEDIUM preset with variational refinement, on the grey frames)
under the linear-motion assumption ``F0t = tau F01``, ``F1t = (1 - tau) F10``, holes filled by
the blend. ``blend`` is the linear cross-fade, ``nearest`` repeats the nearest input frame.
"""

from __future__ import annotations

import time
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
from teto_ros.vfi.flow import event_flows, motion_masks
from teto_ros.vfi.splat_kernels import compose, forward_splat

__all__ = [
    "SplatInterpolator",
    "FrameFlowInterpolator",
    "BlendInterpolator",
    "NearestInterpolator",
    "splat_compose",
    "importance_weights",
    "backward_warp",
    "event_activity",
]

# importance Z = -(ALPHA * photometric error on [0, 1] + BETA * fb flow error in px)
ALPHA = 20.0
BETA = 1.0
Z_MIN = -12.0  # exp(-12) ~ 6e-6: a bad pixel still fills a hole nobody else covers
HOLE_EPS = 1e-8  # summed splat weight below this is a hole
MASK_DILATE_PX = 2  # the motion mask's moving edges, grown by this much (at 640 px wide)
ACTIVITY_PX = 2  # an event within this radius counts as a change of the pixel
# a splatted value within anchor (1 +- 0.2) +- 4 levels of the frame that the events call valid
# is kept: the simulator's and common sensors' contrast threshold is ~0.2 in log intensity
TOLERANCE = (0.2, 4.0)


def _as_float(frame: np.ndarray) -> np.ndarray:
    f = frame.astype(np.float32)
    return f[:, :, None] if f.ndim == 2 else f


def _to_frame(img: np.ndarray, like: np.ndarray) -> np.ndarray:
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return out[:, :, 0] if like.ndim == 2 else out


def backward_warp(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``image`` sampled at ``p + flow(p)`` (bilinear, border replicated).

    Args:
        image: (H, W, C) or (H, W) float32.
        flow: (H, W, 2) float32.

    Returns:
        The warped image, same shape as ``image``.
    """
    h, w = flow.shape[:2]
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    mx, my = gx + flow[..., 0], gy + flow[..., 1]
    out = cv2.remap(image, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(image.shape)


def importance_weights(
    i0: np.ndarray,
    i1: np.ndarray,
    f01: np.ndarray,
    f10: np.ndarray,
    alpha: float = ALPHA,
    beta: float = BETA,
) -> tuple[np.ndarray, np.ndarray]:
    """Softmax-splatting weights ``exp(Z)`` of the pixels of both frames.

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
    out = []
    for a, b, fab, fba in ((i0, i1, f01, f10), (i1, i0, f10, f01)):
        photo = np.abs(a - backward_warp(b, fab)).mean(axis=2) / 255.0
        fb = np.linalg.norm(fab + backward_warp(fba, fab), axis=2)
        z = -(alpha * photo + beta * fb)
        out.append(np.exp(np.maximum(z, Z_MIN)).astype(np.float32))
    return out[0], out[1]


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
    i0, i1, tau, f0t, f1t, w0, w1, before=None, after=None, keep=None, tolerance=(0.0, 0.0)
) -> np.ndarray:
    """Softmax splatting of both frames + hole filling + the event check, one uint8 frame."""
    h, w = i0.shape[:2]
    acc = np.zeros(i0.shape, np.float32)
    wsum = np.zeros((h, w), np.float32)
    forward_splat(i0, f0t, (1.0 - tau) * w0, out=(acc, wsum))
    forward_splat(i1, f1t, tau * w1, out=(acc, wsum))
    yes = np.ones((h, w), bool)
    before = yes if before is None else np.ascontiguousarray(before)
    after = yes if after is None else np.ascontiguousarray(after)
    keep = np.zeros((h, w), bool) if keep is None else np.ascontiguousarray(keep)
    return compose(
        acc, wsum, i0, i1, tau, before, after, keep, tolerance[0], tolerance[1], HOLE_EPS
    )


def event_activity(
    interval: Interval, targets_ns: np.ndarray, radius: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Which pixels had events before and after each target time (3x3 neighbourhood).

    Args:
        interval: the interval (only its own events, ``[t0, t1]``, count).
        targets_ns: (K,) target times.

    Returns:
        ``(before, after)``, (K, H, W) bool: events in ``[t0, t]`` / in ``(t, t1]``.
    """
    w, h = interval.width, interval.height
    ev = interval.events
    k = len(targets_ns)
    before = np.zeros((k, h, w), bool)
    after = np.zeros((k, h, w), bool)
    if ev.size == 0:
        return before, after
    pix = ev["y"].astype(np.int64) * w + ev["x"]
    cut = np.searchsorted(ev["t"], np.asarray(targets_ns, np.int64), side="right")
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    total = np.bincount(pix, minlength=w * h)
    for i, c in enumerate(cut.tolist()):
        nb = np.bincount(pix[:c], minlength=w * h)
        b = (nb > 0).reshape(h, w).astype(np.uint8)
        a = ((total - nb) > 0).reshape(h, w).astype(np.uint8)
        before[i] = cv2.dilate(b, kernel) > 0
        after[i] = cv2.dilate(a, kernel) > 0
    return before, after


def _boundary_frame(interval: Interval, t: int) -> np.ndarray | None:
    if t == interval.t0_ns:
        return interval.frame0.copy()
    if t == interval.t1_ns:
        return interval.frame1.copy()
    return None


@register_interpolator("splat")
class SplatInterpolator(Interpolator):
    """Event-flow softmax splatting with event gating (module docstring).

    Args:
        flow_backend: motion backend of the event flow (``classical``, ``teto``).
        flow_options: its options (dict), e.g. ``{"refine_iters": 1}``.
        window_events: events per event image (None: from the image size).
        alpha: photometric weight of the importance.
        beta: flow-consistency weight of the importance.
        gate: ``"check"`` (event gating of the output and of the flow, steps 4-5) or
            ``"none"`` (plain softmax splatting of the event flow).
        activity_px: radius (px) of the neighbourhood in which an event counts for a pixel.
        tolerance: ``(ratio, abs)``: a splatted value within ``anchor (1 +- ratio) +- abs``
            of the frame that the events say is still valid is kept (a change smaller than
            about one contrast step fires no event).
        use_mask: keep the splatted value inside the dilated event motion mask at t.
    """

    name = "splat"

    def __init__(
        self,
        flow_backend: str = "classical",
        flow_options: dict | None = None,
        window_events: int | None = None,
        alpha: float = ALPHA,
        beta: float = BETA,
        gate: str = "check",
        activity_px: int = ACTIVITY_PX,
        tolerance: tuple[float, float] = TOLERANCE,
        use_mask: bool = True,
    ) -> None:
        if gate not in ("check", "none"):
            raise VfiError(f"splat: gate must be 'check' or 'none', got {gate!r}")
        if int(activity_px) < 0:
            raise VfiError(f"splat: activity_px must be >= 0, got {activity_px}")
        self.flow_backend = str(flow_backend)
        self.flow_options = dict(flow_options or {})
        self.window_events = window_events
        self.alpha, self.beta = float(alpha), float(beta)
        self.gate, self.use_mask = gate, bool(use_mask)
        self.activity_px = int(activity_px)
        self.tolerance = (float(tolerance[0]), float(tolerance[1]))
        self.last_timing: dict[str, float] = {}

    def interpolate(self, interval: Interval, targets_ns: Sequence[int]) -> list[np.ndarray]:
        """Frames at ``targets_ns`` (see :meth:`Interpolator.interpolate`)."""
        t = check_targets(interval, targets_ns)
        inner = [int(x) for x in t.tolist() if _boundary_frame(interval, int(x)) is None]
        out: dict[int, np.ndarray] = {}
        timing = {"flow": 0.0, "weights": 0.0, "splat": 0.0}
        if inner:
            timing, out = self._interpolate(interval, inner)
        self.last_timing = timing
        frames = []
        for x in t.tolist():
            frames.append(out[int(x)] if int(x) in out else _boundary_frame(interval, int(x)))
        return frames

    def _interpolate(self, interval: Interval, inner: list[int]):
        # 1. event flow to each target, and between the frames
        c0 = time.perf_counter()
        f0t, f1t, f01, f10 = event_flows(
            interval,
            inner,
            backend=self.flow_backend,
            window_events=self.window_events,
            return_full=True,
            **self.flow_options,
        )
        c1 = time.perf_counter()
        i0, i1 = _as_float(interval.frame0), _as_float(interval.frame1)
        tk = np.asarray(inner, np.int64)
        gated = self.gate == "check"
        if gated:
            # 2. event activity on each side of t; a pixel that did not change before t did
            # not move before t (and likewise after t)
            before, after = event_activity(interval, tk, self.activity_px)
            for k in range(len(inner)):
                f0t[k][~before[k]] = 0.0
                f1t[k][~after[k]] = 0.0
            if self.use_mask:
                masks = motion_masks(interval, inner)
                r = max(1, round(MASK_DILATE_PX * interval.width / 640))
                ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        # 3. importance of every source pixel
        w0, w1 = importance_weights(i0, i1, f01, f10, self.alpha, self.beta)
        c2 = time.perf_counter()
        out = {}
        for k, (tt, tau) in enumerate(zip(inner, interval.tau(tk).tolist())):
            # 4. softmax splatting of both frames, blended by proximity and coverage; 5. where
            # the events say a boundary frame is still / already valid, a splatted value more
            # than a contrast step away from it is replaced by it (not inside the mask)
            if gated:
                keep = cv2.dilate(masks[k].astype(np.uint8), ker) > 0 if self.use_mask else None
                img = _splat_frame(
                    i0, i1, tau, f0t[k], f1t[k], w0, w1, before[k], after[k], keep, self.tolerance
                )
            else:
                img = _splat_frame(i0, i1, tau, f0t[k], f1t[k], w0, w1)
            out[tt] = img[:, :, 0] if interval.mono else img
        c3 = time.perf_counter()
        return {"flow": c1 - c0, "weights": c2 - c1, "splat": c3 - c2}, out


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
        t = check_targets(interval, targets_ns)
        f01 = frame_flow(interval.frame0, interval.frame1)
        f10 = frame_flow(interval.frame1, interval.frame0)
        i0, i1 = _as_float(interval.frame0), _as_float(interval.frame1)
        w0, w1 = importance_weights(i0, i1, f01, f10, self.alpha, self.beta)
        frames = []
        for tt, tau in zip(t.tolist(), interval.tau(t).tolist()):
            b = _boundary_frame(interval, int(tt))
            if b is None:
                img = _splat_frame(i0, i1, tau, tau * f01, (1.0 - tau) * f10, w0, w1)
                b = img[:, :, 0] if interval.mono else img
            frames.append(b)
        return frames


@register_interpolator("blend")
class BlendInterpolator(Interpolator):
    """Linear cross-fade ``(1 - tau) I0 + tau I1`` (the trivial baseline)."""

    name = "blend"

    def interpolate(self, interval: Interval, targets_ns: Sequence[int]) -> list[np.ndarray]:
        """Frames at ``targets_ns`` (see :meth:`Interpolator.interpolate`)."""
        t = check_targets(interval, targets_ns)
        i0, i1 = _as_float(interval.frame0), _as_float(interval.frame1)
        frames = []
        for tt, tau in zip(t.tolist(), interval.tau(t).tolist()):
            b = _boundary_frame(interval, int(tt))
            frames.append(
                b if b is not None else _to_frame((1.0 - tau) * i0 + tau * i1, interval.frame0)
            )
        return frames


@register_interpolator("nearest")
class NearestInterpolator(Interpolator):
    """The nearest input frame (frame 0 up to and including the midpoint)."""

    name = "nearest"

    def interpolate(self, interval: Interval, targets_ns: Sequence[int]) -> list[np.ndarray]:
        """Frames at ``targets_ns`` (see :meth:`Interpolator.interpolate`)."""
        t = check_targets(interval, targets_ns)
        return [
            (interval.frame0 if tau <= 0.5 else interval.frame1).copy()
            for tau in interval.tau(t).tolist()
        ]
