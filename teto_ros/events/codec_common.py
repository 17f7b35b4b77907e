"""Shared pieces of the event codecs: the error type, the result type and buffer helpers.

Every decoder returns a :class:`Decoded` named tuple ``(events, triggers, faults)``:

- ``events``: structured array of :data:`~teto_ros.events.types.EVENT_DTYPE`, stream order;
- ``triggers``: structured array of :data:`~teto_ros.events.types.TRIGGER_DTYPE`;
- ``faults``: a :class:`collections.Counter` of fault kind -> count for this call.

Fault kinds used by the decoders (all counted, never raised unless ``strict``):

``odd_byte_count``      payload length not a multiple of the word / record size (tail ignored)
``out_of_bounds``       events with x >= width or y >= height (discarded)
``reserved_words``      evt3 words of reserved types 0x1, 0x9, 0xB-0xD (ignored)
``unsynced_words``      evt3 words dropped before the first TIME_HIGH + TIME_LOW pair
``time_backwards``      decoded time decreased (see each decoder for what that means; kept)
``invalid_events``      libcaer records whose valid bit is 0 (discarded)
``unknown_encoding``    StreamDecoder: encoding string not known (message skipped)
``bad_geometry``        StreamDecoder: zero width/height for an encoding that needs it (skipped)
``empty_message``       StreamDecoder: message with an empty payload
``bad_message``         StreamDecoder: message object lacking the needed fields (skipped)
``lost_messages``       StreamDecoder: sum of seq gaps
"""

from __future__ import annotations

import os
from collections import Counter
from typing import NamedTuple

import numpy as np

from .types import EVENT_DTYPE, TRIGGER_DTYPE


class DecodeError(ValueError):
    """Bad event payload. The message names the encoding, what was wrong and where
    (byte offset / word index, message seq when known)."""

    def __init__(self, message: str, *, encoding: str | None = None, seq: int | None = None,
                 offset: int | None = None, kind: str | None = None):
        parts = []
        if encoding is not None:
            parts.append(f"encoding={encoding!r}")
        if seq is not None:
            parts.append(f"seq={seq}")
        if offset is not None:
            parts.append(f"byte offset {offset}")
        where = (" (" + ", ".join(parts) + ")") if parts else ""
        super().__init__(f"{message}{where}")
        self.encoding = encoding
        self.seq = seq
        self.offset = offset
        self.kind = kind


# ---------------------------------------------------------------- decode backends
BACKENDS = ("auto", "numba", "numpy")
#: backend used when a decoder is made with ``backend=None`` (env ``TETO_DECODE_BACKEND``)
DEFAULT_BACKEND = os.environ.get("TETO_DECODE_BACKEND", "auto")
#: |time_base| limit: 2^62 ns (146 years) leaves int64 room for the offsets a decoder adds
#: (libcaer: 2^31 µs per in-message rollover), so event times never wrap
TIME_BASE_LIMIT = 1 << 62
KERNEL_FAULTS = ("odd_byte_count", "out_of_bounds", "reserved_words", "unsynced_words",
                 "time_backwards", "invalid_events")   # order of the numba kernels' fault array


def resolve_backend(backend: str | None, encoding: str) -> str:
    """``"numba"`` or ``"numpy"`` for a decoder of ``encoding``.

    "auto": numba when it imports and the kernels compile/load, else numpy; "numba": numba or a
    :class:`DecodeError` saying why it is unavailable; "numpy": the vectorised numpy decoder.
    None means :data:`DEFAULT_BACKEND`."""
    b = DEFAULT_BACKEND if backend is None else backend
    name = str(b).strip().lower()
    if name not in BACKENDS:
        src = " (from TETO_DECODE_BACKEND)" if backend is None else ""
        raise DecodeError(f"unknown decode backend {b!r}{src}; known: {', '.join(BACKENDS)}",
                          encoding=encoding, kind="bad_backend")
    if name == "numpy":
        return "numpy"
    from . import codec_kernels
    if codec_kernels.load() is None:
        if name == "numba":
            raise DecodeError(f"decode backend 'numba' unavailable: {codec_kernels.error()}",
                              encoding=encoding, kind="bad_backend")
        return "numpy"
    return "numba"


def check_time_base(time_base, encoding: str) -> int:
    """``int(time_base)``, checked against :data:`TIME_BASE_LIMIT`.

    Args:
        time_base: the message's ``time_base`` (ns).
        encoding: for the error message.

    Returns:
        The time base as an int.

    Raises:
        DecodeError: ``|time_base|`` is 2^62 ns or more (a uint64 field near 2^64, or one so
            close to the int64 limit that event times would wrap).
    """
    tb = int(time_base)
    if not -TIME_BASE_LIMIT < tb < TIME_BASE_LIMIT:
        raise DecodeError(f"time_base {tb} ns is beyond 2^62 ns: event times would overflow "
                          "int64", encoding=encoding, kind="bad_time_base")
    return tb


def kernel_faults(fa: np.ndarray) -> Counter:
    """Counter of the non-zero entries of a numba kernel's fault array."""
    return Counter({k: v for k, v in zip(KERNEL_FAULTS, fa.tolist()) if v})


