"""``classical`` backend: weight-free, real-time dense flow and tracks on a CPU.

Per step (see docs/motion.md for the measurements behind every choice):

1. **Image from the events.** By default (``window="period"``) the image is made of the
   events since the previous output (at least ``window_min_events``, at most
   ``window_max_events``, default N/4): consecutive images share no event, whatever the event
   rate. A sparse stream (an output period holding fewer than ``sparse_fill`` x the processing
   pixels events) compares two disjoint windows of m <= ``max_baseline`` periods each instead.
   Slow motion (below ``baseline_px`` / 2 processing px per output) is measured over about
   ``baseline_px``: the image is compared with one kept from several outputs earlier (DIS
   over-estimates the sub-pixel displacements of adjacent windows' event images). A sparse
   stream's pair of images of one motion is blurred to ``sparse_blur`` for the flow and filled
   from its strong edges (``sparse_fill_sigma``, ``sparse_fill_power``): DIS matched the thin,
   speckled edges of a coarse texture short.
   (Fixed-count images, ``window="bins"`` or any explicit ``bins``: some ``bins`` of the
   exponential event stack, e.g. ``(-3,)`` the most recent N/4 events, span 250 ms at
   0.3 M events/s; consecutive images then share most of their events, which pulls the flow
   towards zero: gain 0.15-0.9 instead of 1, docs/benchmarks.md.) The events are taken as
   absolute polarity sums (built straight from the events by :class:`PlaneMaker`),
   area-downscaled to the processing resolution (width <= ``max_proc_width``), compressed with
   ``tanh(x / mean_nonzero(x))`` (so a few hot pixels do not dominate), Gaussian-blurred
   (``blur_sigma``) and quantised to uint8.
2. **Dense flow** between the previous and the current image with OpenCV DIS
   (``dis_preset``, default ULTRAFAST, ``refine_iters`` = 0 variational refinement
   iterations), kept at the field resolution (``field_down``; by default the DIS preset's own
   flow resolution: 1/4 of the processing resolution for ULTRAFAST and FAST, 1/2 for MEDIUM,
   where DIS computes its flow anyway; the images are
   area-downscaled to it and DIS runs with its finest scale lowered to match, so every later
   pass over the field costs 1/16) and upsampled bilinearly to the sensor resolution at the
   end. An image shows its events at
   their mean time, not at the output time: with ``time_correction`` the displacement is
   rescaled by (output interval) / (difference of the images' mean event times), so the flow
   describes the motion over the output interval. Where most of the view has no events (a
   still camera, ``fill_floor`` / ``still_share``) the flow of event-free pixels fades to zero
   (DIS spreads moving objects' flow over the flat image). When the last flow was fast
   (``substep_px``) and the stream dense, the period is split into ``substeps`` sub-periods
   whose flows are composed (each DIS displacement shorter; the "accurate" preset's, off in
   "live").
3. **Accumulated flow** from the reference time by composition (``accumulate_flow``);
   the reference moves to the current output every ``ref_interval_s`` (None: never,
   until :meth:`reset_reference`). Skipped while ``want_flow_ref`` is False (the node).
4. **Tracks** are advanced by the bilinearly sampled flow (a query given after the previous
   output moves by its share of the step only), then **re-anchored**: every
   ``anchor_steps`` outputs the current image becomes a keyframe, and the flow from the
   keyframe to the current image (DIS started from the chained flow) places each anchored
   track (at every ``anchor_every``-th output and at the last before the next keyframe), so
   track errors do not add up over the steps (``anchor_tol``: a track whose
   anchored and chained positions disagree keeps the chained one). A backward DIS flow
   (cheap: ULTRAFAST at ``fb_scale`` of the processing resolution) gives the
   forward-backward error e = |f(x) + b(x + f(x))| (in processing pixels); confidence =
   exp(-(e / fb_sigma)^2 / 2), and a track is visible while e < ``fb_thresh`` + 0.1 |f|
   and it is inside the image. With a still camera (step 2's test) a track moves only where
   the events show motion, and one that something moving covers stays where it is, reported
   occluded, until it has passed (``still_pin``); with a moving camera a track that followed
   the background's affine motion keeps it while the flow at it turns away (an occluder
   coming over it, ``bg_hold``). Dead seeded tracks are re-seeded by the
   :class:`~teto_ros.motion.queries.QueryManager`.

``bins="auto"`` (with ``window="bins"``) chooses, per step, the two nested stacks whose time
spans straddle one output period (from the event times passed as ``step(..., events=...)``).
"""

from __future__ import annotations

import collections
import inspect

import cv2
import numpy as np

from teto_ros.motion.base import (
    BackendOptionError,
    Estimator,
    MotionInputError,
    MotionOutput,
    Timer,
    accumulate_flow,
    check_stack,
    register_backend,
)

__all__ = ["SETTINGS", "ClassicalEstimator", "stack_planes_from_events", "stack_to_image"]

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}

_BG_FIT_PX = (8.0, 4.0, 2.0, 1.0)  # processing px: _fit_affine's inlier tolerances (bg_hold)
_PIN_MAX = 45  # outputs a still camera's covered track is pinned at most (_still_tracks)
_SPARSE_LEAD = 1.5  # a sparse stream's flow is smoothed while its lead is at most this x bulk
_PRIOR_FIT = 0.8  # a fast prior's flow must fit its images this well (_fast_prior)
_NEAR = 16  # processing px around a still track where an arriving occluder moves (_still_tracks)

#: ``preset`` option: the values of the options it sets, unless they are given explicitly.
#: "live" (the default: the live node's targets, docs/benchmarks.md); "accurate" (offline:
#: one variational refinement iteration and the keyframe DIS at every output, about 1.5x the
#: CPU time of "live" per output; and sub-steps for fast objects, ``substeps`` 2: the live
#: bench's striped stream triggers them at every output, which doubles its CPU time)
SETTINGS = {
    "live": {"refine_iters": 0, "anchor_every": 4, "substeps": 1},
    "accurate": {"refine_iters": 1, "anchor_every": 1, "substeps": 2},
}


def stack_to_image(stack: np.ndarray, bins=(-3, -2), size: tuple[int, int] | None = None,
                   blur_sigma: float = 1.0):
    """The concentrated uint8 image the classical backend computes flow on.

    ``stack`` (H, W, B); ``bins`` indices into B (negative from the end); ``size`` (w, h)
    processing resolution (None: native).
    """
    h, w, nb = stack.shape
    planes = []
    for b in bins:
        if not -nb <= b < nb:
            raise MotionInputError(f"classical: bin index {b} out of range for a stack with {nb} "
                                   "bins")
        planes.append(np.abs(stack[:, :, b]))
    return _planes_to_image(planes, size, blur_sigma)


def stack_planes_from_events(events: np.ndarray, width: int, height: int, n: int, nbins: int,
                             mode: str,
                             bins=(-3, -2)) -> list[np.ndarray]:
    """``|stack[:, :, b]|`` for each b in ``bins`` of the (n, nbins, mode) exponential stack of
    ``events`` (:func:`teto_ros.events.stack.exp_stack`), computed from the events alone.

    Equal to the stack's planes (the per-pixel sums of +-1 are exact integers in float32):
    channel c holds the newest ``min(count, n >> (nbins - 1 - c))`` of the last n events;
    ``sum`` sums polarities (ON +1, OFF -1), ``latest`` keeps the latest polarity per pixel, so
    its absolute value is 1 wherever the channel has an event. Costs one ``bincount`` of the
    largest requested channel's events instead of writing all ``nbins`` channels of ``n`` events.
    """
    if mode not in ("sum", "latest"):
        raise MotionInputError(f"classical: stack mode must be 'sum' or 'latest', got {mode!r}")
    ev = events[-int(n):] if events.shape[0] > int(n) else events
    count = int(ev.shape[0])
    pairs = _channel_sizes(count, n, nbins, bins)
    idx = [c for c, _ in pairs]
    sizes = dict(pairs)
    s_max = max(sizes.values()) if sizes else 0
    recent = ev[count - s_max:]
    x, y = recent["x"], recent["y"]
    if s_max and (int(x.max()) >= width or int(y.max()) >= height):
        bad = int(np.flatnonzero((x >= width) | (y >= height))[0])
        raise MotionInputError(f"classical: event {count - s_max + bad} at (x={int(x[bad])}, "
                               f"y={int(y[bad])}) is outside the {width}x{height} sensor")
    pix = y.astype(np.int64) * width + x
    w = None if mode == "latest" else recent["polarity"].astype(np.float64) * 2.0 - 1.0
    npx = width * height
    out = []
    for c in idx:
        k = s_max - sizes[c]  # the channel's events are recent[k:]
        if mode == "latest":
            plane = (np.bincount(pix[k:], minlength=npx) > 0).astype(np.float32)
        else:
            plane = np.abs(np.bincount(pix[k:], weights=w[k:], minlength=npx)).astype(np.float32)
        out.append(plane.reshape(height, width))
    return out


def _channel_sizes(count: int, n: int, nbins: int, bins) -> list[tuple[int, int]]:
    """(channel index c, newest events it holds) for each of ``bins``; validates the indices."""
    out = []
    for b in bins:
        if not -nbins <= b < nbins:
            raise MotionInputError(f"classical: bin index {b} out of range for a stack with "
                                   f"{nbins} bins")
        c = b % nbins
        out.append((c, min(count, int(n) >> (nbins - 1 - c))))
    return out


