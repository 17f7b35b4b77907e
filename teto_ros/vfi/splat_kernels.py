"""Forward (softmax) splatting: a numba kernel and the numpy reference it is tested against.

``forward_splat(image, flow, weight)`` moves every source pixel p to ``p + flow(p)`` and
spreads ``weight(p) * image(p)`` over the four nearest target pixels with bilinear weights;
it returns the weighted sums and the summed weights (the caller normalises). With
``weight = exp(Z)`` this is the softmax splatting of Niklaus & Liu (CVPR 2020): where
several source pixels land on one target pixel, the one of highest importance Z dominates.

The numpy path scatters with ``np.bincount`` (four corners x (C + 1) channels of full-image
passes); the kernel does one pass over the pixels. ``TETO_SPLAT_BACKEND=numpy`` forces the
numpy path. Loaded lazily (:class:`~teto_ros.events.lazy_kernels.LazyKernels`).
"""

from __future__ import annotations

import os

import numpy as np

from teto_ros.events.lazy_kernels import LazyKernels

__all__ = ["forward_splat", "forward_splat_numpy", "compose", "compose_numpy", "load", "error"]

def _build():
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

    @njit(cache=True, nogil=True)
    def compose(acc, wsum, i0, i1, tau, before, after, keep, ratio, absolute, eps, out):
        """out (uint8) = normalised splat (holes: the blend), then the event check against
        i0 where ~before and against i1 where ~after (not where keep); see compose_numpy."""
        h, w, nc = acc.shape
        v = np.empty(nc, np.float32)
        for y in range(h):
            for x in range(w):
                d = wsum[y, x]
                if d >= eps:
                    for c in range(nc):
                        v[c] = acc[y, x, c] / d
                else:
                    for c in range(nc):
                        v[c] = (1.0 - tau) * i0[y, x, c] + tau * i1[y, x, c]
                if not keep[y, x]:
                    for side in range(2):
                        if side == 0 and before[y, x]:
                            continue
                        if side == 1 and after[y, x]:
                            continue
                        bad = False
                        for c in range(nc):
                            a = i0[y, x, c] if side == 0 else i1[y, x, c]
                            if (
                                v[c] < a * (1.0 - ratio) - absolute
                                or v[c] > a * (1.0 + ratio) + absolute
                            ):
                                bad = True
                        if bad:
                            for c in range(nc):
                                v[c] = i0[y, x, c] if side == 0 else i1[y, x, c]
                for c in range(nc):
                    r = np.floor(v[c] + 0.5)
                    out[y, x, c] = 0 if r < 0 else (255 if r > 255 else np.uint8(r))

    return {"splat": splat, "compose": compose}


_KERNELS = LazyKernels(_build)


def load():
    """The kernels (dict), or None when numba is unavailable (see :func:`error`)."""
    return _KERNELS.load()


def error() -> str | None:
    """Why the kernels did not load (None when they did or were not tried)."""
    return _KERNELS.error()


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


def forward_splat_numpy(image, flow, weight=None, out=None):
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
    acc = acc.reshape(h, w, nc).astype(np.float32)
    wsum = wsum.reshape(h, w).astype(np.float32)
    if out is not None:
        out[0][...] += acc
        out[1][...] += wsum
        return out
    return acc, wsum


def forward_splat(image, flow, weight=None, out=None):
    """Softmax / weighted forward splatting.

    Args:
        image: (H, W, C) or (H, W) source image (any numeric dtype; used as float32).
        flow: (H, W, 2) float32 (dx, dy): where each source pixel goes.
        weight: (H, W) non-negative importance weights (None: all 1); 0 or NaN drops a pixel.
        out: optional ``(acc, wsum)`` float32 arrays to add into (C-contiguous).

    Returns:
        ``(acc, wsum)``: (H, W, C) float32 weighted sums and (H, W) float32 summed weights;
        ``acc / wsum`` is the splatted image where ``wsum > 0``.
    """
    k = None if os.environ.get("TETO_SPLAT_BACKEND", "auto") == "numpy" else load()
    if k is None:
        return forward_splat_numpy(image, flow, weight, out)
    img, flow, weight = _prepare(image, flow, weight)
    h, w, nc = img.shape
    if out is None:
        out = (np.zeros((h, w, nc), np.float32), np.zeros((h, w), np.float32))
    k["splat"](img, flow, weight, out[0], out[1])
    return out


def compose_numpy(acc, wsum, i0, i1, tau, before, after, keep, ratio, absolute, eps):
    """Reference of the ``compose`` kernel: the (H, W, C) uint8 output frame.

    ``acc / wsum`` where ``wsum >= eps``, the blend ``(1 - tau) i0 + tau i1`` in the holes;
    then, outside ``keep``, where ``before`` is False a value further than
    ``a (1 +- ratio) +- absolute`` from ``a = i0`` (any channel) becomes ``i0``, and likewise
    with ``i1`` where ``after`` is False; rounded half up and clipped to [0, 255].
    """
    hole = wsum < eps
    v = acc / np.where(hole, np.float32(1.0), wsum)[..., None]
    v = np.where(hole[..., None], (1.0 - tau) * i0 + tau * i1, v).astype(np.float32)
    for anchor, side in ((i0, before), (i1, after)):
        lo = anchor * (1.0 - ratio) - absolute
        hi = anchor * (1.0 + ratio) + absolute
        bad = ((v < lo) | (v > hi)).any(axis=2) & ~side & ~keep
        v = np.where(bad[..., None], anchor, v)
    return np.clip(np.floor(v + 0.5), 0, 255).astype(np.uint8)


def compose(acc, wsum, i0, i1, tau, before, after, keep, ratio, absolute, eps):
    """The output frame from the splat sums and the event gating (see :func:`compose_numpy`).

    Args:
        acc: (H, W, C) float32 splat sums of both frames.
        wsum: (H, W) float32 summed weights.
        i0: frame 0, (H, W, C) float32.
        i1: frame 1.
        tau: normalised target time.
        before: (H, W) bool, events before the target.
        after: (H, W) bool, events after it.
        keep: (H, W) bool, pixels never replaced.
        ratio: relative tolerance.
        absolute: absolute tolerance (levels).
        eps: summed weight below which a pixel is a hole.

    Returns:
        (H, W, C) uint8.
    """
    k = None if os.environ.get("TETO_SPLAT_BACKEND", "auto") == "numpy" else load()
    if k is None:
        return compose_numpy(acc, wsum, i0, i1, tau, before, after, keep, ratio, absolute, eps)
    out = np.empty(acc.shape, np.uint8)
    k["compose"](
        acc,
        wsum,
        i0,
        i1,
        np.float32(tau),
        before,
        after,
        keep,
        np.float32(ratio),
        np.float32(absolute),
        np.float32(eps),
        out,
    )
    return out
