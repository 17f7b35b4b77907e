"""Optional numba kernels for the exponential event stack (see :mod:`.stack` for the definition).

Why: the numpy path expands every event into its ~2 channels and scatter-adds ~2 n entries,
then (without :class:`~.stack.ExpStacker`) zeroes the whole 37 MB output; on one core that is
above the 5 ms limit for N = 300 000, B = 10 at 1280x720 (docs/benchmarks.md, design measurements).
These kernels do one pass over the events writing only the *smallest* stack of each event, remember
which pixels they touched, and then run the per-pixel prefix sum over channels only on those
pixels, so the cost is O(n), independent of H x W x B. The numpy path stays as the fallback and the
two are tested against each other.

Loaded lazily by :func:`load` (:class:`~.lazy_kernels.LazyKernels`).
"""

from __future__ import annotations

import numpy as np

from .lazy_kernels import LazyKernels


def _build():
    from numba import njit

    # ``mark`` (uint8, one per pixel, all zero between calls) flags the pixels touched in this
    # call; they are listed in ``touched`` and their marks are reset before returning.

    @njit(cache=True, nogil=True)
    def stack_sum(x, y, pol, width, sizes, out, mark, touched):
        """out (flat H*W*B float32, zero where it will be written) += stack; returns #touched."""
        count = x.shape[0]
        bins = sizes.shape[0]
        one = np.float32(1.0)
        m = 0
        # segment c (newest-first ranks [sizes[c-1], sizes[c])) has smallest stack c
        for c in range(bins - 1, -1, -1):
            lo = count - sizes[c]
            hi = count - (sizes[c - 1] if c > 0 else 0)
            for i in range(lo, hi):
                pix = np.int64(y[i]) * width + np.int64(x[i])
                if mark[pix] == 0:
                    mark[pix] = 1
                    touched[m] = pix
                    m += 1
                out[pix * bins + c] += one if pol[i] else -one
        for k in range(m):  # channel c = sum of the segments 0..c (nested suffixes)
            pix = touched[k]
            mark[pix] = 0
            base = pix * bins
            for c in range(1, bins):
                out[base + c] += out[base + c - 1]
        return m

    @njit(cache=True, nogil=True)
    def stack_latest(x, y, pol, width, sizes, out, mark, touched):
        """Per-pixel newest polarity in every stack that holds the pixel's newest event."""
        count = x.shape[0]
        bins = sizes.shape[0]
        m = 0
        c = 0
        for r in range(count):  # newest first
            while sizes[c] <= r:
                c += 1
            i = count - 1 - r
            pix = np.int64(y[i]) * width + np.int64(x[i])
            if mark[pix] == 0:
                mark[pix] = 1
                touched[m] = pix
                m += 1
                v = np.float32(1.0) if pol[i] else np.float32(-1.0)
                base = pix * bins
                for j in range(c, bins):
                    out[base + j] = v
        for k in range(m):
            mark[touched[k]] = 0
        return m

    @njit(cache=True, nogil=True)
    def clear(out, touched, m, bins):
        for k in range(m):
            base = touched[k] * bins
            for c in range(bins):
                out[base + c] = 0.0

    @njit(cache=True, nogil=True)
    def channel_planes(x, y, pol, width, starts, latest, scratch, out):
        """``|value|`` planes of nested stack channels, straight from the events.

        Channel j holds the events ``[starts[j], n)`` (nested suffixes: the newest events); its
        value at a pixel is the polarity sum (``latest``: 1 wherever it has an event).
        ``scratch`` (H*W, C) int16 or int32 is zero between calls (one cache line holds a
        pixel's C channels; int16 halves the randomly written memory, and a value saturates at
        +-32767, where ``tanh`` of the normalised value is 1.0 anyway) and is left zero; ``out``
        (C, H*W) float32 receives ``|value|``. Both passes are O(n) + O(H*W) with sequential access
        in the second (measured faster than clearing only the touched pixels, whose random reads
        are memory-latency bound). (Downscaling in this pass instead
        of cv2.resize afterwards was measured no faster.)
        """
        n = x.shape[0]
        nc = starts.shape[0]
        lim = np.iinfo(scratch.dtype).max
        for i in range(n):
            pix = np.int64(y[i]) * width + np.int64(x[i])
            v = 1 if (latest or pol[i]) else -1
            for j in range(nc):
                if i >= starts[j]:
                    if latest:
                        scratch[pix, j] = 1
                    else:
                        s = scratch[pix, j] + v
                        if -lim <= s <= lim:  # saturate (int16: a pixel with > 32767 net events)
                            scratch[pix, j] = s
        npx = scratch.shape[0]
        for p in range(npx):
            for j in range(nc):
                out[j, p] = np.float32(abs(scratch[p, j]))
                scratch[p, j] = 0

    @njit(cache=True, nogil=True)
    def channel_counts(x, y, pol, width, height, starts, latest, scratch, stats):
        """The scatter of :func:`channel_planes` (same values, same saturation) leaving the
        values in ``scratch``; ``stats`` (C, 3) int64 receives per channel the number of
        nonzero pixels, the sum of ``|value|`` and an upper bound of ``|value|`` (the largest
        ``|value|`` reached on the way), kept up to date while scattering: no pass over the
        pixels here. Returns -1, or the index of the first event outside the sensor (then
        ``scratch`` is cleared again and nothing else is valid)."""
        n = x.shape[0]
        nc = starts.shape[0]
        lim = np.iinfo(scratch.dtype).max
        for j in range(nc):
            stats[j, 0] = 0
            stats[j, 1] = 0
            stats[j, 2] = 0
        for i in range(n):
            if x[i] >= width or y[i] >= height:
                scratch[:] = 0
                return i
            pix = np.int64(y[i]) * width + np.int64(x[i])
            v = 1 if (latest or pol[i]) else -1
            for j in range(nc):
                if i >= starts[j]:
                    old = np.int64(scratch[pix, j])
                    if latest:
                        s = np.int64(1)
                    else:
                        s = old + v
                        if s < -lim or s > lim:
                            # saturate (int16: a pixel with > 32767 net events)
                            continue
                    scratch[pix, j] = s
                    a_old = old if old >= 0 else -old
                    a_new = s if s >= 0 else -s
                    stats[j, 0] += (1 if a_new else 0) - (1 if a_old else 0)
                    stats[j, 1] += a_new - a_old
                    if a_new > stats[j, 2]:
                        stats[j, 2] = a_new
        return -1

    @njit(cache=True, nogil=True)
    def lut_image(scratch, luts, k, out):
        """``out[p] = (sum_j luts[j, |scratch[p, j]|]) * k`` in float32 (the classical image
        before its blur: the LUTs hold tanh of the normalised values), and ``scratch`` is
        left zero. One sequential pass over the pixels."""
        npx = scratch.shape[0]
        nc = scratch.shape[1]
        for p in range(npx):
            acc = np.float32(0.0)
            for j in range(nc):
                c = np.int64(scratch[p, j])
                acc = acc + luts[j, c if c >= 0 else -c]
                scratch[p, j] = 0
            out[p] = acc * k

    @njit(cache=True, nogil=True, inline="always")
    def add_run(out, p, nch, v):
        """``out[p : p + nch] += v`` (``p`` unsigned); one and two channels, the common runs,
        without a loop."""
        if nch == 1:
            out[p] += v
        elif nch == 2:
            out[p] += v
            out[p + np.uint64(1)] += v
        else:
            for c in range(np.uint64(nch)):
                out[p + c] += v

    prefetchw = _prefetch_intrinsic()
    ahead = 64  # events between a line's prefetch and its update (docs/benchmarks.md)

    @njit(cache=True, nogil=True)
    def sorted_cuts(cuts, lo, hi):
        """``cuts`` clipped to ``[lo, hi]``, sorted, repeats dropped: the first entries of
        ``cuts`` (in place); returns how many."""
        for i in range(cuts.shape[0]):
            cuts[i] = min(max(cuts[i], lo), hi)
        cuts.sort()
        n = 0
        for i in range(cuts.shape[0]):
            if n == 0 or cuts[i] != cuts[n - 1]:
                cuts[n] = cuts[i]
                n += 1
        return n

    @njit(cache=True, nogil=True)
    def count_le(sizes, r):
        """How many of ``sizes`` are ``<= r`` (``np.searchsorted(sizes, r, "right")``)."""
        c = 0
        for i in range(sizes.shape[0]):
            c += 1 if sizes[i] <= r else 0
        return c

    @njit(cache=True, nogil=True)
    def ring_update(ev, width, height, ring, old_end, k, so, sn, count_old, bins, out, codes):
        """Move a sum-mode stack (flat ``out``) from one window of a stream to a later one.

        The old window's ``count_old`` events end at stream position ``old_end`` (their codes
        ``pix * 2 + ON`` in ``ring``, stream index ``i`` at slot ``i % len(ring)``; stack
        sizes ``so``); the new window ends ``k`` events later (sizes ``sn``) and the records
        ``ev`` (fields ``x``, ``y``, ``polarity``) are its newest ``m`` events (oldest first),
        those that enter it. An old event of newest-first rank ``r`` is in channels ``c`` with
        ``so[c] > r`` before and ``sn[c] > r + k`` after: it leaves ``co..cn-1`` with
        ``co = #(so <= r)``, ``cn = #(sn <= r + k)``, which are constant between the
        breakpoints ``so[c]`` and ``sn[c] - k`` (runs; only those with ``co < cn`` change
        anything). A new event of rank ``r`` enters ``c..B-1`` with ``c = #(sn <= r)``.
        ``codes`` (same dtype as ``ring``, at least ``m`` long) is scratch. Returns -1, or the
        index of the first new event outside the sensor (then nothing was changed).

        One pass over ``ev`` checks the bounds and writes the new events' codes into
        ``codes``, so that the leaving and the entering loops are alike: read a code, update
        one run of channels (one or two channels, the common cases, without an inner loop).
        The updates are scattered over the 37 MB output (1280x720x10): each pixel's line is
        prefetched ``ahead`` events early, which overlaps the memory waits
        (docs/benchmarks.md). The runs are found here, not in Python (tens of numpy calls on
        a cache the updates have just evicted cost about 0.35 ms per call).
        """
        cap = ring.shape[0]
        m = ev.shape[0]
        uw = np.uint64(width)
        u1 = np.uint64(1)
        for i in range(m):  # bounds and codes, before anything changes
            e = ev[i]
            if e.x >= width or e.y >= height or e.x < 0 or e.y < 0:
                return i
            codes[i] = (np.uint64(e.y) * uw + np.uint64(e.x)) * np.uint64(2) + np.uint64(
                e.polarity != 0)
        ub = np.uint64(bins)
        uahead = np.uint64(ahead)
        cuts = np.empty(2 * bins + 2, np.int64)
        cuts[0], cuts[1] = 0, count_old
        for c in range(bins):
            cuts[2 + 2 * c] = so[c]
            cuts[3 + 2 * c] = sn[c] - k
        nc = sorted_cuts(cuts, 0, count_old)
        # unsigned (u64) indices in the loops: numba then skips its negative-index wraparound
        for q in range(nc - 1):
            r0, r1 = cuts[q], cuts[q + 1]
            co, cn = count_le(so, r0), count_le(sn, r0 + k)
            if co >= cn:
                continue
            uco = np.uint64(co)
            nch = cn - co
            s = (old_end - 1 - r0) % cap  # slots run down from s (wrapping below 0)
            left = r1 - r0
            while left > 0:
                piece = min(left, s + 1)
                us = np.uint64(s)
                for t in range(np.uint64(piece)):
                    j = us - t
                    if j >= uahead:
                        prefetchw(out, (np.uint64(ring[j - uahead]) >> u1) * ub + uco)
                    code = np.uint64(ring[j])
                    # minus the polarity (x + (-v) is x - v exactly)
                    add_run(out, (code >> u1) * ub + uco, nch,
                            np.float32(1 - np.int64(code & u1) * 2))
                left -= piece
                s = cap - 1
        um = np.uint64(m)
        cuts = np.empty(bins + 2, np.int64)
        cuts[0], cuts[1] = 0, m
        cuts[2:] = sn
        nc = sorted_cuts(cuts, 0, m)
        for q in range(nc - 1):
            r0, r1 = cuts[q], cuts[q + 1]
            c = count_le(sn, r0)
            uc = np.uint64(c)
            nch = bins - c
            for r in range(np.uint64(r0), np.uint64(r1)):
                i = um - u1 - r
                if i >= uahead:
                    prefetchw(out, (np.uint64(codes[i - uahead]) >> u1) * ub + uc)
                code = np.uint64(codes[i])
                add_run(out, (code >> u1) * ub + uc, nch, np.float32(np.int64(code & u1) * 2 - 1))
        s = (old_end + k - m) % cap  # the new events' slots, oldest first (after the leaving)
        for i in range(m):
            ring[s] = codes[i]
            s = s + 1 if s + 1 < cap else 0
        return -1

    far = 64  # rebuild_sum: events (or listed pixels) between a prefetch and its use

    @njit(cache=True, nogil=True)
    def rebuild_sum(ev, width, height, sizes, out, mark, g_new, g_old, touched, m_old,
                    ring, old_end, n_old, new_end, write_ring, res, codes):
        """Replace the sum-mode stack in ``out`` (flat) by the stack of the event records ``ev``
        (fields ``x``, ``y``, ``polarity``; the whole window, oldest first, ``sizes`` its stack
        sizes).

        0. One pass over the records checks the bounds and writes each event's code
           ``pix * 2 + ON`` into ``codes`` (scratch, the ring's dtype, at least ``count``
           long): the loops below then read one code per event (fewer instructions than the
           record fields, for the event and for its prefetch).
        1. Clear what the previous stack wrote: the ``m_old`` distinct pixels listed in
           ``touched``, or, when ``m_old < 0`` (no valid list, e.g. after ``ring_update``), the
           pixels of the old window's ``n_old`` codes in ``ring`` (ending at stream position
           ``old_end``; each pixel once, deduplicated with marks equal to ``g_old``).
        2. Add every event to the channels of its stacks (``c..B-1``, the expanded form, so no
           prefix pass; one- and two-channel runs without an inner loop) and list each
           distinct pixel once in ``touched`` (a pixel is new while its ``mark`` differs from
           ``g_new``: branch-free, and no reset pass afterwards).
        3. When ``write_ring``, copy the codes to the slots of stream positions
           ``new_end - count .. new_end - 1`` (only needed when the next call may be
           incremental).

        ``g_new``/``g_old``: distinct uint8 values that no mark holds yet (the caller cycles
        them and zeroes ``mark`` when they run out). The lines of the 37 MB output
        (1280x720x10) that the events and the lists will touch are prefetched ``far`` entries
        early. Returns -1 with ``res[0]`` = the number of distinct pixels (the new list
        length), or the index of the first event outside the sensor: then nothing was
        changed.
        """
        count = ev.shape[0]
        bins = sizes.shape[0]
        cap = ring.shape[0]
        # indices are unsigned (u64) in the loops: numba then skips its negative-index
        # wraparound, several instructions per access
        ub = np.uint64(bins)
        uw = np.uint64(width)
        one = np.uint64(1)
        ufar = np.uint64(far)
        for i in range(count):  # bounds and codes, before anything changes
            e = ev[i]
            if e.x >= width or e.y >= height or e.x < 0 or e.y < 0:
                res[0] = 0
                return np.int64(i)
            codes[i] = (np.uint64(e.y) * uw + np.uint64(e.x)) * np.uint64(2) + np.uint64(
                e.polarity != 0)
        if m_old >= 0:
            um = np.uint64(m_old)
            for q in range(um):
                if q + ufar < um:
                    pb = np.uint64(touched[q + ufar]) * ub
                    prefetchw(out, pb)
                    prefetchw(out, pb + ub - one)
                base = np.uint64(touched[q]) * ub
                for c in range(ub):
                    out[base + c] = 0.0
        elif n_old > 0:
            go = np.uint8(g_old)
            s = (old_end - 1) % cap
            ps = (old_end - 1 - far) % cap
            for q in range(n_old):  # newest first, slots running down (wrapping below 0)
                if q + far < n_old:
                    pb = (np.uint64(ring[ps]) >> one) * ub
                    prefetchw(out, pb)
                    prefetchw(out, pb + ub - one)
                ps = ps - 1 if ps > 0 else cap - 1
                pix = np.uint64(ring[s]) >> one
                s = s - 1 if s > 0 else cap - 1
                if mark[pix] != go:
                    mark[pix] = go
                    base = pix * ub
                    for c in range(ub):
                        out[base + c] = 0.0
        gn = np.uint8(g_new)
        m = 0
        ucount = np.uint64(count)
        for c in range(bins - 1, -1, -1):  # segment c: newest-first ranks [sizes[c-1], sizes[c])
            lo = np.uint64(count - sizes[c])
            hi = np.uint64(count - (sizes[c - 1] if c > 0 else 0))
            uc = np.uint64(c)
            nch = bins - c
            for i in range(lo, hi):
                j = i + ufar
                if j < ucount:
                    pj = np.uint64(codes[j]) >> one
                    prefetchw(out, pj * ub + uc)
                    prefetchw(mark, pj)
                code = np.uint64(codes[i])
                pix = code >> one
                touched[np.uint64(m)] = np.int64(pix)
                m += 1 if mark[pix] != gn else 0
                mark[pix] = gn
                add_run(out, pix * ub + uc, nch, np.float32(np.int64(code & one) * 2 - 1))
        if write_ring and cap > 0:
            ws = (new_end - count) % cap
            for i in range(count):
                ring[ws] = codes[i]
                ws = ws + 1 if ws + 1 < cap else 0
        res[0] = m
        return -1

    return {"sum": stack_sum, "latest": stack_latest, "clear": clear,
            "channel_planes": channel_planes,
            "channel_counts": channel_counts, "lut_image": lut_image,
            "ring_update": ring_update, "rebuild_sum": rebuild_sum}


