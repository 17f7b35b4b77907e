"""Slow, obviously-correct per-word pure-Python reference decoders.

Used only by the tests (fast decoder == reference) and by the benchmark for the speed ratio.
They implement exactly the semantics documented in :mod:`teto_ros.events.evt3` and
:mod:`teto_ros.events.libcaer` (including fault counting), one word at a time.
"""

from __future__ import annotations

from collections import Counter


from .codec_common import Decoded, as_u8, build_events, build_triggers

_RESERVED = {0x1, 0x9, 0xB, 0xC, 0xD}


def _payload(payload, word: int) -> tuple[bytes, Counter]:
    """The payload's bytes and a fresh fault counter (``odd_byte_count`` when its length is
    not a whole number of ``word``-byte words)."""
    b = bytes(as_u8(payload))
    faults: Counter = Counter()
    if len(b) % word:
        faults["odd_byte_count"] += 1
    return b, faults


class Evt3ReferenceDecoder:
    """The evt3 reference: one 16-bit word at a time, state kept across messages like
    :class:`teto_ros.events.evt3.Evt3Decoder`.

    Args:
        width: sensor width (events at x >= width are counted and discarded).
        height: sensor height.
    """
    def __init__(self, width: int = 1 << 16, height: int = 1 << 16):
        self.width, self.height = int(width), int(height)
        self.synced = False
        self.seen_high = False
        self.high_raw = 0
        self.rollovers = 0
        self.low = 0
        self.y = 0
        self.base_x = 0
        self.vpol = 0
        self.last_t = None

    def decode(self, payload, time_base: int = 0) -> Decoded:
        b, faults = _payload(payload, 2)
        xs, ys, ps, ts = [], [], [], []
        trt, trc, tre = [], [], []
        W, H = self.width, self.height

        def emit(x, y, p, t):
            if x < W and y < H:
                xs.append(x)
                ys.append(y)
                ps.append(p)
                ts.append(t)
                if self.last_t is not None and t < self.last_t:
                    faults["time_backwards"] += 1
                self.last_t = t
            else:
                faults["out_of_bounds"] += 1

        for i in range(len(b) // 2):
            w = b[2 * i] | (b[2 * i + 1] << 8)
            typ = w >> 12
            if typ == 0x8:
                h = w & 0xFFF
                if self.high_raw - h >= 2048:  # evt3.ROLLOVER_MIN_DROP
                    self.rollovers += 1
                self.high_raw = h
                self.seen_high = True
                continue
            if typ == 0x6:
                self.low = w & 0xFFF
                if not self.synced and self.seen_high:
                    self.synced = True
                continue
            if not self.synced:
                faults["unsynced_words"] += 1
                continue
            t = time_base + 1000 * ((self.rollovers << 24) + (self.high_raw << 12) + self.low)
            if typ == 0x0:
                self.y = w & 0x7FF
            elif typ == 0x2:
                emit(w & 0x7FF, self.y, (w >> 11) & 1, t)
            elif typ == 0x3:
                self.base_x = w & 0x7FF
                self.vpol = (w >> 11) & 1
            elif typ in (0x4, 0x5):
                nbits = 12 if typ == 0x4 else 8
                for k in range(nbits):
                    if (w >> k) & 1:
                        emit((self.base_x + k) & 0xFFFF, self.y, self.vpol, t)
                self.base_x = (self.base_x + nbits) & 0xFFFF
            elif typ == 0xA:
                trt.append(t)
                trc.append((w >> 8) & 0xF)
                tre.append(w & 1)
            elif typ in _RESERVED:
                faults["reserved_words"] += 1
            # 0x7, 0xE, 0xF: ignored
        return Decoded(build_events(xs, ys, ps, ts), build_triggers(trt, trc, tre), faults)


def decode_evt3_reference(payload, width: int = 1 << 16, height: int = 1 << 16,
                          time_base: int = 0) -> Decoded:
    """Decode one self-contained evt3 payload word by word (fresh decoder state)."""
    return Evt3ReferenceDecoder(width, height).decode(payload, time_base)


def decode_libcaer_cmp_reference(payload, time_base: int = 0, width: int = 1 << 16,
                                 height: int = 1 << 16) -> Decoded:
    """Decode one libcaer_cmp payload word by word (self-contained per message)."""
    b, faults = _payload(payload, 2)
    high = low = x = base_y = vpol = 0
    xs, ys, ps, ts = [], [], [], []
    last_t = None

    def emit(xx, yy, p, t):
        nonlocal last_t
        if xx < width and yy < height:
            xs.append(xx)
            ys.append(yy)
            ps.append(p)
            ts.append(t)
            if last_t is not None and t < last_t:
                faults["time_backwards"] += 1
            last_t = t
        else:
            faults["out_of_bounds"] += 1

    for i in range(len(b) // 2):
        w = b[2 * i] | (b[2 * i + 1] << 8)
        typ = w >> 12
        t = time_base + 1000 * ((high << 12) | low)
        if typ == 0x0:
            high = w & 0xFFF
        elif typ == 0x1:
            low = w & 0xFFF
        elif typ == 0x2:
            x = w & 0x7FF
        elif typ == 0x3:
            emit(x, w & 0x7FF, (w >> 11) & 1, t)
        elif typ == 0x4:
            base_y = w & 0x7FF
            vpol = (w >> 11) & 1
        elif typ == 0x5:
            for k in range(8):
                if (w >> k) & 1:
                    emit(x, (base_y + k) & 0xFFFF, vpol, t)
            base_y = (base_y + 8) & 0xFFFF
        else:
            faults["reserved_words"] += 1
    return Decoded(build_events(xs, ys, ps, ts), build_triggers([], [], []), faults)


class LibcaerReferenceDecoder:
    """libcaer records one at a time (semantics of
    :class:`~teto_ros.events.libcaer.LibcaerDecoder`): each decrease of ts adds 2^31 µs (counted
    over all records, valid or not), invalid records and (with a non-zero geometry) out-of-bounds
    events are dropped, and ``time_backwards`` counts a message whose first
    event is earlier than the previous message's last event."""

    def __init__(self, width: int = 0, height: int = 0):
        self.width, self.height = int(width), int(height)
        self.last_t = None

    def decode(self, payload, time_base: int = 0) -> Decoded:
        b, faults = _payload(payload, 8)
        xs, ys, ps, ts = [], [], [], []
        roll, prev = 0, None
        for i in range(len(b) // 8):
            d = int.from_bytes(b[8 * i:8 * i + 4], "little")
            ts_us = int.from_bytes(b[8 * i + 4:8 * i + 8], "little", signed=True)
            if prev is not None and ts_us < prev:
                roll += 1
            prev = ts_us
            if not d & 1:
                faults["invalid_events"] += 1
                continue
            x, y = (d >> 17) & 0x7FFF, (d >> 2) & 0x7FFF
            if self.width > 0 and self.height > 0 and (x >= self.width or y >= self.height):
                faults["out_of_bounds"] += 1
                continue
            xs.append(x)
            ys.append(y)
            ps.append((d >> 1) & 1)
            ts.append(time_base + 1000 * (ts_us + (roll << 31)))
        if ts:
            if self.last_t is not None and ts[0] < self.last_t:
                faults["time_backwards"] += 1
            self.last_t = ts[-1]
        return Decoded(build_events(xs, ys, ps, ts), build_triggers([], [], []), faults)
