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

__all__ = [
    "forward_splat",
    "forward_splat_numpy",
    "compose",
    "compose_numpy",
    "splat_frame",
    "splat_frame_numpy",
    "affine_flow",
    "importance",
    "importance_numpy",
    "load",
    "error",
]

_NONE = np.zeros((0, 0), bool)  # "no mask" for the kernels' optional (H, W) bool inputs


def _kernels():
    """The kernels, or None for the numpy path (unavailable, or TETO_SPLAT_BACKEND=numpy)."""
    return None if os.environ.get("TETO_SPLAT_BACKEND", "auto") == "numpy" else load()


def _build():
    from numba import njit

    @njit(cache=True, nogil=True)
    def splat_into(img, flow, weight, scale, gate, model, follow, acc, wsum):
        """acc (H, W, C) += bilinear splat of scale * weight * img; wsum (H, W) += weights.

        ``gate`` (H, W) bool, or an empty array for none: a pixel whose gate is False does
        not move (its flow counts as zero). ``follow`` (H, W) bool, or empty: a pixel where
        it is True goes to ``model @ (x, y, 1)`` (``model``: a 2x3 affine map) instead of
        along its flow."""
        h, w, nc = img.shape
        gated = gate.shape[0] == h
        modelled = follow.shape[0] == h
        for y in range(h):
            for x in range(w):
                wt = weight[y, x] * scale
                if not wt > 0.0:  # also skips NaN
                    continue
                if gated and not gate[y, x]:  # stays: all of the weight on its own pixel
                    b = np.float32(wt)
                    wsum[y, x] += b
                    for c in range(nc):
                        acc[y, x, c] += b * img[y, x, c]
                    continue
                if modelled and follow[y, x]:
                    tx = model[0, 0] * x + model[0, 1] * y + model[0, 2]
                    ty = model[1, 0] * x + model[1, 1] * y + model[1, 2]
                else:
                    tx = x + flow[y, x, 0]
                    ty = y + flow[y, x, 1]
                if not (tx > -1.0 and tx < w and ty > -1.0 and ty < h):
                    continue
                x0 = int(np.floor(tx))
                y0 = int(np.floor(ty))
                ax = tx - x0
                ay = ty - y0
                if x0 >= 0 and y0 >= 0 and x0 + 1 < w and y0 + 1 < h:  # all four inside
                    b00 = np.float32((1.0 - ax) * (1.0 - ay) * wt)
                    b01 = np.float32(ax * (1.0 - ay) * wt)
                    b10 = np.float32((1.0 - ax) * ay * wt)
                    b11 = np.float32(ax * ay * wt)
                    wsum[y0, x0] += b00
                    wsum[y0, x0 + 1] += b01
                    wsum[y0 + 1, x0] += b10
                    wsum[y0 + 1, x0 + 1] += b11
                    for c in range(nc):
                        v = img[y, x, c]
                        acc[y0, x0, c] += b00 * v
                        acc[y0, x0 + 1, c] += b01 * v
                        acc[y0 + 1, x0, c] += b10 * v
                        acc[y0 + 1, x0 + 1, c] += b11 * v
                    continue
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
    def splat(img, flow, weight, acc, wsum):
        """acc (H, W, C) += bilinear splat of weight * img; wsum (H, W) += weights."""
        none = np.zeros((0, 0), np.bool_)
        splat_into(img, flow, weight, np.float32(1.0), none, np.zeros((2, 3)), none, acc, wsum)

    @njit(cache=True, nogil=True)
    def compose(acc, wsum, i0, i1, tau, before, after, strict, ratio, absolute, eps, out):
        """out (uint8) = normalised splat (holes: the blend), then the event check against
        i0 where ~before and against i1 where ~after, without the relative tolerance where
        strict; see compose_numpy. ``before``, ``after``, ``strict``: (H, W) bool, or empty
        arrays for all True / all True / all False."""
        h, w, nc = acc.shape
        has_b = before.shape[0] == h
        has_a = after.shape[0] == h
        has_s = strict.shape[0] == h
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
                r_ = np.float32(0.0) if (has_s and strict[y, x]) else ratio
                for side in range(2):
                    if side == 0 and (not has_b or before[y, x]):
                        continue
                    if side == 1 and (not has_a or after[y, x]):
                        continue
                    bad = False
                    for c in range(nc):
                        a = i0[y, x, c] if side == 0 else i1[y, x, c]
                        if v[c] < a * (1.0 - r_) - absolute or v[c] > a * (1.0 + r_) + absolute:
                            bad = True
                    if bad:
                        for c in range(nc):
                            v[c] = i0[y, x, c] if side == 0 else i1[y, x, c]
                for c in range(nc):
                    r = np.floor(v[c] + 0.5)
                    out[y, x, c] = 0 if r < 0 else (255 if r > 255 else np.uint8(r))

    @njit(cache=True, nogil=True)
    def frame(i0, i1, tau, f0t, f1t, w0, w1, before, after, strict, ratio, absolute, eps,
              hold, m0, m1, follow0, follow1, acc, wsum, out):
        """One output frame: both frames splatted to tau (frame 0 with weight
        (1 - tau) w0, not moving where ~before when ``hold``, along the affine map ``m0``
        where ``follow0``; frame 1 with tau w1, not moving where ~after when ``hold``, along
        ``m1`` where ``follow1``) into the zeroed scratch ``acc``, ``wsum``, then
        ``compose`` into ``out``."""
        acc[:] = 0.0
        wsum[:] = 0.0
        none = np.zeros((0, 0), np.bool_)
        splat_into(i0, f0t, w0, np.float32(1.0 - tau), before if hold else none, m0, follow0,
                   acc, wsum)
        splat_into(i1, f1t, w1, np.float32(tau), after if hold else none, m1, follow1,
                   acc, wsum)
        compose(acc, wsum, i0, i1, tau, before, after, strict, ratio, absolute, eps, out)

    @njit(cache=True, nogil=True)
    def importance(a, b, fab, fba, alpha, beta, zmin, out):
        """out (H, W) = exp(max(Z, zmin)), Z = -(alpha photo + beta fb) of frame a's pixels:
        photo = mean_c |a(p) - b(q)| / 255, fb = |fab(p) + fba(q)|, q = p + fab(p), b and
        fba sampled bilinearly with the border replicated (see importance_numpy). float32."""
        h, w, nc = a.shape
        one = np.float32(1.0)
        zero = np.float32(0.0)
        xmax = np.float32(w - 1)
        ymax = np.float32(h - 1)
        alpha = np.float32(alpha)
        beta = np.float32(beta)
        zmin = np.float32(zmin)
        norm = np.float32(1.0 / (nc * 255.0))
        floor_w = np.exp(zmin)
        for y in range(h):
            for x in range(w):
                fx = fab[y, x, 0]
                fy = fab[y, x, 1]
                qx = np.float32(x) + fx
                qy = np.float32(y) + fy
                if not (qx == qx and qy == qy):  # NaN flow: as bad as it gets
                    out[y, x] = floor_w
                    continue
                qx = min(max(qx, zero), xmax)
                qy = min(max(qy, zero), ymax)
                x0 = min(int(qx), w - 2)
                y0 = min(int(qy), h - 2)
                ax = qx - np.float32(x0)
                ay = qy - np.float32(y0)
                c00 = (one - ax) * (one - ay)
                c01 = ax * (one - ay)
                c10 = (one - ax) * ay
                c11 = ax * ay
                photo = zero
                for c in range(nc):
                    s = (c00 * b[y0, x0, c] + c01 * b[y0, x0 + 1, c]
                         + c10 * b[y0 + 1, x0, c] + c11 * b[y0 + 1, x0 + 1, c])
                    photo += abs(a[y, x, c] - s)
                gx = fx + (c00 * fba[y0, x0, 0] + c01 * fba[y0, x0 + 1, 0]
                           + c10 * fba[y0 + 1, x0, 0] + c11 * fba[y0 + 1, x0 + 1, 0])
                gy = fy + (c00 * fba[y0, x0, 1] + c01 * fba[y0, x0 + 1, 1]
                           + c10 * fba[y0 + 1, x0, 1] + c11 * fba[y0 + 1, x0 + 1, 1])
                z = -(alpha * photo * norm + beta * np.sqrt(gx * gx + gy * gy))
                out[y, x] = np.exp(max(z, zmin))

    return {"splat": splat, "compose": compose, "frame": frame, "importance": importance}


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
    k = _kernels()
    if k is None:
        return forward_splat_numpy(image, flow, weight, out)
    img, flow, weight = _prepare(image, flow, weight)
    h, w, nc = img.shape
    if out is None:
        out = (np.zeros((h, w, nc), np.float32), np.zeros((h, w), np.float32))
    k["splat"](img, flow, weight, out[0], out[1])
    return out


