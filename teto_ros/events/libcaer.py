"""iniVation libcaer encodings (libcaer_cmp, libcaer), the deprecated mono encoding and the
trigger encoding: vectorised decoders, plus the libcaer_cmp encoder. libcaer_cmp and libcaer
also have numba kernels (:mod:`.codec_kernels`, used by default; ``backend=``).

libcaer_cmp (16-bit little-endian words, type = bits 15..12), self-contained per message:
  0 TIME_HIGH [11:0] dt bits 23..12, 1 TIME_LOW [11:0] dt bits 11..0, 2 ADDR_X [10:0] x,
  3 ADDR_Y [10:0] y + [11] polarity -> emits (x, y), 4 VECT_BASE_Y [10:0] y + [11] polarity,
  5 VECT_8 [7:0] valid bits -> events at base_y + i, then base_y += 8.
  All state (time, x, base y, polarity) starts at 0 in every message.
  ``t_ns = time_base + 1000 * ((high << 12) | low)``.  Types 6..15 are ignored and counted as
  ``reserved_words``. "Time going backwards": a CD event earlier than the previous CD event
  (inside the message, or against the previous message's last event); counted, events kept.

libcaer (8 bytes per event): uint32 data [0] valid, [1] polarity, [16:2] y, [31:17] x; int32 ts
  in µs. ``t_ns = time_base + 1000 * ts``; each decrease of ts inside a message adds 2^31 µs (a
  rollover), so ts decreasing never counts as "time going backwards" inside a message; a message
  whose first event is earlier than the previous message's last event counts ``time_backwards``
  (kept). Records with valid bit 0 are discarded (``invalid_events``).

mono (8 bytes per event, uint64): [31:0] dt ns, [47:32] x, [62:48] y, [63] polarity;
  ``t_ns = time_base + dt``. Decreasing times are counted as ``time_backwards`` and kept.

trigger (8 bytes per event, uint64): [31:0] dt ns, [62:48] channel, [63] edge (1 rising);
  ``t_ns = time_base + dt``.

For libcaer / mono / trigger a zero geometry disables the bounds check; otherwise events with
x >= width or y >= height are discarded (``out_of_bounds``).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from .codec_common import (BACKENDS, KERNEL_FAULTS, DecodeError, Decoded, EncodeError, as_u8,
                           bit_positions, build_events, build_triggers, check_time_base,
                           count_backwards, encoder_fields, kernel_faults, resolve_backend,
                           view_words)
from .types import EVENT_DTYPE, TRIGGER_DTYPE

C_TIME_HIGH, C_TIME_LOW, C_ADDR_X, C_ADDR_Y, C_VECT_BASE_Y, C_VECT_8 = 0, 1, 2, 3, 4, 5
CHUNK_WORDS = 1 << 15
_VOID = np.dtype((np.void, EVENT_DTYPE.itemsize))   # raw records: gathers are memcpy-fast

# _BITPOS8[m * 8 + k] = position of the k-th set bit of the 8-bit mask m (m = 0x100: ADDR_Y)
_BITPOS8 = bit_positions(8, 257)


_NO_TRIGGERS = np.zeros(0, TRIGGER_DTYPE)
_NO_TRIGGERS.flags.writeable = False     # shared empty result (nothing to write anyway)


def _empty(faults) -> Decoded:
    return Decoded(np.zeros(0, EVENT_DTYPE), np.zeros(0, TRIGGER_DTYPE), faults)


class _KernelState:
    """The numba kernel of a libcaer decoder (``backend == "numba"``) and the
    ``[has_last, last_t_ns]`` state it shares with it (``last_t_ns`` reads and sets it)."""

    def _use_kernel(self, name: str) -> None:
        self._last = np.zeros(2, np.int64)      # [has_last, last_t_ns]
        self._kern = None
        if self.backend == "numba":
            from . import codec_kernels
            self._kern = codec_kernels.load()[name]
            self._fa = np.zeros(len(KERNEL_FAULTS), np.int64)

    @property
    def last_t_ns(self) -> int | None:
        return int(self._last[1]) if self._last[0] else None

    @last_t_ns.setter
    def last_t_ns(self, value) -> None:
        self._last[0] = 0 if value is None else 1
        self._last[1] = 0 if value is None else int(value)


class LibcaerCmpDecoder(_KernelState):
    """libcaer_cmp: each ``decode`` call is self-contained (one message); only the last event
    time carries over (for ``time_backwards``). ``backend``: "auto" | "numba" | "numpy" (see
    :class:`~teto_ros.events.evt3.Evt3Decoder`)."""

    encoding = "libcaer_cmp"

    def __init__(self, width: int, height: int, backend: str | None = None):
        width, height = int(width), int(height)
        if width <= 0 or height <= 0:
            raise DecodeError(f"libcaer_cmp needs a positive geometry, got {width}x{height}",
                              encoding="libcaer_cmp", kind="bad_geometry")
        self.width, self.height = width, height
        self.backend = resolve_backend(backend, "libcaer_cmp")
        self._use_kernel("cmp_decode")

    def reset(self) -> None:
        self.last_t_ns = None

    def decode(self, payload, time_base: int = 0) -> Decoded:
        buf = as_u8(payload)
        time_base = check_time_base(time_base, "libcaer_cmp")
        if self._kern is not None:        # numba: one compiled pass
            ev, anyf = self._kern(buf, self._last, self.width, self.height, time_base, self._fa)
            return Decoded(ev, _NO_TRIGGERS, kernel_faults(self._fa) if anyf else Counter())
        faults: Counter = Counter()
        w, _ = view_words(buf, 2, "<u2", faults)
        # message-local state: high, low, x, base_y, polarity
        self._st = [0, 0, 0, 0, 0]
        n = w.shape[0]
        if n <= CHUNK_WORDS:
            return self._decode_words(w, int(time_base), faults)
        evs = []
        for a in range(0, n, CHUNK_WORDS):
            d = self._decode_words(w[a:a + CHUNK_WORDS], int(time_base), faults)
            if d.events.shape[0]:
                evs.append(d.events)
        return Decoded(np.concatenate(evs) if evs else np.zeros(0, EVENT_DTYPE),
                       np.zeros(0, TRIGGER_DTYPE), faults)

    def _decode_words(self, w, time_base, faults) -> Decoded:
        if w.shape[0] == 0:
            return _empty(faults)
        st = self._st
        typ = w >> 12
        nres = int(np.count_nonzero(typ > C_VECT_8))
        if nres:
            faults["reserved_words"] += nres
        # ---- time at each time word
        is_time = typ <= C_TIME_LOW
        tw = np.flatnonzero(is_time)
        t_all = np.empty(tw.shape[0] + 1, np.int64)
        t_all[0] = (st[0] << 12) | st[1]
        if tw.shape[0]:
            tv = (w[tw] & 0xFFF).astype(np.int64)
            ish = typ[tw] == C_TIME_HIGH
            hi = np.flatnonzero(ish)
            lo = np.flatnonzero(~ish)
            hv = np.empty(hi.shape[0] + 1, np.int64)
            hv[0] = st[0]
            hv[1:] = tv[hi]
            lv = np.empty(lo.shape[0] + 1, np.int64)
            lv[0] = st[1]
            lv[1:] = tv[lo]
            ch = np.cumsum(ish, dtype=np.int32)
            cl = np.arange(1, tw.shape[0] + 1, dtype=np.int32) - ch
            t_all[1:] = (hv[ch] << 12) | lv[cl]
            st[0], st[1] = int(hv[-1]), int(lv[-1])
        t_all = t_all * 1000 + time_base
        # ---- x at each word (ADDR_X), counted together with time words
        xw = np.flatnonzero(typ == C_ADDR_X)
        xvals = np.empty(xw.shape[0] + 1, np.int32)
        xvals[0] = st[2]
        xvals[1:] = w[xw] & 0x7FF
        st[2] = int(xvals[-1])
        comb = is_time.astype(np.uint32)
        comb[xw] = 1 << 16
        cs = np.cumsum(comb, dtype=np.uint32)
        # ---- vector base y / polarity (types 4, 5)
        vi = np.flatnonzero((typ - C_VECT_BASE_Y) <= 1)
        has_vec = False
        if vi.shape[0]:
            vt = typ[vi]
            vw = w[vi]
            isb = vt == C_VECT_BASE_Y
            inc = (~isb).astype(np.int32) * 8
            csum = np.cumsum(inc, dtype=np.int32)
            cinc = csum - inc
            bw = np.flatnonzero(isb)
            key = np.empty(bw.shape[0] + 1, np.int32)
            key[0] = st[3]
            key[1:] = (vw[bw] & 0x7FF).astype(np.int32) - cinc[bw]
            pvals = np.empty(bw.shape[0] + 1, np.uint8)
            pvals[0] = st[4]
            pvals[1:] = (vw[bw] >> 11) & 1
            cb = np.cumsum(isb, dtype=np.int32)
            st[3] = int((int(key[-1]) + int(csum[-1])) & 0xFFFF)
            st[4] = int(pvals[-1])
            sel = np.flatnonzero(~isb)
            has_vec = sel.shape[0] > 0
            vbase = (key[cb[sel]] + cinc[sel]) & 0xFFFF
            vpol = pvals[cb[sel]]
        # ---- event words: ADDR_Y (3) and VECT_8 (5)
        if has_vec:
            ev_idx = np.flatnonzero((typ == C_ADDR_Y) | (typ == C_VECT_8))
        else:
            ev_idx = np.flatnonzero(typ == C_ADDR_Y)
        if ev_idx.shape[0] == 0:
            return _empty(faults)
        c = cs[ev_idx]
        ev_x = xvals[c >> 16]
        ev_t = t_all[c & 0xFFFF]
        ev_w = w[ev_idx]
        if not has_vec:
            x, y, p = ev_x, ev_w & 0x7FF, (ev_w >> 11) & 1
            if x.max() >= self.width or y.max() >= self.height:
                keep = (x < self.width) & (y < self.height)
                faults["out_of_bounds"] += keep.shape[0] - int(np.count_nonzero(keep))
                x, y, p, ev_t = x[keep], y[keep], p[keep], ev_t[keep]
            events = build_events(x, y, p, ev_t)
        else:
            vsel = (ev_w >> 12) == C_VECT_8
            yb = (ev_w & 0x7FF).astype(np.int32)
            pw = ((ev_w >> 11) & 1).astype(np.uint8)
            yb[vsel] = vbase
            pw[vsel] = vpol
            mask = np.full(ev_idx.shape[0], 0x100, np.int32)
            mask[vsel] = ev_w[vsel] & 0xFF
            cnt = np.bitwise_count(mask)
            start = np.cumsum(cnt, dtype=np.int32)
            start -= cnt
            rep = np.repeat(np.arange(ev_idx.shape[0], dtype=np.int32), cnt)
            tmpl = build_events(ev_x, yb, pw, ev_t)
            events = np.take(tmpl.view(_VOID), rep).view(EVENT_DTYPE)
            g = (mask * 8 - start)[rep]
            g += np.arange(rep.shape[0], dtype=np.int32)
            ys = events["y"]
            ys += _BITPOS8[g]
            if ev_x.max() >= self.width or yb.max() + 7 >= self.height:
                keep = (events["x"] < self.width) & (ys < self.height)
                nk = int(np.count_nonzero(keep))
                if nk != keep.shape[0]:
                    faults["out_of_bounds"] += keep.shape[0] - nk
                    events = events.view(_VOID)[keep].view(EVENT_DTYPE)
        if events.shape[0]:
            t = events["t"]
            if (t_all.shape[0] > 1 and bool(np.any(t_all[1:] < t_all[:-1]))) or (
                    self.last_t_ns is not None and self.last_t_ns > int(t[0])):
                nb = count_backwards(t, self.last_t_ns)
                if nb:
                    faults["time_backwards"] += nb
            self.last_t_ns = int(t[-1])
        return Decoded(events, np.zeros(0, TRIGGER_DTYPE), faults)


class _FixedRecordDecoder:
    encoding = ""

    def __init__(self, width: int = 0, height: int = 0, backend: str | None = None):
        self.width, self.height = int(width), int(height)
        self.last_t_ns: int | None = None
        if backend is not None and str(backend).strip().lower() not in BACKENDS:
            raise DecodeError(f"unknown decode backend {backend!r}; known: {', '.join(BACKENDS)}",
                              encoding=self.encoding, kind="bad_backend")
        self.backend = "numpy"     # fixed-size records: already a few whole-array numpy ops

    def reset(self) -> None:
        self.last_t_ns = None

    def _bounds(self, x, y, p, t, faults):
        if self.width > 0 and self.height > 0:
            keep = (x < self.width) & (y < self.height)
            nk = int(np.count_nonzero(keep))
            if nk != keep.shape[0]:
                faults["out_of_bounds"] += keep.shape[0] - nk
                x, y, p, t = x[keep], y[keep], p[keep], t[keep]
        return x, y, p, t

    def _words(self, payload, time_base: int) -> tuple[np.ndarray, np.ndarray, Counter]:
        """The payload as uint64 words (low 32 bits: ns after ``time_base``), their times in
        ns and a fresh fault counter (an odd byte count counted in it)."""
        time_base = check_time_base(time_base, self.encoding)
        faults: Counter = Counter()
        q, _ = view_words(as_u8(payload), 8, "<u8", faults)
        return q, time_base + (q & 0xFFFFFFFF).astype(np.int64), faults

    def _note_times(self, t: np.ndarray, faults: Counter) -> None:
        """Count the decreases of ``t`` (also against the previous message's last time) and
        keep its last time."""
        nb = count_backwards(t, self.last_t_ns)
        if nb:
            faults["time_backwards"] += nb
        if t.shape[0]:
            self.last_t_ns = int(t[-1])


class LibcaerDecoder(_KernelState, _FixedRecordDecoder):
    """libcaer: uint32 data + int32 µs timestamp per event; in-message rollover adds 2^31 µs.
    ``backend``: "auto" | "numba" | "numpy" (see :class:`~teto_ros.events.evt3.Evt3Decoder`)."""

    encoding = "libcaer"

    def __init__(self, width: int = 0, height: int = 0, backend: str | None = None):
        self.width, self.height = int(width), int(height)
        self.backend = resolve_backend(backend, "libcaer")
        self._use_kernel("libcaer_decode")

    def decode(self, payload, time_base: int = 0) -> Decoded:
        time_base = check_time_base(time_base, self.encoding)
        if self._kern is not None:        # numba: one compiled pass
            ev, anyf = self._kern(as_u8(payload), self._last, self.width, self.height, time_base,
                                  self._fa)
            return Decoded(ev, _NO_TRIGGERS, kernel_faults(self._fa) if anyf else Counter())
        faults: Counter = Counter()
        rec, _ = view_words(as_u8(payload), 8, np.dtype([("d", "<u4"), ("ts", "<i4")]), faults)
        if rec.shape[0] == 0:
            return _empty(faults)
        d = rec["d"]
        ts = rec["ts"].astype(np.int64)
        roll = np.zeros(ts.shape[0], np.int64)
        roll[1:] = np.cumsum(ts[1:] < ts[:-1])
        t = time_base + 1000 * (ts + (roll << 31))
        valid = (d & 1).astype(bool)
        x = (d >> 17) & 0x7FFF
        y = (d >> 2) & 0x7FFF
        p = (d >> 1) & 1
        nv = int(np.count_nonzero(valid))
        if nv != valid.shape[0]:
            faults["invalid_events"] += valid.shape[0] - nv
            x, y, p, t = x[valid], y[valid], p[valid], t[valid]
        x, y, p, t = self._bounds(x, y, p, t, faults)
        if t.shape[0]:
            if self.last_t_ns is not None and t[0] < self.last_t_ns:
                faults["time_backwards"] += 1
            self.last_t_ns = int(t[-1])
        return Decoded(build_events(x, y, p, t), np.zeros(0, TRIGGER_DTYPE), faults)


class MonoDecoder(_FixedRecordDecoder):
    """Decoder of the deprecated ``mono`` encoding (module docstring: layout, faults)."""
    encoding = "mono"

    def decode(self, payload, time_base: int = 0) -> Decoded:
        q, t, faults = self._words(payload, time_base)
        if q.shape[0] == 0:
            return _empty(faults)
        x = (q >> 32) & 0xFFFF
        y = (q >> 48) & 0x7FFF
        p = q >> 63
        x, y, p, t = self._bounds(x, y, p, t, faults)
        self._note_times(t, faults)
        return Decoded(build_events(x, y, p, t), np.zeros(0, TRIGGER_DTYPE), faults)


class TriggerDecoder(_FixedRecordDecoder):
    """Decoder of the ``trigger`` encoding (module docstring: layout)."""
    encoding = "trigger"

    def decode(self, payload, time_base: int = 0) -> Decoded:
        q, t, faults = self._words(payload, time_base)
        self._note_times(t, faults)
        tr = build_triggers(t, (q >> 48) & 0x7FFF, q >> 63)
        return Decoded(np.zeros(0, EVENT_DTYPE), tr, faults)


# ============================================================================ encoders
def encode_libcaer_cmp(events, time_base: int) -> bytes:
    """Encode one libcaer_cmp message. ``events`` time-sorted, ``time_base <= t <
    time_base + 2^24 µs``; x, y < 2048. Runs of >= 3 events with equal time, x and polarity
    and increasing y (gaps < 8) become VECT_BASE_Y + VECT_8 words; the others ADDR_Y. Time and
    ADDR_X words are written only when they change (message state starts at 0)."""
    ev = np.asarray(events)
    n = ev.shape[0]
    if n == 0:
        return b""
    time_base = int(time_base)
    dt = (ev["t"].astype(np.int64) - time_base) // 1000
    if dt[0] < 0:
        raise EncodeError("libcaer_cmp encoder: event 0 earlier than time_base")
    bad = np.flatnonzero(dt[1:] < dt[:-1])
    if bad.size:
        raise EncodeError(f"libcaer_cmp encoder: time decreases at event {bad[0] + 1}")
    if dt[-1] >= 1 << 24:
        raise EncodeError("libcaer_cmp encoder: message spans more than 2^24 µs")
    ex, ey, ep = encoder_fields(ev, "libcaer_cmp encoder")

    brk = np.ones(n, bool)
    brk[1:] = ((dt[1:] != dt[:-1]) | (ex[1:] != ex[:-1]) | (ep[1:] != ep[:-1])
               | (ey[1:] <= ey[:-1]) | (ey[1:] - ey[:-1] >= 8))
    rs = np.flatnonzero(brk)
    rl = np.diff(np.append(rs, n))
    run_of = np.repeat(np.arange(rs.shape[0]), rl)
    isvec_run = rl >= 3
    isvec_ev = isvec_run[run_of]
    # units: single events and vector runs, ordered by first event
    ufirst = np.where(isvec_ev, rs[run_of], np.arange(n))
    ustart = np.flatnonzero(~isvec_ev | brk)            # first event of each unit
    uf = ufirst[ustart]
    uvec = isvec_ev[ustart]
    urun = run_of[ustart]
    # vector blocks
    rel = ey - ey[rs][run_of]
    blk = rel // 8
    nblk_run = np.zeros(rs.shape[0], np.int64)
    last_in_run = np.append(rs, n)[1:] - 1
    nblk_run[isvec_run] = blk[last_in_run[isvec_run]] + 1
    blk_off_run = np.cumsum(nblk_run) - nblk_run
    nblk_total = int(nblk_run.sum())
    gblk = blk_off_run[run_of[isvec_ev]] + blk[isvec_ev]
    blk_bits = np.bincount(gblk, weights=(1 << (rel[isvec_ev] % 8)).astype(np.float64),
                           minlength=nblk_total).astype(np.int64)
    # word counts per unit
    t_u = dt[uf]
    x_u = ex[uf]
    hi, lo = t_u >> 12, t_u & 0xFFF
    prev = lambda a: np.concatenate([[0], a[:-1]])   # noqa: E731  (message state starts at 0)
    n_th = (hi != prev(hi)).astype(np.int64)
    n_tl = (lo != prev(lo)).astype(np.int64)
    n_x = (x_u != prev(x_u)).astype(np.int64)
    n_pl = np.where(uvec, 1 + nblk_run[urun], 1)
    cnt = n_th + n_tl + n_x + n_pl
    start = np.cumsum(cnt) - cnt
    out = np.zeros(int(cnt.sum()), np.uint16)
    k = np.flatnonzero(n_th)
    out[start[k]] = (C_TIME_HIGH << 12) | hi[k]
    k = np.flatnonzero(n_tl)
    out[start[k] + n_th[k]] = (C_TIME_LOW << 12) | lo[k]
    k = np.flatnonzero(n_x)
    out[start[k] + n_th[k] + n_tl[k]] = (C_ADDR_X << 12) | x_u[k]
    p0 = start + n_th + n_tl + n_x
    code = np.where(uvec, C_VECT_BASE_Y, C_ADDR_Y)
    out[p0] = (code << 12) | (ep[uf] << 11) | ey[uf]
    vu = np.flatnonzero(uvec)
    if vu.shape[0]:
        nb = nblk_run[urun[vu]]
        rb = np.repeat(np.arange(vu.shape[0]), nb)
        jb = np.arange(rb.shape[0]) - np.repeat(np.cumsum(nb) - nb, nb)
        out[p0[vu][rb] + 1 + jb] = (C_VECT_8 << 12) | blk_bits[blk_off_run[urun[vu]][rb] + jb]
    return out.tobytes()


def encode_libcaer(events, time_base: int) -> bytes:
    """Encode events as libcaer records (valid bit set); ts = (t - time_base) // 1000 µs
    (must fit int32; no rollovers produced)."""
    ev = np.asarray(events)
    ts = (ev["t"].astype(np.int64) - int(time_base)) // 1000
    if ts.shape[0] and (ts.min() < 0 or ts.max() >= 1 << 31):
        raise EncodeError("libcaer encoder: timestamps outside [0, 2^31) µs of time_base")
    rec = np.empty(ev.shape[0], np.dtype([("d", "<u4"), ("ts", "<i4")]))
    rec["d"] = ((ev["x"].astype(np.uint32) << 17) | (ev["y"].astype(np.uint32) << 2)
                | (ev["polarity"].astype(np.uint32) << 1) | 1)
    rec["ts"] = ts
    return rec.tobytes()


def encode_mono(events, time_base: int) -> bytes:
    """Encode events in the ``mono`` encoding (the inverse of :class:`MonoDecoder`).

    Args:
        events: EVENT_DTYPE events.
        time_base: the message's time base (ns); every event time must be in
            [time_base, time_base + 2^32).

    Returns:
        The payload, 8 bytes per event.

    Raises:
        EncodeError: a time outside that range.
    """
    ev = np.asarray(events)
    dt = ev["t"].astype(np.int64) - int(time_base)
    if dt.shape[0] and (dt.min() < 0 or dt.max() >= 1 << 32):
        raise EncodeError("mono encoder: times outside [0, 2^32) ns of time_base")
    q = (dt.astype(np.uint64) | (ev["x"].astype(np.uint64) << np.uint64(32))
         | (ev["y"].astype(np.uint64) << np.uint64(48))
         | (ev["polarity"].astype(np.uint64) << np.uint64(63)))
    return q.astype("<u8").tobytes()
