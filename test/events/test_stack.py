"""exp_stack: nesting, sums, latest mode, fewer-than-n, hand-computed small cases."""

import numpy as np
import pytest

from teto_ros.events.stack import (
    RepresentationError,
    exp_stack,
    latest_per_pixel,
    pixel_index,
    scatter_add,
    stack_sizes,
    stack_times,
)
from teto_ros.events.types import make_events


def _naive(ev, w, h, n, bins, mode="sum"):
    """Direct transcription of the definition: per stack, per event, in Python."""
    ev = ev[-n:]
    out = np.zeros((h, w, bins), np.float32)
    for c in range(bins):
        s = min(len(ev), n // 2 ** (bins - 1 - c))
        for e in ev[len(ev) - s:]:
            v = 1.0 if e["polarity"] else -1.0
            if mode == "sum":
                out[e["y"], e["x"], c] += v
            else:
                out[e["y"], e["x"], c] = v
    return out


def test_stack_sizes():
    assert stack_sizes(300_000, 10) == [585, 1171, 2343, 4687, 9375, 18750, 37500, 75000, 150000,
                                        300000]
    assert stack_sizes(8, 3) == [2, 4, 8]
    assert stack_sizes(8, 3, count=5) == [2, 4, 5]
    assert stack_sizes(3, 3) == [0, 1, 3]


def test_hand_computed_sum():
    # 4x3 sensor, n=8, B=3: stacks hold the newest 2, 4, 8 events.
    x = [0, 1, 2, 3, 0, 0, 1, 1, 2, 3]
    y = [0, 0, 0, 0, 1, 1, 2, 2, 2, 2]
    p = [1, 1, 1, 1, 1, 0, 1, 1, 0, 1]
    ev = make_events(x, y, p, np.arange(10) * 1000)
    s = exp_stack(ev, 4, 3, n=8, bins=3)
    assert s.shape == (3, 4, 3) and s.dtype == np.float32 and s.flags.c_contiguous
    # the first two events (x=0,1 at y=0) are older than n=8 and ignored
    exp = np.zeros((3, 4, 3), np.float32)
    # channel 0: events 8 (2,2,OFF), 9 (3,2,ON)
    exp[2, 2, 0] = -1
    exp[2, 3, 0] = 1
    # channel 1: events 6..9: (1,2,ON) (1,2,ON) (2,2,OFF) (3,2,ON)
    exp[2, 1, 1] = 2
    exp[2, 2, 1] = -1
    exp[2, 3, 1] = 1
    # channel 2: events 2..9 adds (2,0,ON) (3,0,ON) (0,1,ON) (0,1,OFF)
    exp[:, :, 2] = exp[:, :, 1]
    exp[0, 2, 2] = 1
    exp[0, 3, 2] = 1
    exp[1, 0, 2] = 0  # +1 - 1
    np.testing.assert_array_equal(s, exp)


def test_hand_computed_latest():
    x = [0, 0, 1, 0]
    y = [0, 0, 0, 0]
    p = [1, 1, 1, 0]  # pixel (0,0): ON, ON, then OFF last
    ev = make_events(x, y, p, [1, 2, 3, 4])
    s = exp_stack(ev, 2, 1, n=4, bins=2, mode="latest")  # sizes 2, 4
    np.testing.assert_array_equal(s[0, :, 0], [-1, 1])
    np.testing.assert_array_equal(s[0, :, 1], [-1, 1])
    s = exp_stack(ev[:3], 2, 1, n=4, bins=3, mode="latest")  # sizes 1, 2, 3(min with count)
    np.testing.assert_array_equal(s[0, 0], [0, 1, 1])
    np.testing.assert_array_equal(s[0, 1], [1, 1, 1])
    s = exp_stack(ev[:3], 2, 1, n=4, bins=3, mode="sum")
    np.testing.assert_array_equal(s[0, 0], [0, 1, 2])
    np.testing.assert_array_equal(s[0, 1], [1, 1, 1])


def test_fewer_than_n_stays_nested():
    ev = make_events([0, 1, 1, 2, 2], [0, 0, 0, 0, 0], [1, 0, 0, 1, 1], np.arange(5))
    s = exp_stack(ev, 3, 1, n=8, bins=3)  # sizes min(5, [2, 4, 8]) = [2, 4, 5]
    np.testing.assert_array_equal(s[0, :, 0], [0, 0, 2])
    np.testing.assert_array_equal(s[0, :, 1], [0, -2, 2])
    np.testing.assert_array_equal(s[0, :, 2], [1, -2, 2])


def test_random_against_naive_and_nesting():
    rng = np.random.default_rng(3)
    w, h, m = 9, 7, 700
    ev = make_events(rng.integers(0, w, m), rng.integers(0, h, m), rng.integers(0, 2, m),
                     np.arange(m) * 10)
    for mode in ("sum", "latest"):
        for n, bins in ((512, 10), (600, 4), (1000, 3), (100, 1)):
            got = exp_stack(ev, w, h, n=n, bins=bins, mode=mode)
            np.testing.assert_array_equal(got, _naive(ev, w, h, n, bins, mode),
                                          err_msg=f"{mode} n={n} B={bins}")
    s = exp_stack(ev, w, h, n=512, bins=10)
    # nesting: |channel c| counts are non-decreasing; total
    # |sum| of the last channel == 512 events' net polarity
    assert s[..., -1].sum() == (2.0 * ev["polarity"][-512:] - 1).sum()
    assert s[..., 0].sum() == (2.0 * ev["polarity"][-1:] - 1).sum()  # 512 // 2**9 == 1 event


def test_out_reused_and_empty():
    ev = make_events([1], [1], [1], [5])
    out = np.full((2, 2, 3), 7.0, np.float32)
    r = exp_stack(ev, 2, 2, n=4, bins=3, out=out)
    assert r is out
    np.testing.assert_array_equal(out[1, 1], [1, 1, 1])  # sizes min(1,[1,2,4])
    assert out.sum() == 3
    z = exp_stack(make_events([], [], [], []), 2, 2, n=4, bins=3)
    assert z.shape == (2, 2, 3) and not z.any()


def test_stack_times():
    ev = make_events(np.zeros(6), np.zeros(6), np.ones(6), [10, 20, 30, 40, 50, 60])
    st = stack_times(ev, n=4, bins=3)  # sizes 1, 2, 4
    np.testing.assert_array_equal(st, [[60, 60], [50, 60], [30, 60]])
    st = stack_times(ev[:1], n=4, bins=3)  # one event: sizes 0, 1, 1 -> empty stack gets [t, t]
    np.testing.assert_array_equal(st, [[10, 10], [10, 10], [10, 10]])


def test_latest_per_pixel_and_scatter_add():
    pix = np.array([3, 1, 3, 0, 1, 3], np.int32)
    np.testing.assert_array_equal(latest_per_pixel(pix, 4), [0, 0, 0, 1, 1, 1])
    key = np.array([5, 9, 1, 0, 2, 3])  # by time: pixel 3 newest is index 0 (t=5), pixel 1 index 1
    np.testing.assert_array_equal(latest_per_pixel(pix, 4, key=key), [1, 1, 0, 1, 0, 0])
    out = np.zeros(4, np.float32)
    scatter_add(out, pix, np.array([1, 2, 3, 4, 5, 6], np.float32))
    np.testing.assert_array_equal(out, [4, 7, 0, 10])


def test_errors():
    ev = make_events([4], [0], [1], [0])
    with pytest.raises(RepresentationError, match=r"event 0 at \(x=4, y=0\) is outside the 4x3 "
                                                  r"sensor"):
        exp_stack(ev, 4, 3)
    with pytest.raises(RepresentationError, match="mode"):
        exp_stack(ev, 8, 3, mode="max")
    with pytest.raises(RepresentationError, match="out must be"):
        exp_stack(ev, 8, 3, bins=2, out=np.zeros((3, 8, 3), np.float32))
    with pytest.raises(RepresentationError, match="structured"):
        exp_stack(np.zeros(3), 8, 3)
    with pytest.raises(RepresentationError, match="bins"):
        exp_stack(ev, 8, 3, bins=0)
    with pytest.raises(RepresentationError, match="outside"):
        pixel_index(make_events([0], [3], [1], [0]), 4, 3)
    assert issubclass(RepresentationError, ValueError)


def test_torch_variant_matches():
    torch = pytest.importorskip("torch")
    from teto_ros.events.stack import exp_stack_torch

    rng = np.random.default_rng(5)
    w, h, m = 11, 6, 900
    ev = make_events(rng.integers(0, w, m), rng.integers(0, h, m), rng.integers(0, 2, m),
                     np.arange(m))
    for mode in ("sum", "latest"):
        ref = exp_stack(ev, w, h, n=640, bins=7, mode=mode)
        got = exp_stack_torch(ev, w, h, n=640, bins=7, mode=mode)
        assert got.dtype == torch.float32 and tuple(got.shape) == (7, h, w)
        np.testing.assert_array_equal(got.numpy(), np.transpose(ref, (2, 0, 1)))
        np.testing.assert_array_equal(exp_stack_torch(ev, w, h, n=640, bins=7, mode=mode,
                                                      layout="HWB").numpy(), ref)
    assert not exp_stack_torch(ev[:0], w, h, n=8, bins=3).any()


def test_exp_stacker_equals_exp_stack_over_sliding_windows():
    from teto_ros.events.stack import ExpStacker

    rng = np.random.default_rng(9)
    w, h, m = 13, 9, 3000
    ev = make_events(rng.integers(0, w, m), rng.integers(0, h, m), rng.integers(0, 2, m),
                     np.arange(m))
    for mode in ("sum", "latest"):
        st = ExpStacker(w, h, n=512, bins=6, mode=mode)
        assert st.shape == (h, w, 6)
        for a in (0, 400, 450, 2000, 2990):  # overlapping, disjoint and short windows
            got = st(ev[a:a + 700])
            assert not got.flags.writeable
            np.testing.assert_array_equal(got,
                                          exp_stack(ev[a:a + 700], w, h, n=512, bins=6, mode=mode))
        assert not st(ev[:0]).any()
    with pytest.raises(RepresentationError, match="outside"):
        st(make_events([w], [0], [1], [0]))