def compose_numpy(acc, wsum, i0, i1, tau, before, after, strict, ratio, absolute, eps):
    """Reference of the ``compose`` kernel: the (H, W, C) uint8 output frame.

    ``acc / wsum`` where ``wsum >= eps``, the blend ``(1 - tau) i0 + tau i1`` in the holes;
    then where ``before`` is False a value further than ``a (1 +- ratio) +- absolute`` from
    ``a = i0`` (any channel) becomes ``i0``, and likewise with ``i1`` where ``after`` is
    False; where ``strict`` the ratio is 0 (only ``+- absolute``). Rounded half up and
    clipped to [0, 255].
    """
    hole = wsum < eps
    v = acc / np.where(hole, np.float32(1.0), wsum)[..., None]
    v = np.where(hole[..., None], (1.0 - tau) * i0 + tau * i1, v).astype(np.float32)
    r = np.where(strict, np.float32(0.0), np.float32(ratio))[..., None]
    for anchor, side in ((i0, before), (i1, after)):
        lo = anchor * (1.0 - r) - absolute
        hi = anchor * (1.0 + r) + absolute
        bad = ((v < lo) | (v > hi)).any(axis=2) & ~side
        v = np.where(bad[..., None], anchor, v)
    return np.clip(np.floor(v + 0.5), 0, 255).astype(np.uint8)


