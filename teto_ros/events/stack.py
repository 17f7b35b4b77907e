"""The TETO exponential event stack (paper Sec. 3 and appendix: N = 300 000, B = 10).

Definition implemented here
---------------------------
Given the events *before* time t (oldest first), keep the most recent ``n``. Stack ``b``
(``b = 1..B``, output channel ``b - 1``) holds the most recent ``n // 2**(B - b)`` events
(floor division; channel ``B - 1`` holds all ``n``, channel 0 the newest ``n // 2**(B-1)``),
each accumulated into a one-channel polarity image:

- ``mode="sum"``: ``+1`` per ON event, ``-1`` per OFF event, summed per pixel;
- ``mode="latest"``: the polarity (``+1``/``-1``) of the newest event at that pixel within the
  stack, 0 where the stack has no event at that pixel.

Fewer than ``n`` events: stack ``b`` takes the ``min(count, n // 2**(B-b))`` most recent
events, so the stacks stay nested suffixes; the largest stacks then all hold every event
and are equal. No events: all zeros.

Output: ``(H, W, B)`` float32, C-contiguous (channels last, as the paper writes
``E_t in R^{H x W x B}``). ``np.transpose(out, (2, 0, 1))`` gives the channels-first view.

Algorithm (one pass, no per-event Python)
-----------------------------------------
Because stacks are nested suffixes, channel ``c`` = sum of events in the newest ``s_c``
events. The events of the age segment ``[s_{j-1}, s_j)`` (newest-first rank) contribute to
channels ``j..B-1``; expanding every event into its channels costs
``sum_c s_c ~= 2 n`` entries (each older half contributes one entry, the next quarter two,
...). These (flat index, weight) pairs are scattered with one C scatter-add
(scipy's ``coo_todense``, falling back to ``np.add.at``) straight into the zeroed float32
output, event-major so each event touches one cache line. ``mode="latest"`` first keeps
only the newest event of each pixel (an order-independent scatter/gather with a fix-up
pass, see :func:`latest_per_pixel`), because the newest event of a pixel inside a suffix
is the newest event of that pixel overall whenever the suffix contains one.
"""

from __future__ import annotations

import ctypes
import sys
import threading

import numpy as np

try:  # C scatter-add into a dense array (part of scipy, which the project pins)
    from scipy.sparse._sparsetools import coo_todense as _coo_todense
except Exception:  # pragma: no cover - exercised only without scipy
    _coo_todense = None


class RepresentationError(ValueError):
    """Bad input to an event representation (stack, mask, rendering)."""


MODES = ("sum", "latest")


def _check_events(events, what: str) -> np.ndarray:
    if not isinstance(events, np.ndarray) or events.dtype.names is None:
        got = events.dtype if isinstance(events, np.ndarray) else type(events).__name__
        raise RepresentationError(f"{what}: expected a structured event array (EVENT_DTYPE), got "
                                  f"{got}")
    missing = [f for f in ("x", "y", "polarity") if f not in events.dtype.names]
    if missing:
        raise RepresentationError(f"{what}: event array lacks field(s) {missing}")
    if events.ndim != 1:
        raise RepresentationError(f"{what}: expected a 1-D event array, got shape {events.shape}")
    return events


def _check_geometry(width, height, what: str) -> tuple[int, int]:
    width, height = int(width), int(height)
    if width < 1 or height < 1 or width > 65536 or height > 65536:
        raise RepresentationError(f"{what}: bad sensor geometry {width}x{height}")
    return width, height


def pixel_index(events: np.ndarray, width: int, height: int, what: str = "events",
                scale: int = 1) -> np.ndarray:
    """Flat pixel index ``(y * width + x) * scale`` of every event (int32, or int64 if large).

    Raises :class:`RepresentationError` naming the first event outside the sensor.
    """
    width, height = _check_geometry(width, height, what)
    _check_events(events, what)
    n = events.shape[0]
    dt = np.int32 if width * height * scale < 2**31 else np.int64
    if n == 0:
        return np.empty(0, dtype=dt)
    x = events["x"]
    y = events["y"]
    if int(x.max()) >= width or int(y.max()) >= height:
        bad = np.flatnonzero((x >= width) | (y >= height))[0]
        raise RepresentationError(
            f"{what}: event {bad} at (x={int(x[bad])}, y={int(y[bad])}) is outside the "
            f"{width}x{height} sensor"
        )
    pix = y.astype(dt)
    pix *= width * scale
    if scale == 1:
        pix += x
    else:
        pix += x.astype(dt) * scale
    return pix


