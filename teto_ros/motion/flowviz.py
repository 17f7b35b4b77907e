"""Flow and track renderings: Middlebury/Baker colour wheel and a track overlay.

- :func:`flow_to_rgb` maps a flow field (H, W, 2) to RGB with the colour wheel of Baker
  et al. ("A Database and Evaluation Methodology for Optical Flow", 2011): hue = flow
  direction, saturation = magnitude / ``max_mag`` (white = no motion); magnitudes beyond
  ``max_mag`` are darkened. Written from the published description.
- :func:`draw_tracks` draws a :class:`~teto_ros.motion.base.TrackSet` (filled dots for
  visible tracks, small grey dots for occluded ones) and optional trails from a
  :class:`TrackHistory`.

All drawing is vectorised numpy (no Python loop over pixels or tracks).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping

import numpy as np

from teto_ros.events.lazy_kernels import LazyKernels

__all__ = ["FlowVizError", "color_wheel", "flow_to_rgb", "warm", "track_colors", "TrackHistory",
           "draw_tracks"]


class FlowVizError(ValueError):
    """Bad input to a rendering function."""


def color_wheel() -> np.ndarray:
    """The 55-entry RGB colour wheel (float64 in [0, 1]): red-yellow-green-cyan-blue-magenta."""
    segs = [(15, (1, 0, 0), (1, 1, 0)), (6, (1, 1, 0), (0, 1, 0)), (4, (0, 1, 0), (0, 1, 1)),
            (11, (0, 1, 1), (0, 0, 1)), (13, (0, 0, 1), (1, 0, 1)), (6, (1, 0, 1), (1, 0, 0))]
    parts = []
    for n, a, b in segs:
        f = (np.arange(n) / n)[:, None]
        parts.append((1 - f) * np.array(a, float) + f * np.array(b, float))
    return np.concatenate(parts, axis=0)


_WHEEL = color_wheel()


def _build_flow_rgb():
    from numba import njit

    @njit(cache=True, nogil=True)
    def flow_rgb(u, v, max_mag, wheel, out):
        h, w = u.shape
        ncols = wheel.shape[0]
        if max_mag < 0:  # the largest finite magnitude
            m = np.float32(0.0)
            for i in range(h):
                for j in range(w):
                    a, b = u[i, j], v[i, j]
                    if np.isfinite(a) and np.isfinite(b):
                        mg = np.sqrt(a * a + b * b)
                        if mg > m:
                            m = mg
            max_mag = np.float64(m)
        denom = np.float32(max(max_mag, 1e-9))
        half = np.float32(0.5)
        span = np.float32(ncols - 1)
        pi = np.float32(np.pi)
        for i in range(h):
            for j in range(w):
                a, b = u[i, j], v[i, j]
                if not (np.isfinite(a) and np.isfinite(b)):
                    out[i, j, 0] = 0
                    out[i, j, 1] = 0
                    out[i, j, 2] = 0
                    continue
                r = np.sqrt(a * a + b * b) / denom
                fk = (np.arctan2(-b, -a) / pi + np.float32(1.0)) * half * span
                fl = np.floor(fk)
                k0 = np.int64(fl) % ncols
                k1 = (k0 + 1) % ncols
                wf = fk - fl
                wt = np.float64(wf)
                omw = np.float64(np.float32(1.0) - wf)  # in float32, as numpy's (1 - w)
                rr = np.float64(r)
                for c in range(3):
                    col = omw * wheel[k0, c] + wt * wheel[k1, c]
                    col = 1.0 - rr * (1.0 - col) if r <= 1 else col * 0.75
                    x = np.rint(col * 255.0)
                    out[i, j, c] = 0 if x < 0 else (255 if x > 255 else np.uint8(x))

    return flow_rgb


_KERNEL = LazyKernels(_build_flow_rgb)


def _kernel():
    """The numba colour-wheel kernel (one pass per pixel, faster than the numpy path it mirrors
    operation for operation: docs/benchmarks.md, design measurements), or None without numba."""
    return _KERNEL.load()


def warm() -> None:
    """Compile (first run) or load from numba's cache the colour-wheel kernel now, for the
    array layouts :func:`flow_to_rgb` passes, so that the first live rendering does not
    stall (compile and cache-load times: docs/benchmarks.md, design measurements)."""
    flow_to_rgb(np.zeros((2, 2, 2), np.float32))
    flow_to_rgb(np.zeros((2, 2, 2), np.float32), max_mag=1.0)


def flow_to_rgb(flow, max_mag: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 colour-wheel rendering of ``flow`` (H, W, 2).

    ``max_mag``: magnitude shown fully saturated (None: the largest finite magnitude in
    ``flow``). Non-finite flow is drawn black. Uses the numba kernel when it is available,
    else :func:`_flow_to_rgb_numpy`; the two are tested equal (a pixel may differ by 1 where
    numpy's float32 ``arctan2`` and libm's differ in the last bit).
    """
    f = np.asarray(flow, dtype=np.float32)
    if f.ndim != 3 or f.shape[2] != 2:
        raise FlowVizError(f"flow_to_rgb: expected an (H, W, 2) flow, got shape {f.shape}")
    if max_mag is not None and not (max_mag > 0 and np.isfinite(max_mag)):
        raise FlowVizError(f"flow_to_rgb: max_mag must be a positive number, got {max_mag}")
    k = _kernel()
    if k is None:
        return _flow_to_rgb_numpy(f, max_mag)
    out = np.empty(f.shape[:2] + (3,), np.uint8)
    k(f[..., 0], f[..., 1], -1.0 if max_mag is None else float(max_mag), _WHEEL, out)
    return out


