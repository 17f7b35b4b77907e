"""Prophesee EVT 3.0: stateful decoder (numba kernel from :mod:`.codec_kernels` by default,
vectorised numpy fallback; ``backend=``) and encoder.

Word layout (little-endian uint16, type = bits 15..12): see docs in event_formats.md.

Decoder semantics (identical in :mod:`teto_ros.events.reference`):

- A fresh decoder (or one reset after a seq gap) drops every non-time word until it has seen a
  TIME_HIGH followed (later, possibly in a later message) by a TIME_LOW. Time words before that
  point still update the clock. Dropped words are counted as ``unsynced_words``.
- ``t_us = rollovers * 2^24 + (high << 12) + low``; a TIME_HIGH smaller than the previous one by
  at least ``ROLLOVER_MIN_DROP`` (2048, half the 12-bit range: the wrapped step forward is then at
  most 2048 units, the encoder's largest step) counts one rollover; a smaller step back sets the
  high bits anyway (time goes back: a sensor restart, a bit error or a corrupted word is never
  read as 16.8 s of time passing).
- ADDR_Y sets y; ADDR_X emits (x, y, polarity bit 11); VECT_BASE_X sets base x and polarity;
  VECT_12 / VECT_8 emit base_x + i for each set bit i, then base_x += 12 / 8 (uint16 wrap);
  EXT_TRIGGER emits a trigger (edge bit 0, channel bits 11..8) at the current time.
- CONTINUED_4 (0x7), OTHERS (0xE), CONTINUED_12 (0xF) are ignored silently; reserved types
  (0x1, 0x9, 0xB, 0xC, 0xD) are ignored and counted as ``reserved_words``.
- Events with x >= width or y >= height are discarded and counted as ``out_of_bounds``.
- "Time going backwards" for evt3: a CD event whose time is smaller than the previous CD event's
  time (also across messages). That happens with TIME_HIGH steps back of less than 2048 or
  TIME_LOW going back; the events are KEPT (as the sensor reported them) and counted as
  ``time_backwards``.
- ``t_ns = time_base + 1000 * t_us`` (time_base is 0 for evt3 in practice).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from .codec_common import (KERNEL_FAULTS, DecodeError, Decoded, EncodeError, as_u8, bit_positions,
                           build_events, build_triggers, check_time_base, encoder_fields,
                           count_backwards, kernel_faults, resolve_backend, view_words)
from .types import EVENT_DTYPE, TRIGGER_DTYPE

ADDR_Y, ADDR_X, VECT_BASE_X, VECT_12, VECT_8 = 0x0, 0x2, 0x3, 0x4, 0x5
TIME_LOW, TIME_HIGH, EXT_TRIGGER = 0x6, 0x8, 0xA
RESERVED_TYPES = (0x1, 0x9, 0xB, 0xC, 0xD)
#: a TIME_HIGH this much below the previous one is a rollover; a smaller drop is time going back
ROLLOVER_MIN_DROP = 2048
_IGNORED = 0x7  # CONTINUED_4: used to blank words dropped before sync

_LUT_INC = np.zeros(16, np.int32)
_LUT_INC[VECT_12] = 12
_LUT_INC[VECT_8] = 8
CHUNK_WORDS = 1 << 15   # decode in cache-sized chunks; per-chunk counters fit in 16 bits
_KOFF = 1 << 20   # keeps packed vector keys positive (chunk increments < 2^20)
_VOID = np.dtype((np.void, EVENT_DTYPE.itemsize))   # raw records: gathers are memcpy-fast
# _BITPOS[m * 12 + k] = position of the k-th set bit of the 12-bit mask m
_BITPOS = bit_positions(12)
_LUT_VMASK = np.zeros(16, np.uint16)
_LUT_VMASK[VECT_12] = 0xFFF
_LUT_VMASK[VECT_8] = 0xFF

class _Slot:
    """A decoder state variable stored in the decoder's int64 state array ``_st`` (so the
    numba kernel can update it in place and the attribute API stays the same)."""

    def __init__(self, index: int, kind=int):
        self.index, self.kind = index, kind

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        return self.kind(obj._st[self.index])

    def __set__(self, obj, value) -> None:
        obj._st[self.index] = int(value)


class Evt3Decoder:
    """Stateful evt3 decoder: feed the messages of one topic in order.

    ``backend``: "auto" (numba kernel when importable, else numpy), "numba" or "numpy";
    None = :data:`codec_common.DEFAULT_BACKEND` (env ``TETO_DECODE_BACKEND``, default "auto").
    Both backends give identical results (events, triggers, faults, state)."""

    encoding = "evt3"
    # state: [synced, seen_high, high_raw, rollovers, low, y, base_x, vpol, has_last, last_t_ns]
    synced = _Slot(0, bool)
    seen_high = _Slot(1, bool)
    high_raw = _Slot(2)      # last TIME_HIGH payload (12 bits)
    rollovers = _Slot(3)
    low = _Slot(4)
    y = _Slot(5)
    base_x = _Slot(6)
    vpol = _Slot(7)

    def __init__(self, width: int, height: int, backend: str | None = None):
        width, height = int(width), int(height)
        if width <= 0 or height <= 0:
            raise DecodeError(f"evt3 needs a positive geometry, got {width}x{height}",
                              encoding="evt3", kind="bad_geometry")
        self.width = width
        self.height = height
        self.backend = resolve_backend(backend, "evt3")
        self._kern = None
        if self.backend == "numba":
            from . import codec_kernels
            self._kern = codec_kernels.load()["evt3_decode"]
            self._fa = np.zeros(len(KERNEL_FAULTS), np.int64)
        self.reset()

    @property
    def last_t_ns(self) -> int | None:
        return int(self._st[9]) if self._st[8] else None

    @last_t_ns.setter
    def last_t_ns(self, value) -> None:
        if value is None:
            self._st[8] = 0
            self._st[9] = 0
        else:
            self._st[8] = 1
            self._st[9] = int(value)

    def reset(self) -> None:
        """Forget all state (as after a seq gap): wait for TIME_HIGH + TIME_LOW again."""
        self._st = np.zeros(10, np.int64)
        self.total_events = 0

    def resync(self) -> None:
        """Keep the clock but require a fresh TIME_HIGH + TIME_LOW before trusting events."""
        self.synced = False
        self.seen_high = False

    @property
    def t_us(self) -> int:
        return (self.rollovers << 24) + (self.high_raw << 12) + self.low

    def decode(self, payload, time_base: int = 0) -> Decoded:
        buf = as_u8(payload)
        time_base = check_time_base(time_base, "evt3")
        if self._kern is not None:        # numba: one compiled pass, state in self._st
            ev, tr, anyf = self._kern(buf, self._st, self.width, self.height, time_base, self._fa)
            self.total_events += ev.shape[0]
            return Decoded(ev, tr, kernel_faults(self._fa) if anyf else Counter())
        faults: Counter = Counter()
        w, _ = view_words(buf, 2, "<u2", faults)
        n = w.shape[0]
        if n <= CHUNK_WORDS:
            return self._decode_words(w, int(time_base), faults)
        evs, trs = [], []
        for a in range(0, n, CHUNK_WORDS):
            d = self._decode_words(w[a:a + CHUNK_WORDS], int(time_base), faults)
            if d.events.shape[0]:
                evs.append(d.events)
            if d.triggers.shape[0]:
                trs.append(d.triggers)
        return Decoded(np.concatenate(evs) if evs else np.zeros(0, EVENT_DTYPE),
                       np.concatenate(trs) if trs else np.zeros(0, TRIGGER_DTYPE), faults)

    def _decode_words(self, w: np.ndarray, time_base: int, faults: Counter) -> Decoded:
        n = w.shape[0]
        if n == 0:
            return Decoded(np.zeros(0, EVENT_DTYPE), np.zeros(0, TRIGGER_DTYPE), faults)
        typ = w >> 12
        is_time = ((typ - TIME_LOW) & 0xFFFD) == 0    # type 6 or 8 (uint16 wrap-around)

        # ---- start-up synchronisation
        if not self.synced:
            tw = np.flatnonzero(is_time)
            ttyp = typ[tw]
            if self.seen_high:
                cand = tw[ttyp == TIME_LOW]
            else:
                hpos = tw[ttyp == TIME_HIGH]
                cand = tw[(ttyp == TIME_LOW) & (tw > hpos[0])] if hpos.size else tw[:0]
                if hpos.size:
                    self.seen_high = True
            s = int(cand[0]) if cand.size else n
            pre = ~is_time[:s]
            nun = int(np.count_nonzero(pre))
            if nun:
                faults["unsynced_words"] += nun
            typ = typ.copy()
            typ[:s][pre] = _IGNORED
            self.synced = s < n
            if not self.synced:
                # nothing but clock updates in this message
                self._clock(w, typ, is_time)
                return Decoded(np.zeros(0, EVENT_DTYPE), np.zeros(0, TRIGGER_DTYPE), faults)

        hist = np.bincount(typ, minlength=16).tolist()
        nres = hist[0x1] + hist[0x9] + hist[0xB] + hist[0xC] + hist[0xD]
        if nres:
            faults["reserved_words"] += nres
        n_vec = hist[VECT_BASE_X] + hist[VECT_12] + hist[VECT_8]

        # ---- clock at every time word
        t_all = self._clock(w, typ, is_time, hist[TIME_HIGH])  # [0] = clock before
        t_all *= 1000
        t_all += int(time_base)
        # one cumsum counts both time words (low 16 bits) and ADDR_Y words (high 16 bits)
        comb = is_time.astype(np.uint32)
        if hist[ADDR_Y]:
            yw = np.flatnonzero(typ == ADDR_Y)
            comb[yw] = 1 << 16
            yvals = np.empty(yw.shape[0] + 1, np.int64)
            yvals[0] = self.y
            yvals[1:] = w[yw] & 0x7FF
            self.y = int(yvals[-1])
        else:
            yvals = np.array([self.y], np.int64)
        cs = np.cumsum(comb, dtype=np.uint32)

        # ---- event words
        events = None
        if n_vec == 0:
            if hist[ADDR_X]:
                ev_idx = np.flatnonzero(typ == ADDR_X)
                c = cs[ev_idx]
                ev_w = w[ev_idx]
                y = yvals[c >> 16]
                t = t_all[c & 0xFFFF]
                x = ev_w & 0x7FF
                p = (ev_w >> 11) & 1
                if ev_idx.shape[0] and (x.max() >= self.width or y.max() >= self.height):
                    keep = (x < self.width) & (y < self.height)
                    faults["out_of_bounds"] += keep.shape[0] - int(np.count_nonzero(keep))
                    x, y, p, t = x[keep], y[keep], p[keep], t[keep]
                events = build_events(x, y, p, t)
        else:
            # words of types 2..5 (ADDR_X, VECT_BASE_X, VECT_12, VECT_8), in order
            xi = np.flatnonzero((typ - ADDR_X) <= 3)
            xw = w[xi]
            xt = xw >> 12
            isb = xt == VECT_BASE_X
            inc = _LUT_INC[xt]
            csum = np.cumsum(inc, dtype=np.int32)             # inclusive
            csum -= inc                                        # increments before each word
            bw = np.flatnonzero(isb)
            # per VECT_BASE_X: (polarity << 24) | (x - increments so far + 2^20); index 0 = state
            key = np.empty(bw.shape[0] + 1, np.int32)
            key[0] = (self.vpol << 24) | (self.base_x + _KOFF)
            bwv = xw[bw].astype(np.int32)
            key[1:] = ((bwv & 0x800) << 13) + (bwv & 0x7FF) + _KOFF - csum[bw]
            cb = np.cumsum(isb, dtype=np.int32)
            last = xi.shape[0] - 1
            klast = int(key[cb[last]])
            self.base_x = ((klast & 0xFFFFFF) - _KOFF + int(csum[last]) + int(inc[last])) & 0xFFFF
            self.vpol = klast >> 24
            es = np.flatnonzero(~isb)                          # event words in the subset
            if es.shape[0]:
                ew = xw[es]
                et = xt[es]
                is_ax = et == ADDR_X
                ke = key[cb[es]]
                xb = np.where(is_ax, ew & 0x7FF, ((ke & 0xFFFFFF) + csum[es] - _KOFF) & 0xFFFF)
                pw = np.where(is_ax, (ew >> 11) & 1, ke >> 24)
                mask = (ew & _LUT_VMASK[et]) | is_ax            # ADDR_X: mask 1
                c = cs[xi[es]]
                # per-word template events, then one gather expands the vectors
                tmpl = build_events(xb, yvals[c >> 16], pw, t_all[c & 0xFFFF])
                cnt = np.bitwise_count(mask)
                start = np.cumsum(cnt, dtype=np.int32)
                start -= cnt
                # repeat each word's template record once per set bit (raw void records: fast)
                events = np.repeat(tmpl.view(_VOID), cnt).view(EVENT_DTYPE)
                # bit position of the k-th set bit of the word's mask, from a lookup table
                gk = np.repeat(mask * 12 - start, cnt)
                gk += np.arange(gk.shape[0], dtype=np.int32)
                xs = events["x"]
                xs += _BITPOS[gk]
                if (xb.max() + 11 >= self.width) or (tmpl["y"].max() >= self.height):
                    keep = (xs < self.width) & (events["y"] < self.height)
                    nk = int(np.count_nonzero(keep))
                    if nk != keep.shape[0]:
                        faults["out_of_bounds"] += keep.shape[0] - nk
                        events = events.view(_VOID)[keep].view(EVENT_DTYPE)
        if events is None:
            events = np.zeros(0, EVENT_DTYPE)
        if events.shape[0]:
            t = events["t"]
            # events take their times from t_all in order: a monotonic clock (and a previous
            # event not later than it) means no event goes backwards; else count exactly
            if (t_all.shape[0] > 1 and bool(np.any(t_all[1:] < t_all[:-1]))) or (
                    self.last_t_ns is not None and self.last_t_ns > t_all[0]):
                nb = count_backwards(t, self.last_t_ns)
                if nb:
                    faults["time_backwards"] += nb
            self.last_t_ns = int(t[-1])
        self.total_events += events.shape[0]

        # ---- triggers
        if hist[EXT_TRIGGER]:
            tr_idx = np.flatnonzero(typ == EXT_TRIGGER)
            trw = w[tr_idx]
            triggers = build_triggers(t_all[cs[tr_idx] & 0xFFFF], (trw >> 8) & 0xF, trw & 1)
        else:
            triggers = np.zeros(0, TRIGGER_DTYPE)
        return Decoded(events, triggers, faults)

    # -- helpers -------------------------------------------------------------------------------
    def _clock(self, w, typ, is_time, n_high=None):
        """Update the clock from the time words; return t_us before each message (index 0) and
        after each time word (index k = k-th time word)."""
        tw = np.flatnonzero(is_time)
        t_all = np.empty(tw.shape[0] + 1, np.int64)
        t_all[0] = self.t_us
        if tw.shape[0] == 0:
            return t_all
        tv = w[tw] & 0xFFF
        if n_high == 0:                       # common case: only TIME_LOW words
            t_all[1:] = tv
            t_all[1:] += (self.rollovers << 24) + (self.high_raw << 12)
            self.low = int(tv[-1])
            return t_all
        tv = tv.astype(np.int64)
        ish = typ[tw] == TIME_HIGH
        hv = tv[ish]
        hfull = np.empty(hv.shape[0] + 1, np.int64)
        hfull[0] = (self.rollovers << 24) + (self.high_raw << 12)
        if hv.shape[0]:
            prev = np.empty(hv.shape[0], np.int64)
            prev[0] = self.high_raw
            prev[1:] = hv[:-1]
            rolls = (self.rollovers + np.cumsum(prev - hv >= ROLLOVER_MIN_DROP,
                                                dtype=np.int32).astype(np.int64))
            hfull[1:] = (rolls << 24) + (hv << 12)
            self.high_raw = int(hv[-1])
            self.rollovers = int(rolls[-1])
        lv = np.empty(tv.shape[0] - hv.shape[0] + 1, np.int64)
        lv[0] = self.low
        lv[1:] = tv[~ish]
        if lv.shape[0] > 1:
            self.low = int(lv[-1])
        ch = np.cumsum(ish, dtype=np.int32)
        cl = np.arange(1, tw.shape[0] + 1, dtype=np.int32) - ch
        t_all[1:] = hfull[ch] + lv[cl]
        return t_all

# ============================================================================ encoder
HIGH_STEP = 2048  # max forward TIME_HIGH step so decoders detect every rollover


class Evt3Encoder:
    """Stateful evt3 encoder producing a packetised stream.

    ``encode(events, triggers=None) -> bytes`` for one packet; call it repeatedly for
    consecutive packets (time words are only emitted when the time changes, ADDR_Y only when y
    changes, also across packets). Events (and triggers) must be in non-decreasing time order,
    times >= 0 ns, with ``x, y < 2048``. Event time is sensor time: ``t_us = t_ns // 1000``
    (sub-µs parts are lost). Runs of three or more consecutive events with equal time, y and
    polarity and increasing x (gaps < 12) become VECT_BASE_X + VECT_12 words (the last block
    VECT_8 when it fits); the others become ADDR_X. Triggers are merged in by time (stable:
    at equal times after the CD events of the packet). Forward time jumps are written as
    TIME_HIGH steps of at most 2048 units so every rollover is seen by a decoder. The decoder's
    output order equals the input order.
    """

    def __init__(self):
        self.started = False
        self.high_full = 0   # (rollovers << 12) | high, in units of 4096 µs
        self.low = 0
        self.y = -1
        self.last_t_us = 0

    def encode(self, events, triggers=None) -> bytes:
        ev = np.asarray(events) if events is not None else np.zeros(0, EVENT_DTYPE)
        tr = np.asarray(triggers) if triggers is not None else np.zeros(0, TRIGGER_DTYPE)
        ne, nt = ev.shape[0], tr.shape[0]
        if ne + nt == 0:
            return b""
        et = ev["t"].astype(np.int64) // 1000 if ne else np.zeros(0, np.int64)
        tt = tr["t"].astype(np.int64) // 1000 if nt else np.zeros(0, np.int64)
        for name, arr in (("events", et), ("triggers", tt)):
            if arr.shape[0]:
                if arr[0] < 0:
                    raise EncodeError(f"evt3 encoder: negative time in {name}[0]")
                bad = np.flatnonzero(arr[1:] < arr[:-1])
                if bad.size:
                    raise EncodeError(f"evt3 encoder: {name} time decreases at index {bad[0] + 1}")
                if arr[0] < self.last_t_us:
                    raise EncodeError(f"evt3 encoder: {name}[0] earlier than the previous packet")
        if ne:
            ex, ey, ep = encoder_fields(ev, "evt3 encoder")
        else:
            ex = ey = ep = np.zeros(0, np.int64)

        # ---- CD units: single ADDR_X or vector runs
        if ne:
            brk = np.ones(ne, bool)
            brk[1:] = ((et[1:] != et[:-1]) | (ey[1:] != ey[:-1]) | (ep[1:] != ep[:-1])
                       | (ex[1:] <= ex[:-1]) | (ex[1:] - ex[:-1] >= 12))
            rs = np.flatnonzero(brk)                        # run starts
            rl = np.diff(np.append(rs, ne))                 # run lengths
            run_of = np.repeat(np.arange(rs.shape[0]), rl)
            isvec_run = rl >= 3
            isvec_ev = isvec_run[run_of]
            # singles: each non-vector event is its own unit
            # unit list: vector runs (one unit each) + single events; order by first event index
            single_ev = np.flatnonzero(~isvec_ev)
            vec_runs = np.flatnonzero(isvec_run)
            u_first = np.concatenate([single_ev, rs[vec_runs]])
            u_kind = np.concatenate([np.zeros(single_ev.shape[0], np.int8),
                                     np.ones(vec_runs.shape[0], np.int8)])
            u_ref = np.concatenate([single_ev, vec_runs])   # event index or run index
            o = np.argsort(u_first, kind="stable")
            u_first, u_kind, u_ref = u_first[o], u_kind[o], u_ref[o]
            # vector blocks
            vx0 = ex[rs]                                    # per run base x
            blk = (ex - vx0[run_of]) // 12
            bit = (ex - vx0[run_of]) % 12
            nblk_run = np.zeros(rs.shape[0], np.int64)
            last_in_run = np.append(rs, ne)[1:] - 1
            nblk_run[isvec_run] = blk[last_in_run[isvec_run]] + 1
            blk_off_run = np.cumsum(nblk_run) - nblk_run
            gblk = blk_off_run[run_of[isvec_ev]] + blk[isvec_ev]
            nblk_total = int(nblk_run.sum())
            blk_bits = np.bincount(gblk, weights=(1 << bit[isvec_ev]).astype(np.float64),
                                   minlength=nblk_total).astype(np.int64)
            is_last_blk = np.zeros(nblk_total, bool)
            if nblk_total:
                is_last_blk[(blk_off_run + nblk_run - 1)[isvec_run]] = True
            blk_word = np.where(is_last_blk & (blk_bits < 256),
                                (VECT_8 << 12) | blk_bits, (VECT_12 << 12) | blk_bits)
            cd_t = et[u_first]
            cd_y = ey[u_first]
            cd_payload_n = np.where(u_kind == 1, 1 + nblk_run[np.where(u_kind == 1, u_ref, 0)], 1)
            cd_first_word = np.where(
                u_kind == 1,
                (VECT_BASE_X << 12) | (ep[u_first] << 11) | ex[u_first],
                (ADDR_X << 12) | (ep[u_first] << 11) | ex[u_first])
        else:
            cd_t = cd_y = cd_payload_n = cd_first_word = u_kind = u_ref = np.zeros(0, np.int64)
            blk_word = np.zeros(0, np.int64)
            blk_off_run = np.zeros(0, np.int64)

        nu_cd = cd_t.shape[0]
        # ---- merge CD units and triggers by time (stable: CD first)
        all_t = np.concatenate([cd_t, tt])
        all_is_tr = np.concatenate([np.zeros(nu_cd, bool), np.ones(nt, bool)])
        o = np.argsort(all_t, kind="stable")
        ut = all_t[o]
        uis_tr = all_is_tr[o]
        ucd = np.where(uis_tr, -1, o)              # index into CD unit arrays
        utr = np.where(uis_tr, o - nu_cd, -1)      # index into triggers
        nu = ut.shape[0]

        # ---- time words
        hf = ut >> 12
        lo = ut & 0xFFF
        prev_hf = np.empty(nu, np.int64)
        prev_lo = np.empty(nu, np.int64)
        prev_hf[0] = self.high_full if self.started else 0
        prev_lo[0] = self.low if self.started else -1
        prev_hf[1:] = hf[:-1]
        prev_lo[1:] = lo[:-1]
        n_th = np.where(hf != prev_hf, -(-(hf - prev_hf) // HIGH_STEP), 0)
        if not self.started:
            n_th[0] = max(int(n_th[0]), 1)       # sync needs TIME_HIGH then TIME_LOW
        n_tl = ((lo != prev_lo) | (n_th > 0 if not self.started else False)).astype(np.int64)
        if not self.started:
            n_tl[0] = 1
        # ---- y words (CD units only)
        n_y = np.zeros(nu, np.int64)
        cd_pos = np.flatnonzero(~uis_tr)
        if cd_pos.shape[0]:
            yy = cd_y[ucd[cd_pos]]
            py = np.empty_like(yy)
            py[0] = self.y
            py[1:] = yy[:-1]
            n_y[cd_pos] = (yy != py).astype(np.int64)
        n_pl = np.ones(nu, np.int64)
        if cd_pos.shape[0]:
            n_pl[cd_pos] = cd_payload_n[ucd[cd_pos]]
        cnt = n_th + n_tl + n_y + n_pl
        start = np.cumsum(cnt) - cnt
        out = np.zeros(int(cnt.sum()), np.uint16)

        # TIME_HIGH words (possibly several steps)
        thu = np.flatnonzero(n_th)
        if thu.shape[0]:
            k = n_th[thu]
            ru = np.repeat(thu, k)
            j = np.arange(ru.shape[0]) - np.repeat(np.cumsum(k) - k, k) + 1   # 1..k
            val = np.minimum(prev_hf[ru] + j * HIGH_STEP, hf[ru])
            out[start[ru] + j - 1] = (TIME_HIGH << 12) | (val & 0xFFF)
        tlu = np.flatnonzero(n_tl)
        out[start[tlu] + n_th[tlu]] = (TIME_LOW << 12) | lo[tlu]
        yu = np.flatnonzero(n_y)
        if yu.shape[0]:
            out[start[yu] + n_th[yu] + n_tl[yu]] = (ADDR_Y << 12) | cd_y[ucd[yu]]
        p0 = start + n_th + n_tl + n_y
        # payload first words
        tru = np.flatnonzero(uis_tr)
        if tru.shape[0]:
            trs = tr[utr[tru]]
            out[p0[tru]] = ((EXT_TRIGGER << 12) | ((trs["channel"].astype(np.int64) & 0xF) << 8)
                            | (trs["edge"].astype(np.int64) & 1))
        if cd_pos.shape[0]:
            out[p0[cd_pos]] = cd_first_word[ucd[cd_pos]]
            # vector block words
            vu = cd_pos[u_kind[ucd[cd_pos]] == 1]
            if vu.shape[0]:
                runs = u_ref[ucd[vu]]
                nb = cd_payload_n[ucd[vu]] - 1
                rb = np.repeat(np.arange(vu.shape[0]), nb)
                jb = np.arange(rb.shape[0]) - np.repeat(np.cumsum(nb) - nb, nb)
                out[p0[vu][rb] + 1 + jb] = blk_word[blk_off_run[runs][rb] + jb]

        # ---- state
        self.started = True
        self.high_full = int(hf[-1])
        self.low = int(lo[-1])
        if cd_pos.shape[0]:
            self.y = int(cd_y[ucd[cd_pos[-1]]])
        self.last_t_us = int(ut[-1])
        return out.tobytes()

    def encode_packets(self, events, triggers=None, events_per_packet: int = 1000) -> list[bytes]:
        """Split a time-sorted stream into packets of ``events_per_packet`` CD events (triggers
        go with the packet covering their time) and encode them in order."""
        ev = np.asarray(events)
        tr = np.asarray(triggers) if triggers is not None else np.zeros(0, TRIGGER_DTYPE)
        cuts = list(range(0, ev.shape[0], max(1, int(events_per_packet)))) + [ev.shape[0]]
        packets = []
        tr_pos = 0
        for i in range(len(cuts) - 1):
            part = ev[cuts[i]:cuts[i + 1]]
            last = i == len(cuts) - 2
            if last:
                tr_end = tr.shape[0]
            else:
                t_next = int(ev["t"][cuts[i + 1]]) // 1000
                tr_end = (int(np.searchsorted(tr["t"] // 1000, t_next, "left")) if tr.shape[0]
                          else 0)
            packets.append(self.encode(part, tr[tr_pos:tr_end]))
            tr_pos = tr_end
        return packets


def encode_evt3(events, triggers=None) -> bytes:
    """Encode a time-sorted event array (and triggers) as one self-contained evt3 payload."""
    return Evt3Encoder().encode(events, triggers)
