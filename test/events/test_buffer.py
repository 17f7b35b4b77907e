"""EventBuffer: wrap-around, latest(n), time windows, capacity bound, order counting."""

import numpy as np
import pytest

from teto_ros.events.buffer import EventBuffer, EventBufferError
from teto_ros.events.types import EVENT_DTYPE, make_events


def _ev(t):
    t = np.asarray(t, dtype=np.int64)
    return make_events(t % 7, t % 5, t % 2, t)


def test_empty():
    b = EventBuffer(10)
    assert len(b) == 0 and b.total == 0 and b.t_last is None and b.t_first is None
    assert b.latest(5).shape == (0,) and b.latest(5).dtype == EVENT_DTYPE
    assert b.index_of_time(100) == 0
    assert len(b.window_before(100, 3)) == 0 and len(b.window_after(100, 3)) == 0


def test_append_latest_and_wraparound_many_small_packets():
    b = EventBuffer(10)
    for start in range(0, 100, 4):  # packets of 4: wrap the ring many times
        b.append(_ev(np.arange(start, start + 4)))
        held = b.view()
        assert len(held) == min(10, start + 4)
        # always the newest events, in order, contiguous
        np.testing.assert_array_equal(held["t"], np.arange(start + 4 - len(held), start + 4))
        assert held.flags.c_contiguous
    assert b.total == 100 and len(b) == 10 and b.dropped == 90
    assert b.wrap_copies > 0
    np.testing.assert_array_equal(b.latest(3)["t"], [97, 98, 99])
    np.testing.assert_array_equal(b.latest(50)["t"], np.arange(90, 100))
    assert b.t_last == 99 and b.t_first == 90
    # the other fields travel with t
    lat = b.latest(10)
    np.testing.assert_array_equal(lat["x"], lat["t"] % 7)
    np.testing.assert_array_equal(lat["polarity"], lat["t"] % 2)


def test_capacity_bound_and_memory_bound():
    b = EventBuffer(1000)
    assert b.nbytes == 1000 * EVENT_DTYPE.itemsize
    for i in range(50):
        b.append(_ev(np.arange(i * 137, (i + 1) * 137)))
        assert len(b) <= 1000
    np.testing.assert_array_equal(b.view()["t"], np.arange(50 * 137 - 1000, 50 * 137))


def test_packet_larger_than_capacity_and_equal():
    b = EventBuffer(8)
    b.append(_ev(np.arange(3)))
    b.append(_ev(np.arange(3, 23)))  # 20 > capacity: keep the last 8
    np.testing.assert_array_equal(b.view()["t"], np.arange(15, 23))
    b.append(_ev(np.arange(23, 31)))  # exactly capacity
    np.testing.assert_array_equal(b.view()["t"], np.arange(23, 31))
    assert b.total == 31


def test_packet_crossing_the_wrap_point():
    b = EventBuffer(10)
    b.append(_ev(np.arange(9)))
    b.append(_ev(np.arange(9, 16)))  # 1 slot at the end, 6 wrap to the front
    np.testing.assert_array_equal(b.view()["t"], np.arange(6, 16))
    b.append(_ev(np.arange(16, 17)))
    np.testing.assert_array_equal(b.view()["t"], np.arange(7, 17))
    assert b.t_first == 7 and b.t_last == 16


def test_views_when_contiguous_copies_when_wrapped():
    b = EventBuffer(10)
    b.append(_ev(np.arange(8)))
    v = b.latest(5)
    assert np.shares_memory(v, b._store) and b.wrap_copies == 0
    b.append(_ev(np.arange(8, 12)))  # head now at slot 2: held data = slots 2..9, 0..1
    w = b.latest(5)  # slots 7..9, 0..1: crosses the wrap point
    assert not np.shares_memory(w, b._store) and b.wrap_copies == 1
    np.testing.assert_array_equal(w["t"], np.arange(7, 12))
    np.testing.assert_array_equal(b.latest(2)["t"], [10, 11])  # slots 0..1: a view again
    assert np.shares_memory(b.latest(2), b._store)
    c = b.latest(2, copy=True)
    assert not np.shares_memory(c, b._store)


