"""Raw EventPacket intake: ``event_camera_msgs/msg/EventPacket`` parsed straight from CDR.

The live node takes event_camera_msgs/EventPacket as serialised CDR bytes (rclpy
``raw=True``) and parses the few fixed fields itself: no Python message object and no
copy of the payload per packet (``events`` is a zero-copy numpy view of the bytes).

  std_msgs/Header header   (builtin_interfaces/Time stamp:
  int32 sec, uint32 nanosec; string frame_id)
  uint32 height, uint32 width, uint64 seq, uint64 time_base, string encoding,
  bool is_bigendian, uint8[] events

The CDR rules are in :mod:`teto_ros.contract.cdr`.
"""

from __future__ import annotations

import numpy as np

from teto_ros.contract.cdr import _CDR_KINDS, _STRUCTS
from teto_ros.contract.errors import CdrError


class _Stamp:
    __slots__ = ("sec", "nanosec")

    def __init__(self, sec: int, nanosec: int) -> None:
        self.sec, self.nanosec = sec, nanosec


class _Header:
    __slots__ = ("stamp", "frame_id")

    def __init__(self, stamp: _Stamp, frame_id: str) -> None:
        self.stamp, self.frame_id = stamp, frame_id


class EventPacketView:
    """The fields of one EventPacket parsed from CDR (attribute access like the rclpy message).

    ``events`` is a read-only uint8 numpy view into the serialised bytes (no copy).
    """

    __slots__ = ("header", "height", "width", "seq", "time_base", "encoding", "is_bigendian",
                 "events")

    def __repr__(self) -> str:
        return (f"EventPacketView(seq={self.seq}, {self.width}x{self.height}, "
                f"encoding={self.encoding!r}, time_base={self.time_base}, {self.events.shape[0]} "
                "bytes)")


_STRINGS: dict[bytes, str] = {}  # frame_id / encoding bytes -> str (a stream repeats the same few)


def _cdr_string(raw, off: int, u32, what: str) -> tuple[str, int]:
    """(string, offset after it) of a CDR string whose uint32
    length is at ``off`` (buffer offsets)."""
    n_total = len(raw)
    if off + 4 > n_total:
        raise CdrError(f"EventPacket CDR: truncated before the length of {what} at byte {off} "
                       f"({n_total} bytes)")
    (n,) = u32.unpack_from(raw, off)
    end = off + 4 + n
    if end > n_total:
        raise CdrError(f"EventPacket CDR: {what} length {n} at byte {off} runs past the end "
                       f"({n_total} bytes)")
    b = bytes(raw[off + 4:end])
    s = _STRINGS.get(b)
    if s is None:
        if n and b[-1:] != b"\0":
            raise CdrError(f"EventPacket CDR: {what} at byte {off} is not NUL-terminated")
        s = b.rstrip(b"\0").decode("utf-8", "replace")
        if len(_STRINGS) < 256:
            _STRINGS[b] = s
    return s, end


def parse_event_packet_cdr(raw) -> EventPacketView:
    """Parse serialised (CDR) ``event_camera_msgs/msg/EventPacket`` bytes.

    The payload is not copied.

    Args:
        raw: bytes / bytearray / memoryview / uint8 array of the whole serialised message (as
            rclpy gives with ``raw=True``), XCDR1 or XCDR2, either byte order.

    Returns:
        An :class:`EventPacketView` (``events`` a read-only view into ``raw``).

    Raises:
        CdrError: a bad encapsulation or a truncated or malformed field (names which, and the
            byte offset).
    """
    if isinstance(raw, np.ndarray):
        raw = memoryview(np.ascontiguousarray(raw, np.uint8)).cast("B")
    n_total = len(raw)
    if n_total < 4 + 8 + 4:
        raise CdrError(f"EventPacket CDR: message too short ({n_total} bytes)")
    kind = _CDR_KINDS.get(raw[1]) if raw[0] == 0 else None
    if kind is None:
        raise CdrError(f"EventPacket CDR: unsupported encapsulation {bytes(raw[0:2]).hex()} at "
                       "byte 0 (expected 0001/0007 little endian or 0000/0006 big endian)")
    order, align8 = kind
    s_time, s_u32, s_2u32, s_2u64 = _STRUCTS[order]
    base = 4  # CDR alignment is relative to the byte after the encapsulation header
    sec, nanosec = s_time.unpack_from(raw, base)
    frame_id, off = _cdr_string(raw, base + 8, s_u32, "header.frame_id")
    off = base + ((off - base + 3) & ~3)
    if off + 8 > n_total:
        raise CdrError(f"EventPacket CDR: truncated in height/width at byte {off} ({n_total} "
                       "bytes)")
    height, width = s_2u32.unpack_from(raw, off)
    off += 8
    off = base + ((off - base + align8 - 1) & ~(align8 - 1))
    if off + 16 > n_total:
        raise CdrError(f"EventPacket CDR: truncated in seq/time_base at byte {off} ({n_total} "
                       "bytes)")
    seq, time_base = s_2u64.unpack_from(raw, off)
    off += 16  # 4-aligned already
    encoding, off = _cdr_string(raw, off, s_u32, "encoding")
    if off + 1 > n_total:
        raise CdrError(f"EventPacket CDR: truncated before is_bigendian at byte {off} ({n_total} "
                       "bytes)")
    is_bigendian = raw[off] != 0
    off = base + ((off + 1 - base + 3) & ~3)
    if off + 4 > n_total:
        raise CdrError(f"EventPacket CDR: truncated before the events length at byte {off} "
                       f"({n_total} bytes)")
    (n,) = s_u32.unpack_from(raw, off)
    off += 4
    if off + n > n_total:
        raise CdrError(f"EventPacket CDR: events length {n} at byte {off - 4} runs past the end "
                       f"({n_total} bytes)")
    m = EventPacketView()
    m.header = _Header(_Stamp(sec, nanosec), frame_id)
    m.height, m.width, m.seq, m.time_base = height, width, seq, time_base
    m.encoding, m.is_bigendian = encoding, is_bigendian
    m.events = np.frombuffer(raw, np.uint8, count=n, offset=off)
    return m