def latest_per_pixel(pix: np.ndarray, npix: int, key: np.ndarray | None = None) -> np.ndarray:
    """Boolean mask marking, for every pixel present in ``pix``, its newest event.

    "Newest" is the largest ``key`` (e.g. event times; ties go to the later index in
    practice), or the largest index when ``key`` is None. Exactly one event per distinct
    pixel is marked. Works whatever order numpy applies duplicate fancy-index writes in:
    a scatter/gather is followed by fix-up passes until no event beats its pixel's
    recorded winner (one check in the usual sequential case).
    """
    n = pix.shape[0]
    # no reset needed: read only where written
    win = _scratch(npix, np.int64 if n >= 2**31 else np.int32)
    ar = np.arange(n, dtype=win.dtype)
    win[pix] = ar
    cur = win[pix]
    while True:
        if key is None:
            better = ar > cur
        else:
            kc = key[cur]
            better = (key > kc) | ((key == kc) & (ar > cur))
        if not better.any():
            break
        sel = np.flatnonzero(better)
        win[pix[sel]] = ar[sel]
        cur = win[pix]
    return cur == ar


def stack_sizes(n: int = 300_000, bins: int = 10, count: int | None = None) -> list[int]:
    """Events per stack, channel 0 (newest, smallest) first: ``min(count, n // 2**(B-1-c))``."""
    n, bins = int(n), int(bins)
    sizes = [n >> (bins - 1 - c) for c in range(bins)]
    if count is not None:
        sizes = [min(int(count), s) for s in sizes]
    return sizes


def stack_times(events: np.ndarray, n: int = 300_000, bins: int = 10) -> np.ndarray:
    """``(B, 2)`` int64 ``[t_first, t_last]`` (ns) of the events in each stack.

    A stack with no event gets ``[t_newest, t_newest]``; no events at all is an error.
    """
    _check_events(events, "stack_times")
    if events.shape[0] == 0:
        raise RepresentationError("stack_times: no events")
    ev = events[-int(n):]
    t = ev["t"]
    out = np.empty((int(bins), 2), dtype=np.int64)
    out[:, 1] = t[-1]
    for c, s in enumerate(stack_sizes(n, bins, len(ev))):
        out[c, 0] = t[len(ev) - s] if s > 0 else t[-1]
    return out


def _zero(out: np.ndarray) -> None:
    if out.flags.c_contiguous and out.nbytes > (1 << 20):
        # non-temporal stores: faster than numpy's fill
        ctypes.memset(out.ctypes.data, 0, out.nbytes)
    else:
        out.fill(0)


_ZEROS: dict = {}
_LOCAL = threading.local()


_HUGE = 2 << 20  # a transparent huge page on x86-64 Linux


def huge_page_zeros(shape, dtype=np.float32) -> np.ndarray:
    """A zeroed C-contiguous array whose memory starts on a 2 MiB boundary and is advised
    for transparent huge pages (``madvise(MADV_HUGEPAGE)``; Linux; ignored elsewhere).

    For the large stack outputs: their updates are scattered over tens of MB, and with
    4 KiB pages most of them miss the TLB (about 30 % more time, docs/benchmarks.md). numpy
    advises only the 2 MiB-aligned interior of an allocation, and whether a region gets huge
    pages is decided when it is first touched; this array is aligned and advised as a whole.
    The kernel may still back parts with 4 KiB pages (``teto bench stack`` reports how much
    was huge: ``huge_page_kb``).
    Smaller arrays (< 4 MiB) are plain ``np.zeros``.
    """
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if nbytes < 2 * _HUGE:
        return np.zeros(shape, dtype=dtype)
    raw = np.zeros(nbytes + 2 * _HUGE, dtype=np.uint8)
    off = (-raw.ctypes.data) % _HUGE
    a = raw[off:off + nbytes]
    if sys.platform.startswith("linux"):  # the advice number is Linux's (MADV_HUGEPAGE = 14)
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            size = (nbytes + _HUGE - 1) // _HUGE * _HUGE  # within raw: off + size <= its end
            libc.madvise(ctypes.c_void_p(a.ctypes.data), ctypes.c_size_t(size), ctypes.c_int(14))
        except (OSError, AttributeError):  # pragma: no cover - no libc symbol table
            pass
    return a.view(dtype).reshape(shape)


