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
    est = get_backend(backend, **cfg)
    est.want_flow_ref = True
    est.reset(width, height)
    return est


def _step_flows(
    est, events: np.ndarray, step_ns: np.ndarray, window: int, width: int, height: int
) -> list[np.ndarray]:
    """Step ``est`` at each time of ``step_ns`` (increasing) with the ``window`` events centred
    on it and return the flow from ``step_ns[0]`` to each step time (the first is zero).

    A window clipped by the end of the events is not centred on its step: its image shows
    the edges at its middle event's time ("effective time"). The estimator's accumulated flow
    is a sampling of the trajectory at the effective times; it is resampled at the step times
    piecewise linearly in time (extrapolated from the nearest segment at the ends), which
    removes the offset of the clipped windows.
    """
    from teto_ros.events.stack import exp_stack

    t = events["t"]
    n_ev = events.shape[0]
    centres = np.searchsorted(t, step_ns, side="right")
    half = window // 2
    flows, eff = [], []
    for t_ns, c in zip(step_ns.tolist(), centres.tolist()):
        hi = min(n_ev, max(c + half, min(window, n_ev)))
        lo = max(0, hi - window)
        ev = events[lo:hi]
        if ev.shape[0] == 0:
            raise VfiError(f"event flow: no events around {t_ns} ns to measure motion from")
        spec = (4 * window, _STACK_BINS, "sum")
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
        # effective time: the middle event of the window; never before the previous one
        te = float(ev["t"][ev.shape[0] // 2])
        eff.append(max(te, eff[-1] + 1.0) if eff else te)
    return _resample(flows, np.asarray(eff), step_ns.astype(np.float64))


def _resample(flows: list[np.ndarray], eff: np.ndarray, at: np.ndarray) -> list[np.ndarray]:
    """Trajectory samples ``flows`` at times ``eff`` (increasing) resampled at times ``at``
    (piecewise linear, linear extrapolation from the end segments) and re-referenced to
    ``at[0]``."""
    n = len(flows)
    if n == 1:
        return [np.zeros_like(flows[0])]
    if np.allclose(eff, at, rtol=0.0, atol=0.5):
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
    for i in range(1, n):
        out.append(sample(i) - ref)
    return out


def event_flows(
    interval: Interval,
    targets_ns: Sequence[int],
    backend: str = "classical",
    window_events: int | None = None,
    return_full: bool = False,
    **opts,
):
    """Flow from each boundary frame to each target time, from the events.

    Args:
        interval: the frames' times, geometry and events (context events used when present).
        targets_ns: K target times inside ``[t0, t1]``, increasing.
        backend: motion backend name (:func:`teto_ros.motion.base.get_backend`).
        window_events: events per event image (None: :func:`default_window_events`).
        return_full: also return the whole-interval flows ``(flow_01, flow_10)``.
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
    steps = np.concatenate([[t0], t, [t1]]).astype(np.int64)
    fwd = _step_flows(_make_estimator(backend, w, h, opts), allev, steps, window, w, h)
    rev = reverse_events(allev, t0, t1)
    bsteps = (t0 + t1) - steps[::-1]
    bwd = _step_flows(_make_estimator(backend, w, h, opts), rev, bsteps, window, w, h)[::-1]
    k = t.size
    flow_0t = np.stack(fwd[1 : k + 1]) if k else np.zeros((0, h, w, 2), np.float32)
    flow_1t = np.stack(bwd[1 : k + 1]) if k else np.zeros((0, h, w, 2), np.float32)
    if return_full:
        return flow_0t, flow_1t, fwd[-1], bwd[0]
    return flow_0t, flow_1t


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
