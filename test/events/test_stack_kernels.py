"""The numba stack kernels give exactly the numpy path's stacks (sum and latest modes)."""

import numpy as np
import pytest

from teto_ros.events import stack as stack_mod
from teto_ros.events import stack_kernels
from teto_ros.events.stack import ExpStacker, RepresentationError, exp_stack
from teto_ros.events.types import make_events

pytestmark = pytest.mark.skipif(stack_kernels.load() is None,
                                reason=f"numba kernels unavailable: {stack_kernels.error()}")


def _random_events(rng, count, w, h):
    t = np.sort(rng.integers(0, 10**9, count))
    return make_events(rng.integers(0, w, count), rng.integers(0, h, count),
                       rng.integers(0, 2, count), t)


def _numpy_stack(monkeypatch, *args, **kw):
    monkeypatch.setenv("TETO_STACK_BACKEND", "numpy")
    try:
        return exp_stack(*args, **kw)
    finally:
        monkeypatch.delenv("TETO_STACK_BACKEND")


@pytest.mark.parametrize("mode", ["sum", "latest"])
@pytest.mark.parametrize("count,n,bins", [(5000, 4096, 10), (1000, 4096, 10), (3000, 3000, 4),
                                          (0, 100, 3), (7, 64, 1)])
def test_kernel_equals_numpy(monkeypatch, mode, count, n, bins):
    rng = np.random.default_rng(count + bins)
    w, h = 23, 17  # small sensor: many events per pixel, so sums and "latest" are exercised
    ev = _random_events(rng, count, w, h)
    ref = _numpy_stack(monkeypatch, ev, w, h, n=n, bins=bins, mode=mode)
    got = exp_stack(ev, w, h, n=n, bins=bins, mode=mode)
    np.testing.assert_array_equal(got, ref)
    out = np.full((h, w, bins), 7.0, np.float32)  # a dirty preallocated output is zeroed first
    np.testing.assert_array_equal(exp_stack(ev, w, h, n=n, bins=bins, mode=mode, out=out), ref)


def test_hand_computed_sum_and_latest():
    # n = 4, B = 2: channel 0 = newest 2 events, channel 1 = all 4
    ev = make_events([0, 1, 1, 0], [0, 0, 0, 0], [1, 1, 0, 0], [1, 2, 3, 4])
    s = exp_stack(ev, 2, 1, n=4, bins=2)
    assert s[0, 0].tolist() == [-1.0, 0.0] and s[0, 1].tolist() == [-1.0, 0.0]
    lat = exp_stack(ev, 2, 1, n=4, bins=2, mode="latest")
    assert lat[0, 0].tolist() == [-1.0, -1.0] and lat[0, 1].tolist() == [-1.0, -1.0]


@pytest.mark.parametrize("mode", ["sum", "latest"])
def test_stacker_sliding_windows_clear_previous(monkeypatch, mode):
    rng = np.random.default_rng(3)
    w, h = 31, 11
    ev = _random_events(rng, 20000, w, h)
    st = ExpStacker(w, h, n=2048, bins=6, mode=mode)
    for lo in (0, 700, 5000, 19000, 19990):
        win = ev[lo:lo + 2048]
        np.testing.assert_array_equal(st(win),
                                      _numpy_stack(monkeypatch, win, w, h, n=2048, bins=6,
                                                   mode=mode))


def test_out_of_bounds_named():
    ev = make_events([0, 5], [0, 0], [1, 1], [1, 2])
    with pytest.raises(RepresentationError, match=r"x=5.*outside the 4x4"):
        exp_stack(ev, 4, 4, n=10, bins=2)
    assert stack_mod._kernels() is not None
