"""The output clock on event (sensor) time, ROS-free and without an estimator.

Output k is due at ``t0 + k * period`` (``t0`` = time of the first event after a (re)start
plus one period) once an event at or after that time has arrived. A forward gap in the
stream (longer than ``max_gap_s`` between events, detected by the intake) moves the clock to
the first tick at or after the stream resumed, on the same grid, instead of producing a
burst of outputs over the gap.

Each tick remembers the arrival time (``time.perf_counter()``) of the first packet whose
events reached it, so that an output's end-to-end latency counts from the packet that
completed it, also when a burst makes several outputs due at once.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass


@dataclass(frozen=True)
class Tick:
    """One output time taken from the clock.

    Attributes:
        t_sensor_ns: the output's event (sensor) time.
        arrival: ``time.perf_counter()`` when the packet that
        made it due arrived (None if unknown).
        dropped: older due outputs skipped to take this one (``latest=True``), else 0.
    """

    t_sensor_ns: int
    arrival: float | None
    dropped: int = 0


class EventClock:
    """Due outputs on a fixed grid of event time (not thread-safe: the pipeline holds its lock).

    Args:
        period_ns: the output period in ns of event time.
    """

    def __init__(self, period_ns: int) -> None:
        self.period_ns = int(period_ns)
        self.next_tick: int | None = None  # event time of the next output (None before events)
        # (newest event time, arrival) of the first packet to reach each tick not yet taken
        self._arrivals: collections.deque = collections.deque(maxlen=4096)

    def restart(self, period_ns: int | None = None) -> None:
        """Forget the grid (a new stream); the next events start it again.

        Args:
            period_ns: a new period, or None to keep the current one.
        """
        if period_ns is not None:
            self.period_ns = int(period_ns)
        self.next_tick = None
        self._arrivals.clear()

    def advance(self, t_first: int, t_last: int, arrival: float, gap: bool) -> bool:
        """Account for one packet of buffered events.

        Args:
            t_first: time of the packet's first event (ns).
            t_last: newest buffered event time after the packet (ns).
            arrival: when the packet arrived (``time.perf_counter()``).
            gap: the stream paused before this packet (longer than the intake's ``max_gap_s``).

        Returns:
            True when the clock re-synchronised over the gap.
        """
        period = self.period_ns
        resynced = False
        if self.next_tick is None:
            self.next_tick = t_first + period
        elif gap and t_first > self.next_tick:
            # skip the gap, on the same grid: the next output is the first tick at or after the
            # stream resumed. (Only a pause of the *stream* does this: outputs left behind by a
            # slow estimator are coalesced by take(latest=True) or all taken one by one.)
            self.next_tick += -(-(t_first - self.next_tick) // period) * period
            resynced = True
        if t_last >= self.next_tick:
            step = (t_last - self.next_tick) // period  # the newest tick this packet reached
            arr = self._arrivals
            if not arr or step > (arr[-1][0] - self.next_tick) // period:
                arr.append((t_last, arrival))  # the first packet to reach it
        return resynced

    def due_count(self, t_last: int | None) -> int:
        """Outputs due given the newest buffered event time ``t_last`` (None: no events).

        Returns:
            0 before the first tick is reached, else the number of ticks up to ``t_last``.
        """
        if self.next_tick is None or t_last is None or t_last < self.next_tick:
            return 0
        return 1 + (int(t_last) - self.next_tick) // self.period_ns

    def take(self, t_last: int | None, latest: bool) -> Tick | None:
        """Take the next due output and advance the clock past it.

        Args:
            t_last: the newest buffered event time (None: no events).
            latest: take the newest due tick and count the older ones as dropped (live);
                False: the oldest (offline, nothing dropped).

        Returns:
            The :class:`Tick`, or None when nothing is due.
        """
        n_due = self.due_count(t_last)
        if n_due == 0:
            return None
        period = self.period_ns
        tick = self.next_tick + (n_due - 1) * period if latest else self.next_tick
        dropped = n_due - 1 if latest else 0
        self.next_tick = tick + period
        return Tick(int(tick), self._arrival_of(tick), dropped)

    def skip(self, t_last: int | None) -> int:
        """Consume every due output without computing it.

        Returns:
            How many were skipped.
        """
        n = self.due_count(t_last)
        if n:
            self.next_tick += n * self.period_ns
            self._arrivals.clear()
        return n

    def _arrival_of(self, tick: int) -> float | None:
        """The arrival time of the first packet whose events reached ``tick``; entries of
        ticks before the next one are dropped."""
        arr = self._arrivals
        arrival = None
        for t_last, a in arr:
            if t_last >= tick:
                arrival = a
                break
        while arr and arr[0][0] < self.next_tick:
            arr.popleft()
        return arrival
