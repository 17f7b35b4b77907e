"""Event flow and motion masks for frame interpolation.

:func:`event_flows` gives, for each target time t of an :class:`~teto_ros.vfi.base.Interval`,
the flow from each boundary frame to t, measured from the events between them by the
project's motion core (a :mod:`teto_ros.motion` estimator, ``classical`` by default): no
linear-motion assumption, the flow follows whatever path the events trace.

- **0 -> t**: the estimator is stepped at t0, then at every target time in order; its
  accumulated flow ``flow_ref`` (reference time t0, composed step by step) is the flow from
  a pixel of frame 0 to its position at t.
- **1 -> t**: the same on the time-reversed events (t' = t0 + t1 - t, polarity flipped),
  stepped from t1 down to t0: the flow from a pixel of frame 1 back to its position at t.

Each step's event image is made of the ``window_events`` events *centred* on its time
(half before, half after), so the image shows the edges at that time rather than a lagging
average; at the boundaries the interval's optional context events (``events_before`` /
``events_after``) complete the window, and without them the window is clipped.

:func:`motion_masks` gives the event motion mask (the paper's two-scale construction,
:func:`teto_ros.events.mask.motion_mask`) at each target time.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from teto_ros.events.mask import motion_mask
from teto_ros.vfi.base import Interval, VfiError, check_targets

__all__ = ["event_flows", "motion_masks", "reverse_events", "default_window_events"]

# events per event image, per pixel of the image: 640x480 -> ~46 000 events. Wide enough for
# a dense image of the edges, short enough that they move a few pixels at most within it.
WINDOW_EVENTS_PER_PIXEL = 0.15
# the estimator's stack is (4 window, 10 bins, sum): classical's default bin (-3) is then
# exactly the newest ``window`` events
_STACK_BINS = 10
# the classical backend's DIS preset for frame interpolation (see _make_estimator)
VFI_DIS_PRESET = "medium"
# ... computing its flow field on the processing images downscaled by this much (the
# classical ``field_down``; DIS then runs its finest scale there)
VFI_FIELD_DOWN = 2
# event images per direction and interval at most (event_flows' max_steps; None: one per target)
MAX_STEPS = 5


def default_window_events(width: int, height: int) -> int:
    """Events per event image for a ``width`` x ``height`` sensor (``WINDOW_EVENTS_PER_PIXEL``).

    Args:
        width: image width.
        height: image height.

    Returns:
        The event count (at least 1 000).
    """
    return max(1_000, int(WINDOW_EVENTS_PER_PIXEL * int(width) * int(height)))


def reverse_events(events: np.ndarray, t0_ns: int, t1_ns: int) -> np.ndarray:
    """The events played backwards in ``[t0_ns, t1_ns]``: order reversed, ``t -> t0 + t1 - t``,
    polarity flipped (a brightness increase seen backwards is a decrease).

    Args:
        events: time-sorted ``EVENT_DTYPE`` events.
        t0_ns: start of the mirrored span.
        t1_ns: end of the mirrored span.

    Returns:
        A new time-sorted array.
    """
    rev = events[::-1].copy()
    rev["t"] = (int(t0_ns) + int(t1_ns)) - rev["t"]
    rev["polarity"] = 1 - rev["polarity"]
    return rev


def _make_estimator(backend: str, width: int, height: int, opts: dict):
    from teto_ros.motion.base import get_backend

    cfg = dict(opts)
    if backend == "classical":
        # fixed-count images (the newest ``window`` events of each centred window: see
        # _STACK_BINS), not the per-output-period images of the live default (issue 12)
        cfg.setdefault("window", "bins")
        cfg.setdefault("ref_interval_s", None)  # flow_ref from t0, never re-referenced
        cfg.setdefault("fb_check", False)
        cfg.setdefault("max_queries", 0)
        cfg.setdefault("seeding", "none")
        # DIS at half the processing resolution (MEDIUM on images downscaled by
        # VFI_FIELD_DOWN), not the live default's quarter (ULTRAFAST): the flow of small
        # fast objects and of the ego-motion background is resolved (docs/vfi.md, step 1)
        cfg.setdefault("dis_preset", VFI_DIS_PRESET)
        cfg.setdefault("field_down", VFI_FIELD_DOWN)
        # measured without the still-camera fade of the tracker's flow (issue 12)
        cfg.setdefault("fill_floor", 0.0)
    est = get_backend(backend, **cfg)
    est.want_flow_ref = True
    est.reset(width, height)
    return est


def _windows(events: np.ndarray, step_ns: np.ndarray, window: int) -> list[tuple[int, int]]:
    """``(lo, hi)``: the ``window`` events centred on each step time (half before, half
    after), clipped by the ends of ``events``."""
    n_ev = events.shape[0]
    centres = np.searchsorted(events["t"], step_ns, side="right")
    half = window // 2
    out = []
    for c in centres.tolist():
        hi = min(n_ev, max(c + half, min(window, n_ev)))
        out.append((max(0, hi - window), hi))
    return out


def _effective_times(events: np.ndarray, spans: list[tuple[int, int]], step_ns) -> np.ndarray:
    """The time of each window's middle event, never before the previous one's."""
    eff: list[float] = []
    for (lo, hi), t_ns in zip(spans, np.asarray(step_ns).tolist()):
        if hi <= lo:
            raise VfiError(f"event flow: no events around {t_ns} ns to measure motion from")
        te = float(events["t"][lo + (hi - lo) // 2])
        eff.append(max(te, eff[-1] + 1.0) if eff else te)
    return np.asarray(eff)


def _step_flows(
    est, events: np.ndarray, step_ns: np.ndarray, window: int, width: int, height: int, at=None
) -> list[np.ndarray]:
    """Step ``est`` at each time of ``step_ns`` (increasing) with the ``window`` events centred
    on it and return the flow from ``step_ns[0]`` to each step time (the first is zero).

    A window clipped by the end of the events is not centred on its step: its image shows
    the edges at its middle event's time ("effective time"). The estimator's accumulated flow
    is a sampling of the trajectory at the effective times; it is resampled at the step times
    piecewise linearly in time (extrapolated from the nearest segment at the ends), which
    removes the offset of the clipped windows. ``at`` (default ``step_ns``): the times to
    resample at (from ``step_ns[0]`` to ``step_ns[-1]``).
    """
    from teto_ros.events.stack import exp_stack

    spans = _windows(events, step_ns, window)
    eff = _effective_times(events, spans, step_ns)
    spec = (4 * window, _STACK_BINS, "sum")
    flows = []
    for t_ns, (lo, hi) in zip(step_ns.tolist(), spans):
        ev = events[lo:hi]
        if getattr(est, "events_only", False):
            res = est.step(None, int(t_ns), events=ev, stack_spec=spec)
        else:
            stack = exp_stack(ev, width, height, n=spec[0], bins=spec[1], mode=spec[2])
            res = est.step(stack, int(t_ns), events=ev)
        if res.flow_ref is None:
            raise VfiError(
                f"event flow: backend {est.name!r} gives no accumulated flow (flow_ref)"
            )
        flows.append(np.asarray(res.flow_ref, np.float32))
    return _resample(flows, eff, (step_ns if at is None else at).astype(np.float64))


def _chain(est, imgs: list, zero: np.ndarray) -> list[np.ndarray]:
    """The flows from ``imgs[0]`` to each image, composed image to image (processing res)."""
    from teto_ros.motion.base import accumulate_flow

    out = [zero]
    for a, b in zip(imgs[:-1], imgs[1:]):
        out.append(accumulate_flow(out[-1], est.image_flow(a, b)))
    return out


def _shared_image_flows(est_f, est_b, events, step_ns, window, t0, t1, at=None, pool=None):
    """Both trajectories of the classical backend from one sequence of event images.

    The image at a step time is made of the ``window`` events centred on it, the same events
    whichever way the stream is played (its absolute polarity sums do not change with the
    flipped polarity of the reversed stream), so each image is made once and used by both
    directions: forward, the DIS flow from each image to the next; backward, from each image
    to the previous one; each composed from its reference at processing resolution, as
    :meth:`~teto_ros.motion.classical.ClassicalEstimator.step` does, resampled at the step
    times there (:func:`_resample`, linear, so it commutes with the upsampling), and only the
    flows that are used are upsampled.

    With a thread ``pool`` the two directions run side by side (each has its own DIS
    instance; OpenCV releases the GIL).

    Returns:
        ``(fwd, bwd)``: lists of processing-resolution (h, w, 2) flows at the times ``at``
        (default: the step times; processing pixels), ``fwd[i]`` from the first step time,
        ``bwd[i]`` from the last.
    """
    spans = _windows(events, step_ns, window)
    eff = _effective_times(events, spans, step_ns)
    spec = (4 * window, _STACK_BINS, "sum")
    imgs = [est_f.bins_image(events[lo:hi], spec) for lo, hi in spans]
    zero = np.zeros(imgs[0].shape + (2,), np.float32)
    if pool is None:
        fwd, bwd = _chain(est_f, imgs, zero), _chain(est_b, imgs[::-1], zero)
    else:
        job = pool.submit(_chain, est_b, imgs[::-1], zero)
        fwd = _chain(est_f, imgs, zero)
        bwd = job.result()
    at = (step_ns if at is None else at).astype(np.float64)
    fwd = _resample(fwd, eff, at)
    mirror = float(t0 + t1)
    bwd = _resample(bwd, mirror - eff[::-1], mirror - at[::-1])[::-1]
    return fwd, bwd


def _resample(flows: list[np.ndarray], eff: np.ndarray, at: np.ndarray) -> list[np.ndarray]:
    """Trajectory samples ``flows`` at times ``eff`` (increasing) resampled at times ``at``
    (increasing; piecewise linear, linear extrapolation from the end segments) and
    re-referenced to ``at[0]``."""
    n = len(flows)
    if n == 1:
        return [np.zeros_like(flows[0]) for _ in range(len(at))]
    if len(at) == n and np.allclose(eff, at, rtol=0.0, atol=0.5):
        return flows
    j = np.clip(np.searchsorted(eff, at, side="right") - 1, 0, n - 2)

    def sample(i: int) -> np.ndarray:
        a, b = int(j[i]), int(j[i]) + 1
        w = (at[i] - eff[a]) / (eff[b] - eff[a])
        if abs(w) < 1e-9:
            return flows[a]
        if abs(w - 1.0) < 1e-9:
            return flows[b]
        return flows[a] + np.float32(w) * (flows[b] - flows[a])

    ref = sample(0)
    out = [np.zeros_like(flows[0])]
    for i in range(1, len(at)):
        out.append(sample(i) - ref)
    return out


def event_flows(
    interval: Interval,
    targets_ns: Sequence[int],
    backend: str = "classical",
    window_events: int | None = None,
    return_full: bool = False,
    max_steps: int | None = MAX_STEPS,
    pool=None,
    **opts,
):
    """Flow from each boundary frame to each target time, from the events.

    Args:
        interval: the frames' times, geometry and events (context events used when present).
        targets_ns: K target times inside ``[t0, t1]``, increasing.
        backend: motion backend name (:func:`teto_ros.motion.base.get_backend`).
        window_events: events per event image (None: :func:`default_window_events`).
        return_full: also return the whole-interval flows ``(flow_01, flow_10)``.
        max_steps: at most this many event images per direction (t0, t1 and evenly spaced
            times between them); the trajectory is resampled at the targets piecewise
            linearly in time (None: an image at t0, every target and t1).
        pool: optional ``concurrent.futures`` thread pool: the two directions (classical
            backend) and the upsampling of the two directions' flows run side by side.
        **opts: options of the motion backend (e.g. ``refine_iters=1``, ``dis_preset``).

    Returns:
        ``(flow_0t, flow_1t)``, each (K, H, W, 2) float32 (dx, dy) in pixels: ``flow_0t[k]``
        maps a pixel p of frame 0 to ``p + flow_0t[k](p)`` at ``targets_ns[k]``, ``flow_1t[k]``
        a pixel of frame 1 likewise. With ``return_full``: ``(flow_0t, flow_1t, flow_01,
        flow_10)`` with the (H, W, 2) flows between the two frames.
    """
    t = check_targets(interval, targets_ns)
    w, h = interval.width, interval.height
    window = int(window_events) if window_events else default_window_events(w, h)
    if window < 2:
        raise VfiError(f"event flow: window_events must be >= 2, got {window_events}")
    t0, t1 = interval.t0_ns, interval.t1_ns
    if interval.events.size == 0:  # nothing changed that the sensor saw: no motion
        z = np.zeros((t.size, h, w, 2), np.float32)
        zf = np.zeros((h, w, 2), np.float32)
        return (z, z.copy(), zf, zf.copy()) if return_full else (z, z.copy())
    allev = interval.all_events()
    at = np.concatenate([[t0], t, [t1]]).astype(np.int64)
    steps = at
    if max_steps is not None and at.size > max(2, int(max_steps)):
        steps = np.linspace(t0, t1, max(2, int(max_steps))).round().astype(np.int64)
    est_f = _make_estimator(backend, w, h, opts)
    k = t.size
    if _shares_images(est_f):
        est_b = _make_estimator(backend, w, h, opts)
        fwd, bwd = _shared_image_flows(est_f, est_b, allev, steps, window, t0, t1, at, pool)
        up = est_f.upsample
    else:
        fwd = _step_flows(est_f, allev, steps, window, w, h, at)
        rev = reverse_events(allev, t0, t1)
        bsteps = (t0 + t1) - steps[::-1]
        best = _make_estimator(backend, w, h, opts)
        bwd = _step_flows(best, rev, bsteps, window, w, h, (t0 + t1) - at[::-1])[::-1]
        up = _copy_into
    flow_0t = np.empty((k, h, w, 2), np.float32)
    flow_1t = np.empty((k, h, w, 2), np.float32)

    def upsample(flows, out):
        for i in range(k):
            up(flows[i + 1], out=out[i])

    if pool is None:
        upsample(fwd, flow_0t)
        upsample(bwd, flow_1t)
    else:
        job = pool.submit(upsample, bwd, flow_1t)
        upsample(fwd, flow_0t)
        job.result()
    if return_full:
        return flow_0t, flow_1t, up(fwd[-1]), up(bwd[0])
    return flow_0t, flow_1t


def _copy_into(flow: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    if out is None:
        return np.asarray(flow, np.float32)
    out[...] = flow
    return out


def _shares_images(est) -> bool:
    """Whether ``est`` is the classical backend with fixed-count images and fixed bins (the
    case :func:`_shared_image_flows` computes from one image sequence)."""
    return (
        getattr(est, "name", None) == "classical"
        and getattr(est, "window", None) == "bins"
        and not getattr(est, "auto_bins", True)
        and hasattr(est, "bins_image")
    )


def motion_masks(
    interval: Interval, targets_ns: Sequence[int], n_wide: int = 10_000, n_narrow: int = 1_000
) -> np.ndarray:
    """The event motion mask at each target time (two-scale construction, paper appendix).

    Args:
        interval: the interval (its context events, when present, complete the windows).
        targets_ns: K target times inside ``[t0, t1]``.
        n_wide: wide window (events, paper 10 000).
        n_narrow: narrow window (events, paper 1 000).

    Returns:
        (K, H, W) bool.
    """
    t = check_targets(interval, targets_ns)
    allev = interval.all_events()
    out = np.zeros((t.size, interval.height, interval.width), bool)
    for i, tk in enumerate(t.tolist()):
        out[i] = motion_mask(allev, int(tk), interval.width, interval.height, n_wide, n_narrow)
    return out