def _prefetch_intrinsic():
    """``prefetchw(array, index)``: a numba intrinsic emitting LLVM's ``llvm.prefetch`` (write,
    high locality) for ``array[index]``; no bounds check (a prefetch never faults)."""
    from llvmlite import ir
    from numba.core import cgutils, types
    from numba.extending import intrinsic

    @intrinsic
    def prefetchw(typingctx, arr, idx):
        def codegen(context, builder, signature, args):
            aryty = signature.args[0]
            ary = context.make_array(aryty)(context, builder, args[0])
            ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]],
                                           wraparound=False)
            i8p = ir.IntType(8).as_pointer()
            i32 = ir.IntType(32)
            fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
            builder.call(fn, [builder.bitcast(ptr, i8p), i32(1), i32(3), i32(1)])
            return context.get_dummy_value()

        return types.void(arr, idx), codegen

    return prefetchw


_KERNELS = LazyKernels(_build)


def load():
    """The kernels dict, or None when numba is unavailable (reason in :func:`error`)."""
    return _KERNELS.load()


def error():
    """Why the numba stack kernels are unavailable (None when they loaded)."""
    return _KERNELS.error()


class KernelStacker:
    """Reusable state for the kernels: pixel marks, the touched list, the last output."""

    def __init__(self, width: int, height: int, bins: int) -> None:
        self.width, self.height, self.bins = int(width), int(height), int(bins)
        self.mark = np.zeros(self.width * self.height, dtype=np.uint8)  # all zero between calls
        self.touched = np.zeros(0, dtype=np.int64)
        self.m = 0

    def run(self, kernels, mode: str, ev: np.ndarray, sizes: np.ndarray, flat_out: np.ndarray,
            clear_previous: bool) -> None:
        """Write the stack of ``ev`` into ``flat_out`` (zeroed, or holding our previous output)."""
        if clear_previous and self.m:
            kernels["clear"](flat_out, self.touched, self.m, self.bins)
        self.m = 0
        if self.touched.shape[0] < ev.shape[0]:
            self.touched = np.zeros(max(ev.shape[0], 1024), dtype=np.int64)
        self.m = int(kernels[mode](ev["x"], ev["y"], ev["polarity"], self.width, sizes, flat_out,
                                   self.mark, self.touched))
