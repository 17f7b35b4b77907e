"""Legacy per-event arrays: dvs_msgs/msg/EventArray and prophesee_event_msgs/msg/EventArray.

Both types have the same fields: ``header, height, width, Event[] events`` with
``Event = uint16 x, uint16 y, Time ts, bool polarity``.

Two ways in:

1. From deserialised message objects (rosbags dataclasses, rclpy or rospy messages): the events
   are a Python list of objects, so the attributes must be read one by one (unavoidable; done
   with ``np.fromiter``). ``ts`` may carry ``sec/nanosec`` (ROS 2, rosbags) or ``secs/nsecs``
   (rospy).
2. Fast path from the serialised bytes, through numpy strided views (no per-event Python).

Byte layouts derived (offsets in bytes; all little endian):

ROS 2 CDR (``parse_legacy_cdr``): 4-byte encapsulation header (00 01 00 00 = CDR little
endian); alignment is relative to the byte after it. Then
``stamp.sec int32 @0, stamp.nanosec uint32 @4, frame_id: uint32 length L (incl. NUL) @8,
L bytes @12``, align 4, ``height uint32, width uint32, events length N uint32``. The first event
starts 4-aligned: ``x @0, y @2, ts.sec @4, ts.nanosec @8, polarity @12`` (13 bytes), the next
event starts at the next 2-aligned offset (+14, which is 2 mod 4); from then on every event
starts at 2 mod 4 and so needs 2 padding bytes before ``ts``: stride 16 with
``x @0, y @2, (pad 2), ts.sec @4+2, ts.nanosec @10, polarity @14, (pad 1)``.

ROS 1 (``parse_legacy_ros1``): no alignment: ``header.seq uint32, stamp.secs uint32,
stamp.nsecs uint32, frame_id: uint32 length + bytes (no NUL), height uint32, width uint32,
N uint32``, then N packed 13-byte events ``x u2, y u2, ts.secs u4, ts.nsecs u4, polarity u1``.

Event time in ns = ``sec * 10^9 + nanosec`` (absolute ROS time); the event time is ROS time
already, so no TimeSync is needed for these.
"""

from __future__ import annotations

from collections import Counter
from typing import NamedTuple

import numpy as np

from teto_ros.contract.errors import ConversionError
from teto_ros.contract.stamps import stamp_to_ns

from .codec_common import DecodeError, Decoded, as_u8
from .types import EVENT_DTYPE, TRIGGER_DTYPE

LEGACY_TYPES = ("dvs_msgs/msg/EventArray", "prophesee_event_msgs/msg/EventArray",
                "dvs_msgs/EventArray", "prophesee_event_msgs/EventArray")

_CDR_FIRST = np.dtype({"names": ["x", "y", "sec", "nsec", "p"],
                       "formats": ["<u2", "<u2", "<i4", "<u4", "u1"],
                       "offsets": [0, 2, 4, 8, 12], "itemsize": 13})
_CDR_REST = np.dtype({"names": ["x", "y", "sec", "nsec", "p"],
                      "formats": ["<u2", "<u2", "<i4", "<u4", "u1"],
                      "offsets": [0, 2, 6, 10, 14], "itemsize": 15})
_ROS1_EV = np.dtype({"names": ["x", "y", "sec", "nsec", "p"],
                     "formats": ["<u2", "<u2", "<u4", "<u4", "u1"],
                     "offsets": [0, 2, 4, 8, 12], "itemsize": 13})


class LegacyArray(NamedTuple):
    """One decoded legacy event-array message (dvs_msgs / prophesee_event_msgs): header
    stamp (ns), frame id, sensor geometry and the events (EVENT_DTYPE).
    """
    stamp_ns: int
    frame_id: str
    width: int
    height: int
    events: np.ndarray  # EVENT_DTYPE


def _fail(msg, fmt, off):
    raise DecodeError(msg, encoding=fmt, offset=off, kind="bad_message")


def _u32(b: np.ndarray, off: int, fmt: str) -> int:
    if off + 4 > b.shape[0]:
        _fail(f"truncated message: need 4 bytes at {off}, have {b.shape[0]}", fmt, off)
    return int(b[off:off + 4].view("<u4")[0]) if (b[off:off + 4].ctypes.data % 4 == 0) \
        else int.from_bytes(bytes(b[off:off + 4]), "little")


def _events_from_records(rec: np.ndarray) -> np.ndarray:
    ev = np.empty(rec.shape[0], EVENT_DTYPE)
    ev["x"] = rec["x"]
    ev["y"] = rec["y"]
    ev["polarity"] = rec["p"] != 0
    ev["t"] = rec["sec"].astype(np.int64) * 1_000_000_000 + rec["nsec"]
    return ev


