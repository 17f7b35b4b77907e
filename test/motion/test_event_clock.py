"""EventClock on its own (no estimator, no buffer): the grid, coalescing, gaps, arrivals."""

from __future__ import annotations

from teto_ros.motion.clock import EventClock, Tick

MS = 1_000_000


def test_grid_starts_one_period_after_the_first_event_and_takes_in_order():
    c = EventClock(10 * MS)
    assert c.due_count(None) == 0 and c.take(None, latest=False) is None
    c.advance(t_first=5 * MS, t_last=9 * MS, arrival=1.0, gap=False)
    assert c.next_tick == 15 * MS and c.due_count(9 * MS) == 0
    c.advance(t_first=10 * MS, t_last=36 * MS, arrival=2.0, gap=False)
    assert c.due_count(36 * MS) == 3  # 15, 25, 35 ms
    assert c.take(36 * MS, latest=False) == Tick(15 * MS, 2.0, 0)
    assert c.take(36 * MS, latest=False) == Tick(25 * MS, 2.0, 0)  # completed by the same packet
    assert c.due_count(36 * MS) == 1 and c.next_tick == 35 * MS


def test_latest_takes_the_newest_due_tick_and_counts_the_dropped():
    c = EventClock(10 * MS)
    c.advance(0, 0, 0.0, False)
    for k, t in enumerate(range(5, 46, 5)):
        c.advance(t * MS, t * MS, float(k), False)
    tick = c.take(45 * MS, latest=True)
    assert tick.t_sensor_ns == 40 * MS and tick.dropped == 3  # 10, 20, 30 coalesced
    assert tick.arrival == 7.0  # the packet ending at 40 ms was the 8th (k = 7)
    assert c.next_tick == 50 * MS and c.due_count(45 * MS) == 0
    assert len(c._arrivals) == 0


def test_a_gap_resyncs_on_the_same_grid_and_skip_consumes():
    c = EventClock(10 * MS)
    c.advance(0, 2 * MS, 0.0, False)
    assert not c.advance(3 * MS, 4 * MS, 0.0, gap=False)
    assert c.advance(2_003 * MS, 2_004 * MS, 1.0, gap=True)  # the stream paused ~2 s
    assert c.next_tick == 2_010 * MS  # the first tick at or after the resume, on the 10 ms grid
    c.advance(2_005 * MS, 2_031 * MS, 2.0, gap=False)
    assert c.skip(2_031 * MS) == 3 and c.next_tick == 2_040 * MS
    c.restart(20 * MS)
    assert c.next_tick is None and c.period_ns == 20 * MS