class PlaneMaker:
    """``|stack[:, :, b]|`` planes for the classical image, built from the events by one numba
    kernel (``channel_planes`` in :mod:`teto_ros.events.stack_kernels`) into reused buffers.

    Equal to :func:`stack_planes_from_events` (tested; except that a pixel's value saturates
    at +-32767 net events, where the image's ``tanh`` is 1.0 either way) at about half its
    cost (docs/motion.md: no float64 ``bincount`` weights, no fresh full-resolution arrays
    per call, int16 scratch). Falls back to that numpy path when numba is unavailable or
    ``TETO_STACK_BACKEND=numpy``. The planes returned are valid until the next call.
    """

    def __init__(self, width: int, height: int) -> None:
        import os

        from teto_ros.events import stack_kernels

        self.width, self.height = int(width), int(height)
        self._k = (None if os.environ.get("TETO_STACK_BACKEND", "auto") == "numpy"
                   else stack_kernels.load())
        self._scratch = None
        self._out = None

    @property
    def uses_kernel(self) -> bool:
        return self._k is not None

    def _channels(self, events: np.ndarray, n: int, nbins: int, mode: str,
                  bins) -> tuple[np.ndarray, np.ndarray]:
        """The kernels' inputs: the most recent events any channel reads and, per channel, the
        index in them where its events start; (re)allocates the scratch for that many channels."""
        if mode not in ("sum", "latest"):
            raise MotionInputError(
                f"classical: stack mode must be 'sum' or 'latest', got {mode!r}")
        ev = events[-int(n):] if events.shape[0] > int(n) else events
        sizes = _channel_sizes(int(ev.shape[0]), n, nbins, bins)
        s_max = max(sz for _, sz in sizes)
        nc = len(sizes)
        if self._scratch is None or self._scratch.shape[1] != nc:
            npx = self.width * self.height
            # zero between calls (the kernels clear it)
            self._scratch = np.zeros((npx, nc), np.int16)
            self._out = np.empty((nc, npx), np.float32)
        return ev[ev.shape[0] - s_max:], np.array([s_max - sz for _, sz in sizes], np.int64)

    def planes(self, events: np.ndarray, n: int, nbins: int, mode: str, bins) -> list[np.ndarray]:
        """One float32 (H, W) plane per entry of ``bins``
        (see :func:`stack_planes_from_events`)."""
        if self._k is None:
            return stack_planes_from_events(events, self.width, self.height, n, nbins, mode, bins)
        recent, starts = self._channels(events, n, nbins, mode, bins)
        x, y = recent["x"], recent["y"]
        if len(recent) and (int(x.max()) >= self.width or int(y.max()) >= self.height):
            # raises, with details
            stack_planes_from_events(events, self.width, self.height, n, nbins, mode, bins)
        nc = len(starts)
        self._k["channel_planes"](x, y, recent["polarity"], self.width, starts, mode == "latest",
                                  self._scratch, self._out)
        return [self._out[j].reshape(self.height, self.width) for j in range(nc)]

    def image(self, events: np.ndarray, n: int, nbins: int, mode: str, bins,
              size: tuple[int, int] | None,
              blur_sigma: float) -> np.ndarray:
        """The classical uint8 image, equal to ``_planes_to_image(self.planes(...), size,
        blur_sigma)`` (tested bit for bit; the per-channel sum of ``|value|`` is exact here, in
        float32 there only below 2**24).

        At the sensor resolution the planes are never made: the kernel counts while it
        scatters, ``tanh`` of the normalised values comes from a lookup table of the few
        integer values present, and one pass writes the image (about 6 fewer passes over the
        full-resolution float32 planes; docs/motion.md has the image step's time). Downscaled
        (``size`` other than the sensor's) or without the
        kernel: the planes path."""
        native = size is None or tuple(size) == (self.width, self.height)
        if self._k is None or not native:
            return _planes_to_image(self.planes(events, n, nbins, mode, bins), size, blur_sigma)
        recent, starts = self._channels(events, n, nbins, mode, bins)
        nc = len(starts)
        stats = np.zeros((nc, 3), np.int64)
        # checks the bounds too
        bad = self._k["channel_counts"](recent["x"], recent["y"], recent["polarity"], self.width,
                                        self.height,
                                        starts, mode == "latest", self._scratch, stats)
        if bad >= 0:
            # raises, with details
            stack_planes_from_events(events, self.width, self.height, n, nbins, mode, bins)
        luts = np.empty((nc, int(stats[:, 2].max()) + 1), np.float32)
        for j in range(nc):
            cnt = int(stats[j, 0])
            scale = float(stats[j, 1]) / cnt if cnt else 1.0
            v = luts[j]
            v[:] = np.arange(v.shape[0], dtype=np.float32)
            np.multiply(v, 1.0 / scale, out=v)  # the same float32 operations as _planes_to_image
            np.tanh(v, out=v)
        acc = self._out[0]
        self._k["lut_image"](self._scratch, luts, np.float32(255.0 / nc), acc)
        return _finish_image(acc.reshape(self.height, self.width), blur_sigma)


def _planes_to_image(planes, size: tuple[int, int] | None, blur_sigma: float) -> np.ndarray:
    """The uint8 image of non-negative float32 planes. Works in place: the planes are consumed
    (every caller passes fresh or scratch arrays; in place saves a full-image pass per step)."""
    acc = None
    for x in planes:
        h, w = x.shape
        if size is not None and size != (w, h):
            x = cv2.resize(x, size, interpolation=cv2.INTER_AREA)
        cnt = int(np.count_nonzero(x))  # x >= 0: nonzero = positive
        scale = float(x.sum()) / cnt if cnt else 1.0
        np.multiply(x, 1.0 / scale, out=x)
        np.tanh(x, out=x)
        if acc is None:
            acc = x
        else:
            acc += x
    acc *= 255.0 / len(planes)
    return _finish_image(acc, blur_sigma)


def _finish_image(acc: np.ndarray, blur_sigma: float) -> np.ndarray:
    """Blur, clip and quantise the float32 image (``acc`` is consumed)."""
    if blur_sigma > 0:
        acc = cv2.GaussianBlur(acc, (0, 0), blur_sigma)
    np.clip(acc, 0, 255, out=acc)
    return acc.astype(np.uint8)


