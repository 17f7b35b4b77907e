"""InterpolationPipeline: when intervals are emitted (offline vs live), stamps, errors."""

from __future__ import annotations

import numpy as np
import pytest

from teto_ros.vfi.base import VfiError, make_interpolator
from teto_ros.vfi.pipeline import InterpolationPipeline


def _events(t0, t1, n, w=16, h=12):
    from teto_ros.events.types import EVENT_DTYPE

    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.linspace(t0, t1, n).astype(np.int64)
    ev["x"], ev["y"] = np.arange(n) % w, (np.arange(n) // w) % h
    return ev


def _frames():
    return [np.full((12, 16, 3), v, np.uint8) for v in (0, 100, 200)]


def test_live_mode_emits_each_interval_when_its_closing_frame_arrives():
    p = InterpolationPipeline(
        make_interpolator("blend"),
        4,
        to_sensor=lambda s: s - 1000,
        context_events=50,
        wait_context=False,
    )
    f = _frames()
    out = p.push_frame(f[0], 1000)
    assert [(o.stamp_ns, o.interpolated) for o in out] == [(1000, False)]
    p.push_events(_events(0, 400, 100), 16, 12)
    assert p.process_ready() == []
    p.push_frame(f[1], 1401)
    assert p.pending and p.process_ready() == []  # the events end at 400 < 401: wait
    p.push_events(_events(401, 500, 10), 16, 12)
    out = p.process_ready()
    assert [o.stamp_ns for o in out] == [1100, 1200, 1300, 1401]  # 1000 + i * 401 // 4
    assert [o.interpolated for o in out] == [True, True, True, False]
    assert out[1].image.mean() == pytest.approx(200 / 401 * 100, abs=0.6)  # blend at tau 200/401
    np.testing.assert_array_equal(out[3].image, f[1])
    # no events after the closing frame: processed when forced, or when a later image came
    p.push_frame(f[2], 1801)
    assert p.process_ready() == []
    assert [o.stamp_ns for o in p.process_ready(force=True)][-1] == 1801
    p.push_frame(f[0], 2201)
    p.push_frame(f[1], 2601)
    assert [o.stamp_ns for o in p.process_ready()][-1] == 2201 and p.pending


def test_offline_mode_waits_for_context_after_the_closing_frame():
    p = InterpolationPipeline(make_interpolator("blend"), 2, context_events=50, wait_context=True)
    f = _frames()
    p.push_frame(f[0], 0)
    p.push_events(_events(0, 100, 100))
    p.push_frame(f[1], 100)
    assert p.process_ready() == []  # no events after t1 yet
    p.push_events(_events(101, 200, 60))
    assert [o.stamp_ns for o in p.process_ready()] == [50, 100]
    p.push_frame(f[2], 200)
    assert [o.stamp_ns for o in p.finish()] == [150, 200]


def test_errors():
    p = InterpolationPipeline(make_interpolator("blend"), 2)
    f = _frames()
    p.push_frame(f[0], 10)
    with pytest.raises(VfiError, match="only 1 image"):
        p.finish()
    with pytest.raises(VfiError, match=r"image 1 \(stamp 10 ns\): image stamps must increase"):
        p.push_frame(f[1], 10)
    with pytest.raises(VfiError, match="size 8x12"):
        p.push_frame(np.zeros((12, 8, 3), np.uint8), 20)
    with pytest.raises(VfiError, match="factor"):
        InterpolationPipeline(make_interpolator("blend"), 0)