def _scratch(n: int, dtype) -> np.ndarray:
    """A per-thread reusable uninitialised array (avoids fresh-page faults on every call)."""
    cache = getattr(_LOCAL, "cache", None)
    if cache is None:
        cache = _LOCAL.cache = {}
    key = np.dtype(dtype)
    a = cache.get(key)
    if a is None or a.shape[0] < n:
        a = cache[key] = np.empty(n, dtype=key)
    return a[:n]


def _zeros_cached(n: int, dtype) -> np.ndarray:
    dtype = np.dtype(dtype)
    z = _ZEROS.get(dtype)
    if z is None or z.shape[0] < n:
        z = np.zeros(max(n, 1 << 16), dtype=dtype)
        z.setflags(write=False)
        _ZEROS[dtype] = z
    return z[:n]


def scatter_add(flat_out: np.ndarray, idx: np.ndarray, weights: np.ndarray) -> None:
    """``flat_out[idx] += weights`` with duplicates accumulated (C loop, no Python per entry)."""
    if idx.shape[0] == 0:
        return
    if (_coo_todense is not None and flat_out.flags.c_contiguous
        and weights.dtype == flat_out.dtype):
        idx = np.ascontiguousarray(idx)
        _coo_todense(1, flat_out.shape[0], idx.shape[0], _zeros_cached(idx.shape[0], idx.dtype),
                     idx,
                     np.ascontiguousarray(weights), flat_out, 0)
    else:  # pragma: no cover - fallback without scipy
        np.add.at(flat_out, idx, weights.astype(flat_out.dtype, copy=False))


def _check_params(what: str, width, height, n, bins, mode) -> tuple[int, int, int, int]:
    width, height = _check_geometry(width, height, what)
    n, bins = int(n), int(bins)
    if n < 1:
        raise RepresentationError(f"{what}: n must be >= 1, got {n}")
    if not 1 <= bins <= 30:
        raise RepresentationError(f"{what}: bins must be in 1..30, got {bins}")
    if mode not in MODES:
        raise RepresentationError(f"{what}: mode must be one of {MODES}, got {mode!r}")
    return width, height, n, bins


def _stack_entries(events, width: int, height: int, n: int, bins: int, mode: str, what: str):
    """(flat index into the (H, W, B) output, float32 weight) pairs of the stack, event-major."""
    ev = events[-n:] if events.shape[0] > n else events
    count = ev.shape[0]
    pix = pixel_index(ev, width, height, what)
    if count == 0:
        return pix, np.empty(0, dtype=np.float32)
    w = ev["polarity"].astype(np.float32)
    w *= 2.0
    w -= 1.0
    if mode == "latest":
        keep = latest_per_pixel(pix, width * height)
    if width * height * bins >= 2**31:
        pix = pix.astype(np.int64)
    pixb = pix
    pixb *= bins  # flat index of channel 0 in the (H, W, B) output
    sizes = stack_sizes(n, bins, count)
    # age segments, oldest first: segment j = events with newest-first rank in [s_{j-1}, s_j)
    segs = []
    for j in range(bins - 1, -1, -1):
        hi = count - (sizes[j - 1] if j > 0 else 0)
        lo = count - sizes[j]
        if hi <= lo:
            continue
        p, ww = pixb[lo:hi], w[lo:hi]
        if mode == "latest":
            k = keep[lo:hi]
            p, ww = p[k], ww[k]
        if p.shape[0]:
            segs.append((j, p, ww))
    total = sum(p.shape[0] * (bins - j) for j, p, _ in segs)
    idx = np.empty(total, dtype=pixb.dtype)
    wts = np.empty(total, dtype=np.float32)
    o = 0
    for j, p, ww in segs:
        m = p.shape[0] * (bins - j)
        iv = idx[o:o + m].reshape(p.shape[0], bins - j)  # event-major: one row per event
        wv = wts[o:o + m].reshape(p.shape[0], bins - j)
        for c in range(j, bins):  # column writes: fast strided loops (broadcasting would not be)
            np.add(p, c, out=iv[:, c - j])
            wv[:, c - j] = ww
        o += m
    return idx, wts


