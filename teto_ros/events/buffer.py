"""Rolling buffer of the most recent decoded events.

:class:`EventBuffer` keeps the newest ``capacity`` events of one stream in one structured
array (:data:`~teto_ros.events.types.EVENT_DTYPE`) used as a ring.

Storage layout ("ring, copy on wrapped reads")
----------------------------------------------
The storage has exactly ``capacity`` slots; a packet is copied once (two memcpys when it
crosses the end of the storage) and overwrites the oldest events. So an append costs one
13-byte copy per event, no per-event Python, and memory is bounded by ``capacity * 13``
bytes (10 M events: 130 MB). A read (:meth:`latest`, :meth:`view`, :meth:`window_before`,
:meth:`window_after`) whose range is contiguous in the storage returns a *view*; one that
crosses the wrap point returns a fresh contiguous *copy* (two memcpys; counted in
:attr:`wrap_copies`). For ``n``-event reads that happens with probability about
``n / capacity`` per read. (Measured against a linear buffer compacted on overflow, which
keeps every read a view: that design moves ``capacity / slack`` extra events per appended
event and needs ``(1 + slack/capacity)`` the memory; the ring appends faster, see
``teto bench io``.)

Views
-----
Treat every returned array as valid only until the next :meth:`append`/:meth:`clear`
(a view's slots get overwritten); pass ``copy=True`` to always get an independent copy.
All copies go through a ``uint8`` view: numpy copies the packed 13-byte structured dtype
field by field, a byte copy is a memcpy (much faster). The buffer is not
thread-safe: appends and reads must come from one thread, or be guarded by the caller's lock.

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
    """The most recent ``capacity`` events of one stream, in arrival order (a ring)."""

    def __init__(self, capacity: int, check_order: bool = True) -> None:
        capacity = int(capacity)
        if capacity < 1:
            raise EventBufferError(f"EventBuffer: capacity must be >= 1, got {capacity}")
        self._capacity = capacity
        # np.empty does not touch the pages: resident memory grows with use.
        self._store = np.empty(capacity, dtype=EVENT_DTYPE)
        self._bytes = self._store.view(np.uint8)  # all copies go through this byte view
        self._times = self._store["t"]  # strided view, no copy
        self._head = 0  # next slot to write
        self._count = 0
        self._total = 0
        self._out_of_order = 0
        self._wrap_copies = 0
        self._check_order = bool(check_order)

    # ------------------------------------------------------------------ properties
    @property
    def capacity(self) -> int:
        return self._capacity

    @property
    def total(self) -> int:
        """Number of events ever appended (including those already dropped)."""
        return self._total

    @property
    def dropped(self) -> int:
        """Events appended but no longer held (pushed out by newer ones or cleared)."""
        return self._total - self._count

    @property
    def out_of_order(self) -> int:
        """Events whose time was smaller than the time of the event before them."""
        return self._out_of_order

    @property
    def wrap_copies(self) -> int:
        """Reads that crossed the ring's wrap point and were returned as copies."""
        return self._wrap_copies

    @property
    def nbytes(self) -> int:
        """Bytes of the (virtual) storage allocation: capacity * itemsize."""
        return self._store.nbytes

    @property
    def t_last(self) -> int | None:
        """Time (ns) of the newest held event, None when empty."""
        if self._count == 0:
            return None
        return int(self._times[(self._head - 1) % self._capacity])

    @property
    def t_first(self) -> int | None:
        """Time (ns) of the oldest held event, None when empty."""
        if self._count == 0:
            return None
        return int(self._times[self._start()])

    def __len__(self) -> int:
        return self._count

    def __repr__(self) -> str:
        return (
            f"EventBuffer(capacity={self._capacity}, len={len(self)}, total={self._total}, "
            f"t_first={self.t_first}, t_last={self.t_last})"
        )

    def _start(self) -> int:
        """Storage slot of the oldest held event."""
        return (self._head - self._count) % self._capacity

    # ------------------------------------------------------------------ writing
    def append(self, events: np.ndarray) -> None:
        """Append one decoded packet (EVENT_DTYPE array, oldest first)."""
        if not isinstance(events, np.ndarray) or events.dtype != EVENT_DTYPE:
            got = events.dtype if isinstance(events, np.ndarray) else type(events).__name__
            raise EventBufferError("EventBuffer.append: expected an EVENT_DTYPE numpy array, got "
                                   f"{got}")
        if events.ndim != 1:
            raise EventBufferError("EventBuffer.append: expected a 1-D event array, got shape "
                                   f"{events.shape}")
        m = events.shape[0]
        if m == 0:
            return
        if self._check_order:
            t = events["t"].copy()  # contiguous: faster compare than the 13-byte-strided field
            bad = int(np.count_nonzero(t[1:] < t[:-1])) if m > 1 else 0
            if self._count and int(t[0]) < int(self._times[(self._head - 1) % self._capacity]):
                bad += 1
            self._out_of_order += bad
        self._total += m
        cap = self._capacity
        isz = EVENT_DTYPE.itemsize
        if m >= cap:
            events = events[m - cap:]
            m = cap
        src = np.ascontiguousarray(events).view(np.uint8)
        h = self._head
        first = min(m, cap - h)
        self._bytes[h * isz:(h + first) * isz] = src[:first * isz]
        if first < m:
            self._bytes[:(m - first) * isz] = src[first * isz:]
        self._head = (h + m) % cap
        self._count = min(cap, self._count + m)

    def clear(self) -> None:
        """Drop every held event (``total`` keeps counting what was ever appended)."""
        self._head = self._count = 0

    # ------------------------------------------------------------------ reading
    def _slice(self, lo: int, hi: int, copy: bool) -> np.ndarray:
        """Held events ``lo..hi`` (0 = oldest): a view if contiguous in storage, else a copy."""
        n = hi - lo
        if n <= 0:
            return self._store[:0].copy() if copy else self._store[:0]
        cap = self._capacity
        a = (self._start() + lo) % cap
        if a + n <= cap:
            out = self._store[a:a + n]
            return _copy(out) if copy else out
        self._wrap_copies += 1
        isz = EVENT_DTYPE.itemsize
        out = np.empty(n, dtype=EVENT_DTYPE)
        ob = out.view(np.uint8)
        first = cap - a
        ob[:first * isz] = self._bytes[a * isz:]
        ob[first * isz:] = self._bytes[:(n - first) * isz]
        return out

    def view(self, copy: bool = False) -> np.ndarray:
        """All held events, oldest first (see the module doc on views and copies)."""
        return self._slice(0, self._count, copy)

    def latest(self, n: int, copy: bool = False) -> np.ndarray:
        """The ``n`` newest events (fewer if fewer are held), chronological, contiguous."""
        n = int(n)
        if n < 0:
            raise EventBufferError(f"EventBuffer.latest: n must be >= 0, got {n}")
        n = min(n, self._count)
        return self._slice(self._count - n, self._count, copy)

    def index_of_time(self, t_ns: int) -> int:
        """Number of held events with ``t <= t_ns`` (0..len): the split index at time ``t_ns``.

        ``view()[:i]`` are the events at or before ``t_ns``, ``view()[i:]`` those after.
        A binary search: it assumes the held times are sorted (see :attr:`out_of_order`).
        """
        t_ns = int(t_ns)
        if self._count == 0:
            return 0
        cap = self._capacity
        s0 = self._start()
        end = s0 + self._count
        times = self._times
        # bisect on strided views: O(log n) element reads (np.searchsorted would copy the
        # strided field, O(n)). Wrapped: the held data is times[s0:cap] then times[0:end-cap].
        if end <= cap:
            return bisect.bisect_right(times, t_ns, s0, end) - s0
        n1 = cap - s0
        if int(times[0]) <= t_ns:
            return n1 + bisect.bisect_right(times, t_ns, 0, end - cap)
        return bisect.bisect_right(times, t_ns, s0, cap) - s0

    def position(self, t_ns: int | None = None) -> int:
        """Stream position just after the newest held event with ``t <= t_ns`` (after every
        held event when ``t_ns`` is None): how many events of the stream, dropped ones
        included, came up to and including it. It is the ``end`` of the window
        ``window_before(t_ns, n)`` for an incremental
        :class:`~teto_ros.events.stack.ExpStacker`."""
        if t_ns is None:
            return self._total
        return self._total - self._count + self.index_of_time(t_ns)

    def window_before(self, t_ns: int, n: int, copy: bool = False) -> np.ndarray:
        """The ``n`` most recent events with ``t <= t_ns`` (fewer if fewer are held)."""
        n = int(n)
        if n < 0:
            raise EventBufferError(f"EventBuffer.window_before: n must be >= 0, got {n}")
        i = self.index_of_time(t_ns)
        return self._slice(max(0, i - n), i, copy)

    def window_after(self, t_ns: int, n: int, copy: bool = False) -> np.ndarray:
        """The ``n`` first events with ``t > t_ns`` (may be shorter: not yet arrived)."""
        n = int(n)
        if n < 0:
            raise EventBufferError(f"EventBuffer.window_after: n must be >= 0, got {n}")
        i = self.index_of_time(t_ns)
        return self._slice(i, min(self._count, i + n), copy)
