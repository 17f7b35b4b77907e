"""Incremental ExpStacker (``end=`` positions): every output equals the full rebuild, bit for bit.

Values are integer sums of +-1 with ``|value| <= n < 2**24`` (exact in float32), so the
tests ask for exact equality, not a tolerance.
"""

import numpy as np
import pytest

from teto_ros.events import stack_kernels
from teto_ros.events.buffer import EventBuffer
from teto_ros.events.stack import ExpStacker, RepresentationError, exp_stack
from teto_ros.events.types import make_events

pytestmark = pytest.mark.skipif(
    stack_kernels.load() is None, reason=f"numba kernels unavailable: {stack_kernels.error()}"
)


def _stream(rng, count, w, h, p_on=0.5):
    t = np.sort(rng.integers(0, 10**9, count))
    pol = (rng.random(count) < p_on).astype(np.uint8)
    return make_events(rng.integers(0, w, count), rng.integers(0, h, count), pol, t)


def _numpy_rebuild(monkeypatch, ev, w, h, n, bins):
    monkeypatch.setenv("TETO_STACK_BACKEND", "numpy")
    try:
        return exp_stack(ev, w, h, n=n, bins=bins)
    finally:
        monkeypatch.delenv("TETO_STACK_BACKEND")


@pytest.mark.parametrize(
    "n,bins,w,h",
    [
        (1000, 5, 13, 7),  # small sensor: many events per pixel, sums far from +-1
        (300, 10, 40, 30),  # n < 2**(B-1): the newest stacks hold no event at all
        (4096, 10, 64, 48),
        (1, 1, 3, 2),
    ],
)
def test_random_steps_equal_rebuild(monkeypatch, n, bins, w, h):
    """Steps of every size (0, 1, < the smallest stack, > n), through the growth phase (fewer
    than n events) and many ring rollovers, against the numpy rebuild of the same window."""
    rng = np.random.default_rng(n + bins)
    ev = _stream(rng, 40 * n + 500, w, h, p_on=0.7)
    st = ExpStacker(w, h, n=n, bins=bins)
    end = 0
    steps = [0, 1, 2, 3] + list(rng.integers(0, max(2, n // 8), 30)) + [n - 1, n, n + 1, 3 * n]
    steps += list(rng.integers(0, 2 * n + 2, 30))
    for k in steps:
        end = min(ev.shape[0], end + int(k))
        win = ev[max(0, end - n) : end]
        got = st(win, end=end)
        np.testing.assert_array_equal(got, _numpy_rebuild(monkeypatch, win, w, h, n, bins))
    assert st.rebuilds == 0
    assert end > 10 * n  # the ring rolled over many times


def test_polarity_and_cancellation():
    """ON/OFF pairs at one pixel cancel to +0.0 (never -0.0) in every channel, as in the
    rebuild; hand-computed values for n = 8, B = 3 (sizes 2, 4, 8)."""
    n, bins = 8, 3
    pol = [1, 0] * 6  # ON at even times, OFF at odd times
    ev = make_events([0] * 12, [0] * 12, pol, np.arange(12))
    st = ExpStacker(1, 1, n=n, bins=bins)
    for end in range(1, 13):
        win = ev[max(0, end - n) : end]
        got = st(win, end=end)
        np.testing.assert_array_equal(got, exp_stack(win, 1, 1, n=n, bins=bins))
        assert not np.signbit(got[got == 0]).any()
        # alternating ON/OFF, the newest ON when end is odd: a stack of s events sums to 1 when
        # s is odd (one unpaired ON), else 0
        want = [float(min(end, s) % 2) for s in (2, 4, 8)]
        assert got[0, 0].tolist() == want, end


def test_event_buffer_positions_with_wrapped_reads(monkeypatch):
    """Windows read from a small EventBuffer (its ring wraps, some reads are copies) with
    ``end=buf.position(t)``, at 30 Hz-like output times, equal the rebuild."""
    rng = np.random.default_rng(5)
    w, h, n, bins = 50, 40, 2000, 10
    ev = _stream(rng, 60_000, w, h)
    buf = EventBuffer(capacity=2600)
    st = ExpStacker(w, h, n=n, bins=bins)
    pos = 0
    t_out = np.linspace(ev["t"][0], ev["t"][-1], 120)[1:]
    for t in t_out:
        hi = int(np.searchsorted(ev["t"], t, side="right")) + int(rng.integers(0, 50))
        buf.append(ev[pos:hi])  # events after t arrive before the output is computed
        pos = max(pos, hi)
        win = buf.window_before(int(t), n)
        got = st(win, end=buf.position(int(t)))
        np.testing.assert_array_equal(got, _numpy_rebuild(monkeypatch, win, w, h, n, bins))
    assert buf.wrap_copies > 0
    assert st.rebuilds == 0


def test_window_that_does_not_continue_is_rebuilt(monkeypatch):
    rng = np.random.default_rng(9)
    w, h, n, bins = 20, 10, 500, 6
    ev = _stream(rng, 5000, w, h)
    other = _stream(rng, 5000, w, h)
    st = ExpStacker(w, h, n=n, bins=bins)
    cases = [
        (ev[1000:1500], 1500),
        (other[1100:1600], 1600),  # positions continue but the events are another stream's
        (ev[:300], 300),  # positions go back (a restart)
        (ev[:400], 400),  # continues
        (ev[100:400], 500),  # a count that does not match the positions
        (ev[2000:2500], 2500),
        (ev[2000:2500], None),  # no position: rebuilt
        (ev[2100:2600], 2600),  # no previous position: rebuilt
        (ev[2200:2700], 2700),
    ]
    for win, end in cases:
        np.testing.assert_array_equal(
            st(win, end=end), _numpy_rebuild(monkeypatch, win, w, h, n, bins)
        )
    assert st.rebuilds == 3


def test_bad_event_leaves_the_stacker_unchanged(monkeypatch):
    rng = np.random.default_rng(2)
    w, h, n, bins = 16, 8, 256, 4
    ev = _stream(rng, 2000, w, h)
    st = ExpStacker(w, h, n=n, bins=bins)
    st(ev[:600], end=600)
    bad = ev[:700].copy()
    bad["x"][650] = w  # outside the sensor
    with pytest.raises(RepresentationError, match=r"x=16.*outside the 16x8 sensor"):
        st(bad[700 - n :], end=700)
    np.testing.assert_array_equal(
        st(ev[:700][-n:], end=700), _numpy_rebuild(monkeypatch, ev[700 - n : 700], w, h, n, bins)
    )
    with pytest.raises(RepresentationError, match="end=10 is before"):
        st(ev[700 - n : 700], end=10)


def test_switching_backends_keeps_values(monkeypatch):
    """Incremental, then the numpy path, then incremental again: every output is right."""
    rng = np.random.default_rng(4)
    w, h, n, bins = 30, 20, 1024, 8
    ev = _stream(rng, 8000, w, h)
    st = ExpStacker(w, h, n=n, bins=bins)
    for i, end in enumerate(range(1500, 8000, 700)):
        win = ev[end - n : end]
        ref = _numpy_rebuild(monkeypatch, win, w, h, n, bins)
        if i % 3 == 1:
            monkeypatch.setenv("TETO_STACK_BACKEND", "numpy")
        got = st(win, end=end)
        monkeypatch.delenv("TETO_STACK_BACKEND", raising=False)
        np.testing.assert_array_equal(got, ref)


def test_restart_rebuilds_a_new_stream(monkeypatch):
    """After restart() a window whose positions happen to continue the old ones is rebuilt."""
    rng = np.random.default_rng(6)
    w, h, n, bins = 12, 9, 400, 5
    ev = _stream(rng, 3000, w, h)
    st = ExpStacker(w, h, n=n, bins=bins)
    st(ev[:1000][-n:], end=1000)
    st.restart()
    other = _stream(rng, 3000, w, h)
    win = other[1100 - n : 1100]
    np.testing.assert_array_equal(
        st(win, end=1100), _numpy_rebuild(monkeypatch, win, w, h, n, bins)
    )
    assert st.rebuilds == 0  # a restart is not a failed continuation


@pytest.mark.parametrize("share", [0.0, 0.75, float("inf")])
def test_fresh_rebuild_and_ring_paths_equal_rebuild(monkeypatch, share):
    """``rebuild_share`` 0 (every call rebuilt by ``rebuild_sum``), the default, and inf (always
    ``ring_update``): random steps through the growth phase and ring rollovers all equal the
    numpy rebuild; the default switches between both paths (the rebuild then clears through
    the ring, since ``ring_update`` leaves no pixel list)."""
    rng = np.random.default_rng(11)
    w, h, n, bins = 24, 16, 512, 10
    ev = _stream(rng, 90 * n, w, h, p_on=0.6)
    st = ExpStacker(w, h, n=n, bins=bins)
    st.rebuild_share = share
    end = 0
    steps = [1, 5, 100, n // 2] + list(rng.integers(0, 2 * n, 60)) + [n - 1, n, n + 1, 5 * n]
    for k in steps:
        end = min(ev.shape[0], end + int(k))
        win = ev[max(0, end - n) : end]
        np.testing.assert_array_equal(st(win, end=end), _numpy_rebuild(monkeypatch, win, w, h, n,
                                                                        bins))
    assert st.rebuilds == 0
    assert end < ev.shape[0]  # no step was cut short
    # rebuilt: the first call (no previous position), every step of >= share * n events (the
    # ring is then not filled), and the step after such a one when it is smaller (it fills it)
    many = [k >= share * n for k in steps]
    want = 1 + sum(m or (i > 1 and many[i - 1]) for i, m in enumerate(many) if i > 0)
    assert st.fresh_rebuilds == want
    assert end > 20 * n  # the ring rolled over many times


def test_more_events_than_n_per_output_like_10m(monkeypatch):
    """At 10 M events/s and 30 Hz more than n events arrive per output (every bin replaced):
    steps of n + 1 .. 1.3 n on a 10-bin stack, many outputs (the ring wraps at every one, the
    mark generations run out and restart), each equal to the numpy rebuild; the same windows
    stacked without positions give the same arrays."""
    rng = np.random.default_rng(12)
    w, h, n, bins = 40, 30, 1200, 10
    ev = _stream(rng, 400 * n, w, h, p_on=0.7)
    st = ExpStacker(w, h, n=n, bins=bins)
    plain = ExpStacker(w, h, n=n, bins=bins)
    end = n
    outputs = 0
    while end + 1.3 * n < ev.shape[0]:
        end += int(rng.integers(n + 1, int(1.3 * n)))
        win = ev[end - n : end]
        got = st(win, end=end)
        want = _numpy_rebuild(monkeypatch, win, w, h, n, bins)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(plain(win), want)
        outputs += 1
    assert outputs > 255 // 2  # more outputs than mark generations
    assert st.fresh_rebuilds == outputs and st.rebuilds == 0


def test_hand_computed_fresh_rebuild_replaces_every_pixel():
    """n = 4, B = 2 (sizes 2, 4) on a 3x1 sensor: a window of 4 new events replaces the old
    stack, pixels it no longer holds read 0."""
    st = ExpStacker(3, 1, n=4, bins=2)
    st.rebuild_share = 0.5
    a = make_events([0, 0, 1, 2], [0] * 4, [1, 1, 0, 1], np.arange(4))
    got = st(a, end=4)
    assert got[0].tolist() == [[0.0, 2.0], [-1.0, -1.0], [1.0, 1.0]]
    b = make_events([1, 1, 1, 0], [0] * 4, [1, 0, 0, 1], np.arange(4, 8))
    got = st(b, end=8)  # newest two: x=1 OFF, x=0 ON; all four: x=1 -> 1 - 2 = -1, x=0 -> +1
    assert got[0].tolist() == [[1.0, 1.0], [-1.0, -1.0], [0.0, 0.0]]
    assert st.fresh_rebuilds == 2


def test_bad_event_in_a_fresh_rebuild_resets(monkeypatch):
    """An event outside the sensor found while rebuilding raises naming it; the stacker is
    reset and the next window is right."""
    rng = np.random.default_rng(13)
    w, h, n, bins = 16, 8, 256, 4
    ev = _stream(rng, 3000, w, h)
    st = ExpStacker(w, h, n=n, bins=bins)
    st(ev[:600][-n:], end=600)
    bad = ev[:1000].copy()
    bad["y"][900] = h
    with pytest.raises(RepresentationError, match=r"y=8\).*outside the 16x8 sensor"):
        st(bad[1000 - n :], end=1000)
    for end in (1300, 1400):
        win = ev[end - n : end]
        np.testing.assert_array_equal(st(win, end=end),
                                      _numpy_rebuild(monkeypatch, win, w, h, n, bins))


def test_other_record_layouts_and_negative_coordinates(monkeypatch):
    """The kernels read the event records: another field order and wider signed fields give
    the same stacks on both paths; a negative coordinate raises on both (no write outside)."""
    rng = np.random.default_rng(14)
    w, h, n, bins = 20, 12, 400, 6
    ev = _stream(rng, 6000, w, h)
    dt = np.dtype([("t", "<i8"), ("polarity", "?"), ("y", "<i4"), ("x", "<i4")])
    other = np.empty(ev.shape[0], dtype=dt)
    for f in ("t", "polarity", "y", "x"):
        other[f] = ev[f]
    st = ExpStacker(w, h, n=n, bins=bins)
    ends = (400, 450, 500, 550, 1000, 1050, 1100)  # rebuilt at 400, 450, 1000, 1050
    for end in ends:
        win = other[end - n : end]
        np.testing.assert_array_equal(
            st(win, end=end), _numpy_rebuild(monkeypatch, ev[end - n : end], w, h, n, bins))
    assert st.fresh_rebuilds == 4
    for step in (10, 3 * n):  # ring_update, then rebuild_sum
        bad = other[: 1100 + step].copy()
        bad["x"][-2] = -1
        with pytest.raises(RepresentationError, match="outside the 20x12 sensor"):
            st(bad[-n:], end=1100 + step)
    assert st.fresh_rebuilds == 4  # the bad rebuild was not counted


def test_rate_changes_at_a_fixed_output_rate(monkeypatch):
    """Outputs at fixed times on a stream whose rate jumps (0, ~0.02 n, ~0.5 n and > n events
    per output, back and forth, with empty stretches): the window is every event before the
    output time (growth phase, empty windows, steps that replace every bin), as the pipeline
    takes it from its buffer; each output equals the numpy rebuild and the kernel rebuild,
    and both incremental paths run."""
    rng = np.random.default_rng(15)
    w, h, n, bins = 48, 32, 2048, 10
    per_output = [0, 0, 40, 1000, 1000, 3000, 0, 40, 40, 2500, 1100, 1000, 30, 0, 5000, 900]
    per_output = per_output * 3
    times = np.arange(len(per_output) + 1) * 1000
    t = np.concatenate([np.sort(rng.integers(times[i], times[i + 1], c))
                        for i, c in enumerate(per_output)])
    ev = make_events(rng.integers(0, w, t.size), rng.integers(0, h, t.size),
                     (rng.random(t.size) < 0.6).astype(np.uint8), t)
    st = ExpStacker(w, h, n=n, bins=bins)
    ends = np.searchsorted(ev["t"], times[1:], side="left")  # the events before each time
    for end in ends:
        win = ev[max(0, end - n) : end]
        got = st(win, end=int(end))
        want = _numpy_rebuild(monkeypatch, win, w, h, n, bins)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got, exp_stack(win, w, h, n=n, bins=bins))
        if win.shape[0] == 0:
            assert not got.any()
    assert st.rebuilds == 0
    assert 0 < st.fresh_rebuilds < len(ends) - 10  # both rebuild_sum and ring_update ran


def test_output_contract_read_only_view_of_one_buffer():
    """What a consumer receives: a read-only float32 (H, W, B) C-contiguous view of the
    stacker's own buffer, the same memory at every call (valid until the next call; copy
    to keep), which the next call updates in place; the buffer starts on a 2 MiB boundary
    when it is large (huge pages, see ``huge_page_zeros``)."""
    rng = np.random.default_rng(16)
    w, h, n, bins = 320, 240, 4000, 10  # 3 MB output: below the huge-page size class
    ev = _stream(rng, 3 * n, w, h)
    st = ExpStacker(w, h, n=n, bins=bins)
    a = st(ev[:n], end=n)
    kept = a.copy()
    b = st(ev[n // 2 : n + n // 2], end=n + n // 2)
    assert a.dtype == np.float32 and a.shape == (h, w, bins) and a.flags.c_contiguous
    assert not a.flags.writeable and not b.flags.writeable
    assert np.shares_memory(a, b)
    np.testing.assert_array_equal(a, b)  # a is the live buffer, updated by the second call
    assert not np.array_equal(kept, b)
    np.testing.assert_array_equal(kept, exp_stack(ev[:n], w, h, n=n, bins=bins))
    with pytest.raises(ValueError):
        a[0, 0, 0] = 1.0
    big = ExpStacker(1280, 720, n=16, bins=10)
    out = big(ev[:16], end=16)
    assert out.__array_interface__["data"][0] % (2 << 20) == 0


def test_huge_page_zeros():
    """Zeroed, the dtype and shape asked for, C-contiguous and writable; large arrays start
    on a 2 MiB boundary and do not overlap; small ones are plain arrays."""
    from teto_ros.events.stack import huge_page_zeros

    a = huge_page_zeros((720, 1280, 10), np.float32)
    b = huge_page_zeros((5 << 20,), np.uint8)
    assert a.shape == (720, 1280, 10) and a.dtype == np.float32 and a.flags.c_contiguous
    assert a.flags.writeable and not a.any() and not b.any()
    assert a.__array_interface__["data"][0] % (2 << 20) == 0
    assert b.__array_interface__["data"][0] % (2 << 20) == 0
    a[-1, -1, -1] = 3.0
    b[:] = 7
    assert a[-1, -1, -1] == 3.0 and a.sum() == 3.0 and not np.shares_memory(a, b)
    small = huge_page_zeros((3, 4), np.int16)
    assert small.shape == (3, 4) and small.dtype == np.int16 and not small.any()