def compose(acc, wsum, i0, i1, tau, before, after, strict, ratio, absolute, eps):
    """The output frame from the splat sums and the event gating (see :func:`compose_numpy`).

    Args:
        acc: (H, W, C) float32 splat sums of both frames.
        wsum: (H, W) float32 summed weights.
        i0: frame 0, (H, W, C) float32.
        i1: frame 1.
        tau: normalised target time.
        before: (H, W) bool, events before the target.
        after: (H, W) bool, events after it.
        strict: (H, W) bool, pixels checked without the relative tolerance.
        ratio: relative tolerance.
        absolute: absolute tolerance (levels).
        eps: summed weight below which a pixel is a hole.

    Returns:
        (H, W, C) uint8.
    """
    k = _kernels()
    if k is None:
        return compose_numpy(acc, wsum, i0, i1, tau, before, after, strict, ratio, absolute, eps)
    out = np.empty(acc.shape, np.uint8)
    k["compose"](
        acc,
        wsum,
        i0,
        i1,
        np.float32(tau),
        before,
        after,
        strict,
        np.float32(ratio),
        np.float32(absolute),
        np.float32(eps),
        out,
    )
    return out


def _mask(m, h: int, w: int, what: str) -> np.ndarray:
    if m is None:
        return _NONE
    m = np.ascontiguousarray(m, bool)
    if m.shape != (h, w):
        raise ValueError(f"splat_frame: {what} shape {m.shape} does not match ({h}, {w})")
    return m


def affine_flow(model, h: int, w: int) -> np.ndarray:
    """The (H, W, 2) float32 flow ``model @ (x, y, 1) - (x, y)`` of a 2x3 affine map."""
    m = np.asarray(model, np.float64)
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack(
        [m[0, 0] * gx + m[0, 1] * gy + m[0, 2] - gx, m[1, 0] * gx + m[1, 1] * gy + m[1, 2] - gy],
        axis=-1,
    ).astype(np.float32)