def _flow_to_rgb_numpy(flow, max_mag: float | None = None) -> np.ndarray:
    """The numpy definition of :func:`flow_to_rgb` (its fallback and test reference)."""
    f = np.asarray(flow, dtype=np.float32)
    u = f[..., 0]
    v = f[..., 1]
    bad = ~(np.isfinite(u) & np.isfinite(v))
    u = np.where(bad, 0, u)
    v = np.where(bad, 0, v)
    mag = np.sqrt(u * u + v * v)
    if max_mag is None:
        max_mag = float(mag.max()) if mag.size else 0.0
    elif not (max_mag > 0 and np.isfinite(max_mag)):
        raise FlowVizError(f"flow_to_rgb: max_mag must be a positive number, got {max_mag}")
    rad = mag / max(float(max_mag), 1e-9)
    ncols = _WHEEL.shape[0]
    ang = np.arctan2(-v, -u) / np.pi  # in [-1, 1]
    fk = (ang + 1.0) * 0.5 * (ncols - 1)
    k0 = np.floor(fk).astype(np.int64) % ncols
    k1 = (k0 + 1) % ncols
    w = (fk - np.floor(fk))[..., None]
    col = (1 - w) * _WHEEL[k0] + w * _WHEEL[k1]
    r = rad[..., None]
    inside = r <= 1
    col = np.where(inside, 1 - r * (1 - col), col * 0.75)
    col[bad] = 0
    return np.clip(np.round(col * 255), 0, 255).astype(np.uint8)


def track_colors(ids) -> np.ndarray:
    """A stable bright RGB uint8 colour per track id (N, 3)."""
    ids = np.asarray(ids, dtype=np.uint64).reshape(-1)
    h = (ids * np.uint64(2654435761)) % np.uint64(55)
    return np.round(_WHEEL[h.astype(np.int64)] * 255).astype(np.uint8)


