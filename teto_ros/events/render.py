"""Event renderings for display and diagnostics (vectorised, no per-event Python).

- :func:`event_count_image`: events per pixel (uint32 by default; uint16 saturates at 65535).
- :func:`time_surface`: ``exp(-(t_ref - t_last(x)) / tau)`` of the newest event at each
  pixel (events after ``t_ref`` are ignored), float32 in [0, 1]; ``signed=True``
  multiplies by the polarity (+1 ON, -1 OFF) of that newest event, giving [-1, 1].
- :func:`event_frame_rgb`: an rgb8 ``(H, W, 3)`` frame of a time slice, in the manner of
  event_camera_renderer's ``time_slice`` display: every ON event lights the ON colour's
  channels and every OFF event the OFF colour's (combined by per-channel max, so a pixel
  with both shows both), on a black background. Defaults: ON blue (0, 0, 255), OFF red
  (255, 0, 0), both magenta.
"""

from __future__ import annotations

import numpy as np

from teto_ros.events.stack import (
    RepresentationError,
    _check_events,
    _check_geometry,
    latest_per_pixel,
    pixel_index,
)

_COUNT_DTYPES = (np.uint8, np.uint16, np.uint32, np.uint64, np.int32, np.int64)


def event_count_image(
    events: np.ndarray, width: int, height: int, dtype=np.uint32, polarity: int | None = None
) -> np.ndarray:
    """``(H, W)`` event counts; ``polarity=1``/``0`` counts only ON/OFF events.

    Counts above the dtype's maximum saturate (e.g. 65535 for uint16).
    """
    what = "event_count_image"
    width, height = _check_geometry(width, height, what)
    dtype = np.dtype(dtype)
    if dtype.type not in _COUNT_DTYPES:
        raise RepresentationError(f"{what}: dtype must be an integer type, got {dtype}")
    _check_events(events, what)
    if polarity is not None and polarity not in (0, 1):
        raise RepresentationError(f"{what}: polarity must be None, 0 or 1, got {polarity!r}")
    pix = pixel_index(events, width, height, what)
    if polarity is not None:  # filter the indices, not the (slow to copy) structured events
        pix = pix[(events["polarity"] != 0) == bool(polarity)]
    counts = np.bincount(pix, minlength=width * height)
    hi = np.iinfo(dtype).max
    if counts.shape[0] and int(counts.max()) > hi:
        np.minimum(counts, hi, out=counts)
    return counts.astype(dtype).reshape(height, width)


def time_surface(
    events: np.ndarray,
    width: int,
    height: int,
    t_ref_ns: int | None = None,
    tau_ns: float = 30e6,
    signed: bool = False,
) -> np.ndarray:
    """Exponentially decaying time surface ``(H, W)`` float32 at ``t_ref_ns``.

    ``t_ref_ns`` defaults to the newest event time. Pixels without an event (at or before
    ``t_ref_ns``) are 0. ``tau_ns`` > 0 is the decay constant (default 30 ms).
    """
    what = "time_surface"
    width, height = _check_geometry(width, height, what)
    _check_events(events, what)
    tau = float(tau_ns)
    if not tau > 0:
        raise RepresentationError(f"{what}: tau_ns must be > 0, got {tau_ns}")
    out = np.zeros(width * height, dtype=np.float32)
    if events.shape[0] == 0:
        return out.reshape(height, width)
    t = events["t"]
    if t_ref_ns is None:
        t_ref_ns = int(t.max())
    t_ref_ns = int(t_ref_ns)
    pix = pixel_index(events, width, height, what)
    pol = events["polarity"]
    t = np.ascontiguousarray(t)
    sel = t <= t_ref_ns
    if not sel.all():  # filter the fields, not the (slow to copy) structured events
        pix, t, pol = pix[sel], t[sel], pol[sel]
    if t.shape[0] == 0:
        return out.reshape(height, width)
    win = latest_per_pixel(pix, width * height, key=t)
    p = pix[win]
    val = np.exp((t[win] - t_ref_ns).astype(np.float64) / tau).astype(np.float32)
    if signed:
        val[pol[win] == 0] *= -1.0
    out[p] = val
    return out.reshape(height, width)


def _color(c, name: str) -> np.ndarray:
    arr = np.asarray(c)
    if arr.shape != (3,) or arr.min() < 0 or arr.max() > 255:
        raise RepresentationError(f"event_frame_rgb: {name} must be three values in 0..255, got "
                                  f"{c!r}")
    return arr.astype(np.uint8)


def event_frame_rgb(
    events: np.ndarray,
    width: int,
    height: int,
    on_color=(0, 0, 255),
    off_color=(255, 0, 0),
    out: np.ndarray | None = None,
) -> np.ndarray:
    """rgb8 ``(H, W, 3)`` uint8 frame of ``events`` (see the module doc).

    ``out``: optional ``(H, W, 3)`` uint8 array to draw into *without* clearing it (pass a
    background image, or zeros); default a fresh black frame.
    """
    what = "event_frame_rgb"
    width, height = _check_geometry(width, height, what)
    _check_events(events, what)
    on_c, off_c = _color(on_color, "on_color"), _color(off_color, "off_color")
    if out is None:
        out = np.zeros((height, width, 3), dtype=np.uint8)
    elif out.shape != (height, width, 3) or out.dtype != np.uint8 or not out.flags.c_contiguous:
        raise RepresentationError(f"{what}: out must be C-contiguous uint8 of shape "
                                  f"{(height, width, 3)}, got {out.dtype} {out.shape}")
    if events.shape[0] == 0:
        return out
    pix = pixel_index(events, width, height, what)
    flags = np.zeros(width * height, dtype=np.uint8)
    on = events["polarity"] != 0
    flags[pix[on]] |= 1
    flags[pix[~on]] |= 2
    hit = np.flatnonzero(flags)
    f = flags[hit]
    lut = np.zeros((4, 3), dtype=np.uint8)
    lut[1] = on_c
    lut[2] = off_c
    lut[3] = np.maximum(on_c, off_c)
    flat = out.reshape(-1, 3)
    flat[hit] = np.maximum(flat[hit], lut[f])
    return out