def _match(known: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each of ``ids`` sits in the sorted track ids ``known``: ``(pos, found)``, ``pos``
    valid only where ``found`` (per-track state kept across steps)."""
    if not known.size:
        return np.zeros(ids.size, np.int64), np.zeros(ids.size, bool)
    pos = np.minimum(np.searchsorted(known, ids), known.size - 1)
    return pos, known[pos] == ids


def _sample(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of an (h, w, C) field at (N, 2) float positions (border clamped)."""
    if xy.shape[0] == 0:
        return np.zeros((0, field.shape[2]), np.float32)
    mx = np.ascontiguousarray(xy[:, 0:1], dtype=np.float32)
    my = np.ascontiguousarray(xy[:, 1:2], dtype=np.float32)
    out = cv2.remap(field, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(xy.shape[0], field.shape[2])


def _integral(img: np.ndarray) -> np.ndarray:
    """The integral image of ``img > 0`` ((H + 1, W + 1) int32), for :func:`_support`."""
    return cv2.integral((img > 0).view(np.uint8))


def _support(ii: np.ndarray, pts: np.ndarray, r: int = 5) -> np.ndarray:
    """The share of event pixels in the (2 r + 1)^2 box around each of ``pts`` ((N, 2), x, y;
    clipped at the border) from the integral image ``ii`` of :func:`_integral`."""
    h, w = ii.shape[0] - 1, ii.shape[1] - 1
    c = np.rint(pts).astype(np.int64)
    x0 = np.clip(c[:, 0] - r, 0, w)
    x1 = np.clip(c[:, 0] + r + 1, 0, w)
    y0 = np.clip(c[:, 1] - r, 0, h)
    y1 = np.clip(c[:, 1] + r + 1, 0, h)
    s = ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]
    area = np.maximum((x1 - x0) * (y1 - y0), 1)
    return s / area


def _fit_affine(flow: np.ndarray, step: int = 2, tol: tuple = (2.0, 1.0, 0.5),
                share_tol: float | None = None) -> tuple[np.ndarray, float]:
    """The dominant (background) motion of a displacement field ``flow`` (h, w, 2) as a 2x3
    affine map of the positions (x, y, 1) -> displacement: least squares over every
    ``step``-th pixel within ``tol[0]`` px of the median
    displacement, refitted to the pixels within each next tolerance of the last fit.
    ``(A, share)``: the map and the share of the sampled pixels within ``share_tol`` (default
    ``tol[-1]``) of it (0 when too few pixels fit). (Sums instead of matrix products: a
    3x3 system needs no BLAS call, which costs more than the fit on a busy machine.)"""
    h, w = flow.shape[:2]
    f = flow[::step, ::step].reshape(-1, 2).astype(np.float64)
    ys, xs = np.mgrid[0:h:step, 0:w:step]
    x, y = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    n = f.shape[0]
    k = n // 2
    A = np.zeros((2, 3))
    A[:, 2] = np.partition(f, k, axis=0)[k]  # the median (np.median: several times slower)
    u, v = f[:, 0] - A[0, 2], f[:, 1] - A[1, 2]
    for t in tol:
        inl = u * u + v * v < t * t
        m = int(inl.sum())
        if m < 12:
            return A.astype(np.float32), 0.0
        xi, yi, fu, fv = x[inl], y[inl], f[inl, 0], f[inl, 1]
        sx, sy = xi.sum(), yi.sum()
        M = np.array([[(xi * xi).sum(), (xi * yi).sum(), sx],
                      [(xi * yi).sum(), (yi * yi).sum(), sy],
                      [sx, sy, float(m)]])
        b = np.array([[(xi * fu).sum(), (xi * fv).sum()],
                      [(yi * fu).sum(), (yi * fv).sum()],
                      [fu.sum(), fv.sum()]])
        try:
            A = np.linalg.solve(M, b).T
        except np.linalg.LinAlgError:  # all inliers on one line
            return A.astype(np.float32), 0.0
        u = f[:, 0] - (A[0, 0] * x + A[0, 1] * y + A[0, 2])
        v = f[:, 1] - (A[1, 0] * x + A[1, 1] * y + A[1, 2])
    st = tol[-1] if share_tol is None else share_tol
    return A.astype(np.float32), float(np.mean(u * u + v * v < st * st))


def _check_values(o: dict) -> tuple[str, tuple, bool]:
    """The value rules of the classical options (their names and types: the base check).

    Args:
        o: the options of :class:`ClassicalEstimator` with its defaults filled in (others
            are ignored).

    Returns:
        ``(window, bins, auto_bins)``: the image window, the stack bins as a tuple (the
        start-up pair for ``"auto"``) and whether they are chosen per step.

    Raises:
        BackendOptionError: the first value out of range, named.
    """
    bins, window, dis_preset = o["bins"], o["window"], o["dis_preset"]
    if dis_preset not in _PRESETS:
        raise BackendOptionError(f"classical: dis_preset must be one of {sorted(_PRESETS)}, "
                                 f"got {dis_preset!r}")
    if window is None:  # naming stack bins asks for the fixed-count images
        window = "period" if bins is None else "bins"
    if window not in ("period", "bins"):
        raise BackendOptionError(f"classical: window must be 'period' or 'bins', got {window!r}")
    if bins is None:
        bins = (-3,)
    auto_bins = isinstance(bins, str)
    if auto_bins:
        if bins != "auto":
            raise BackendOptionError("classical: bins must be 'auto' or a list of stack bin "
                                     f"indices, got {bins!r}")
        bins = (-3, -2)  # used until event times are known
    try:
        bins = (bins,) if isinstance(bins, int) else tuple(int(b) for b in bins)
    except (TypeError, ValueError):
        raise BackendOptionError("classical: bins must be 'auto' or a list of stack bin "
                                 f"indices, got {bins!r}") from None
    if not bins:
        raise BackendOptionError("classical: bins must name at least one stack bin")
    width, wmax, wmin = o["max_proc_width"], o["window_max_events"], o["window_min_events"]
    if int(width) < 16:
        raise BackendOptionError(f"classical: max_proc_width must be >= 16, got {width}")
    if wmax is not None and int(wmax) < 1:
        raise BackendOptionError(f"classical: window_max_events must be >= 1, got {wmax}")
    if int(wmin) < 1:
        raise BackendOptionError(f"classical: window_min_events must be >= 1, got {wmin}")
    sparse_fill, max_baseline = o["sparse_fill"], o["max_baseline"]
    if float(sparse_fill) < 0 or int(max_baseline) < 1:
        raise BackendOptionError("classical: need sparse_fill >= 0 and max_baseline >= 1, got "
                                 f"{sparse_fill}, {max_baseline}")
    sb, ss, sp = o["sparse_blur"], o["sparse_fill_sigma"], o["sparse_fill_power"]
    if float(sb) < 0 or float(ss) < 0 or float(sp) < 1:
        raise BackendOptionError(
            "classical: need sparse_blur >= 0, sparse_fill_sigma >= 0 (0 for either: off) and "
            f"sparse_fill_power >= 1 (1: off), got {sb}, {ss}, {sp}")
    preset = o.get("preset", "live")
    if preset not in SETTINGS:
        raise BackendOptionError(f"classical: preset must be one of {sorted(SETTINGS)}, got "
                                 f"{preset!r}")
    anchor_steps, anchor_tol, every = o["anchor_steps"], o["anchor_tol"], o["anchor_every"]
    every = SETTINGS[preset]["anchor_every"] if every is None else every
    if int(anchor_steps) < 0 or float(anchor_tol) <= 0 or int(every) < 1:
        raise BackendOptionError("classical: need anchor_steps >= 0, anchor_tol > 0 and "
                                 f"anchor_every >= 1, got {anchor_steps}, {anchor_tol}, {every}")
    fill_down, fill_sigma, fill_level = o["fill_down"], o["fill_sigma"], o["fill_level"]
    if int(fill_down) < 0 or float(fill_sigma) <= 0 or not 0 < float(fill_level) <= 1:
        raise BackendOptionError(
            "classical: need fill_down >= 0 (0: off), fill_sigma > 0 and 0 < fill_level <= 1,"
            f" got {fill_down}, {fill_sigma}, {fill_level}")
    if not 0 < float(o["still_support"]) < 1:
        raise BackendOptionError(
            f"classical: need 0 < still_support < 1, got {o['still_support']}")
    floor, share, still_sigma = o["fill_floor"], o["still_share"], o["still_sigma"]
    if float(floor) < 0 or not 0 <= float(share) <= 1 or float(still_sigma) <= 0:
        raise BackendOptionError(
            "classical: need fill_floor >= 0 (0: off), 0 <= still_share <= 1 and still_sigma > 0,"
            f" got {floor}, {share}, {still_sigma}")
    substeps, substep_px = o["substeps"], o["substep_px"]
    substeps = SETTINGS[preset]["substeps"] if substeps is None else substeps
    if not 1 <= int(substeps) <= 8 or float(substep_px) < 0:
        raise BackendOptionError("classical: need 1 <= substeps <= 8 and substep_px >= 0, got "
                                 f"{substeps}, {substep_px}")
    if float(o["prior_px"]) < 0:
        raise BackendOptionError(f"classical: need prior_px >= 0 (0: off), got {o['prior_px']}")
    if (int(o["bg_steps"]) < 0 or float(o["bg_tol"]) <= 0 or float(o["bg_depart"]) <= 0
            or not 0 <= float(o["bg_share"]) <= 1):
        raise BackendOptionError(
            "classical: need bg_steps >= 0, bg_tol > 0, bg_depart > 0 and 0 <= bg_share <= 1, got "
            f"{o['bg_steps']}, {o['bg_tol']}, {o['bg_depart']}, {o['bg_share']}")
    if float(o["baseline_px"]) < 0:
        raise BackendOptionError(f"classical: need baseline_px >= 0 (0: off), got "
                                 f"{o['baseline_px']}")
    field_down = o["field_down"]
    finest = cv2.DISOpticalFlow_create(_PRESETS[dis_preset]).getFinestScale()
    if field_down is not None and (int(field_down) not in (1, 2, 4)
                                   or int(field_down) > 2 ** finest):
        raise BackendOptionError(
            f"classical: field_down must be 1, 2 or 4 and at most {2 ** finest} (the finest "
            f"scale of DIS preset {dis_preset!r}), got {field_down}")
    return window, bins, auto_bins


@register_backend("classical")
class ClassicalEstimator(Estimator):
    """The ``classical`` backend: DIS optical flow on images made from the events (module
    docstring: the method; docs/motion.md: every option and its measurements).

    The keyword arguments are the backend options (``backend_options``); an unknown or
    out-of-range one raises :class:`BackendOptionError`. ``preset`` ("live" or "accurate",
    :data:`SETTINGS`) gives ``refine_iters`` and ``anchor_every`` when they are not given.
    """
    name = "classical"
    extra_options = ()  # **unknown: refused

    @classmethod
    def check_options(cls, options: dict) -> None:
        """The base check (names, types), then the value rules :meth:`__init__` applies
        (presets, bins, widths, windows, anchoring, fill), without building anything.

        Args:
            options: the keyword options of a build.

        Raises:
            BackendOptionError: the first refused option, named.
        """
        super().check_options(options)
        defaults = {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items()
                    if p.default is not p.empty}
        _check_values({**defaults, **options})

    def __init__(
        self,
        bins=None,
        blur_sigma: float = 1.0,
        max_proc_width: int = 640,
        dis_preset: str = "ultrafast",
        refine_iters: int | None = None,
        fb_check: bool = True,
        fb_scale: float = 0.5,
        fb_thresh: float = 5.0,
        fb_sigma: float = 3.0,
        ref_interval_s: float | None = 1.0,
        max_queries: int = 256,
        seeding: str = "grid",
        min_confidence: float = 0.3,
        patience: int = 3,
        queries=None,
        window: str | None = None,
        window_max_events: int | None = None,
        window_min_events: int = 2_000,
        sparse_fill: float = 0.1,
        max_baseline: int = 6,
        sparse_blur: float = 2.5,
        sparse_fill_sigma: float = 6.0,
        sparse_fill_power: float = 3.0,
        sparse_kf_fill: bool = True,
        time_correction: bool = True,
        anchor_steps: int = 8,
        anchor_tol: float = 2.0,
        flow_prior: bool = False,
        prior_px: float = 30.0,
        fill_down: int = 8,
        fill_sigma: float = 2.0,
        fill_level: float = 0.3,
        fill_floor: float = 1.0,
        still_share: float = 0.25,
        still_sigma: float = 0.5,
        substeps: int | None = None,
        substep_px: float = 8.0,
        baseline_px: float = 3.5,
        field_down: int | None = None,
        anchor_every: int | None = None,
        preset: str = "live",
        still_pin: bool = True,
        still_support: float = 0.3,
        bg_hold: bool = True,
        bg_steps: int = 1,
        bg_tol: float = 1.5,
        bg_depart: float = 2.0,
        bg_share: float = 0.3,
        **unknown,
    ) -> None:
        if unknown:
            raise BackendOptionError(f"classical: unknown option(s) {', '.join(sorted(unknown))}")
        window, bins, self.auto_bins = _check_values(dict(
            bins=bins, window=window, dis_preset=dis_preset, max_proc_width=max_proc_width,
            window_max_events=window_max_events, window_min_events=window_min_events,
            sparse_fill=sparse_fill, max_baseline=max_baseline, sparse_blur=sparse_blur,
            sparse_fill_sigma=sparse_fill_sigma, sparse_fill_power=sparse_fill_power,
            anchor_steps=anchor_steps,
            anchor_tol=anchor_tol, anchor_every=anchor_every, fill_down=fill_down,
            fill_sigma=fill_sigma, fill_level=fill_level, field_down=field_down, preset=preset,
            still_support=still_support,
            fill_floor=fill_floor, still_share=still_share, still_sigma=still_sigma,
            substeps=substeps, substep_px=substep_px, baseline_px=baseline_px,
            prior_px=prior_px, bg_steps=bg_steps, bg_tol=bg_tol, bg_depart=bg_depart,
            bg_share=bg_share))
        self.preset = preset
        refine_iters = SETTINGS[preset]["refine_iters"] if refine_iters is None else refine_iters
        anchor_every = SETTINGS[preset]["anchor_every"] if anchor_every is None else anchor_every
        substeps = SETTINGS[preset]["substeps"] if substeps is None else substeps
        super().__init__(
            queries=queries,
            max_queries=max_queries,
            seeding=seeding,
            min_confidence=min_confidence,
            patience=patience,
        )
        self.bins = bins
        self.blur_sigma = float(blur_sigma)
        self.max_proc_width = int(max_proc_width)
        self.dis_preset = dis_preset
        self.refine_iters = int(refine_iters)
        self.fb_check = bool(fb_check)
        self.fb_scale = float(fb_scale)
        self.fb_thresh = float(fb_thresh)
        self.fb_sigma = float(fb_sigma)
        self.ref_interval_ns = None if ref_interval_s is None else int(float(ref_interval_s) * 1e9)
        self.window = window
        self.window_max_events = None if window_max_events is None else int(window_max_events)
        self.window_min_events = int(window_min_events)
        self.time_correction = bool(time_correction)
        self.sparse_fill = float(sparse_fill)
        self.sparse_blur = float(sparse_blur)
        self.sparse_fill_sigma = float(sparse_fill_sigma)
        self.sparse_fill_power = float(sparse_fill_power)
        self.sparse_kf_fill = bool(sparse_kf_fill)
        self.max_baseline = int(max_baseline)
        self.anchor_steps = int(anchor_steps)
        self.anchor_every = int(anchor_every)
        self.anchor_tol = float(anchor_tol)
        self.flow_prior = bool(flow_prior)
        self.prior_px = float(prior_px)
        self.fill_down = int(fill_down)
        self.fill_sigma = float(fill_sigma)
        self.fill_level = float(fill_level)
        self.still_pin = bool(still_pin)
        self.still_support = float(still_support)
        self.bg_hold = bool(bg_hold)
        self.bg_steps = int(bg_steps)
        self.bg_tol = float(bg_tol)
        self.bg_depart = float(bg_depart)
        self.bg_share = float(bg_share)
        self.fill_floor = float(fill_floor)
        self.substeps = int(substeps)
        self.still_share = float(still_share)
        self.still_sigma = float(still_sigma)
        self.substep_px = float(substep_px)
        self.baseline_px = float(baseline_px)
        finest = cv2.DISOpticalFlow_create(_PRESETS[dis_preset]).getFinestScale()
        # None: the DIS preset's own flow resolution (4 for ultrafast / fast, 2 for medium)
        self.field_down = min(4, 2 ** finest) if field_down is None else int(field_down)
        self._finest = finest - {1: 0, 2: 1, 4: 2}[self.field_down]
        self.last_bins = self.bins
        self._dis = None
        self._dis_b = None
        self._prev = None

    # ------------------------------------------------------------------ lifecycle
    def reset(self, width: int, height: int) -> None:
        super().reset(width, height)
        pw = min(self.max_proc_width, self.width)
        ph = max(8, int(round(self.height * pw / self.width)))
        self.proc_size = (pw, ph)
        d = self.field_down
        # the flow field's resolution: DIS's finest scale at the processing resolution, where
        # DIS itself works (it upsamples its result bilinearly from there)
        fw, fh = (pw, ph) if d == 1 else (max(8, pw // d), max(8, ph // d))
        self.field_size = (fw, fh)
        self._sx = self.width / fw
        self._sy = self.height / fh
        self._scale = np.array([self._sx, self._sy], np.float32)
        self._proc_scale = np.array([pw / self.width, ph / self.height], np.float32)
        self._dis = self._make_dis(self.dis_preset)
        self._dis_b = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        if d == 1:
            self.fb_size = (max(8, int(round(pw * self.fb_scale))),
                            max(8, int(round(ph * self.fb_scale))))
        else:  # on the field images, at the same effective resolution as with d = 1
            # (ULTRAFAST's finest scale 2 at fb_scale of the processing resolution)
            self.fb_size = (fw, fh)
            lv = 2 + int(round(np.log2(1.0 / self.fb_scale))) - int(round(np.log2(d)))
            self._dis_b.setFinestScale(max(0, lv))
        # the backward DIS started from an initial flow (the negated forward flow after a fast
        # prior or sub-steps): its own instance, as self._dis_p
        self._dis_bp = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        self._dis_bp.setFinestScale(self._dis_b.getFinestScale())
        self._prior_used = False  # this step's forward DIS started from a fast prior
        self._carried = None  # (flow, alpha, _carry_forward's result) of the last call
        self._prev = None
        # the last step's 99th percentile of |flow - its median| (processing px): substeps
        self._fast = 0.0
        # the last step's speed (processing px per output): the larger of the bulk's (median
        # flow) and the fastest part's lead over it (99th percentile); 0 = unknown
        self._speed = 0.0
        self._m_slow = 1  # the baseline (output periods) the speed asked for last step
        # the last images of whole output periods: (output time, periods, field image, mean
        # event time, processing-resolution image), for the long baselines of _period_window
        self._hist = collections.deque(maxlen=self.max_baseline + 1)
        self._win_periods = 0  # periods of this step's image (0: not kept)
        self._sparse = False  # this step's images are a sparse stream's (sparse_blur)
        # the last flow's bulk speed (|median|) and its fastest part's lead over it (99th
        # percentile of |flow - median|), processing px per output (_speed_of)
        self._bulk = self._lead = 0.0
        self._fb_small = None  # (image, downscaled to fb_size) for the next step's check
        self._t_prev = None
        self._c_prev = None  # event-time centroid of the previous image (ns)
        self._kf = None  # the keyframe tracks are re-anchored against (see _anchor)
        self._dis_kf = self._make_dis(self.dis_preset)
        # DIS started from an initial flow (_direct_flow): its own instance, as OpenCV's DIS
        # keeps an initial flow it was given for later calls without one
        self._dis_p = self._make_dis(self.dis_preset)
        self._flow_ref_p = None
        self.t_ref_ns = None
        self._planes = PlaneMaker(self.width, self.height)
        gx, gy = np.meshgrid(np.arange(fw, dtype=np.float32), np.arange(fh, dtype=np.float32))
        self._grid = np.dstack([gx, gy])  # (fh, fw, 2) pixel coordinates, for _shift_field
        self._last_raw = None  # (DIS flow, its images' mean event times) of the last step
        self._last_pair = None  # (image, image, flow after the fill): _fast_prior
        self._prev_p = None  # the previous processing-resolution image (_still_tracks)
        self._pin = None  # (ids, still steps, pinned steps, moved) of the tracks (_still_tracks)
        self._prev_ii = None  # (image, integral image of its events) (_still_tracks)
        # (ids, outputs each agreed with the background, held, moved on its own) (bg_hold)
        self._bg = None

    def _make_dis(self, preset: str):
        """A DIS instance of ``preset`` with ``refine_iters`` and the finest scale that gives
        its flow at the field resolution."""
        dis = cv2.DISOpticalFlow_create(_PRESETS[preset])
        dis.setVariationalRefinementIterations(self.refine_iters)
        if self.field_down != 1:
            dis.setFinestScale(self._finest)
        return dis

    def _field(self, img: np.ndarray) -> np.ndarray:
        """The processing-resolution image at the field resolution (area average)."""
        if self.field_down == 1:
            return img
        return cv2.resize(img, self.field_size, interpolation=cv2.INTER_AREA)

    def reset_reference(self) -> None:
        """Make the next output the new reference time of ``flow_ref``."""
        self._flow_ref_p = None
        self.t_ref_ns = None

    # ------------------------------------------------------------------ helpers
    def _fill_flat(self, flow_p: np.ndarray, img: np.ndarray) -> np.ndarray:
        """Where the earlier image has no events DIS has nothing to match and returns patches
        of whatever its coarse levels left there (the patchy background): blend the flow
        there with its event-weighted average over the neighbourhood (normalised
        convolution at 1/``fill_down`` resolution, Gaussian ``fill_sigma`` coarse pixels),
        keeping DIS's own flow where the image is at least ``fill_level`` of full scale. For a
        sparse stream's pair (``self._sparse``) the weights are (img / 255) **
        ``sparse_fill_power`` and the Gaussian ``sparse_fill_sigma``."""
        ph, pw = img.shape
        # 1/fill_down of the processing resolution (img is at the field resolution)
        size = (max(4, self.proc_size[0] // self.fill_down),
                max(4, self.proc_size[1] // self.fill_down))
        wt = img.astype(np.float32)
        sigma, conf, floor = self.fill_sigma, wt, np.float32(1e-3)
        if self._sparse and self.sparse_fill_power > 1:
            # a sparse stream's weak, speckled parts match to short flows: weight the strong
            # edges more (confidence (img / 255) ** sparse_fill_power), over a wider reach
            conf = np.power(wt * np.float32(1.0 / 255.0), np.float32(self.sparse_fill_power))
            floor = np.float32(1e-9)
        if self._sparse and self.sparse_fill_sigma > 0:
            sigma = self.sparse_fill_sigma
        ws = cv2.GaussianBlur(cv2.resize(conf, size, interpolation=cv2.INTER_AREA), (0, 0),
                              sigma)
        fs = cv2.resize(flow_p * conf[..., None], size, interpolation=cv2.INTER_AREA)
        fs = cv2.GaussianBlur(fs, (0, 0), sigma)
        fs /= np.maximum(ws, floor)[..., None]
        smooth = cv2.resize(fs, (pw, ph), interpolation=cv2.INTER_LINEAR)
        lam = np.minimum(wt, np.float32(255.0 * self.fill_level))
        lam *= np.float32(1.0 / (255.0 * self.fill_level))
        flow_p -= smooth  # flow_p is DIS's fresh output (not kept elsewhere): in place
        flow_p *= lam[..., None]
        flow_p += smooth
        ramp = self._still_ramp(img, ws if conf is wt and sigma == self.fill_sigma else None)
        if ramp is not None:
            flow_p *= ramp[..., None]
        return flow_p

    def _sparse_pair(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Field images ``a``, ``b`` (made with ``blur_sigma``) blurred to ``sparse_blur``
        processing px, for a sparse stream's flow (as they are where ``sparse_blur`` is not
        above ``blur_sigma``)."""
        if self.sparse_blur <= self.blur_sigma:
            return a, b
        sig = np.sqrt(self.sparse_blur ** 2 - self.blur_sigma ** 2) / self.field_down
        return cv2.GaussianBlur(a, (0, 0), sig), cv2.GaussianBlur(b, (0, 0), sig)

    def _warp_error(self, a: np.ndarray, b: np.ndarray, flow: np.ndarray) -> np.ndarray:
        """|b(x + flow(x)) - a(x)| per field pixel (in the images' dtype)."""
        warped = cv2.remap(b, self._grid + flow, None, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        return cv2.absdiff(warped, a)

    def _residual(self, a: np.ndarray, b: np.ndarray, flow: np.ndarray) -> np.ndarray:
        """How badly ``flow`` maps image ``a`` onto ``b``: :meth:`_warp_error` averaged
        over 5x5 field pixels."""
        return cv2.blur(self._warp_error(a, b, flow).astype(np.float32), (5, 5))

    def _still_ramp(self, img: np.ndarray, ws: np.ndarray | None = None) -> np.ndarray | None:
        """A still camera: most of the view has no events (its neighbourhood's event weight,
        ``ws``: ``img`` at 1/``fill_down`` blurred by ``fill_sigma``, below ``fill_floor``), so
        an event-free pixel shows a still background, even next to a moving object; DIS's
        coarse levels spread the objects' flow over the flat image and the few isolated (noise)
        events there carry it too. Returns the factor (at ``img``'s size) that fades a flow to
        zero where a narrower neighbourhood (``still_sigma`` coarse pixels) has no events, or
        None (not a still view, or ``fill_floor`` 0). With a moving camera an event-free pixel
        is untextured: its neighbours' flow (the fill) is the better guess, and nothing
        changes."""
        if self.fill_floor <= 0 or not self.fill_down:
            return None
        ph, pw = img.shape
        size = (max(4, self.proc_size[0] // self.fill_down),
                max(4, self.proc_size[1] // self.fill_down))
        small = cv2.resize(img.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        if ws is None:
            ws = cv2.GaussianBlur(small, (0, 0), self.fill_sigma)
        floor = np.float32(self.fill_floor)
        if float(np.mean(ws < floor)) <= self.still_share:
            return None
        ws = cv2.GaussianBlur(small, (0, 0), self.still_sigma)
        ramp = np.clip((ws - floor * np.float32(0.5)) * (np.float32(2.0) / floor), 0.0, 1.0)
        return cv2.resize(ramp, (pw, ph), interpolation=cv2.INTER_LINEAR)

    def _flow_prior(self, c0: float | None, c1: float | None) -> np.ndarray | None:
        """The initial flow of DIS for images at mean event times ``c0 -> c1``: the previous
        step's displacement field carried along itself to the positions at ``c0`` and scaled
        to the span ``c1 - c0`` (motion keeps its velocity between outputs), or None."""
        if self._last_raw is None or c0 is None or c1 is None or c1 <= c0:
            return None
        f, a0, a1 = self._last_raw
        s0 = a1 - a0
        alpha = (c0 - a0) / s0
        if not 0.0 <= alpha <= 2.0:
            return None
        f = self._shift_field(f, alpha) if alpha else f
        return f * np.float32((c1 - c0) / s0)

    def _fast_prior(self, a: np.ndarray, b: np.ndarray, c0: float | None,
                    c1: float | None) -> np.ndarray | None:
        """The initial flow of DIS for fast motion (``prior_px``), or None (start from zero).

        DIS finds a displacement from zero only up to a few pixels of its coarsest level
        (40x30 at 640x480): at 50 px per output the sweep's ego1500 got gain 0.56, most of its
        flow aliased to a neighbouring texture cell. When the last output moved by at least
        ``prior_px`` processing px (:meth:`_speed_of`), DIS starts from the last output's
        flow carried forward (:meth:`_carry_forward`) and scaled to the span ``c1 - c0`` of
        the images' mean event times (motion keeps its velocity over one output); before the
        first flow of a stream (speed unknown) from the global translation that phase
        correlation finds between ``a`` and ``b``, when that is at least ``prior_px``."""
        if self.prior_px <= 0 or c0 is None or c1 is None or c1 <= c0:
            return None
        if self._speed == 0.0 and self._last_raw is None:
            # the stream's first flow (or the first after a still view): a global translation
            win = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F)
            (dx, dy), _ = cv2.phaseCorrelate(a.astype(np.float32), b.astype(np.float32), win)
            if np.hypot(dx, dy) * self.field_down < self.prior_px:
                return None
            init = np.empty((a.shape[0], a.shape[1], 2), np.float32)
            init[..., 0], init[..., 1] = dx, dy
            return init
        if self._speed < self.prior_px or self._last_raw is None:
            return None
        last = self._last_pair  # the last flow must map its images well (no self-locking)
        if last is None or self._fit(*last) > _PRIOR_FIT:
            return None
        f, a0, a1 = self._last_raw
        alpha = (c0 - a0) / (a1 - a0)
        if not 0.0 <= alpha <= 2.0:
            return None
        f = self._carry_forward(f, alpha) if alpha else f
        return f * np.float32((c1 - c0) / (a1 - a0))

    def _carry_forward(self, flow_p: np.ndarray, alpha: float) -> np.ndarray:
        """``flow_p`` moved along itself by ``alpha`` of its displacement, as a forward splat:
        each field pixel's flow lands on the nearest pixel of ``x + alpha flow_p(x)``, the
        fastest one where several land, :meth:`_shift_field` elsewhere. Unlike the fixed
        point of :meth:`_shift_field`, this carries a small object moving by more than its
        size to where it went (the sweep's objects1500: gain 0.939 -> 0.959 as the prior)."""
        memo = self._carried
        if memo is not None and memo[0] is flow_p and memo[1] == alpha:
            return memo[2]  # the backward DIS's start of the last step is the next prior
        fh, fw = flow_p.shape[:2]
        n = fh * fw
        tgt = self._grid + np.float32(alpha) * flow_p
        tx = np.rint(tgt[..., 0]).astype(np.int64).ravel()
        ty = np.rint(tgt[..., 1]).astype(np.int64).ravel()
        src = np.flatnonzero((tx >= 0) & (tx < fw) & (ty >= 0) & (ty < fh))
        flat = flow_p.reshape(-1, 2)
        # one sort of (target, speed in 1/16 px, source) keys: the fastest source of each
        # target comes last in its run
        bits = max(1, int(n - 1).bit_length())
        speed = np.minimum(np.hypot(flat[src, 0], flat[src, 1]) * 16.0, 65535.0)
        key = np.sort(((ty[src] * fw + tx[src]) << (16 + bits))
                      | (speed.astype(np.int64) << bits) | src)
        dst = key >> (16 + bits)
        last = np.append(dst[1:] != dst[:-1], True)
        out = self._shift_field(flow_p, alpha).reshape(-1, 2)
        out[dst[last]] = flat[key[last] & ((1 << bits) - 1)]
        out = out.reshape(fh, fw, 2)
        self._carried = (flow_p, alpha, out)
        return out

    def _direct_flow(self, a: np.ndarray, b: np.ndarray, c0: float | None,
                     c1: float | None) -> np.ndarray:
        """DIS flow ``a -> b`` over the whole output period (images at mean event times
        ``c0 -> c1``), started from :meth:`_flow_prior` (``flow_prior``) or
        :meth:`_fast_prior`, with the flat-region fill."""
        init = self._flow_prior(c0, c1) if self.flow_prior else self._fast_prior(a, b, c0, c1)
        self._prior_used = init is not None and not self.flow_prior
        if init is None:
            flow = self._dis.calc(a, b, None)
        else:  # an instance of its own: DIS reuses a given initial flow in later calls
            flow = self._dis_p.calc(a, b, init)
            if not self.flow_prior and self._fit(a, b, flow) > _PRIOR_FIT:
                # the images do not bear it out (a wrong prior would perpetuate itself)
                flow = self._dis.calc(a, b, None)
                self._prior_used = False
        if self.fill_down:
            flow = self._fill_flat(flow, a)
        self._last_pair = (a, b, flow)  # the flow as returned (the fill works in place)
        return flow

    def _fit(self, a: np.ndarray, b: np.ndarray, flow: np.ndarray) -> float:
        """How well ``flow`` maps image ``a`` onto ``b``: mean |b(x + flow(x)) - a(x)| over
        mean |b(x) - a(x)| (below 1: better than no motion)."""
        still = float(cv2.absdiff(a, b).mean())
        return float(self._warp_error(a, b, flow).mean()) / max(still, 1e-6)

    def _shift_field(self, flow_p: np.ndarray, alpha: float) -> np.ndarray:
        """The displacement field ``flow_p`` (indexed by positions x at the earlier image's
        time) indexed by the positions ``x + alpha flow_p(x)`` instead: ``F(y) = flow_p(x)``,
        found by two fixed-point steps ``x = y - alpha F(y)`` (exact where the flow is
        smooth; at a motion boundary the moving side's flow is carried with it)."""
        f = flow_p
        for _ in range(2):
            f = cv2.remap(flow_p, self._grid - np.float32(alpha) * f, None, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        return f

    def _upsample(self, flow_p: np.ndarray) -> np.ndarray:
        if self.field_size == (self.width, self.height):
            return flow_p  # fresh arrays every step (DIS output / accumulate_flow result): no copy
        # scale at the processing resolution (4x fewer values than after the resize)
        return cv2.resize(flow_p * self._scale, (self.width, self.height),
                          interpolation=cv2.INTER_LINEAR)

    # ------------------------------------------------------------------ building blocks
    # the parts of a fixed-count step (window="bins", fixed bins: no time correction), for a
    # caller that steps one sequence of images in both directions (vfi.flow)
    def bins_image(self, events: np.ndarray, stack_spec) -> np.ndarray:
        """The uint8 image :meth:`step` makes of ``events`` with ``stack=None`` and
        ``stack_spec=(n, bins, mode)`` (window "bins", fixed bins only), at the field
        resolution (``field_down``) that :meth:`image_flow` takes."""
        self._require_reset()
        if self.window != "bins" or self.auto_bins:
            raise BackendOptionError("classical.bins_image: needs window='bins' and fixed bins")
        n, nbins, mode = int(stack_spec[0]), int(stack_spec[1]), str(stack_spec[2])
        return self._field(self._planes.image(events, n, nbins, mode, self.bins, self.proc_size,
                                              self.blur_sigma))

    def image_flow(self, prev_img: np.ndarray, img: np.ndarray) -> np.ndarray:
        """The DIS flow (field pixels) from ``prev_img`` to ``img``, as :meth:`step`
        computes it in window "bins" (the flat-region fill included when ``fill_down``)."""
        self._require_reset()
        flow_p = self._dis.calc(prev_img, img, None)
        return self._fill_flat(flow_p, prev_img) if self.fill_down else flow_p

    def upsample(self, flow_p: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """A field-resolution flow at the sensor resolution, in sensor pixels (written
        into ``out``, an (H, W, 2) float32 array, when given)."""
        self._require_reset()
        if out is None:
            return self._upsample(flow_p)
        if self.field_size == (self.width, self.height):
            out[...] = flow_p
            return out
        return cv2.resize(flow_p * self._scale, (self.width, self.height), dst=out,
                          interpolation=cv2.INTER_LINEAR)

    # ------------------------------------------------------------------ step
    # step(None, t, events=..., stack_spec=(n, bins, mode)) builds the same image from the events
    # without the full stack (TrackingPipeline uses it: a 10-channel stack of N events is most of
    # the cost of a step, and only two of its channels are used)
    events_only = True

    def step(self, stack: np.ndarray | None, t_ns: int, events=None,
             stack_spec=None) -> MotionOutput:
        """``stack`` (H, W, B); or ``stack=None`` with ``events`` (the stack's events) and
        ``stack_spec=(n, bins, mode)``: the image is made from the events, equal to the stack's."""
        self._require_reset()
        t_ns = int(t_ns)
        if self._t_prev is not None and t_ns < self._t_prev:
            raise MotionInputError(f"classical: step time {t_ns} ns is before the previous output "
                                   f"{self._t_prev} ns")
        if stack is None:
            if events is None or stack_spec is None:
                raise MotionInputError("classical.step: without a stack, events and "
                                       "stack_spec=(n, bins, mode) are needed")
            n_stack, nbins, mode = int(stack_spec[0]), int(stack_spec[1]), str(stack_spec[2])
            if events.shape[0] == 0:
                raise MotionInputError("classical.step: no events to build the image from")
        else:
            stack = check_stack(stack, self.width, self.height, where="classical.step")
            nbins = stack.shape[2]
        timer = Timer()
        centroid = None
        self._sparse = False  # this step's images are a sparse stream's (sparse_blur)
        mids = []  # the images inside the output period (substeps)
        ref = None  # (image, centroid) of the earlier window of a long baseline (sparse streams)
        with timer("image"):
            if self.window == "period" and events is not None and len(events):
                n_cap = n_stack if stack is None else int(len(events))
                recent, older, ref = self._period_window(events, n_cap, t_ns)
                subs = (self._substep_windows(events, n_cap, t_ns)
                        if older is None and ref is None else [])
                if subs:
                    recent = subs[-1]
                    self._win_periods = 0  # not an image of whole periods: not kept
                centroid = t_ns + float(np.mean(recent["t"] - np.int64(t_ns)))
                self.last_bins = ()
                m_ = mode if stack is None else "sum"
                # a sparse stream's multi-period windows, while the last flow was one motion
                # (no part led its bulk by more than _SPARSE_LEAD x the bulk's speed): the
                # blur and the wide fill of sparse_blur / sparse_fill_* assume a smooth field;
                # an object's flow would be spread over the background (bags/sample: its
                # background's EPE 1.1 -> 1.9 px at its sparse outputs)
                self._sparse = (self._win_periods > 1 and self._bulk > 0
                                and self._lead <= _SPARSE_LEAD * self._bulk)
                img = self._planes.image(recent, len(recent), 1, m_, (0,), self.proc_size,
                                         self.blur_sigma)
                if older is not None:
                    ref_p = self._planes.image(older, len(older), 1, m_, (0,), self.proc_size,
                                               self.blur_sigma)
                    ref = (self._field(ref_p), t_ns + float(np.mean(older["t"] - np.int64(t_ns))),
                           ref_p)
                mids = [self._field(self._planes.image(w, len(w), 1, m_, (0,), self.proc_size,
                                                       self.blur_sigma)) for w in subs[:-1]]
            else:
                bins = self.bins
                if self.auto_bins and events is not None and self._t_prev is not None:
                    bins = self._auto_bins(events, nbins, t_ns - self._t_prev)
                self.last_bins = bins
                if stack is None:
                    img = self._planes.image(events, n_stack, nbins, mode, bins, self.proc_size,
                                             self.blur_sigma)
                else:
                    img = stack_to_image(stack, bins, self.proc_size, self.blur_sigma)
            seed_img = img  # corners are seeded on the processing-resolution image
            img = self._field(img)
            prev_p = self._prev_p  # the earlier image at the processing resolution
            if ref is not None:
                prev_p = ref[2]
                ref = (ref[0], ref[1])
        pw, ph = self.field_size
        first = self._prev is None
        prev_img, c_prev = (self._prev, self._c_prev) if ref is None else ref
        with timer("flow"):
            if first:
                flow_p = np.zeros((ph, pw, 2), np.float32)
            else:
                if mids:
                    # fast motion in a dense stream: the flow over shorter sub-periods, each a
                    # few pixels, composed (DIS loses fast, small objects over a whole period)
                    chain = [prev_img] + mids + [img]
                    self._last_pair = None  # (_fast_prior: no prior after a composed flow)
                    self._prior_used = False
                    flow_p = None
                    for a, b in zip(chain[:-1], chain[1:]):
                        f = self._dis.calc(a, b, None)
                        if self.fill_down:
                            f = self._fill_flat(f, a)
                        flow_p = f if flow_p is None else accumulate_flow(flow_p, f)
                    # composing carries an object's flow onto the background it occludes at
                    # the sub-step times: per pixel, keep the direct flow unless the
                    # composed one matches the two images better
                    direct = self._dis.calc(prev_img, img, None)
                    if self.fill_down:
                        direct = self._fill_flat(direct, prev_img)
                    better = self._residual(prev_img, img, flow_p) < self._residual(
                        prev_img, img, direct)
                    flow_p = np.where(better[..., None], flow_p, direct)
                elif self._sparse:
                    # a sparse stream's thin, speckled edges: DIS matched them short (the
                    # sweep's ego80_sparse, gain 0.964); both images blurred to sparse_blur
                    # processing px for the flow only (the kept images stay as they are)
                    flow_p = self._direct_flow(*self._sparse_pair(prev_img, img), c_prev,
                                               centroid)
                else:
                    flow_p = self._direct_flow(prev_img, img, c_prev, centroid)
            if self.substeps > 1:  # how much faster than the bulk (camera) the fastest move
                dev = np.abs(flow_p - np.median(flow_p.reshape(-1, 2), axis=0)).max(axis=2)
                self._fast = float(np.percentile(dev, 99)) * self.field_down
        # the images describe the mean times of their events, not the output times: rescale
        # the displacement to the output interval (unbiased whatever the event rate; with a
        # long baseline, from several output intervals to one)
        gain = 1.0
        if not first and centroid is not None and c_prev is not None and (
                self.time_correction or ref is not None):
            span = centroid - c_prev
            if span > 0:
                gain = (t_ns - self._t_prev) / span
                gain = gain if 0.1 <= gain <= 4.0 else 1.0
        self.last_time_gain = gain
        # ... and DIS indexes the displacement by the positions at the earlier image's mean
        # event time (half a period before the previous output with per-period windows): move
        # the field to the positions at the previous output, where the flow is wanted (and
        # tracks are); at 600 px/s and 30 Hz the object boundaries were 10 px off
        alpha = 0.0
        if not first and centroid is not None and c_prev is not None and centroid > c_prev and (
                self.time_correction or ref is not None):
            alpha = (self._t_prev - c_prev) / (centroid - c_prev)
            alpha = alpha if 0.0 < alpha <= 2.0 else 0.0
        self.last_time_shift = alpha
        if (self.flow_prior or self.prior_px > 0) and not first and centroid is not None \
                and c_prev is not None and centroid > c_prev:
            self._last_raw = (flow_p, c_prev, centroid)
        else:
            self._last_raw = None
        fb_flow = flow_p
        flow_s = self._shift_field(flow_p, alpha) if alpha else flow_p
        flow_p = flow_s * np.float32(gain) if gain != 1.0 else flow_s
        if (self.baseline_px > 0 or self.prior_px > 0) and not first:
            self._speed = self._speed_of(flow_p)
        q = self.queries
        n = len(q)
        with timer("tracks"):
            if n and not first:
                xy_p = q.xy * np.array([1.0 / self._sx, 1.0 / self._sy], np.float32)
                d_p = _sample(flow_s, xy_p)  # the step's displacement of the track
                move = d_p * np.float32(gain)
                # a query given after the previous output moves by its share of the step
                late = q.t_query_ns > self._t_prev
                share = np.ones(n, np.float32)
                if late.any():
                    frac = (t_ns - q.t_query_ns[late]) / max(1, t_ns - self._t_prev)
                    share[late] = np.clip(frac, 0.0, 1.0)
                    move[late] *= share[late][:, None]
                quiet = pinned = bg_held = np.zeros(n, bool)
                still_view = ((self.still_pin or self.bg_hold) and prev_p is not None
                              and self._still_ramp(prev_img) is not None)
                if self.still_pin and still_view:
                    move, quiet, pinned = self._still_tracks(q.ids, q.xy, xy_p, move, flow_s,
                                                             prev_p, seed_img)
                elif self.bg_hold and ref is None and not still_view:
                    d_bg, bg_held = self._background_tracks(q.ids, xy_p, d_p, flow_s)
                    bg_held &= ~late  # a query given after the previous output has no history
                    move = np.where(bg_held[:, None], d_bg * np.float32(gain), move)
                new_xy = q.xy + move * np.array([self._sx, self._sy], np.float32)
                if self._kf is not None:  # (timed as part of "tracks")
                    step_flow = fb_flow if ref is None else flow_p  # one output interval
                    new_xy = self._anchor(q.ids, new_xy, move, step_flow, img, t_ns, centroid,
                                          quiet | pinned | bg_held)
                if self.fb_check:
                    fbw, fbh = self.fb_size
                    small = self._fb_small  # (image, its fb_size version) of the last step
                    if self.field_down != 1:
                        a, b = prev_img, img  # at the field resolution already
                    elif small is not None and small[0] is prev_img:
                        a = small[1]  # the previous image was downscaled last step: reuse it
                    else:
                        a = cv2.resize(prev_img, self.fb_size, interpolation=cv2.INTER_AREA)
                    if self.field_down == 1:
                        b = cv2.resize(img, self.fb_size, interpolation=cv2.INTER_AREA)
                        self._fb_small = (img, b)
                    init_b = None
                    if mids and self.field_down != 1:
                        # the forward flow was composed over sub-steps: start the backward DIS
                        # from it (negated, at the current image's positions), or it loses the
                        # fast objects the forward flow followed and flags them occluded
                        init_b = -self._shift_field(fb_flow, 1.0)
                    if init_b is None and self._prior_used and self.field_down != 1:
                        # the forward DIS started from a fast prior: the backward one from its
                        # negation at the current image's positions (from zero it loses the
                        # fast motion and flags the tracks occluded)
                        init_b = -self._carry_forward(fb_flow, 1.0)
                    # an initial flow goes to the instance that is always given one: OpenCV's
                    # DIS starts every later call without one from its last result once it has
                    # been given one (the backward flow of the outputs without sub-steps must
                    # start from zero; _dis_b is never given one)
                    dis_b = self._dis_b if init_b is None else self._dis_bp
                    back = dis_b.calc(b, a, init_b)
                    ramp = self._still_ramp(b)  # as the forward flow: still background, 0
                    if ramp is not None:
                        back *= ramp[..., None]
                    k = np.array([fbw / pw, fbh / ph], np.float32)
                    # forward-backward at the track's position at the earlier image's time
                    bwd = _sample(back, (xy_p + np.float32(1.0 - alpha) * d_p) * k) / k
                    # in processing pixels
                    err = np.linalg.norm(d_p + bwd, axis=1) * np.float32(self.field_down)
                    mag = np.linalg.norm(d_p, axis=1) * np.float32(self.field_down)
                    conf = np.exp(-0.5 * (err / self.fb_sigma) ** 2).astype(np.float32)
                    vis = err < self.fb_thresh + 0.1 * mag
                else:
                    conf = np.ones(n, np.float32)
                    vis = np.ones(n, bool)
                if quiet.any() or pinned.any():  # still camera (_still_tracks)
                    # a pinned track is occluded (reported invisible) but not lost
                    vis = (vis | quiet) & ~pinned
                    conf[quiet] = 1.0
                q.update(new_xy, vis, conf, held=pinned)
            elif n:
                q.update(q.xy, q.visible, q.confidence)
            q.reseed(image=self._seed_image(seed_img) if q.seeding == "corners" else None,
                     t_ns=t_ns)
            if self.anchor_steps and (self._kf is None or self._kf["steps"] >= self.anchor_steps):
                self._set_keyframe(img, t_ns, centroid)
        flow_ref = None
        if self.want_flow_ref:
            with timer("accumulate"):
                if self._flow_ref_p is None or (
                    self.ref_interval_ns is not None
                    and t_ns - self.t_ref_ns >= self.ref_interval_ns
                ):
                    self._flow_ref_p = np.zeros((ph, pw, 2), np.float32)
                    self.t_ref_ns = t_ns
                else:
                    self._flow_ref_p = accumulate_flow(self._flow_ref_p, flow_p)
                flow_ref = self._upsample(self._flow_ref_p)
                if flow_ref is self._flow_ref_p:  # kept for the next step: the caller gets a copy
                    flow_ref = flow_ref.copy()
        else:
            # not wanted (the node): no composition; the reference restarts when it is wanted again
            self._flow_ref_p = None
            self.t_ref_ns = t_ns
        with timer("upsample"):
            flow = self._upsample(flow_p)
        self._prev = img
        self._prev_p = seed_img
        self._t_prev = t_ns
        self._c_prev = centroid
        if self._win_periods:  # kept for a later step's long baseline (_period_window)
            self._hist.append((t_ns, self._win_periods, img, centroid, seed_img))
        return MotionOutput(
            t_ns=t_ns, flow=flow, flow_ref=flow_ref, t_ref_ns=int(self.t_ref_ns),
            tracks=q.trackset(),
            timing=timer.finish(),
        )

    def warmup(self) -> None:
        """Two steps on a tiny synthetic stream: loads the numba kernel and runs DIS once. The
        queries are set aside meanwhile (track ids are never reused: warming up takes none)."""
        from teto_ros.events.types import EVENT_DTYPE
        from teto_ros.motion.queries import QueryManager

        rng = np.random.default_rng(0)
        ev = np.zeros(2_000, EVENT_DTYPE)
        ev["x"], ev["y"] = rng.integers(0, 64, ev.size), rng.integers(0, 48, ev.size)
        ev["polarity"], ev["t"] = rng.integers(0, 2, ev.size), np.arange(ev.size) * 1_000
        real, self.queries = self.queries, QueryManager(max_queries=4)
        try:
            self.reset(64, 48)
            for k in (1, 2):
                self.step(None, int(ev["t"][-1]) + k, events=ev, stack_spec=(2_000, 10, "sum"))
        finally:
            self.queries = real
        self.reset(64, 48)

    def _still_tracks(self, ids: np.ndarray, xy: np.ndarray, xy_p: np.ndarray,
                      move: np.ndarray, field: np.ndarray, prev_p: np.ndarray,
                      cur_p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A still camera (:meth:`_still_ramp`): the background does not move, so a track
        moves only where the events show motion; ``still_pin``.

        - *quiet*: the previous image around the track or the current image around its new
          position has no events (fewer than ``still_support`` of the pixels of an 11 x 11
          processing-pixel box): a point that moves shows events where it was and where it
          is, so this is the flow DIS's coarse levels or a few noise events left; the track
          stays where it is, visible.
        - *pinned*: a track that has never moved by more than 2 px in one output (an object's
          track that stalls is not a background point), has stood still for 2 steps or more
          and whose flow now moves it by more than 1 px into events, while the previous image
          had events around it or where its new content comes from (at ``x - flow``), is
          being covered by something moving (an occluder): it stays where it is and is
          reported occluded until its box has no events in the current image (the occluder
          has passed; at most ``_PIN_MAX`` outputs), then it is visible again where it was.
        - *starts*: events appear around a track that had none while its flow is still below
          1 px and nothing moves by more than 3 px within ``_NEAR`` px of it (nothing came
          from elsewhere: the point itself starts to move, an object at rest): it no longer
          counts as standing still, and it moves with the flow from the next output on.

        Args:
            ids: the tracks (sorted).
            xy: their positions at the previous output (sensor px, (N, 2)).
            xy_p: the same in field px.
            move: their flow displacements this step (field px, (N, 2)).
            field: the step's flow (field px, (fh, fw, 2)) they were sampled from.
            prev_p: the earlier image of the flow at the processing resolution (the previous
                output's, or a sparse stream's older window).
            cur_p: the current image at the processing resolution.

        Returns:
            ``(move, quiet, pinned)``: the displacements to apply (zero for a quiet or pinned
            track and for one just released), the quiet (and just released) tracks and the
            pinned ones.
        """
        n = int(ids.size)
        still, psteps = np.zeros(n, np.int32), np.zeros(n, np.int32)
        moved = np.zeros(n, bool)
        st = self._pin
        if st is not None:
            pos, m_ = _match(st[0], ids)
            still[m_], psteps[m_], moved[m_] = st[1][pos[m_]], st[2][pos[m_]], st[3][pos[m_]]
        ph, pw = cur_p.shape
        k = np.array([pw / self.field_size[0], ph / self.field_size[1]], np.float32)
        p = xy * self._proc_scale
        m = move * k
        last = self._prev_ii  # (image, its integral) made by the last step, if any
        ii_prev = last[1] if last is not None and last[0] is prev_p else _integral(prev_p)
        ii_cur = _integral(cur_p)
        self._prev_ii = (cur_p, ii_cur)
        th = self.still_support
        was_at = _support(ii_prev, p) >= th  # events where the track was ...
        goes_to = _support(ii_cur, p + m) >= th  # ... where the flow moves it
        covered = _support(ii_cur, p) >= th  # ... and where it was, now
        upstream = _support(ii_prev, p - m) >= th  # ... where its new content was before
        was = psteps > 0
        fresh = ~was & goes_to & (np.linalg.norm(m, axis=1) > 1.0)
        # something moving came over a point that stood still: an occluder
        arrive = fresh & ~moved & (still >= 2) & (was_at | upstream)
        quiet = ~arrive & (~was_at | ~goes_to)
        pinned = (was & covered & (psteps < _PIN_MAX)) | arrive
        released = was & ~pinned
        stop = quiet | pinned | released
        out = np.where(stop[:, None], np.float32(0.0), move).astype(np.float32)
        step_px = np.linalg.norm(out * k, axis=1)
        still = np.where(step_px < 0.5, still + 1, 0).astype(np.int32)
        moved |= step_px > 2.0
        # events appear around a track that had none, and the flow brings nothing from
        # elsewhere (DIS has no motion yet from an image without events there): the point
        # itself starts to move; it no longer counts as standing still
        lit = ~was & ~was_at & covered & (np.linalg.norm(m, axis=1) <= 1.0)
        if lit.any():  # ... unless something moves next to it (an occluder arriving)
            mag = np.linalg.norm(field, axis=2)
            r = max(1, int(round(_NEAR / float(k.max()))))
            near = cv2.dilate(mag, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
            lit &= _sample(near[..., None], xy_p)[:, 0] * float(k.max()) <= 3.0
        still[lit] = 0
        psteps = np.where(pinned, psteps + 1, 0).astype(np.int32)
        self._pin = (ids.copy(), still, psteps, moved)
        return out, quiet | released, pinned

    def _background_tracks(self, ids: np.ndarray, xy_p: np.ndarray, d_img: np.ndarray,
                           field: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A moving camera's background tracks keep the background's motion where the flow at
        them turns away from it: an occluder coming over them (or DIS spreading its flow
        next to it) would carry them away (``bg_hold``).

        The background's motion is an affine map of the positions fitted robustly to the
        step's flow (:func:`_fit_affine`; used when at least ``bg_share`` of the field fits
        it). A track whose displacement agreed with the map (within ``bg_tol`` processing px)
        at each of its last ``bg_steps`` outputs counts as background; when the flow at it
        departs from the map by more than ``bg_depart`` processing px, it moves by the map
        instead (and is not re-anchored at that output: the keyframe flow there is the
        occluder's too), until the flow at it agrees with the map again. A track that has
        departed from the map while not held (it moved on its own: an object's) is never held
        afterwards. Its visibility stays
        the forward-backward check's: a track that the flow had lost to the background may
        be held too, and must not be reported occluded for it (the removed occlusion hold's
        failure, docs/benchmarks.md).

        Args:
            ids: the tracks (sorted).
            xy_p: their positions at the previous output (field px, (N, 2)).
            d_img: the flow's image displacement at them (field px, (N, 2)).
            field: the step's image displacement field (field px) they were sampled from.

        Returns:
            ``(d_img, held)``: the image displacements to apply (field px) and the tracks
            moved by the map.
        """
        n = int(ids.size)
        A, share = _fit_affine(field, tol=tuple(t / self.field_down for t in _BG_FIT_PX),
                               share_tol=self.bg_tol / self.field_down)
        model = np.concatenate([xy_p, np.ones((n, 1), np.float32)], axis=1) @ A.T
        dev = np.linalg.norm(d_img - model, axis=1) * np.float32(self.field_down)
        agree = np.zeros(n, np.int32)
        was = np.zeros(n, bool)
        own = np.zeros(n, bool)
        st = self._bg
        if st is not None:
            pos, found = _match(st[0], ids)
            agree[found], was[found] = st[1][pos[found]], st[2][pos[found]]
            own[found] = st[3][pos[found]]
        # held from a departure above bg_depart until the flow agrees again (below bg_tol)
        held = (share >= self.bg_share) & (agree >= self.bg_steps) & (
            (dev > self.bg_depart) | (was & (dev >= self.bg_tol)))
        # a track that has moved on its own (an object's, even one the flow has since lost to
        # the background) is never held: holding it cost the object tracks
        held &= ~own
        own |= ~held & (dev > self.bg_depart) & (share >= self.bg_share)
        out = np.where(held[:, None], model, d_img).astype(np.float32)
        # agreeing adds to the count, any other step starts it again (a slow object's track
        # must not count as background, docs/benchmarks.md); a held track keeps its count
        agree = np.where(held, agree, np.where(dev < self.bg_tol, agree + 1, 0))
        self._bg = (ids.copy(), np.minimum(agree, 1_000).astype(np.int32), held.copy(), own)
        return out, held

    def _set_keyframe(self, img: np.ndarray, t_ns: int, centroid: float | None) -> None:
        """Make ``img`` the keyframe: every current track is anchored at its position now (a
        pinned track, :meth:`_still_tracks`, not on a keyframe that shows its occluder)."""
        q = self.queries
        order = np.argsort(q.ids, kind="stable")
        ids = q.ids[order].copy()
        ok = np.ones(ids.size, bool)
        st = self._pin
        if st is not None:
            pos, found = _match(st[0], ids)
            ok[found] = st[2][pos[found]] <= 0  # not while pinned (_still_tracks)
        self._kf = {"img": img, "t": t_ns, "c": centroid, "steps": 0,
                    "flow": np.zeros((self.field_size[1], self.field_size[0], 2), np.float32),
                    "ids": ids, "ok": ok,
                    "xy": (q.xy[order] / self._scale).astype(np.float32)}

    def _anchor(self, ids: np.ndarray, new_xy: np.ndarray, move: np.ndarray, step_flow: np.ndarray,
                img: np.ndarray, t_ns: int, centroid: float | None,
                held: np.ndarray | None = None) -> np.ndarray:
        """Re-anchor tracks against the keyframe: positions from the flow keyframe -> now.

        Chaining per-output flow adds every step's error to a track. Here the flow from the
        keyframe (the image of up to ``anchor_steps`` outputs ago) to the current image is
        estimated directly (DIS started from the chained flow, so large displacements are
        fine) and an anchored track moves to its keyframe position plus that flow: the error
        is that of one estimate, not of the sum of the steps. A track whose anchored position
        is more than ``anchor_tol`` (+10 % of its step) from the chained one keeps the chained
        position and is not anchored again until the next keyframe (occlusion, a failed
        match). The keyframe DIS runs at every ``anchor_every``-th step after the keyframe and
        at the last one before the next (by default every 4th: twice per keyframe; the tracks
        in between are chained from their last anchored positions); the other steps only
        compose the chained flow, its initial value. A ``held`` track (:meth:`_still_tracks`:
        quiet or pinned) is not anchored at this step but keeps its anchor. A sparse stream's
        pair of one motion (``self._sparse``, ``sparse_kf_fill``) gets the step flow's blur
        and fill here too.
        Positions in ``new_xy`` are sensor pixels, flows in field pixels."""
        kf = self._kf
        # the first step after the keyframe composes with its zero flow: that is the step flow
        # itself (bilinear samples at whole pixels are exact), so the remap is skipped
        if kf["steps"] == 0:
            init = kf["flow"] + step_flow
        else:
            init = accumulate_flow(kf["flow"], step_flow)
        kf["steps"] += 1
        if kf["steps"] % self.anchor_every and kf["steps"] < self.anchor_steps:
            kf["flow"] = init  # chained only: the keyframe DIS runs every anchor_every-th step
            return new_xy
        a, b = kf["img"], img
        sparse = self._sparse and self.sparse_kf_fill
        if sparse:
            a, b = self._sparse_pair(a, b)
        kf["flow"] = self._dis_kf.calc(a, b, init)
        if sparse and self.fill_down:
            # a sparse stream's keyframe flow is made as its step flow (blurred images, the
            # sparse fill): DIS's raw flow on its flat, speckled parts moved the anchored
            # tracks (full slow20: median error after 2 s 1.7 -> 0.7 px; 0.9 px without
            # re-anchoring)
            kf["flow"] = self._fill_flat(kf["flow"], a)
        scale = 1.0
        if (self.time_correction and centroid is not None and kf["c"] is not None
                and centroid > kf["c"]):
            scale = (t_ns - kf["t"]) / (centroid - kf["c"])
            scale = scale if 0.25 <= scale <= 4.0 else 1.0
        # the keyframe's flow is indexed by positions at its image's mean event time, the
        # anchors are positions at its output time: sample it where the anchor was then
        beta = 0.0
        if scale != 1.0:
            beta = (kf["t"] - kf["c"]) / (centroid - kf["c"])
            beta = beta if 0.0 < beta <= 2.0 else 0.0
        kids = kf["ids"]
        if not kids.size:
            return new_xy
        pos, has = _match(kids, ids)
        has &= kf["ok"][pos]
        if held is not None:
            has &= ~held
        if not has.any():
            return new_xy
        a_xy = kf["xy"][pos[has]]
        f = _sample(kf["flow"], a_xy)
        for _ in range(2 if beta else 0):
            f = _sample(kf["flow"], a_xy - np.float32(beta) * f)
        pred = (a_xy + np.float32(scale) * f) * self._scale
        step = np.linalg.norm(move[has], axis=1) * float(self._scale.max())
        dev = np.linalg.norm(pred - new_xy[has], axis=1)
        good = dev < self.anchor_tol + 0.1 * step
        out = new_xy.copy()
        rows = np.flatnonzero(has)
        out[rows[good]] = pred[good]
        kf["ok"][pos[has][~good]] = False
        return out

    def _period_window(self, events: np.ndarray, n_cap: int, t_ns: int):
        """The events of the image and, for a sparse stream, of the earlier image to compare it
        with: ``(recent, older, ref)``: ``older`` the earlier window's events or ``ref`` its
        (field image, mean event time, processing-resolution image) kept from an earlier step,
        or both None.

        Normally the events since the previous output (one output period: consecutive images
        share no event, so nothing pulls the flow towards zero), at least
        ``window_min_events``, at most ``window_max_events`` (default N/4: dense streams get a
        shorter window, less motion blur). When one period holds fewer events than
        ``sparse_fill`` x the processing pixels (a sparse, noisy image), the image spans the
        last m periods (m <= ``max_baseline``, enough to reach that count) and is compared
        with the m periods before them: a longer baseline with two disjoint windows, whose
        displacement the time correction scales back to one output interval."""
        cap = self.window_max_events
        cap = max(1, int(n_cap) >> 2) if cap is None else cap
        total = int(events.shape[0])
        self._win_periods = 0
        if self._t_prev is None:
            return events[total - max(1, min(cap, total)):], None, None
        t = events["t"]
        count = total - int(np.searchsorted(t, self._t_prev, side="right"))
        fill = self.sparse_fill * self.proc_size[0] * self.proc_size[1]
        # m: periods per window (a sparse stream's images need that many); base: periods
        # between the two windows' ends
        m = int(min(self.max_baseline, np.ceil(fill / max(count, 1)))) if count < fill else 1
        base = m
        if self.baseline_px > 0 and self._speed > 0:
            # slow motion: a baseline of about baseline_px; it grows by one period per output
            # (an object that starts moving is not lost to a long baseline) and drops at once
            want = int(min(self.max_baseline, self.baseline_px / self._speed))
            self._m_slow = max(1, min(want, self._m_slow + 1))
            base = max(m, self._m_slow)
        if self.max_baseline > 1 and base > 1:
            period = t_ns - self._t_prev
            lo = int(np.searchsorted(t, t_ns - m * period, side="right"))
            hi2 = int(np.searchsorted(t, t_ns - base * period, side="right"))
            lo2 = int(np.searchsorted(t, t_ns - (base + m) * period, side="right"))
            lo = max(lo, total - cap)
            if m == 1:  # a dense stream's window: at least window_min_events
                lo = max(0, min(lo, total - self.window_min_events))
            recent = events[lo:]
            if len(recent):
                self._win_periods = m
                # the image of the window ending base periods ago, if an earlier step made it
                # (at any event rate; the events read need not reach back that far)
                for t_o, k, im, c, im_p in reversed(self._hist):
                    if k == m and abs(t_o - (t_ns - base * period)) <= period // 4:
                        return recent, None, (im, c, im_p)
            older = events[max(lo2, hi2 - cap):hi2]
            # an empty recent window (no event in the last m periods) has no mean time: the
            # newest events below, as for a dense stream
            if len(recent) and len(older) >= max(1, len(recent) // 2):
                return recent, older, None
        count = min(max(count, self.window_min_events), cap, total)
        self._win_periods = 1
        return events[total - max(count, 1):], None, None

    def _speed_of(self, flow_p: np.ndarray) -> float:
        """The speed a baseline must suit (processing px per output): the larger of the
        bulk's (|median flow|: the camera's) and the fastest part's lead over it (99th
        percentile of |flow - median|: independently moving objects). Both are kept as
        ``_bulk`` and ``_lead`` (processing px) for the next step's sparse gate."""
        f = flow_p[::3, ::3].reshape(-1, 2)  # every 9th field pixel is plenty
        n = f.shape[0]
        med = np.partition(f, n // 2, axis=0)[n // 2]  # (np.median / percentile: 10x slower)
        k = (99 * (n - 1)) // 100
        lead = float(np.partition(np.abs(f - med).max(axis=1), k)[k])
        self._lead = lead * self.field_down
        self._bulk = float(np.hypot(med[0], med[1])) * self.field_down
        return max(self._bulk, self._lead)

    def _substep_windows(self, events: np.ndarray, n_cap: int, t_ns: int) -> list:
        """The events of ``substeps`` evenly spaced sub-periods of the output period (each at
        most the window cap, the newest of its sub-period), when part of the previous step's
        flow was ``substep_px`` processing pixels faster than its bulk (99th percentile of the
        difference to the median flow: fast objects; a fast camera alone is followed well by
        DIS over the whole period, sub-steps cost it accuracy) and the stream is dense enough
        (every sub-period holds ``sparse_fill`` x the processing pixels events); else ``[]``.
        The last one is the step's image: all images of the chain span the same time."""
        k = self.substeps
        if k < 2 or self._t_prev is None or self._fast < self.substep_px:
            return []
        cap = self.window_max_events
        cap = max(1, int(n_cap) >> 2) if cap is None else cap
        period = t_ns - self._t_prev
        ends = [self._t_prev + (period * j) // k for j in range(k)] + [t_ns]
        cuts = np.searchsorted(events["t"], ends, side="right")
        need = max(2 * self.window_min_events,
                   self.sparse_fill * self.proc_size[0] * self.proc_size[1])
        if int(np.min(np.diff(cuts))) < need:
            return []
        return [events[max(int(cuts[j - 1]), int(cuts[j]) - cap):int(cuts[j])]
                for j in range(1, k + 1)]

    def events_needed(self, n: int, nbins: int) -> int:
        """How many of the newest events ``step(None, ..., stack_spec=(n, nbins, mode))`` reads:
        the window cap with ``window="period"`` (N/4 by default); else the largest channel
        (N/2 with bins (-3, -2)), or all n with ``bins="auto"``."""
        if self.window == "period":
            cap = self.window_max_events
            cap = max(1, int(n) >> 2) if cap is None else cap
            # a sparse stream's two disjoint windows need up to twice the cap (an older window
            # cut short has a later mean time than its image shows: slow20 gain 1.22 -> 1.10)
            cap = min(int(n), cap) * (2 if self.max_baseline > 1 else 1)
            if self.substeps > 1:  # the sub-periods' windows reach back to the previous output
                cap = max(cap, int(n))  # (at most a stack: 30 ms at 10 M events/s)
            return max(cap, self.window_min_events)
        valid = [b % nbins for b in self.bins if -nbins <= b < nbins]
        if self.auto_bins or not valid:
            return int(n)
        return int(n) >> (nbins - 1 - max(valid))

    @staticmethod
    def _auto_bins(events, nbins: int, period_ns: int) -> tuple[int, int]:
        """The pair of nested stacks (c-1, c) whose time spans straddle the output period.

        Stack c of the exponential stack holds the newest ``len(events) // 2**(B-1-c)``
        events; its span is ``t_last - t_first`` of those. The measured best image is made
        of the two stacks around one output period of events (docs/motion.md).
        """
        try:
            t = events["t"]
        except (KeyError, ValueError, IndexError, TypeError):
            return (-3, -2)
        n = int(t.shape[0])
        if n < 2 or period_ns <= 0 or nbins < 2:
            return (-3, -2) if nbins >= 3 else (max(-nbins, -2), -1)
        counts = np.maximum(1, n // (2 ** np.arange(nbins - 1, -1, -1)))  # channel c -> events
        spans = int(t[-1]) - t[n - counts].astype(np.int64)
        c = int(np.searchsorted(spans, period_ns))  # first channel spanning >= one period
        c = min(max(c, 1), nbins - 1)
        return (c - 1 - nbins, c - nbins)

    def _seed_image(self, img: np.ndarray) -> np.ndarray:
        if self.proc_size == (self.width, self.height):
            return img
        return cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
