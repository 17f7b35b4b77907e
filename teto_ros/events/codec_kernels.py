"""Optional numba kernels for the evt3, libcaer_cmp and libcaer decoders (one pass over the words).

Imported lazily by :func:`load` (so ``import teto_ros.events.codecs`` does not pay for numba);
the numpy decoders in :mod:`.evt3` / :mod:`.libcaer` are the fallback when numba is missing or
fails to load. The kernels implement exactly the semantics of the per-word reference decoders
in :mod:`.reference` (sync, rollover threshold, triggers, reserved words, geometry filter,
fault counting, state across messages) and are tested against them.

Why numba: the numpy decoders need tens of numpy calls per ~1 ms packet (~4-5 k events), so
per-call overhead caps them; one compiled pass does about ten times better (``teto bench io``).

Kernel interface (all integers int64):

- ``evt3_decode(buf uint8[:], st int64[10], width, height, time_base, faults int64[6])
  -> (events, triggers, any_fault)``; ``st`` is the decoder state, updated in place:
  ``[synced, seen_high, high_raw, rollovers, low, y, base_x, vpol, has_last, last_t_ns]``.
- ``cmp_decode(buf uint8[:], st int64[2], width, height, time_base, faults int64[6])
  -> (events, any_fault)``; ``st = [has_last, last_t_ns]``.
- ``libcaer_decode(buf uint8[:], st int64[2], width, height, time_base, faults)
  -> (events, any_fault)``; ``st = [has_last, last_t_ns]``; zero geometry: no bounds check.
- ``faults`` (int64[6], zeroed by the kernel): counts in the order of :data:`FAULT_NAMES`.

Compiled with ``cache=True`` and loaded by :class:`~.lazy_kernels.LazyKernels` (its cache-dir
rule: ``__pycache__`` here, else ``$NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import numpy as np

from .lazy_kernels import LazyKernels, jit
from .types import EVENT_DTYPE, TRIGGER_DTYPE

FAULT_NAMES = ("odd_byte_count", "out_of_bounds", "reserved_words", "unsynced_words",
               "time_backwards", "invalid_events")   # == codec_common.KERNEL_FAULTS


def _build():
    EV = EVENT_DTYPE
    TR = TRIGGER_DTYPE
    POPC = np.bitwise_count(np.arange(4096, dtype=np.uint16)).astype(np.int64)
    # events a word can emit, indexed by the whole 16-bit word (count pass without branches)
    wv = np.arange(1 << 16, dtype=np.uint16)
    wt = wv >> 12
    CNT3 = np.where(wt == 2, 1, np.where(wt == 4, POPC[wv & 0xFFF], np.where(
        wt == 5, POPC[wv & 0xFF], 0))).astype(np.uint8)          # evt3: ADDR_X, VECT_12, VECT_8
    CNTC = np.where(wt == 3, 1, np.where(wt == 5, POPC[wv & 0xFF], 0)).astype(np.uint8)  # cmp
    del wv, wt
    from numba import njit

    @njit(inline="always")
    def begin(buf, faults, word):
        """Zero ``faults``, count a partial word; returns the number of whole words."""
        nb = buf.shape[0]
        n = nb // word
        for i in range(faults.shape[0]):
            faults[i] = 0
        if n * word != nb:
            faults[0] = 1
        return n

    @njit(inline="always")
    def word16(buf, i):
        return np.int64(buf[2 * i]) | (np.int64(buf[2 * i + 1]) << 8)

    @njit(inline="always")
    def put(ev, k, x, y, p, t):
        r = ev[k]
        r.x = x
        r.y = y
        r.polarity = p
        r.t = t

    @njit(inline="always")
    def order(t, has_last, last_t, back):
        """An event at ``t`` was kept: ``(back, last_t)`` updated (back + 1 if t went back)."""
        if has_last != 0 and t < last_t:
            back += 1
        return back, t

    @njit(inline="always")
    def vector(ev, k, m, nbits, base, fixed, limit, along_x, p, t):
        """The set bits b of the ``nbits``-bit mask ``m`` as events at ``base + b`` (mod 2^16)
        along x (``along_x``) or y, the other coordinate ``fixed``; those at or beyond
        ``limit`` are dropped. Every bit is stored and ``k`` advanced by the kept ones (``ev``
        has slack). Returns ``(k, kept, dropped)``."""
        if base + nbits <= limit and base + nbits <= 0x10000:   # all inside
            for b in range(nbits):
                if along_x:
                    put(ev, k, base + b, fixed, p, t)
                else:
                    put(ev, k, fixed, base + b, p, t)
                k += (m >> b) & 1
            return k, POPC[m], 0
        kept = 0
        dropped = 0
        for b in range(nbits):
            bit = (m >> b) & 1
            c = (base + b) & 0xFFFF
            if along_x:
                put(ev, k, c, fixed, p, t)
            else:
                put(ev, k, fixed, c, p, t)
            keep = bit if c < limit else 0
            k += keep
            kept += keep
            dropped += bit - keep
        return k, kept, dropped

    @njit(inline="always")
    def tally(faults, oob, res, uns, back, inval):
        """Store the counts in the order of :data:`FAULT_NAMES` (``faults[0]``, a partial word,
        is set by :func:`begin`); returns their sum (non-zero: some fault)."""
        faults[1] = oob
        faults[2] = res
        faults[3] = uns
        faults[4] = back
        faults[5] = inval
        return faults[0] + oob + res + uns + back + inval

    @njit(inline="always")
    def emit(ev, k, x, y, p, t, width, height, has_last, last_t, back, oob):
        """One addressed event at ``(x, y)``: stored when inside ``width`` x ``height``, else
        counted out of bounds. Returns ``(k, has_last, last_t, back, oob)`` updated."""
        if x < width and y < height:
            put(ev, k, x, y, p, t)
            k += 1
            back, last_t = order(t, has_last, last_t, back)
            has_last = 1
        else:
            oob += 1
        return k, has_last, last_t, back, oob

    @njit(inline="always")
    def emit_vector(ev, k, m, nbits, base, fixed, fixed_limit, limit, along_x, p, t, has_last,
                    last_t, back, oob):
        """A vector word's events (:func:`vector`), all out of bounds when ``fixed`` is at
        or beyond ``fixed_limit``. Returns ``(k, has_last, last_t, back, oob)`` updated."""
        if m != 0:
            if fixed >= fixed_limit:
                oob += POPC[m]
            else:
                k, kept, dropped = vector(ev, k, m, nbits, base, fixed, limit, along_x, p, t)
                oob += dropped
                if kept != 0:
                    back, last_t = order(t, has_last, last_t, back)
                    has_last = 1
        return k, has_last, last_t, back, oob

    @jit
    def evt3_decode(buf, st, width, height, time_base, faults):
        n = begin(buf, faults, 2)
        # pass 1 (branch-free): upper bounds on events and triggers
        ne = 0
        ntr = 0
        for i in range(n):
            w = word16(buf, i)
            ne += CNT3[w]
            ntr += (w >> 12) == 10
        ev = np.empty(ne + 12, EV)      # + slack: vector bits are stored before the check
        tr = np.empty(ntr, TR)
        synced = st[0]
        seen_high = st[1]
        high = st[2]
        roll = st[3]
        low = st[4]
        y = st[5]
        base_x = st[6]
        vpol = st[7]
        has_last = st[8]
        last_t = st[9]
        k = 0
        kt = 0
        oob = 0
        res = 0
        uns = 0
        back = 0
        i = 0
        # start-up: only time words count until TIME_HIGH then TIME_LOW
        while synced == 0 and i < n:
            w = word16(buf, i)
            typ = w >> 12
            if typ == 8:
                h = w & 0xFFF
                if high - h >= 2048:                       # evt3.ROLLOVER_MIN_DROP
                    roll += 1
                high = h
                seen_high = 1
            elif typ == 6:
                low = w & 0xFFF
                if seen_high != 0:
                    synced = 1
            else:
                uns += 1
            i += 1
        t = time_base + 1000 * ((roll << 24) + (high << 12) + low)
        # synced: one switch per word (most frequent types first)
        while i < n:
            w = word16(buf, i)
            i += 1
            typ = w >> 12
            if typ == 0:                                   # ADDR_Y
                y = w & 0x7FF
            elif typ == 3:                                 # VECT_BASE_X
                base_x = w & 0x7FF
                vpol = (w >> 11) & 1
            elif typ == 6:                                 # TIME_LOW
                low = w & 0xFFF
                t = time_base + 1000 * ((roll << 24) + (high << 12) + low)
            elif typ == 5 or typ == 4:                     # VECT_8 / VECT_12
                nbits = 8 if typ == 5 else 12
                k, has_last, last_t, back, oob = emit_vector(
                    ev, k, w & ((1 << nbits) - 1), nbits, base_x, y, height, width, True, vpol, t,
                    has_last, last_t, back, oob)
                base_x = (base_x + nbits) & 0xFFFF
            elif typ == 2:                                 # ADDR_X
                k, has_last, last_t, back, oob = emit(ev, k, w & 0x7FF, y, (w >> 11) & 1, t, width,
                                                      height, has_last, last_t, back, oob)
            elif typ == 8:                                 # TIME_HIGH
                h = w & 0xFFF
                if high - h >= 2048:                       # evt3.ROLLOVER_MIN_DROP
                    roll += 1
                high = h
                seen_high = 1
                t = time_base + 1000 * ((roll << 24) + (high << 12) + low)
            elif typ == 10:                                # EXT_TRIGGER
                q = tr[kt]
                q.t = t
                q.channel = (w >> 8) & 0xF
                q.edge = w & 1
                kt += 1
            elif typ == 1 or typ == 9 or typ == 11 or typ == 12 or typ == 13:
                res += 1
            # 0x7, 0xE, 0xF: ignored
        st[0] = synced
        st[1] = seen_high
        st[2] = high
        st[3] = roll
        st[4] = low
        st[5] = y
        st[6] = base_x
        st[7] = vpol
        st[8] = has_last
        st[9] = last_t
        return ev[:k], tr[:kt], tally(faults, oob, res, uns, back, 0)

    @jit
    def cmp_decode(buf, st, width, height, time_base, faults):
        n = begin(buf, faults, 2)
        ne = 0
        for i in range(n):
            ne += CNTC[word16(buf, i)]
        ev = np.empty(ne + 8, EV)
        has_last = st[0]
        last_t = st[1]
        high = 0
        low = 0
        x = 0
        base_y = 0
        vpol = 0
        t = time_base
        k = 0
        oob = 0
        res = 0
        back = 0
        for i in range(n):
            w = word16(buf, i)
            typ = w >> 12
            if typ == 3:                                   # ADDR_Y: emit
                k, has_last, last_t, back, oob = emit(ev, k, x, w & 0x7FF, (w >> 11) & 1, t, width,
                                                      height, has_last, last_t, back, oob)
            elif typ == 2:                                 # ADDR_X
                x = w & 0x7FF
            elif typ == 1:                                 # TIME_LOW
                low = w & 0xFFF
                t = time_base + 1000 * ((high << 12) | low)
            elif typ == 5:                                 # VECT_8
                k, has_last, last_t, back, oob = emit_vector(
                    ev, k, w & 0xFF, 8, base_y, x, width, height, False, vpol, t, has_last, last_t,
                    back, oob)
                base_y = (base_y + 8) & 0xFFFF
            elif typ == 0:                                 # TIME_HIGH
                high = w & 0xFFF
                t = time_base + 1000 * ((high << 12) | low)
            elif typ == 4:                                 # VECT_BASE_Y
                base_y = w & 0x7FF
                vpol = (w >> 11) & 1
            else:
                res += 1
        st[0] = has_last
        st[1] = last_t
        return ev[:k], tally(faults, oob, res, 0, back, 0)

    @jit
    def libcaer_decode(buf, st, width, height, time_base, faults):
        n = begin(buf, faults, 8)
        ev = np.empty(n, EV)
        check = width > 0 and height > 0
        roll = 0
        prev = 0
        k = 0
        inval = 0
        oob = 0
        for i in range(n):
            o = 8 * i
            d = (np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8) | (np.int64(buf[o + 2]) << 16)
                 | (np.int64(buf[o + 3]) << 24))
            ts = (np.int64(buf[o + 4]) | (np.int64(buf[o + 5]) << 8) | (np.int64(buf[o + 6]) << 16)
                  | (np.int64(buf[o + 7]) << 24))
            if ts >= 0x80000000:
                ts -= 0x100000000                          # int32
            if i > 0 and ts < prev:                        # rollover: +2^31 us
                roll += 1
            prev = ts
            if (d & 1) == 0:
                inval += 1
                continue
            x = (d >> 17) & 0x7FFF
            y = (d >> 2) & 0x7FFF
            if check and (x >= width or y >= height):
                oob += 1
                continue
            r = ev[k]
            r.x = x
            r.y = y
            r.polarity = (d >> 1) & 1
            r.t = time_base + 1000 * (ts + (roll << 31))
            k += 1
        back = 0
        if k > 0:
            if st[0] != 0 and ev[0].t < st[1]:
                back = 1
            st[0] = 1
            st[1] = ev[k - 1].t
        return ev[:k], tally(faults, oob, 0, 0, back, inval)

    return {"evt3_decode": evt3_decode, "cmp_decode": cmp_decode, "libcaer_decode": libcaer_decode}


def _warm(k) -> None:
    """Compile (or load from the cache) every specialisation the decoders use: read-only
    (bytes) and writable (numpy) payload buffers."""
    st10 = np.zeros(10, np.int64)
    st2 = np.zeros(2, np.int64)
    fa = np.zeros(len(FAULT_NAMES), np.int64)
    raw = np.array([0x8001, 0x6002, 0x0003, 0x2004, 0x3010, 0x4FFF, 0x5001, 0xA101],
                   "<u2").tobytes()
    for buf in (np.frombuffer(raw, np.uint8), np.frombuffer(raw, np.uint8).copy()):
        k["evt3_decode"](buf, st10, 64, 64, 0, fa)
        k["cmp_decode"](buf, st2, 64, 64, 0, fa)
        k["libcaer_decode"](buf, st2, 64, 64, 0, fa)


_KERNELS = LazyKernels(_build, _warm)
_STATE = _KERNELS.state


def load():
    """The compiled kernels (dict), or None when numba is unavailable (see :func:`error`)."""
    return _KERNELS.load()


def available() -> bool:
    """Whether the numba kernels loaded (see :func:`error` for why not).

    Returns:
        True when the kernels can be used.
    """
    return load() is not None


def error() -> str | None:
    """Why numba kernels are unavailable (None when they loaded)."""
    load()
    return _KERNELS.error()


def compile_seconds() -> float | None:
    """Seconds the first :func:`load` took (import + compile or cache load + warm-up)."""
    return _KERNELS.compile_seconds()