class TrackHistory:
    """The last ``maxlen`` track sets, for trails: ``hist.push(out.tracks)``."""

    def __init__(self, maxlen: int = 20) -> None:
        self.sets: deque = deque(maxlen=max(1, int(maxlen)))

    def push(self, trackset) -> None:
        self.sets.append(trackset.copy())

    def __len__(self) -> int:
        return len(self.sets)

    def segments(self):
        """(starts (M, 2), ends (M, 2), ids (M,)) for consecutive visible positions of each id."""
        starts, ends, seg_ids = [], [], []
        sets = list(self.sets)
        for a, b in zip(sets[:-1], sets[1:]):  # loop over history steps, vectorised over tracks
            if len(a) == 0 or len(b) == 0:
                continue
            order = np.argsort(a.ids)
            pos = np.searchsorted(a.ids[order], b.ids)
            pos = np.clip(pos, 0, len(a) - 1)
            ia = order[pos]
            ok = (a.ids[ia] == b.ids) & a.visible[ia] & b.visible
            starts.append(a.xy[ia[ok]])
            ends.append(b.xy[ok])
            seg_ids.append(b.ids[ok])
        if not starts:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2),
                                                          np.float32), np.zeros(0, np.uint32)
        return np.concatenate(starts), np.concatenate(ends), np.concatenate(seg_ids)


class _Segments:
    def __init__(self, s, e, ids):
        self._seg = (s, e, ids)

    def __len__(self) -> int:
        return 2

    def segments(self):
        return self._seg


def _segments_from_mapping(history: Mapping) -> _Segments:
    """Trails from ``{id: (K, 2) positions, oldest first}`` (the pipeline's history form)."""
    starts, ends, ids = [], [], []
    for tid, pts in history.items():  # loop over tracks' trails (a few hundred), not pixels
        p = np.asarray(pts, np.float32).reshape(-1, 2)
        if p.shape[0] > 1:
            starts.append(p[:-1])
            ends.append(p[1:])
            ids.append(np.full(p.shape[0] - 1, int(tid), np.uint32))
    if not starts:
        z = np.zeros((0, 2), np.float32)
        return _Segments(z, z, np.zeros(0, np.uint32))
    return _Segments(np.concatenate(starts), np.concatenate(ends), np.concatenate(ids))


def _stamp(img: np.ndarray, xy: np.ndarray, colors: np.ndarray, radius: int) -> None:
    """Draw filled disks of ``radius`` at (N, 2) positions with (N, 3) colours, in place."""
    if xy.shape[0] == 0:
        return
    h, w = img.shape[:2]
    r = int(radius)
    oy, ox = np.mgrid[-r : r + 1, -r : r + 1]
    keep = ox * ox + oy * oy <= r * r + r * 0.5
    ox, oy = ox[keep], oy[keep]
    c = np.round(xy).astype(np.int64)
    px = c[:, 0:1] + ox[None, :]
    py = c[:, 1:2] + oy[None, :]
    ok = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    cols = np.broadcast_to(colors[:, None, :], px.shape + (3,))
    img[py[ok], px[ok]] = cols[ok]


def draw_tracks(image_rgb, trackset, history=None, radius: int = 3,
                show_occluded: bool = True) -> np.ndarray:
    """A copy of ``image_rgb`` (H, W, 3) uint8 (or (H, W) grey) with the tracks drawn.

    ``history``: a :class:`TrackHistory`, or a mapping ``{id: (K, 2) recent positions,
    oldest first}``; trails are drawn 1 px wide in each track's colour.
    """
    img = np.asarray(image_rgb)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise FlowVizError(f"draw_tracks: expected an (H, W, 3) image, got shape {img.shape}")
    out = np.ascontiguousarray(img, dtype=np.uint8).copy()
    if isinstance(history, Mapping):
        history = _segments_from_mapping(history)
    if history is not None and len(history) > 1:
        s, e, ids = history.segments()
        if ids.size:
            length = np.linalg.norm(e - s, axis=1)
            steps = int(min(64, max(2, np.ceil(length.max()) + 1)))
            f = np.linspace(0.0, 1.0, steps, dtype=np.float32)
            pts = s[:, None, :] + (e - s)[:, None, :] * f[None, :, None]
            cols = np.repeat(track_colors(ids), steps, axis=0)
            _stamp(out, pts.reshape(-1, 2), cols, 0)
    if len(trackset):
        vis = trackset.visible
        _stamp(out, trackset.xy[vis], track_colors(trackset.ids[vis]), radius)
        if show_occluded and (~vis).any():
            n = int((~vis).sum())
            _stamp(out, trackset.xy[~vis], np.full((n, 3), 128, np.uint8), max(1, radius // 2))
    return out
