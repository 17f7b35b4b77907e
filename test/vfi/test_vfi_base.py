"""Interval validation, target times and the interpolator registry."""

from __future__ import annotations

import numpy as np
import pytest

from teto_ros.events.types import EVENT_DTYPE
from teto_ros.vfi import base
from teto_ros.vfi.base import Interval, VfiError, check_targets, make_interpolator, target_times


def _frames(h=6, w=8, c=3):
    return np.zeros((h, w, c), np.uint8), np.full((h, w, c), 200, np.uint8)


def _events(ts, x=1, y=2):
    ev = np.zeros(len(ts), EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"] = ts, x, y
    return ev


def test_target_times_exact_integer_split():
    assert target_times(0, 100, 4) == [25, 50, 75]
    assert target_times(10, 20, 3) == [13, 16]  # 10 + 10/3 and 10 + 20/3, floored
    assert target_times(5, 6, 1) == []
    with pytest.raises(VfiError, match="factor"):
        target_times(0, 10, 0)


def test_interval_accepts_good_input_and_mono():
    f0, f1 = _frames()
    iv = Interval(f0, f1, 100, 200, _events([100, 150, 200]), 8, 6)
    assert not iv.mono and iv.duration_ns == 100
    np.testing.assert_allclose(iv.tau([100, 125, 200]), [0.0, 0.25, 1.0])
    m = Interval(f0[:, :, 0], f1[:, :, 0], 0, 1, None, 8, 6)
    assert m.mono and m.events.size == 0 and m.all_events().size == 0


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(frame1=np.zeros((6, 9, 3), np.uint8)), "frame sizes differ"),
        (dict(width=9), "geometry is 9x6"),
        (dict(t1_ns=100), "stamps must increase"),
        (dict(events=_events([150, 120])), "not sorted .*event 1 at 120 ns"),
        (dict(events=_events([150], x=8)), "outside the 8x6 image"),
        (dict(events=_events([250])), "outside the interval"),
        (dict(frame0=np.zeros((6, 8, 3), np.float32)), "uint8"),
        (dict(events=np.zeros(3, np.int64)), "EVENT_DTYPE"),
    ],
)
def test_interval_bad_input_names_the_problem(kw, match):
    f0, f1 = _frames()
    args = dict(
        frame0=f0, frame1=f1, t0_ns=100, t1_ns=200, events=_events([150]), width=8, height=6
    )
    args.update(kw)
    with pytest.raises(VfiError, match=match):
        Interval(**args)


def test_check_targets():
    f0, f1 = _frames()
    iv = Interval(f0, f1, 100, 200, None, 8, 6)
    assert check_targets(iv, [100, 150, 200]).tolist() == [100, 150, 200]
    with pytest.raises(VfiError, match="outside the interval"):
        check_targets(iv, [99])
    with pytest.raises(VfiError, match="increasing"):
        check_targets(iv, [150, 140])


def test_registry_unknown_and_broken_backends(monkeypatch):
    with pytest.raises(VfiError, match="unknown interpolation backend 'nope'; known: .*splat"):
        make_interpolator("nope")
    monkeypatch.setitem(base._LAZY, "broken", "teto_ros.vfi._no_such_module")
    with pytest.raises(VfiError, match="'broken' failed to import: ModuleNotFoundError"):
        make_interpolator("broken")

    class Const(base.Interpolator):
        def interpolate(self, interval, targets_ns):
            return [interval.frame0 for _ in targets_ns]

    monkeypatch.setitem(base._REGISTRY, "const", Const)
    assert isinstance(make_interpolator("const"), Const)