def exp_stack(
    events: np.ndarray,
    width: int,
    height: int,
    n: int = 300_000,
    bins: int = 10,
    mode: str = "sum",
    out: np.ndarray | None = None,
) -> np.ndarray:
    """The exponential event stack ``(H, W, B)`` float32 of the newest ``n`` of ``events``.

    ``events``: EVENT_DTYPE array, oldest first (the events before the stack time t).
    ``out``: optional preallocated ``(H, W, B)`` float32 C-contiguous array to fill
    (avoids fresh-page faults; it is zeroed first). See the module doc for the definition.
    For repeated stacks of one stream, :class:`ExpStacker` is faster.
    """
    what = "exp_stack"
    _check_events(events, what)
    width, height, n, bins = _check_params(what, width, height, n, bins, mode)
    shape = (height, width, bins)
    if out is None:
        # calloc: the kernel zero-fills pages on first touch
        out = np.zeros(shape, dtype=np.float32)
    elif out.shape != shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise RepresentationError(
            f"{what}: out must be a C-contiguous float32 array of shape {shape}, got {out.dtype} "
            f"{out.shape}"
        )
    else:
        _zero(out)
    kernels = _kernels()
    if kernels is not None:
        ev = _kernel_events(events, width, height, n, what)
        st = _kernel_state(width, height, bins)
        st.run(kernels, mode, ev, np.asarray(stack_sizes(n, bins, ev.shape[0]), np.int64),
               out.reshape(-1),
               clear_previous=False)
        return out
    idx, wts = _stack_entries(events, width, height, n, bins, mode, what)
    scatter_add(out.reshape(-1), idx, wts)
    return out


def _kernels():
    """The numba stack kernels (see :mod:`.stack_kernels`), or None: then the numpy path runs.

    ``TETO_STACK_BACKEND=numpy`` forces the numpy path (used by the tests to compare both).
    """
    import os

    if os.environ.get("TETO_STACK_BACKEND", "auto") == "numpy":
        return None
    from . import stack_kernels

    return stack_kernels.load()


def _kernel_events(events, width: int, height: int, n: int, what: str) -> np.ndarray:
    ev = events[-n:] if events.shape[0] > n else events
    pixel_index(ev[:0], width, height, what)  # dtype checks
    if ev.shape[0] and (int(ev["x"].max()) >= width or int(ev["y"].max()) >= height):
        pixel_index(ev, width, height, what)  # raises the out-of-bounds error with details
    return ev


def _kernel_state(width: int, height: int, bins: int):
    from .stack_kernels import KernelStacker

    cache = getattr(_LOCAL, "kstate", None)
    if cache is None:
        cache = _LOCAL.kstate = {}
    st = cache.get((width, height, bins))
    if st is None:
        cache.clear()  # one geometry per thread at a time: bounded memory
        st = cache[(width, height, bins)] = KernelStacker(width, height, bins)
    return st


