"""Rolling buffer of the most recent decoded events.

:class:`EventBuffer` keeps the newest ``capacity`` events of one stream in a single
structured array (:data:`~teto_ros.events.types.EVENT_DTYPE`) so that the newest ``n``
events are always one contiguous slice (a view, no copy).

Storage layout ("linear buffer with slack, compacted on overflow")
------------------------------------------------------------------
The storage has ``capacity + slack`` slots. Packets are copied to the end of the live
region. When a packet does not fit behind it, the newest ``capacity - len(packet)`` events
are moved to the front (one ``memmove`` of at most ``capacity`` events) and the packet is
written after them. A compaction happens at most once per ``slack`` appended events, so
an append costs amortised ``1 + capacity / slack`` event copies and no per-event Python;
memory is bounded by ``(capacity + slack) * 13`` bytes. The default ``slack`` is
``capacity // 4`` (1.25x memory, <= 5 copies per event, measured by ``teto bench io``).

Views
-----
:meth:`latest`, :meth:`window_before`, :meth:`window_after` and :meth:`view` return views
into the storage: they are valid until the next :meth:`append`/:meth:`clear`. Pass
``copy=True`` (or call ``.copy()``) to keep them longer. The buffer is not thread-safe:
appends and reads must come from one thread, or be guarded by the caller's lock.

Time order
----------
Events are expected in non-decreasing ``t`` (stream order of one sensor). The time
queries (:meth:`index_of_time`, :meth:`window_before`, :meth:`window_after`) are binary
searches that *assume* sorted times; the buffer does not re-sort. Out-of-order input is
accepted as is and counted in :attr:`out_of_order` (events whose ``t`` is smaller than the
one before them, across packet boundaries too); with such events present the time queries
return the position a binary search finds, which is only approximate around the disorder.
"""

from __future__ import annotations

import bisect

import numpy as np

from teto_ros.events.types import EVENT_DTYPE


def _copy(a: np.ndarray) -> np.ndarray:
    """Copy of a contiguous EVENT_DTYPE slice as one memcpy (structured copies are slow)."""
    out = np.empty(a.shape[0], dtype=EVENT_DTYPE)
    out.view(np.uint8)[:] = np.ascontiguousarray(a).view(np.uint8)
    return out


class EventBufferError(ValueError):
    """Bad argument or input given to :class:`EventBuffer`."""