def splat_frame_numpy(
    i0, i1, tau, f0t, f1t, w0, w1, before, after, strict, ratio, absolute, eps, hold=True,
    models=None, follow=None,
):
    """Reference of :func:`splat_frame`: :func:`forward_splat_numpy` of both frames (with
    ``hold``, a pixel of frame 0 where ``before`` is False does not move, likewise frame 1
    and ``after``; where ``follow[i]`` the flow of frame i is that of the affine map
    ``models[i]``), then :func:`compose_numpy`."""
    h, w = i0.shape[:2]
    yes, no = np.ones((h, w), bool), np.zeros((h, w), bool)
    acc = np.zeros(i0.shape, np.float32)
    wsum = np.zeros((h, w), np.float32)
    models = (None, None) if models is None else models
    follow = (None, None) if follow is None else follow
    for img, flow, wt, scale, gate, model, fol in (
        (i0, f0t, w0, np.float32(1.0 - tau), before, models[0], follow[0]),
        (i1, f1t, w1, np.float32(tau), after, models[1], follow[1]),
    ):
        flow = np.array(flow, np.float32)
        if hold and gate is not None:
            flow[~np.asarray(gate, bool)] = 0.0
        if model is not None and fol is not None:
            move = np.asarray(fol, bool)  # a pixel held in place stays
            move = move & np.asarray(gate, bool) if hold and gate is not None else move
            flow[move] = affine_flow(model, h, w)[move]
        forward_splat_numpy(img, flow, scale * wt, out=(acc, wsum))
    before = yes if before is None else before
    after = yes if after is None else after
    strict = no if strict is None else strict
    return compose_numpy(acc, wsum, i0, i1, tau, before, after, strict, ratio, absolute, eps)


def splat_frame(
    i0, i1, tau, f0t, f1t, w0, w1, before=None, after=None, strict=None, ratio=0.0, absolute=0.0,
    eps=1e-8, scratch=None, hold=True, models=None, follow=None,
):
    """One output frame: softmax splatting of both frames to ``tau`` and the event check.

    Frame 0 is splatted along ``f0t`` with weights ``(1 - tau) w0``, frame 1 along ``f1t``
    with ``tau w1``; with ``hold``, a pixel of frame 0 where ``before`` is False does not
    move (no event before the target: it did not change), likewise frame 1 where ``after``
    is False. Then :func:`compose` (normalisation, holes, the event check). One pass of the
    fused kernel.

    Args:
        i0: frame 0, (H, W, C) float32.
        i1: frame 1.
        tau: normalised target time.
        f0t: (H, W, 2) float32 flow frame 0 -> t.
        f1t: flow frame 1 -> t.
        w0: (H, W) float32 importance weights of frame 0's pixels.
        w1: those of frame 1.
        before: (H, W) bool, events before the target (None: everywhere, no check).
        after: (H, W) bool, events after it (None: everywhere).
        strict: (H, W) bool, pixels checked without the relative tolerance (None: none).
        ratio: relative tolerance of the check.
        absolute: absolute tolerance (levels).
        eps: summed weight below which a pixel is a hole.
        scratch: optional ``(acc, wsum)`` float32 (H, W, C) and (H, W) arrays to reuse from
            one call to the next (contents overwritten).
        hold: whether ``before`` / ``after`` also keep the pixels without events in place
            (False: they only drive the check).
        models: optional ``(m0, m1)``, 2x3 affine maps frame 0 -> t and frame 1 -> t.
        follow: optional ``(follow0, follow1)``, (H, W) bool: the pixels of frame 0 (1)
            that move by ``m0`` (``m1``) instead of along ``f0t`` (``f1t``); a pixel held
            in place by ``hold`` stays.

    Returns:
        (H, W, C) uint8.
    """
    k = _kernels()
    if k is None:
        return splat_frame_numpy(
            i0, i1, tau, f0t, f1t, w0, w1, before, after, strict, ratio, absolute, eps, hold,
            models, follow,
        )
    i0 = np.ascontiguousarray(i0, np.float32)
    i1 = np.ascontiguousarray(i1, np.float32)
    h, w, nc = i0.shape
    if scratch is None or scratch[0].shape != (h, w, nc):
        scratch = (np.empty((h, w, nc), np.float32), np.empty((h, w), np.float32))
    acc, wsum = scratch
    out = np.empty((h, w, nc), np.uint8)
    k["frame"](
        i0,
        i1,
        np.float32(tau),
        np.ascontiguousarray(f0t, np.float32),
        np.ascontiguousarray(f1t, np.float32),
        np.ascontiguousarray(w0, np.float32),
        np.ascontiguousarray(w1, np.float32),
        _mask(before, h, w, "before"),
        _mask(after, h, w, "after"),
        _mask(strict, h, w, "strict"),
        np.float32(ratio),
        np.float32(absolute),
        np.float32(eps),
        bool(hold),
        *_models(models, follow, h, w),
        acc,
        wsum,
        out,
    )
    return out


