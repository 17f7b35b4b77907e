"""Procedural textures for simulated scenes (no downloads, deterministic from a seed).

A texture spec is a small JSON-able dict, e.g. ``{"kind": "mixed", "seed": 3}``; kinds:

- ``"noise"``: multi-scale value noise (smooth, fine detail),
- ``"blobs"``: thresholded low-frequency noise, slightly blurred: sharp-edged blobs,
- ``"checker"``: a rotated checkerboard modulated by noise,
- ``"mixed"`` (default): blobs + noise + a few rectangles and bars (strong edges),
- ``"flat"``: uniform grey 0.5 (no edges),
- ``"edge"``: a vertical step edge, ``lo`` left of the texture centre column ``(w-1)/2``, ``hi``
  right of it (for hand-computed tests).

``"flat"`` and ``"edge"`` (or any spec with ``"grey": true``) are grey: ``lum == rgb[..., 0]``.

:func:`make_texture` returns ``(rgb (h, w, 3) float32 in [0, 1], lum (h, w) float32)`` where
``lum`` is the Rec. 601 luminance of ``rgb``; the simulator fires events on ``log(lum)``.
All array work is vectorised numpy / OpenCV.
"""

from __future__ import annotations

import cv2
import numpy as np

LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)
KINDS = ("noise", "blobs", "checker", "mixed", "flat", "edge")


class TextureError(ValueError):
    """A texture spec that cannot be rendered (unknown kind, bad size or parameter)."""


def _value_noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """One octave of value noise with features about ``cell`` pixels wide, in [0, 1]."""
    cell = max(float(cell), 1.0)
    gh = int(np.ceil(h / cell)) + 3
    gw = int(np.ceil(w / cell)) + 3
    grid = rng.random((gh, gw), dtype=np.float32)
    big = cv2.resize(grid, (int(round(gw * cell)), int(round(gh * cell))),
                     interpolation=cv2.INTER_CUBIC)
    oy = int(rng.integers(0, max(1, big.shape[0] - h)))
    ox = int(rng.integers(0, max(1, big.shape[1] - w)))
    out = big[oy : oy + h, ox : ox + w]
    if out.shape != (h, w):  # tiny sizes: pad by reflection
        out = cv2.copyMakeBorder(out, 0, h - out.shape[0], 0, w - out.shape[1],
                                 cv2.BORDER_REFLECT_101)
    return np.clip(out, 0.0, 1.0)


def _normalise(a: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(a, [1.0, 99.0])
    if hi - lo < 1e-6:
        return np.full_like(a, 0.5)
    return np.clip((a - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)


def _multiscale(rng, h, w, base_cell, octaves=4, persistence=0.55):
    acc = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    cell = float(base_cell)
    for _ in range(octaves):
        acc += amp * _value_noise(rng, h, w, cell)
        total += amp
        amp *= persistence
        cell /= 2.0
    return _normalise(acc / total)


def _blobs(rng, h, w, cell):
    n = _multiscale(rng, h, w, cell, octaves=2, persistence=0.4)
    b = (n > 0.5).astype(np.float32)
    return cv2.GaussianBlur(b, (0, 0), 0.8)


def _checker(rng, h, w, cell):
    ang = float(rng.uniform(0, np.pi))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u = (xx * np.cos(ang) + yy * np.sin(ang)) / cell
    v = (-xx * np.sin(ang) + yy * np.cos(ang)) / cell
    c = ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)
    c = cv2.GaussianBlur(c, (0, 0), 0.7)
    return 0.75 * c + 0.25 * _multiscale(rng, h, w, cell * 2, octaves=3)


def _shapes(rng, h, w, n):
    """A few filled rectangles and bars with random grey levels (hard edges)."""
    img = np.zeros((h, w), np.float32)
    m = np.zeros((h, w), np.float32)
    for _ in range(n):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        sx = rng.uniform(0.03, 0.15) * max(w, h)
        sy = rng.uniform(0.01, 0.12) * max(w, h)
        ang = rng.uniform(-90, 90)
        box = cv2.boxPoints(((float(cx), float(cy)), (float(sx), float(sy)), float(ang)))
        val = float(rng.choice([0.0, 1.0]))
        cv2.fillConvexPoly(img, np.round(box * 16).astype(np.int32), val, lineType=cv2.LINE_AA,
                           shift=4)
        cv2.fillConvexPoly(m, np.round(box * 16).astype(np.int32), 1.0, lineType=cv2.LINE_AA,
                           shift=4)
    return img, m


def make_texture(spec: dict, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Render the texture described by ``spec`` at ``height`` x ``width``.

    Deterministic: the same spec and size give the same arrays.
    """
    if not isinstance(spec, dict):
        raise TextureError(f"texture spec must be a dict, got {type(spec).__name__}")
    kind = spec.get("kind", "mixed")
    if kind not in KINDS:
        raise TextureError(f"texture spec: unknown kind {kind!r} (known: {', '.join(KINDS)})")
    h, w = int(height), int(width)
    if h < 2 or w < 2:
        raise TextureError(f"texture size must be at least 2x2, got {w}x{h}")
    seed = int(spec.get("seed", 0))
    rng = np.random.default_rng(seed)
    cell = float(spec.get("cell", 32.0))
    if cell <= 0:
        raise TextureError(f"texture spec: cell must be > 0, got {cell}")
    lo = float(spec.get("lo", 0.06))
    hi = float(spec.get("hi", 0.94))
    if not (0.0 < lo < hi <= 1.0):
        raise TextureError(f"texture spec: need 0 < lo < hi <= 1, got lo={lo} hi={hi}")

    if kind == "flat":
        g = np.full((h, w), 0.5, np.float32)
    elif kind == "edge":
        g = np.broadcast_to((np.arange(w) > (w - 1) / 2.0).astype(np.float32), (h, w)).copy()
    elif kind == "noise":
        g = _multiscale(rng, h, w, cell)
    elif kind == "blobs":
        g = _blobs(rng, h, w, cell)
    elif kind == "checker":
        g = _checker(rng, h, w, cell)
    else:  # mixed
        g = 0.55 * _blobs(rng, h, w, cell * 1.5) + 0.45 * _multiscale(rng, h, w, cell * 0.75)
        n_shapes = int(spec.get("shapes", max(3, int(h * w / 40000))))
        s, m = _shapes(rng, h, w, n_shapes)
        g = g * (1 - m) + (0.15 * g + 0.85 * s) * m
        g = _normalise(g)
    g = lo + (hi - lo) * g

    # two random colours with clearly different brightness; rgb = dark + g * (bright - dark)
    if kind in ("flat", "edge") or spec.get("grey", False):
        g = g.astype(np.float32)
        return np.ascontiguousarray(np.repeat(g[..., None], 3, axis=2)), np.ascontiguousarray(g)
    else:
        dark = rng.uniform(0.0, 0.35, 3).astype(np.float32)
        bright = rng.uniform(0.65, 1.0, 3).astype(np.float32)
    rgb = dark + g[..., None] * (bright - dark)
    rgb = np.clip(rgb, 0.0, 1.0).astype(np.float32)
    lum = np.clip(rgb @ LUMA, 1e-4, 1.0).astype(np.float32)
    return np.ascontiguousarray(rgb), np.ascontiguousarray(lum)
