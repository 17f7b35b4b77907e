"""CDR bytes without message objects: a small XCDR1 writer, Image serialisation, and the
header stamp of serialised messages (read and patched in place).

CDR: a 4-byte encapsulation header (0x00 0x01 = XCDR1 little endian, 0x00 0x07 = XCDR2
little endian; 0x00 0x00 / 0x00 0x06 big endian), then the fields aligned to their size
relative to the byte after the header (XCDR2 aligns 8-byte values to 4 only); strings are
uint32 length (including the NUL) + bytes; sequences uint32 count + items.
"""

from __future__ import annotations

import struct
from typing import Any, Mapping

import numpy as np

from teto_ros.contract.errors import CdrError
from teto_ros.contract.stamps import NS_PER_S, split_ns

# encapsulation id (2nd byte) -> (struct byte order, alignment of 8-byte values)
_CDR_KINDS = {0x01: ("<", 8), 0x07: ("<", 4), 0x00: (">", 8), 0x06: (">", 4)}

_STRUCTS: dict[str, tuple] = {
    order: (struct.Struct(order + "iI"), struct.Struct(order + "I"), struct.Struct(order + "II"),
            struct.Struct(order + "QQ"))
    for order in "<>"
}


class CdrWriter:
    """Little-endian XCDR1 (encapsulation 00 01): values aligned to their size relative to
    the byte after the 4-byte header; sequences are a uint32 count, then the items (aligned
    only when there is at least one, as Fast CDR writes them)."""

    def __init__(self) -> None:
        self._parts: list = [b"\x00\x01\x00\x00"]
        self._n = 0

    def _put(self, b, align: int) -> None:
        pad = -self._n % align
        if pad:
            self._parts.append(bytes(pad))
        self._parts.append(b)
        self._n += pad + len(b)

    def u8(self, v: int) -> None:
        """One uint8 (or bool).

        Args:
            v: the value, 0..255.
        """
        self._put(bytes((v,)), 1)

    def u32(self, v: int) -> None:
        """One uint32, 4-aligned.

        Args:
            v: the value.
        """
        self._put(struct.pack("<I", v), 4)

    def values(self, code: str, vs) -> None:
        """Consecutive values of one struct type (a struct of them), aligned to their size.

        Args:
            code: the :mod:`struct` code: ``"i"`` int32, ``"f"`` float32, ``"d"`` float64.
            vs: the values.
        """
        self._put(struct.pack(f"<{len(vs)}{code}", *vs), struct.calcsize("<" + code))

    def raw(self, buf) -> None:
        """Bytes as they are, unaligned.

        Args:
            buf: a bytes-like object (kept by reference until :meth:`bytes`).
        """
        self._put(buf, 1)

    def string(self, s: str) -> None:
        """A string: uint32 length (NUL included), the UTF-8 bytes and a NUL.

        Args:
            s: the string.
        """
        b = s.encode("utf-8") + b"\0"
        self.u32(len(b))
        self._put(b, 1)

    def header(self, sec: int, nsec: int, frame_id: str) -> None:
        """A std_msgs/Header.

        Args:
            sec: stamp seconds (int32).
            nsec: stamp nanoseconds (uint32).
            frame_id: the frame id.
        """
        self._put(struct.pack("<iI", sec, nsec), 4)
        self.string(frame_id)

    def seq(self, items: np.ndarray, align: int) -> None:
        """A sequence of fixed-size structs of floats.

        Args:
            items: (N, K) array, one row per item.
            align: 8 (float64 members) or 4 (float32 members).
        """
        self.u32(items.shape[0])
        if items.shape[0]:
            self._put(np.ascontiguousarray(items, "<f8" if align == 8 else "<f4").tobytes(), align)

    def bytes(self) -> bytes:
        """The message written so far.

        Returns:
            The CDR bytes, encapsulation header included.
        """
        return b"".join(self._parts)


def patch_stamp_cdr(buf: bytearray, t_ns: int) -> None:
    """Overwrite ``header.stamp`` of serialised CDR bytes in place.

    Args:
        buf: CDR bytes (little or big endian) of a message that starts with a std_msgs/Header.
        t_ns: the new stamp in ns.

    Raises:
        CdrError: not CDR, or too short for a header.
    """
    if len(buf) < 12 or buf[0] != 0 or buf[1] not in _CDR_KINDS:
        raise CdrError(f"patch_stamp_cdr: not CDR with a header ({bytes(buf[:2]).hex()}, "
                       f"{len(buf)} bytes)")
    sec, nsec = split_ns(t_ns)
    _STRUCTS[_CDR_KINDS[buf[1]][0]][0].pack_into(buf, 4, sec, nsec)


def stamp_from_cdr(raw) -> int:
    """``header.stamp`` of serialised CDR bytes.

    Args:
        raw: CDR bytes (little or big endian) of a message that starts with a std_msgs/Header.

    Returns:
        The stamp in ns.

    Raises:
        CdrError: not CDR, or too short for a header.
    """
    if len(raw) < 12 or raw[0] != 0 or raw[1] not in _CDR_KINDS:
        raise CdrError(f"stamp_from_cdr: not CDR with a header ({bytes(raw[:2]).hex()}, "
                       f"{len(raw)} bytes)")
    sec, nsec = _STRUCTS[_CDR_KINDS[raw[1]][0]][0].unpack_from(raw, 4)
    return sec * NS_PER_S + nsec


def image_cdr(fields: Mapping[str, Any], t_ns: int, frame_id: str) -> bytes:
    """A sensor_msgs/Image serialised as XCDR1 little endian (what rclpy publishes as raw bytes),
    from :func:`image_fields`-style fields: one copy of the pixels, no message object.

    Layout: encapsulation 00 01 00 00; stamp (int32, uint32); frame_id; uint32 height, width;
    encoding; uint8 is_bigendian; (4-aligned) uint32 step; uint32 data length + bytes.

    Args:
        fields: height, width, encoding, is_bigendian, step and data (:func:`image_fields`).
        t_ns: the stamp in ns.
        frame_id: the frame id.

    Returns:
        The serialised Image.
    """
    sec, nsec = split_ns(t_ns)
    data = np.ascontiguousarray(np.asarray(fields["data"]).reshape(-1)).view(np.uint8)
    w = CdrWriter()
    w.header(sec, nsec, str(frame_id))
    w.u32(int(fields["height"]))
    w.u32(int(fields["width"]))
    # encodings are ASCII: refuse others
    w.string(str(fields["encoding"]).encode("ascii").decode())
    w.u8(1 if fields.get("is_bigendian") else 0)
    w.u32(int(fields["step"]))
    w.u32(data.shape[0])
    w.raw(memoryview(data))  # not copied here: bytes() joins it once
    return w.bytes()