class EncodeError(ValueError):
    """Events that cannot be encoded (the message names the field and index)."""


def encoder_fields(ev: np.ndarray, who: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, polarity of ``ev`` as int64, checked for what the 11-bit address words and the
    polarity bit can carry; raises :class:`EncodeError` naming ``who`` and the first bad event."""
    ex = ev["x"].astype(np.int64)
    ey = ev["y"].astype(np.int64)
    ep = ev["polarity"].astype(np.int64)
    for name, arr in (("x", ex), ("y", ey)):
        bad = np.flatnonzero(arr >= 2048)
        if bad.size:
            raise EncodeError(f"{who}: {name} >= 2048 at event {bad[0]}")
    bad = np.flatnonzero(ep > 1)
    if bad.size:
        raise EncodeError(f"{who}: polarity not 0/1 at event {bad[0]}")
    return ex, ey, ep


class Decoded(NamedTuple):
    """What a decoder returns for one payload: ``events`` (EVENT_DTYPE), ``triggers``
    (TRIGGER_DTYPE) and ``faults`` (fault name -> count, the table above).
    """
    events: np.ndarray
    triggers: np.ndarray
    faults: Counter


def empty_decoded(faults: Counter | None = None) -> Decoded:
    """A :class:`Decoded` with no events and no triggers.

    Args:
        faults: the faults to carry (None: none).

    Returns:
        The empty result.
    """
    return Decoded(np.zeros(0, EVENT_DTYPE), np.zeros(0, TRIGGER_DTYPE),
                   faults if faults is not None else Counter())


def as_u8(payload) -> np.ndarray:
    """A zero-copy uint8 view of any buffer (bytes, bytearray, memoryview, numpy array,
    array.array('B'))."""
    if isinstance(payload, np.ndarray):
        if payload.dtype == np.uint8 and payload.ndim == 1:
            # a strided view (e.g. arr[::2]) cannot be re-viewed as words: one copy
            return payload if payload.flags.c_contiguous else np.ascontiguousarray(payload)
        return np.ascontiguousarray(payload).reshape(-1).view(np.uint8)
    if payload is None:
        return np.zeros(0, np.uint8)
    if isinstance(payload, (list, tuple)):
        return np.asarray(payload, dtype=np.uint8)
    return np.frombuffer(payload, dtype=np.uint8)


def view_words(buf: np.ndarray, itemsize: int, dtype, faults: Counter) -> tuple[np.ndarray, int]:
    """View ``buf`` (uint8) as little-endian words of ``itemsize`` bytes; a tail that does not
    fill a word is counted as ``odd_byte_count`` and ignored. Returns (words, tail_offset)."""
    n = buf.shape[0] // itemsize
    if n * itemsize != buf.shape[0]:
        faults["odd_byte_count"] += 1
    words = buf[: n * itemsize].view(dtype)
    if not words.flags.aligned:      # misaligned buffer: one copy keeps the decoders fast
        words = words.copy()
    return words, n * itemsize


def build_events(x, y, p, t) -> np.ndarray:
    """An EVENT_DTYPE array from four equally long columns.

    Args:
        x: columns (pixels).
        y: rows (pixels).
        p: polarities (0 / 1).
        t: times (ns).

    Returns:
        The events.
    """
    return _from_columns(EVENT_DTYPE, x=x, y=y, polarity=p, t=t)


def build_triggers(t, channel, edge) -> np.ndarray:
    """A TRIGGER_DTYPE array from three equally long columns.

    Args:
        t: times (ns).
        channel: trigger channels.
        edge: edges (1 rising, 0 falling).

    Returns:
        The triggers.
    """
    return _from_columns(TRIGGER_DTYPE, t=t, channel=channel, edge=edge)


def _from_columns(dtype: np.dtype, **columns) -> np.ndarray:
    """A structured array of ``dtype`` with its fields set from equally long columns."""
    out = np.empty(len(columns["t"]), dtype)
    for name, col in columns.items():
        out[name] = col
    return out


def count_backwards(t: np.ndarray, t_prev: int | None) -> int:
    """Number of places where ``t`` decreases (including against ``t_prev``)."""
    if t.shape[0] == 0:
        return 0
    n = int(np.count_nonzero(t[1:] < t[:-1]))
    if t_prev is not None and t[0] < t_prev:
        n += 1
    return n


def bit_positions(nbits: int, rows: int | None = None) -> np.ndarray:
    """Lookup table of set-bit positions: ``out[m * nbits + k]`` is the position of the k-th
    set bit of the ``nbits``-bit mask ``m`` (zero past its last set bit).

    Args:
        nbits: mask width (8 or 12 for the vector words).
        rows: table rows (default ``2**nbits``; rows past the masks stay zero).

    Returns:
        uint16 array of ``rows * nbits`` entries.
    """
    rows = (1 << nbits) if rows is None else rows
    out = np.zeros((rows, nbits), np.uint16)
    for m in range(1 << nbits):
        pos = [b for b in range(nbits) if (m >> b) & 1]
        out[m, :len(pos)] = pos
    return out.ravel()