class ExpStacker:
    """Repeated :func:`exp_stack` for one geometry, touching only what changed since last time.

    ``stacker(events)`` returns a **read-only** ``(H, W, B)`` float32 view of the stacker's own
    output, valid until the next call (copy it to keep it). The values equal ``exp_stack``'s.

    ``stacker(events, end=pos)`` (``pos``: the stream position just after ``events[-1]``, i.e.
    how many events of the stream came up to and including it; :meth:`EventBuffer.position`
    gives it) makes consecutive calls on one stream **incremental** (sum mode with the numba
    kernels): the stacker keeps the codes of its window in a ring of ``n`` slots and applies
    only the events that entered or left each stack since the previous call (see
    ``ring_update`` in :mod:`.stack_kernels`). It relies on ``events`` being the newest events
    of one stream; a window that does not continue the previous one (positions going back, a
    count that does not match, or the newest previous event not where the positions put it)
    is rebuilt from scratch (counted in :attr:`rebuilds`). All values are integer sums of
    +-1 with ``|value| <= n < 2**24``, exact in float32, so the incremental stack is
    bit-for-bit the rebuilt one.

    When at least :attr:`rebuild_share` ``* n`` events arrived since the previous call (at
    10 M events/s and 30 Hz more than ``n``: every stack is replaced), applying the leaving
    and entering events costs more than building the window afresh, so the stacker rebuilds
    instead (``rebuild_sum`` in :mod:`.stack_kernels`: it clears only the pixels the previous
    stack wrote and adds each event once; counted in :attr:`fresh_rebuilds`). Such a rebuild
    does not fill the ring (the next call is expected to rebuild too); a later call with
    fewer new events then rebuilds once more, filling the ring, and the calls after it are
    incremental again. Sum mode without ``end`` rebuilds the same way at every call. An event
    outside the sensor raises :class:`RepresentationError`; after it the stacker may be reset
    (the next call rebuilds; its values stay right).

    In ``latest`` mode, or without numba, every call rebuilds: the entries written by the
    previous call are reset (about ``2 n`` scattered writes) instead of zeroing the whole
    37 MB output.
    """

    rebuild_share = 0.75  # rebuild when >= this share of n events arrived (docs/benchmarks.md)

    def __init__(self, width: int, height: int, n: int = 300_000, bins: int = 10,
                 mode: str = "sum") -> None:
        self.width, self.height, self.n, self.bins = _check_params(
            "ExpStacker", width, height, n, bins, mode)
        self.mode = mode
        self._out = huge_page_zeros((self.height, self.width, self.bins), np.float32)
        self._flat = self._out.reshape(-1)
        self._written: np.ndarray | None = None
        self._kstate = None  # numba rebuild path state (touched pixels of the previous call)
        self._ring: np.ndarray | None = None  # incremental path: codes pix * 2 + ON
        self._codes: np.ndarray | None = None  # the kernels' scratch: the new events' codes
        self._full_sizes: np.ndarray | None = None  # stack sizes of a window of n events
        self._count = 0  # events in the ring's window
        self._iend = 0  # internal stream position after the ring's newest event
        self._end: int | None = None  # the caller's position of that event (None: not a stream)
        self.rebuilds = 0  # incremental calls that had to rebuild (the window did not continue)
        self.fresh_rebuilds = 0  # calls served by rebuild_sum (most of the window was new)
        # rebuild_sum state: per-pixel marks (uint8 generations), the distinct pixels the
        # output holds (_m of them in _touched; -1: unknown, clear through the ring instead)
        self._mark: np.ndarray | None = None
        self._gen = 0
        self._touched: np.ndarray | None = None
        self._m = -1
        self._res = np.zeros(1, dtype=np.int64)
        self._ring_ok = True  # the ring holds the codes of the window (False after a rebuild
        # that skipped them)
        self._last_code = -1  # code pix * 2 + ON of the window's newest event

    @property
    def shape(self) -> tuple[int, int, int]:
        return self._out.shape

    def restart(self) -> None:
        """Forget the stream position: the next call rebuilds (a new stream whose positions
        start again, e.g. after a reset of the event buffer)."""
        self._end = None

    def __call__(self, events: np.ndarray, end: int | None = None) -> np.ndarray:
        what = "ExpStacker"
        _check_events(events, what)
        kernels = _kernels()
        if kernels is not None and self.mode == "sum" and self.n < 2**24:
            self._ring_call(kernels, events, end, what)
        elif kernels is not None:
            self._drop_ring()
            from .stack_kernels import KernelStacker

            if self._written is not None:  # switched from the numpy path: clear its entries
                self._flat[self._written] = 0.0
                self._written = None
            if self._kstate is None:
                self._kstate = KernelStacker(self.width, self.height, self.bins)
            ev = _kernel_events(events, self.width, self.height, self.n, what)
            self._kstate.run(kernels, self.mode, ev,
                             np.asarray(stack_sizes(self.n, self.bins, ev.shape[0]), np.int64),
                             self._flat, clear_previous=True)
        else:
            idx, wts = _stack_entries(events, self.width, self.height, self.n, self.bins,
                                      self.mode, what)
            self._drop_ring()
            if self._kstate is not None and self._kstate.m:
                self._out.fill(0.0)
                self._kstate = None
            if self._written is not None:
                self._flat[self._written] = 0.0
            scatter_add(self._flat, idx, wts)
            self._written = idx
        view = self._out.view()
        view.flags.writeable = False
        return view

    def _drop_ring(self) -> None:
        """Leave the incremental path: clear what the ring's window wrote."""
        if self._ring is not None and self._count:
            self._out.fill(0.0)
        self._ring, self._count, self._end = None, 0, None
        self._m = -1

    def _gens(self) -> tuple[int, int]:
        """Two mark values that no pixel's mark holds (zeroing the marks when they run out)."""
        if self._mark is None:
            self._mark = np.zeros(self.width * self.height, dtype=np.uint8)
            self._gen = 0
        if self._gen + 2 > 255:
            self._mark.fill(0)
            self._gen = 0
        self._gen += 2
        return self._gen, self._gen - 1

    def _continues(self, ev: np.ndarray, end: int, k: int) -> bool:
        """Whether ``ev`` (the new window, ending at ``end``) continues the ring's window."""
        if self._end is None or k < 0 or ev.shape[0] != min(self.n, self._count + k):
            return False
        if k >= ev.shape[0] or self._count == 0:
            return True  # nothing of the old window is left in the new one
        return self._code(ev[ev.shape[0] - 1 - k]) == self._last_code  # the old newest event

    def _sizes(self, count: int) -> np.ndarray:
        """``stack_sizes`` of a window of ``count`` events, int64 (a full window's is kept)."""
        if count >= self.n:
            if self._full_sizes is None:
                self._full_sizes = np.asarray(stack_sizes(self.n, self.bins), np.int64)
            return self._full_sizes
        return np.asarray(stack_sizes(self.n, self.bins, count), np.int64)

    def _code(self, e) -> int:
        return (int(e["y"]) * self.width + int(e["x"])) * 2 + (1 if e["polarity"] else 0)

    def _ring_call(self, kernels, events: np.ndarray, end: int | None, what: str) -> None:
        if self._kstate is not None or self._written is not None:  # switched from a rebuild path
            self._out.fill(0.0)
            self._kstate, self._written = None, None
        if self._ring is None:
            dt = np.uint32 if self.width * self.height < 2**31 else np.int64
            self._ring = np.zeros(self.n, dtype=dt)
            self._count, self._iend, self._end, self._ring_ok = 0, 0, None, True
        ev = events[-self.n:] if events.shape[0] > self.n else events
        pixel_index(ev[:0], self.width, self.height, what)  # field dtype checks
        count_new = ev.shape[0]
        k = None
        if end is not None:
            end = int(end)
            if end < count_new:
                raise RepresentationError(
                    f"{what}: end={end} is before the start of the {count_new} events given")
            if self._end is not None and self._continues(ev, end, end - self._end):
                k = end - self._end
            elif self._end is not None:
                self.rebuilds += 1
        rebuild = k is None
        if rebuild:  # every old event leaves (k >= count_new), all given ones enter
            k = max(count_new, 1)
        sn = self._sizes(count_new)
        many = k >= self.rebuild_share * self.n
        if rebuild or many or not self._ring_ok:
            # fill the ring only where the next call may be incremental
            self._fresh_rebuild(kernels, ev, sn, k, end is not None and not many, what)
        else:
            m = min(k, count_new)
            so = self._sizes(self._count)
            new = ev[count_new - m:]
            if self._codes is None or self._codes.shape[0] < m:
                self._codes = np.empty(self.n, dtype=self._ring.dtype)
            bad = kernels["ring_update"](new, self.width, self.height, self._ring, self._iend, k,
                                         so, sn, self._count, self.bins, self._flat, self._codes)
            if bad >= 0:
                pixel_index(ev, self.width, self.height, what)  # raises, naming the event
                raise RepresentationError(f"{what}: event {count_new - m + bad} is outside the "
                                          f"{self.width}x{self.height} sensor")
            self._m = -1  # the output's pixels are no longer the listed ones
        self._iend += k
        self._count = count_new
        self._end = end
        self._last_code = self._code(ev[-1]) if count_new else -1

    def _fresh_rebuild(self, kernels, ev: np.ndarray, sizes: np.ndarray, k: int,
                       write_ring: bool, what: str) -> None:
        """Rebuild the output (and, with ``write_ring``, the ring) from the window ``ev``
        (``k`` events after the ring's window), see ``rebuild_sum``."""
        g_new, g_old = self._gens()
        if self._touched is None or self._touched.shape[0] < ev.shape[0]:
            self._touched = np.zeros(self.n, dtype=np.int64)
        if self._codes is None or self._codes.shape[0] < ev.shape[0]:
            self._codes = np.empty(self.n, dtype=self._ring.dtype)
        bad = kernels["rebuild_sum"](ev, self.width, self.height, sizes, self._flat, self._mark,
                                     g_new, g_old, self._touched, self._m, self._ring,
                                     self._iend, self._count, self._iend + k, write_ring,
                                     self._res, self._codes)
        if bad >= 0:  # nothing changed; reset to empty all the same, then raise naming it
            self._out.fill(0.0)
            self._ring, self._count, self._end, self._m = None, 0, None, -1
            pixel_index(ev, self.width, self.height, what)
            raise RepresentationError(  # a negative coordinate (pixel_index checks the maxima)
                f"{what}: event {bad} is outside the {self.width}x{self.height} sensor")
        self._m = int(self._res[0])
        self._ring_ok = write_ring
        self.fresh_rebuilds += 1


