"""Forward (softmax) splatting: a numba kernel and the numpy reference it is tested against.

``forward_splat(image, flow, weight)`` moves every source pixel p to ``p + flow(p)`` and
spreads ``weight(p) * image(p)`` over the four nearest target pixels with bilinear weights;
it returns the weighted sums and the summed weights (the caller normalises). With
``weight = exp(Z)`` this is the softmax splatting of Niklaus & Liu (CVPR 2020): where
several source pixels land on one target pixel, the one of highest importance Z dominates.

The numpy path scatters with ``np.bincount`` (four corners x (C + 1) channels of full-image
passes); the kernel does one pass over the pixels. ``TETO_SPLAT_BACKEND=numpy`` forces the
numpy path. Loaded lazily with the decoder kernels' cache-dir rule.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["forward_splat", "forward_splat_numpy", "load", "error"]

_STATE: dict = {"kernels": None, "error": None}


def _build():
    from teto_ros.events.codec_kernels import _ensure_cache_dir

    _ensure_cache_dir()
    from numba import njit

    @njit(cache=True, nogil=True)
    def splat(img, flow, weight, acc, wsum):
        """acc (H, W, C) += bilinear splat of weight * img; wsum (H, W) += weights."""
        h, w, nc = img.shape
        for y in range(h):
            for x in range(w):
                wt = weight[y, x]
                if not wt > 0.0:  # also skips NaN
                    continue
                tx = x + flow[y, x, 0]
                ty = y + flow[y, x, 1]
                if not (tx > -1.0 and tx < w and ty > -1.0 and ty < h):
                    continue
                x0 = int(np.floor(tx))
                y0 = int(np.floor(ty))
                ax = tx - x0
                ay = ty - y0
                for k in range(4):
                    xx = x0 + (k & 1)
                    yy = y0 + (k >> 1)
                    if xx < 0 or xx >= w or yy < 0 or yy >= h:
                        continue
                    bx = ax if (k & 1) else 1.0 - ax
                    by = ay if (k >> 1) else 1.0 - ay
                    b = np.float32(bx * by * wt)
                    wsum[yy, xx] += b
                    for c in range(nc):
                        acc[yy, xx, c] += b * img[y, x, c]

    return {"splat": splat}


def load():
    """The kernels (dict), or None when numba is unavailable (see :func:`error`)."""
    if _STATE["kernels"] is None and _STATE["error"] is None:
        try:
            _STATE["kernels"] = _build()
        except Exception as exc:  # pragma: no cover - depends on the environment
            _STATE["error"] = f"{type(exc).__name__}: {exc}"
    return _STATE["kernels"]


def error() -> str | None:
    """Why the kernels did not load (None when they did or were not tried)."""
    return _STATE["error"]


def _prepare(image, flow, weight):
    img = np.asarray(image, np.float32)
    if img.ndim == 2:
        img = img[:, :, None]
    h, w = img.shape[:2]
    flow = np.ascontiguousarray(flow, np.float32)
    if flow.shape != (h, w, 2):
        raise ValueError(
            f"forward_splat: flow shape {flow.shape} does not match image {img.shape}"
        )
    if weight is None:
        weight = np.ones((h, w), np.float32)
    weight = np.ascontiguousarray(weight, np.float32)
    if weight.shape != (h, w):
        raise ValueError(
            f"forward_splat: weight shape {weight.shape} does not match image {img.shape}"
        )
    return np.ascontiguousarray(img), flow, weight


def forward_splat_numpy(image, flow, weight=None):
    """Reference implementation of :func:`forward_splat` (vectorised numpy, ``np.bincount``)."""
    img, flow, weight = _prepare(image, flow, weight)
    h, w, nc = img.shape
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    tx, ty = gx + flow[..., 0], gy + flow[..., 1]
    ok = (weight > 0) & (tx > -1.0) & (tx < w) & (ty > -1.0) & (ty < h)
    tx, ty, wt, src = tx[ok], ty[ok], weight[ok], img[ok]
    x0, y0 = np.floor(tx).astype(np.int64), np.floor(ty).astype(np.int64)
    ax, ay = tx - x0, ty - y0
    acc = np.zeros((h * w, nc), np.float64)
    wsum = np.zeros(h * w, np.float64)
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        xx, yy = x0 + dx, y0 + dy
        b = (ax if dx else 1.0 - ax) * (ay if dy else 1.0 - ay) * wt
        inb = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
        idx = (yy * w + xx)[inb]
        bb = b[inb].astype(np.float64)
        wsum += np.bincount(idx, weights=bb, minlength=h * w)
        for c in range(nc):
            acc[:, c] += np.bincount(idx, weights=bb * src[inb, c], minlength=h * w)
    return acc.reshape(h, w, nc).astype(np.float32), wsum.reshape(h, w).astype(np.float32)


def forward_splat(image, flow, weight=None):
    """Softmax / weighted forward splatting.

    Args:
        image: (H, W, C) or (H, W) source image (any numeric dtype; used as float32).
        flow: (H, W, 2) float32 (dx, dy): where each source pixel goes.
        weight: (H, W) non-negative importance weights (None: all 1); 0 or NaN drops a pixel.

    Returns:
        ``(acc, wsum)``: (H, W, C) float32 weighted sums and (H, W) float32 summed weights;
        ``acc / wsum`` is the splatted image where ``wsum > 0``.
    """
    k = None if os.environ.get("TETO_SPLAT_BACKEND", "auto") == "numpy" else load()
    if k is None:
        return forward_splat_numpy(image, flow, weight)
    img, flow, weight = _prepare(image, flow, weight)
    h, w, nc = img.shape
    acc = np.zeros((h, w, nc), np.float32)
    wsum = np.zeros((h, w), np.float32)
    k["splat"](img, flow, weight, acc, wsum)
    return acc, wsum