def test_random_packets_against_list_model():
    rng = np.random.default_rng(7)
    for cap in (1, 7, 64):
        b = EventBuffer(cap)
        allt = np.zeros(0, np.int64)
        t0 = 0
        for _ in range(60):
            m = int(rng.integers(0, 2 * cap + 2))
            t = t0 + np.cumsum(rng.integers(0, 3, m))  # sorted with ties
            t0 = int(t[-1]) if m else t0
            b.append(_ev(t))
            allt = np.concatenate([allt, t])[-cap:]
            np.testing.assert_array_equal(b.view()["t"], allt)
            if len(allt):
                for q in (allt[0] - 1, allt[len(allt) // 2], allt[-1], allt[-1] + 1):
                    i = int(np.searchsorted(allt, q, side="right"))
                    assert b.index_of_time(q) == i
                    np.testing.assert_array_equal(b.window_before(q, 3)["t"],
                                                  allt[max(0, i - 3):i])
                    np.testing.assert_array_equal(b.window_after(q, 3)["t"], allt[i:i + 3])
                k = int(rng.integers(0, cap + 2))
                np.testing.assert_array_equal(b.latest(k)["t"],
                                              allt[len(allt) - min(k, len(allt)):])
        assert b.out_of_order == 0


def test_time_windows():
    b = EventBuffer(100)
    t = np.array([10, 20, 20, 30, 40, 50, 60])
    b.append(_ev(t))
    assert b.index_of_time(5) == 0
    assert b.index_of_time(20) == 3  # t <= 20: 10, 20, 20
    assert b.index_of_time(25) == 3
    assert b.index_of_time(60) == 7 and b.index_of_time(1000) == 7
    np.testing.assert_array_equal(b.window_before(20, 2)["t"], [20, 20])
    np.testing.assert_array_equal(b.window_before(20, 10)["t"], [10, 20, 20])
    np.testing.assert_array_equal(b.window_before(45, 3)["t"], [20, 30, 40])
    np.testing.assert_array_equal(b.window_after(20, 2)["t"], [30, 40])
    # shorter: not arrived yet
    np.testing.assert_array_equal(b.window_after(45, 10)["t"], [50, 60])
    assert len(b.window_after(60, 5)) == 0
    assert len(b.window_before(5, 5)) == 0


def test_time_windows_after_wrap():
    b = EventBuffer(6)
    for s in range(0, 30, 3):
        b.append(_ev(np.arange(s, s + 3) * 10))
    # held: t = 240..290
    np.testing.assert_array_equal(b.view()["t"], np.arange(24, 30) * 10)
    assert b.index_of_time(255) == 2
    np.testing.assert_array_equal(b.window_before(255, 5)["t"], [240, 250])
    np.testing.assert_array_equal(b.window_after(255, 2)["t"], [260, 270])


def test_views_and_copies():
    b = EventBuffer(4)
    b.append(_ev([1, 2, 3]))
    kept = b.latest(2, copy=True)
    b.append(_ev([4, 5, 6, 7]))
    np.testing.assert_array_equal(kept["t"], [2, 3])
    np.testing.assert_array_equal(b.latest(2)["t"], [6, 7])


def test_out_of_order_counted_not_sorted():
    b = EventBuffer(100)
    b.append(_ev([1, 2, 5, 4, 6]))  # one inside the packet
    b.append(_ev([3, 7]))  # one across the packet boundary (3 < 6)
    assert b.out_of_order == 2
    np.testing.assert_array_equal(b.view()["t"], [1, 2, 5, 4, 6, 3, 7])  # kept as given


def test_clear():
    b = EventBuffer(5)
    b.append(_ev([1, 2, 3]))
    b.clear()
    assert len(b) == 0 and b.total == 3 and b.t_last is None
    b.append(_ev([9]))
    np.testing.assert_array_equal(b.view()["t"], [9])


def test_bad_input():
    with pytest.raises(EventBufferError, match="capacity"):
        EventBuffer(0)
    b = EventBuffer(5)
    with pytest.raises(EventBufferError, match="EVENT_DTYPE"):
        b.append(np.zeros(3, dtype=np.int64))
    with pytest.raises(EventBufferError, match="EVENT_DTYPE"):
        b.append([1, 2])
    with pytest.raises(EventBufferError, match="n must be"):
        b.latest(-1)
    assert issubclass(EventBufferError, ValueError)


def test_synthetic_bench_stream_through_buffer():
    from teto_ros.bench.io import packet_bounds, synthetic_stream

    ev = synthetic_stream(20_000, 64, 48, seed=1)
    assert ev.shape == (20_000,) and ev.dtype == EVENT_DTYPE
    t = ev["t"]
    assert np.all(np.diff(t) >= 0) and np.all(t % 1000 == 0)  # sorted, µs timestamps
    assert ev["x"].max() < 64 and ev["y"].max() < 48
    b = packet_bounds(t, 100_000)
    assert b[0] == 0 and b[-1] == 20_000 and np.all(np.diff(b) > 0)
    buf = EventBuffer(5_000)
    for i in range(len(b) - 1):
        buf.append(ev[b[i]:b[i + 1]])
    assert buf.out_of_order == 0 and buf.total == 20_000
    np.testing.assert_array_equal(buf.view(), ev[-5_000:])