def parse_legacy_cdr(raw) -> LegacyArray:
    """Parse a CDR (ROS 2) serialised dvs_msgs / prophesee_event_msgs EventArray."""
    fmt = "legacy_cdr"
    b = as_u8(raw)
    if b.shape[0] < 4 + 12:
        _fail(f"message too short ({b.shape[0]} bytes)", fmt, 0)
    if b[1] != 1:
        _fail(f"not little-endian CDR (encapsulation {bytes(b[:2]).hex()})", fmt, 0)
    d = b[4:]
    sec = int.from_bytes(bytes(d[0:4]), "little", signed=True)
    nsec = _u32(d, 4, fmt)
    slen = _u32(d, 8, fmt)
    if 12 + slen > d.shape[0]:
        _fail(f"frame_id length {slen} runs past the end", fmt, 4 + 8)
    frame_id = bytes(d[12:12 + slen]).rstrip(b"\0").decode("utf-8", "replace")
    off = (12 + slen + 3) & ~3
    height = _u32(d, off, fmt)
    width = _u32(d, off + 4, fmt)
    n = _u32(d, off + 8, fmt)
    s = off + 12
    # the first event takes 13 bytes (+1 pad), the others 16 except the last (15, no pad)
    need = 0 if n == 0 else (13 if n == 1 else 14 + 16 * (n - 2) + 15)
    if s + need > d.shape[0]:
        _fail(f"{n} events need {need} bytes at offset {s}, have {d.shape[0] - s}", fmt, 4 + s)
    if n == 0:
        events = np.zeros(0, EVENT_DTYPE)
    else:
        first = np.ndarray((1,), _CDR_FIRST, buffer=d, offset=s)
        parts = [_events_from_records(first)]
        if n > 1:
            # strided view: items of 15 bytes every 16 (the last one lacks its pad byte)
            rest = np.ndarray((n - 1,), _CDR_REST, buffer=d, offset=s + 14, strides=(16,))
            parts.append(_events_from_records(rest))
        events = np.concatenate(parts)
    return LegacyArray(sec * 1_000_000_000 + nsec, frame_id, width, height, events)


def parse_legacy_ros1(raw) -> LegacyArray:
    """Parse a ROS 1 serialised dvs_msgs / prophesee_event_msgs EventArray."""
    fmt = "legacy_ros1"
    b = as_u8(raw)
    if b.shape[0] < 16:
        _fail(f"message too short ({b.shape[0]} bytes)", fmt, 0)
    sec = _u32(b, 4, fmt)
    nsec = _u32(b, 8, fmt)
    slen = _u32(b, 12, fmt)
    if 16 + slen > b.shape[0]:
        _fail(f"frame_id length {slen} runs past the end", fmt, 12)
    frame_id = bytes(b[16:16 + slen]).decode("utf-8", "replace")
    off = 16 + slen
    height = _u32(b, off, fmt)
    width = _u32(b, off + 4, fmt)
    n = _u32(b, off + 8, fmt)
    s = off + 12
    if s + 13 * n > b.shape[0]:
        _fail(f"{n} events need {13 * n} bytes at offset {s}, have {b.shape[0] - s}", fmt, s)
    rec = np.ndarray((n,), _ROS1_EV, buffer=b, offset=s)
    return LegacyArray(sec * 1_000_000_000 + nsec, frame_id, width, height,
                       _events_from_records(rec))


def _time_ns(ts) -> int:
    try:
        return stamp_to_ns(ts)
    except ConversionError:
        raise DecodeError(f"event time stamp of type {type(ts).__name__} has no sec/nanosec",
                          encoding="legacy", kind="bad_message") from None


def legacy_events_from_msg(msg) -> np.ndarray:
    """Events of a deserialised legacy EventArray object (attribute extraction)."""
    evs = msg.events
    n = len(evs)
    ev = np.empty(n, EVENT_DTYPE)
    if n == 0:
        return ev
    ev["x"] = np.fromiter((e.x for e in evs), np.int64, n)
    ev["y"] = np.fromiter((e.y for e in evs), np.int64, n)
    ev["polarity"] = np.fromiter((bool(e.polarity) for e in evs), bool, n)
    ts0 = evs[0].ts
    if hasattr(ts0, "nanosec"):
        sec = np.fromiter((e.ts.sec for e in evs), np.int64, n)
        ns = np.fromiter((e.ts.nanosec for e in evs), np.int64, n)
    elif hasattr(ts0, "nsecs"):
        sec = np.fromiter((e.ts.secs for e in evs), np.int64, n)
        ns = np.fromiter((e.ts.nsecs for e in evs), np.int64, n)
    else:
        ev["t"] = np.fromiter((_time_ns(e.ts) for e in evs), np.int64, n)
        return ev
    ev["t"] = sec * 1_000_000_000 + ns
    return ev


def decode_legacy(events: np.ndarray, width: int, height: int) -> Decoded:
    """Bounds-check legacy events (width/height 0 disables the check)."""
    faults: Counter = Counter()
    if width > 0 and height > 0 and events.shape[0]:
        keep = (events["x"] < width) & (events["y"] < height)
        nk = int(np.count_nonzero(keep))
        if nk != keep.shape[0]:
            faults["out_of_bounds"] += keep.shape[0] - nk
            events = events[keep]
    return Decoded(events, np.zeros(0, TRIGGER_DTYPE), faults)


def is_legacy_msg(msg) -> bool:
    """True for objects shaped like a legacy EventArray (events is a list of Event objects)."""
    if hasattr(msg, "encoding"):
        return False
    evs = getattr(msg, "events", None)
    if evs is None or isinstance(evs, (bytes, bytearray, memoryview, np.ndarray)):
        return False
    return isinstance(evs, (list, tuple)) and (len(evs) == 0 or hasattr(evs[0], "x"))
