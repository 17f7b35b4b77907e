"""Event payload codecs: the public entry points.

- ``make_decoder(encoding, width, height, backend=None) -> decoder`` with ``decode(payload,
  time_base) -> Decoded(events, triggers, faults)``; evt3 decoders keep state across calls.
- ``StreamDecoder``: one per topic, ``decode_message(msg)`` for EventPacket /
  event_array_msgs EventArray objects or legacy per-event arrays; counts faults, never raises
  unless ``strict=True``.
- Encoders: ``Evt3Encoder``, ``encode_evt3``, ``encode_libcaer_cmp`` (+ ``encode_libcaer``,
  ``encode_mono`` for tests and tools).

The implementations live in :mod:`.evt3`, :mod:`.libcaer`, :mod:`.legacy`; see their module
docs for the exact bit layouts and what each decoder does on bad input.

Backends (evt3, libcaer_cmp): ``backend="auto"`` (default; env ``TETO_DECODE_BACKEND``) uses
the numba kernels of :mod:`.codec_kernels` when numba imports (one compiled pass per message,
state in an int64 array), else the vectorised numpy decoders; "numba" / "numpy" force one.
Both give identical events, triggers, faults and state (tested against the per-word reference
decoders). The first numba decoder of a process loads the kernels from the on-disk cache, or
compiles them (first run after install / source change). Speeds: ``teto bench io`` and
docs/benchmarks.md, design measurements.

StreamDecoder behaviour, per message:

- ``seq`` gap (seq > last + 1): ``lost_messages += gap`` (also ``faults["lost_messages"]``), the
  evt3 decoder keeps its clock but waits for a fresh TIME_HIGH + TIME_LOW (``resync``). A gap
  beyond ``MAX_SEQ_GAP`` (2^20) is one ``seq_jump`` fault instead (a seq of 2^64 - 1 is not
  18 x 10^18 lost messages), with no resync (nothing is known to be lost); when the next
  message returns to the numbering before the jump, the jumped seq was corrupt: the gap
  counts from the number it should have had, with no ``seq_reset`` and no decoder restart.
  ``seq`` not increasing (<= last): counted as ``seq_reset``, the decoder is re-created (driver
  restart / bag loop).
- encoding or geometry change: a new decoder (``reinit``). The decoders of the last
  ``MAX_DECODERS`` (encoding, geometry) pairs are kept: a stream that switches back to one
  of them (an encoding alternating every packet) continues its decoder's state
  (``encoding_switch``), so a stateful evt3 stream interleaved with other packets still
  decodes every event instead of waiting for fresh time words after every switch.
- ``is_bigendian`` set: counted as ``is_bigendian``, decoded as little endian anyway.
- empty payload: ``empty_message``; unknown encoding: ``unknown_encoding``; zero geometry for
  evt3 / libcaer_cmp: ``bad_geometry``; object without the fields (or a ``time_base`` beyond
  int64): ``bad_message``. Those messages decode to nothing.
- ``backend`` ("auto" | "numba" | "numpy", see :func:`make_decoder`) is resolved once in the
  constructor (a bad name raises there, never in ``decode_message``).
- ``strict=True``: any fault of the kinds in ``STRICT_FAULTS`` raises :class:`DecodeError`
  naming encoding, seq and (where it can be located) the byte offset.

"Time going backwards" (fault ``time_backwards``; the events are always KEPT, in stream order):

| encoding | counted when |
| --- | --- |
| evt3 | a CD event is earlier than the previous CD event of the topic (TIME_HIGH stepping
back by less than 2048, i.e. not a rollover; TIME_LOW stepping back) |
| libcaer_cmp | a CD event is earlier than the previous one (inside
the message or against the previous message's last event) |
| libcaer | a message's first event is earlier than the previous message's
last event (decreases inside a message are rollovers: +2^31 us) |
| mono, trigger | an event is earlier than the previous one (also across messages) |
| legacy arrays | an event is earlier than the previous one (also across messages) |
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from teto_ros.contract.stamps import header_stamp_ns

from .codec_common import (BACKENDS, DecodeError, Decoded, EncodeError, as_u8, count_backwards,
                           check_time_base, empty_decoded, resolve_backend)
from .evt3 import Evt3Decoder, Evt3Encoder, encode_evt3
from .legacy import (LegacyArray, decode_legacy, is_legacy_msg, legacy_events_from_msg,
                     parse_legacy_cdr, parse_legacy_ros1)
from .libcaer import (LibcaerCmpDecoder, LibcaerDecoder, MonoDecoder, TriggerDecoder,
                      encode_libcaer, encode_libcaer_cmp, encode_mono)
from .timesync import TimeSync

__all__ = [
    "DecodeError", "EncodeError", "Decoded", "make_decoder", "StreamDecoder", "ENCODINGS",
    "Evt3Decoder", "LibcaerCmpDecoder", "LibcaerDecoder", "MonoDecoder", "TriggerDecoder",
    "Evt3Encoder", "encode_evt3", "encode_libcaer_cmp", "encode_libcaer", "encode_mono",
    "LegacyArray", "parse_legacy_cdr", "parse_legacy_ros1", "legacy_events_from_msg",
    "decode_legacy", "TimeSync", "BACKENDS", "decode_backend",
]

ENCODINGS = {
    "evt3": Evt3Decoder,
    "libcaer_cmp": LibcaerCmpDecoder,
    "libcaer": LibcaerDecoder,
    "mono": MonoDecoder,
    "trigger": TriggerDecoder,
}
NEEDS_GEOMETRY = ("evt3", "libcaer_cmp")

#: a seq step forward larger than this is a renumbering (corrupt seq, a publisher that counts
#: differently), counted once as ``seq_jump``, not as that many lost messages (17 min of 1 kHz
#: packets)
MAX_SEQ_GAP = 1 << 20

# fault kinds that make a strict StreamDecoder raise
STRICT_FAULTS = ("odd_byte_count", "unknown_encoding", "bad_geometry", "bad_message",
                 "reserved_words", "out_of_bounds", "invalid_events", "time_backwards")


def make_decoder(encoding: str, width: int = 0, height: int = 0, backend: str | None = None):
    """A decoder for ``encoding`` ("evt3", "libcaer_cmp", "libcaer", "mono", "trigger").
    evt3 and libcaer_cmp need a positive geometry (DecodeError otherwise).

    ``backend`` ("auto" | "numba" | "numpy"; None = ``codec_common.DEFAULT_BACKEND``, i.e.
    env ``TETO_DECODE_BACKEND`` or "auto") picks the evt3 / libcaer_cmp implementation: a
    compiled numba kernel (default when numba is importable) or the vectorised numpy decoder.
    Results are identical. The other encodings always use numpy (the name is still checked).
    The chosen implementation is ``decoder.backend``."""
    cls = ENCODINGS.get(str(encoding).strip().lower())
    if cls is None:
        raise DecodeError(f"unknown event encoding {encoding!r} (known: {', '.join(ENCODINGS)})",
                          encoding=str(encoding), kind="unknown_encoding")
    return cls(width, height, backend=backend)


def decode_backend(backend: str | None = None) -> str:
    """The implementation ("numba" or "numpy") evt3 / libcaer_cmp decoders get for
    ``backend`` (see :func:`make_decoder`); DecodeError for an unknown name or an unavailable
    explicit "numba"."""
    return resolve_backend(backend, "evt3")


def _locate(encoding: str, buf: np.ndarray, kind: str, width: int, height: int) -> int | None:
    """Byte offset of the first offending word/record for strict-mode messages, if findable."""
    if kind == "odd_byte_count":
        rec = 2 if encoding in NEEDS_GEOMETRY else 8
        return buf.shape[0] - buf.shape[0] % rec
    if kind == "reserved_words" and encoding in NEEDS_GEOMETRY:
        w = buf[: buf.shape[0] // 2 * 2].view("<u2") >> 12
        if encoding == "evt3":
            bad = np.flatnonzero(np.isin(w, (0x1, 0x9, 0xB, 0xC, 0xD)))
        else:
            bad = np.flatnonzero(w > 5)
        return int(bad[0]) * 2 if bad.size else None
    if encoding in ("libcaer", "mono") and kind in ("invalid_events", "out_of_bounds"):
        q = buf[: buf.shape[0] // 8 * 8].view("<u8")
        if encoding == "libcaer":
            d = q & 0xFFFFFFFF
            if kind == "invalid_events":
                bad = np.flatnonzero((d & 1) == 0)
            else:
                bad = np.flatnonzero((((d >> 17) & 0x7FFF) >= width)
                                     | (((d >> 2) & 0x7FFF) >= height))
        else:
            bad = np.flatnonzero((((q >> 32) & 0xFFFF) >= width)
                                 | (((q >> 48) & 0x7FFF) >= height))
        return int(bad[0]) * 8 if bad.size else None
    return None


#: decoders kept per StreamDecoder for streams that switch between encodings / geometries
MAX_DECODERS = 4


class StreamDecoder:
    """Decode the messages of one topic, in order. Never raises unless ``strict``."""

    def __init__(self, strict: bool = False, alpha: float = 0.01, backend: str | None = None):
        self.strict = bool(strict)
        self.backend = resolve_backend(backend, "evt3")   # resolved once: never raises later
        self.faults: Counter = Counter()
        self.lost_messages = 0
        self.messages = 0
        self.events_total = 0
        self.triggers_total = 0
        self.decoder = None
        # (encoding, width, height) -> decoder, most recently used last (MAX_DECODERS)
        self._decoders: dict[tuple[str, int, int], object] = {}
        self.encoding: str | None = None
        self.width = 0
        self.height = 0
        self.last_seq: int | None = None
        self._seq_before_jump: int | None = None  # last_seq before a seq_jump, for one message
        self.last_stamp_ns: int | None = None
        self.timesync = TimeSync(alpha)
        self._legacy_last_t: int | None = None

    # ------------------------------------------------------------------------------------
    def _fault(self, faults: Counter, kind: str, n: int = 1, *, seq=None, offset=None,
               detail: str = "") -> None:
        faults[kind] += n
        if self.strict and kind in STRICT_FAULTS:
            self.faults.update(faults)
            raise DecodeError(f"{kind.replace('_', ' ')}{': ' + detail if detail else ''}",
                              encoding=self.encoding, seq=seq, offset=offset, kind=kind)

    def reset(self) -> None:
        """Forget decoder state and sequence tracking (counters are kept)."""
        self.decoder = None
        self._decoders.clear()
        self.last_seq = None
        self._seq_before_jump = None
        self.timesync.reset()

    def decode_message(self, msg) -> Decoded:
        """Decode one EventPacket-like object or legacy EventArray object."""
        self.messages += 1
        if is_legacy_msg(msg):
            return self._decode_legacy_msg(msg)
        faults: Counter = Counter()
        try:
            encoding = str(msg.encoding).strip().lower()
            width, height = int(msg.width), int(msg.height)
            payload = msg.events
            time_base = check_time_base(getattr(msg, "time_base", 0) or 0, encoding)
        except (AttributeError, TypeError, ValueError) as exc:   # DecodeError: bad time_base
            self._fault(faults, "bad_message", detail=f"{type(msg).__name__}: {exc}")
            self.faults.update(faults)
            return empty_decoded(faults)
        seq = getattr(msg, "seq", None)
        seq = int(seq) if seq is not None else None
        stamp = header_stamp_ns(msg)

        # -- decoder (re)initialisation; a decoder seen before continues its state
        if encoding != self.encoding or width != self.width or height != self.height:
            key = (encoding, width, height)
            kept = self._decoders.pop(key, None)
            if kept is not None:
                faults["encoding_switch"] += 1
                self._decoders[key] = kept  # most recently used last
            elif self.decoder is not None:
                faults["reinit"] += 1
            self.decoder = kept
            self.encoding, self.width, self.height = encoding, width, height
        if encoding not in ENCODINGS:
            self._track_seq(seq, faults)
            self._fault(faults, "unknown_encoding", seq=seq, detail=repr(encoding))
            self.faults.update(faults)
            return empty_decoded(faults)
        if encoding in NEEDS_GEOMETRY and (width <= 0 or height <= 0):
            self._track_seq(seq, faults)
            self._fault(faults, "bad_geometry", seq=seq, detail=f"{width}x{height}")
            self.faults.update(faults)
            return empty_decoded(faults)
        if self.decoder is None:
            self.decoder = make_decoder(encoding, width, height, backend=self.backend)
            self._decoders[(encoding, width, height)] = self.decoder
            while len(self._decoders) > MAX_DECODERS:
                del self._decoders[next(iter(self._decoders))]

        self._track_seq(seq, faults)
        if getattr(msg, "is_bigendian", False):
            faults["is_bigendian"] += 1      # never seen in practice; decoded as little endian
        buf = as_u8(payload)
        if buf.shape[0] == 0:
            faults["empty_message"] += 1
            self.faults.update(faults)
            if stamp is not None:
                self._stamp_check(stamp)
            return empty_decoded(faults)
        out = self.decoder.decode(buf, time_base)
        faults.update(out.faults)
        if self.strict:
            for kind in STRICT_FAULTS:
                if out.faults.get(kind):
                    off = _locate(encoding, buf, kind, width, height)
                    self.faults.update(faults)
                    raise DecodeError(f"{kind.replace('_', ' ')} ({out.faults[kind]}x)",
                                      encoding=encoding, seq=seq, offset=off, kind=kind)
        self.faults.update(faults)
        self.events_total += out.events.shape[0]
        self.triggers_total += out.triggers.shape[0]
        if stamp is not None:
            self._stamp_check(stamp)
            t0 = self._first_time(out)
            if t0 is not None:
                self.timesync.update(stamp, t0)
        return Decoded(out.events, out.triggers, faults)

    def decode_legacy_raw(self, raw, fmt: str = "cdr") -> Decoded:
        """Fast path for serialised legacy EventArray bytes (``fmt`` "cdr" or "ros1")."""
        self.messages += 1
        faults: Counter = Counter()
        try:
            la = parse_legacy_cdr(raw) if fmt == "cdr" else parse_legacy_ros1(raw)
        except DecodeError as exc:
            faults["bad_message"] += 1
            self.faults.update(faults)
            if self.strict:
                raise
            del exc
            return empty_decoded(faults)
        return self._finish_legacy(la.events, la.width, la.height, la.stamp_ns, faults)

    # ------------------------------------------------------------------------------------
    def _decode_legacy_msg(self, msg) -> Decoded:
        faults: Counter = Counter()
        try:
            events = legacy_events_from_msg(msg)
            width, height = int(getattr(msg, "width", 0)), int(getattr(msg, "height", 0))
        except (AttributeError, TypeError, ValueError, OverflowError) as exc:
            self._fault(faults, "bad_message", detail=f"legacy {type(msg).__name__}: {exc}")
            self.faults.update(faults)
            return empty_decoded(faults)
        return self._finish_legacy(events, width, height, header_stamp_ns(msg), faults)

    def _finish_legacy(self, events, width, height, stamp, faults) -> Decoded:
        if self.encoding != "legacy":
            self.encoding = "legacy"
            self.decoder = None
        self.width, self.height = width, height
        if events.shape[0] == 0:
            faults["empty_message"] += 1
        out = decode_legacy(events, width, height)
        faults.update(out.faults)
        if out.events.shape[0]:
            nb = count_backwards(out.events["t"], self._legacy_last_t)
            if nb:
                faults["time_backwards"] += nb
            self._legacy_last_t = int(out.events["t"][-1])
        if self.strict and out.faults.get("out_of_bounds"):
            self.faults.update(faults)
            raise DecodeError(f"out of bounds ({out.faults['out_of_bounds']}x) for "
                              f"{width}x{height}", encoding="legacy", kind="out_of_bounds")
        self.faults.update(faults)
        self.events_total += out.events.shape[0]
        if stamp is not None:
            self._stamp_check(stamp)
        # legacy event times are ROS times already: offset 0
        if out.events.shape[0] and stamp is not None:
            self.timesync.update(stamp, stamp)
        return Decoded(out.events, out.triggers, faults)

    def _track_seq(self, seq, faults) -> None:
        if seq is None:
            return
        before_jump, self._seq_before_jump = self._seq_before_jump, None
        if self.last_seq is not None:
            if seq > self.last_seq + 1 and seq - self.last_seq - 1 > MAX_SEQ_GAP:
                # a corrupt seq or a renumbering: nothing is known to be lost, the decoders
                # keep their state; a return to the old numbering next is the corrupt case
                faults["seq_jump"] += 1
                self._seq_before_jump = self.last_seq
            elif seq > self.last_seq + 1:
                gap = seq - self.last_seq - 1
                self.lost_messages += gap
                faults["lost_messages"] += gap
                self._resync()
            elif before_jump is not None and before_jump < seq <= before_jump + 2 + MAX_SEQ_GAP:
                # back to the numbering before a jump: that one message's seq was corrupt
                # (it took the number after before_jump); no restart, no reset
                gap = seq - before_jump - 2
                if gap > 0:
                    self.lost_messages += gap
                    faults["lost_messages"] += gap
                    self._resync()
            elif seq <= self.last_seq:
                faults["seq_reset"] += 1
                if self.decoder is not None:  # a restarted publisher: every state is stale
                    self._decoders.clear()
                    self.decoder = make_decoder(self.encoding, self.width, self.height,
                                                backend=self.backend)
                    self._decoders[(self.encoding, self.width, self.height)] = self.decoder
        self.last_seq = seq

    def _resync(self) -> None:
        for dec in self._decoders.values():  # the lost messages may have been of any of them
            if isinstance(dec, Evt3Decoder):
                dec.resync()

    def _stamp_check(self, stamp: int) -> None:
        self.last_stamp_ns = stamp

    @staticmethod
    def _first_time(out: Decoded) -> int | None:
        ts = []
        if out.events.shape[0]:
            ts.append(int(out.events["t"][0]))
        if out.triggers.shape[0]:
            ts.append(int(out.triggers["t"][0]))
        return min(ts) if ts else None

    def to_ros(self, t_sensor_ns):
        """Map sensor time to ROS time with this topic's TimeSync."""
        return self.timesync.to_ros(t_sensor_ns)

    def stats(self) -> dict:
        return {"messages": self.messages, "events": self.events_total,
                "triggers": self.triggers_total, "lost_messages": self.lost_messages,
                "encoding": self.encoding, "width": self.width, "height": self.height,
                "faults": dict(self.faults)}