def exp_stack_torch(events: np.ndarray, width: int, height: int, n: int = 300_000,
                    bins: int = 10, mode: str = "sum", device="cpu", layout: str = "BHW"):
    """The same stack as :func:`exp_stack` as a float32 torch tensor on ``device``.

    ``layout="BHW"`` (default, channels first as a model takes it) or ``"HWB"``. The index
    work is done in numpy; the scatter-add (``index_add_``) runs on ``device``, so on a GPU
    the dense stack never crosses the bus. On CPU :func:`exp_stack` is faster.
    """
    import torch

    what = "exp_stack_torch"
    _check_events(events, what)
    width, height = _check_geometry(width, height, what)
    n, bins = int(n), int(bins)
    if n < 1 or not 1 <= bins <= 30:
        raise RepresentationError(f"{what}: need n >= 1 and bins in 1..30, got n={n}, bins={bins}")
    if mode not in MODES:
        raise RepresentationError(f"{what}: mode must be one of {MODES}, got {mode!r}")
    if layout not in ("BHW", "HWB"):
        raise RepresentationError(f"{what}: layout must be 'BHW' or 'HWB', got {layout!r}")
    hw = width * height
    out = torch.zeros(bins * hw, dtype=torch.float32, device=device)
    ev = events[-n:] if events.shape[0] > n else events
    count = ev.shape[0]
    if count:
        pix = pixel_index(ev, width, height, what).astype(np.int64)
        w = ev["polarity"].astype(np.float32) * 2.0 - 1.0
        keep = latest_per_pixel(pix, hw) if mode == "latest" else None
        idx_parts, w_parts = [], []
        for c, s in enumerate(stack_sizes(n, bins, count)):  # channel-major: c * H*W + pixel
            if s == 0:
                continue
            p, ww = pix[count - s:], w[count - s:]
            if keep is not None:
                k = keep[count - s:]
                p, ww = p[k], ww[k]
            idx_parts.append(p + c * hw)
            w_parts.append(ww)
        if idx_parts:
            idx = torch.from_numpy(np.concatenate(idx_parts)).to(device)
            out.index_add_(0, idx, torch.from_numpy(np.concatenate(w_parts)).to(device))
    out = out.view(bins, height, width)
    return out if layout == "BHW" else out.permute(1, 2, 0).contiguous()