class EventBuffer:
    """The most recent ``capacity`` events of one stream, contiguous, in arrival order."""

    def __init__(self, capacity: int, slack: int | None = None, check_order: bool = True) -> None:
        capacity = int(capacity)
        if capacity < 1:
            raise EventBufferError(f"EventBuffer: capacity must be >= 1, got {capacity}")
        if slack is None:
            slack = max(capacity // 4, 1)
        slack = int(slack)
        if slack < 1:
            raise EventBufferError(f"EventBuffer: slack must be >= 1, got {slack}")
        self._capacity = capacity
        self._slack = slack
        # np.empty does not touch the pages: resident memory grows with use.
        self._store = np.empty(capacity + slack, dtype=EVENT_DTYPE)
        # byte view for all copies: numpy copies the packed 13-byte structured dtype field by
        # field (~50 M ev/s); a uint8 copy is a memcpy (~10x faster)
        self._bytes = self._store.view(np.uint8)
        self._start = 0
        self._end = 0
        self._total = 0
        self._out_of_order = 0
        self._compactions = 0
        self._check_order = bool(check_order)

    # ------------------------------------------------------------------ properties
    @property
    def capacity(self) -> int:
        return self._capacity

    @property
    def slack(self) -> int:
        return self._slack

    @property
    def total(self) -> int:
        """Number of events ever appended (including those already dropped)."""
        return self._total

    @property
    def dropped(self) -> int:
        """Events appended but no longer held (pushed out by newer ones or cleared)."""
        return self._total - len(self)

    @property
    def out_of_order(self) -> int:
        """Events whose time was smaller than the time of the event before them."""
        return self._out_of_order

    @property
    def compactions(self) -> int:
        """How many times the live region was moved to the front of the storage."""
        return self._compactions

    @property
    def nbytes(self) -> int:
        """Bytes of the (virtual) storage allocation: (capacity + slack) * itemsize."""
        return self._store.nbytes

    @property
    def t_last(self) -> int | None:
        """Time (ns) of the newest held event, None when empty."""
        if self._end == self._start:
            return None
        return int(self._store["t"][self._end - 1])

    @property
    def t_first(self) -> int | None:
        """Time (ns) of the oldest held event, None when empty."""
        if self._end == self._start:
            return None
        return int(self._store["t"][self._start])

    def __len__(self) -> int:
        return self._end - self._start

    def __repr__(self) -> str:
        return (
            f"EventBuffer(capacity={self._capacity}, len={len(self)}, total={self._total}, "
            f"t_first={self.t_first}, t_last={self.t_last})"
        )

    # ------------------------------------------------------------------ writing
    def append(self, events: np.ndarray) -> None:
        """Append one decoded packet (EVENT_DTYPE array, oldest first)."""
        if not isinstance(events, np.ndarray) or events.dtype != EVENT_DTYPE:
            got = events.dtype if isinstance(events, np.ndarray) else type(events).__name__
            raise EventBufferError(f"EventBuffer.append: expected an EVENT_DTYPE numpy array, got {got}")
        if events.ndim != 1:
            raise EventBufferError(f"EventBuffer.append: expected a 1-D event array, got shape {events.shape}")
        m = events.shape[0]
        if m == 0:
            return
        if self._check_order:
            t = events["t"].copy()  # contiguous: faster compare than the 13-byte-strided field
            bad = int(np.count_nonzero(t[1:] < t[:-1])) if m > 1 else 0
            if self._end > self._start and int(t[0]) < int(self._store["t"][self._end - 1]):
                bad += 1
            self._out_of_order += bad
        self._total += m
        cap = self._capacity
        isz = EVENT_DTYPE.itemsize
        if m >= cap:
            events = events[m - cap:]
            m = cap
        src = np.ascontiguousarray(events).view(np.uint8)
        if m == cap:
            self._bytes[:cap * isz] = src
            self._start, self._end = 0, cap
            return
        if self._end + m > self._store.shape[0]:
            keep = min(self._end - self._start, cap - m)
            self._move_to_front(self._end - keep, keep)
            self._start, self._end = 0, keep
            self._compactions += 1
        self._bytes[self._end * isz:(self._end + m) * isz] = src
        self._end += m
        if self._end - self._start > cap:
            self._start = self._end - cap

    def _move_to_front(self, src: int, count: int) -> None:
        """Move store[src:src+count] to store[0:count] in non-overlapping chunks."""
        if count <= 0 or src == 0:
            return
        b = self._bytes
        isz = EVENT_DTYPE.itemsize
        if src * 64 < count:  # tiny slack: one temporary copy beats many small chunks
            b[:count * isz] = b[src * isz:(src + count) * isz].copy()
            return
        step = src  # chunks no longer than the shift never overlap their destination
        i = 0
        while i < count:
            j = min(i + step, count)
            b[i * isz:j * isz] = b[(src + i) * isz:(src + j) * isz]
            i = j

    def clear(self) -> None:
        """Drop every held event (``total`` keeps counting what was ever appended)."""
        self._start = self._end = 0

    # ------------------------------------------------------------------ reading
    def view(self, copy: bool = False) -> np.ndarray:
        """All held events, oldest first (a view unless ``copy``)."""
        out = self._store[self._start:self._end]
        return _copy(out) if copy else out

    def latest(self, n: int, copy: bool = False) -> np.ndarray:
        """The ``n`` newest events (fewer if fewer are held), chronological, contiguous."""
        n = int(n)
        if n < 0:
            raise EventBufferError(f"EventBuffer.latest: n must be >= 0, got {n}")
        n = min(n, self._end - self._start)
        out = self._store[self._end - n:self._end]
        return _copy(out) if copy else out

    def index_of_time(self, t_ns: int) -> int:
        """Number of held events with ``t <= t_ns`` (0..len): the split index at time ``t_ns``.

        ``view()[:i]`` are the events at or before ``t_ns``, ``view()[i:]`` those after.
        A binary search: it assumes the held times are sorted (see :attr:`out_of_order`).
        """
        times = self._store["t"][self._start:self._end]  # strided view, no copy
        # bisect on the view: O(log n) element reads; np.searchsorted would copy the
        # strided field (O(n)) first.
        return bisect.bisect_right(times, int(t_ns))

    def window_before(self, t_ns: int, n: int, copy: bool = False) -> np.ndarray:
        """The ``n`` most recent events with ``t <= t_ns`` (fewer if fewer are held)."""
        n = int(n)
        if n < 0:
            raise EventBufferError(f"EventBuffer.window_before: n must be >= 0, got {n}")
        i = self._start + self.index_of_time(t_ns)
        out = self._store[max(self._start, i - n):i]
        return _copy(out) if copy else out

    def window_after(self, t_ns: int, n: int, copy: bool = False) -> np.ndarray:
        """The ``n`` first events with ``t > t_ns`` (may be shorter: not yet arrived)."""
        n = int(n)
        if n < 0:
            raise EventBufferError(f"EventBuffer.window_after: n must be >= 0, got {n}")
        i = self._start + self.index_of_time(t_ns)
        out = self._store[i:min(self._end, i + n)]
        return _copy(out) if copy else out