def _models(models, follow, h: int, w: int) -> tuple:
    """The kernel's ``m0, m1, follow0, follow1`` (float64 2x3 maps; empty masks for none)."""
    ms, fs = [], []
    for i in range(2):
        m = None if models is None else models[i]
        f = None if follow is None else follow[i]
        if m is None or f is None:
            ms.append(np.zeros((2, 3)))
            fs.append(_NONE)
            continue
        m = np.ascontiguousarray(m, np.float64)
        if m.shape != (2, 3):
            raise ValueError(f"splat_frame: model {i} shape {m.shape} is not (2, 3)")
        ms.append(m)
        fs.append(_mask(f, h, w, f"follow{i}"))
    return ms[0], ms[1], fs[0], fs[1]


def _bilinear(field: np.ndarray, qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
    """``field`` (H, W, C) sampled bilinearly at (H, W) positions, border replicated."""
    h, w = field.shape[:2]
    qx = np.clip(qx, 0.0, w - 1.0)
    qy = np.clip(qy, 0.0, h - 1.0)
    x0 = np.minimum(qx.astype(np.int64), w - 2)
    y0 = np.minimum(qy.astype(np.int64), h - 2)
    ax, ay = (qx - x0)[..., None], (qy - y0)[..., None]
    top = (1.0 - ax) * field[y0, x0] + ax * field[y0, x0 + 1]
    bot = (1.0 - ax) * field[y0 + 1, x0] + ax * field[y0 + 1, x0 + 1]
    return (1.0 - ay) * top + ay * bot


def importance_numpy(a, b, fab, fba, alpha, beta, zmin):
    """Reference of :func:`importance` (vectorised numpy)."""
    a = np.asarray(a, np.float32)
    h, w = a.shape[:2]
    gy, gx = np.mgrid[0:h, 0:w]
    qx, qy = gx + fab[..., 0].astype(np.float64), gy + fab[..., 1].astype(np.float64)
    bad = ~(np.isfinite(qx) & np.isfinite(qy))
    qx, qy = np.where(bad, 0.0, qx), np.where(bad, 0.0, qy)
    photo = np.abs(a - _bilinear(np.asarray(b, np.float64), qx, qy)).mean(axis=2) / 255.0
    fb = np.linalg.norm(fab + _bilinear(np.asarray(fba, np.float64), qx, qy), axis=2)
    z = np.where(bad, zmin, -(alpha * photo + beta * fb))
    return np.exp(np.maximum(z, zmin)).astype(np.float32)


def importance(a, b, fab, fba, alpha, beta, zmin):
    """Softmax-splatting weights ``exp(max(Z, zmin))`` of the pixels of frame ``a``.

    ``Z = -(alpha * photo + beta * fb)`` with the photometric error ``photo = mean_c
    |a(p) - b(q)| / 255`` and the forward-backward flow error ``fb = |fab(p) + fba(q)|``
    (px) at ``q = p + fab(p)``, ``b`` and ``fba`` sampled bilinearly with the border
    replicated; a NaN flow gets ``zmin``.

    Args:
        a: (H, W, C) float32 frame on [0, 255].
        b: the other frame.
        fab: (H, W, 2) flow a -> b.
        fba: flow b -> a.
        alpha: weight of the photometric error (on [0, 1]).
        beta: weight of the flow error (px).
        zmin: lowest Z.

    Returns:
        (H, W) float32.
    """
    k = _kernels()
    if k is None:
        return importance_numpy(a, b, fab, fba, alpha, beta, zmin)
    a = np.ascontiguousarray(a, np.float32)
    out = np.empty(a.shape[:2], np.float32)
    k["importance"](
        a,
        np.ascontiguousarray(b, np.float32),
        np.ascontiguousarray(fab, np.float32),
        np.ascontiguousarray(fba, np.float32),
        float(alpha),
        float(beta),
        float(zmin),
        out,
    )
    return out
