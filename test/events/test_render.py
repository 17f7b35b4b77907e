"""Renderings: counts, time surface, rgb frame, hand-computed on tiny sensors."""

import numpy as np
import pytest

from teto_ros.events.render import event_count_image, event_frame_rgb, time_surface
from teto_ros.events.stack import RepresentationError
from teto_ros.events.types import make_events


def test_event_count_image():
    ev = make_events([0, 1, 1, 2, 1], [0, 0, 0, 1, 0], [1, 0, 1, 1, 0], [1, 2, 3, 4, 5])
    c = event_count_image(ev, 3, 2)
    assert c.dtype == np.uint32 and c.shape == (2, 3)
    np.testing.assert_array_equal(c, [[1, 3, 0], [0, 0, 1]])
    np.testing.assert_array_equal(event_count_image(ev, 3, 2, polarity=1), [[1, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(event_count_image(ev, 3, 2, polarity=0), [[0, 2, 0], [0, 0, 0]])
    many = make_events(np.zeros(70000), np.zeros(70000), np.ones(70000), np.arange(70000))
    c16 = event_count_image(many, 2, 1, dtype=np.uint16)
    assert c16.dtype == np.uint16 and c16[0, 0] == 65535 and c16[0, 1] == 0  # saturates
    assert event_count_image(many[:0], 2, 1).sum() == 0


def test_time_surface_known_values():
    tau = 1000.0
    ev = make_events([0, 0, 1, 2], [0, 0, 0, 0], [1, 0, 1, 1], [0, 1000, 500, 3000])
    ts = time_surface(ev, 3, 1, t_ref_ns=2000, tau_ns=tau)
    # pixel 0: newest at/before 2000 is t=1000 -> e^-1 ;
    # pixel 1: t=500 -> e^-1.5 ; pixel 2: after t_ref -> 0
    np.testing.assert_allclose(ts[0], [np.exp(-1), np.exp(-1.5), 0.0], rtol=1e-6)
    assert ts.dtype == np.float32
    sg = time_surface(ev, 3, 1, t_ref_ns=2000, tau_ns=tau, signed=True)
    # newest at pixel 0 is OFF
    np.testing.assert_allclose(sg[0], [-np.exp(-1), np.exp(-1.5), 0.0], rtol=1e-6)
    d = time_surface(ev, 3, 1, tau_ns=tau)  # t_ref = newest event = 3000
    np.testing.assert_allclose(d[0], [np.exp(-2), np.exp(-2.5), 1.0], rtol=1e-6)
    assert 0.0 <= d.min() and d.max() <= 1.0


def test_time_surface_unsorted_uses_max_time():
    ev = make_events([0, 0], [0, 0], [1, 0], [2000, 1000])  # newer event first
    ts = time_surface(ev, 1, 1, t_ref_ns=2000, tau_ns=1000, signed=True)
    assert ts[0, 0] == pytest.approx(1.0)


def test_event_frame_rgb():
    ev = make_events([0, 1, 1, 2], [0, 0, 0, 0], [1, 0, 1, 0], [1, 2, 3, 4])
    img = event_frame_rgb(ev, 4, 1)
    assert img.dtype == np.uint8 and img.shape == (1, 4, 3)
    np.testing.assert_array_equal(img[0], [[0, 0, 255], [255, 0, 255], [255, 0, 0], [0, 0, 0]])
    bg = np.full((1, 4, 3), 40, np.uint8)
    img2 = event_frame_rgb(ev, 4, 1, on_color=(0, 200, 0), off_color=(10, 10, 10), out=bg)
    assert img2 is bg
    np.testing.assert_array_equal(img2[0], [[40, 200, 40], [40, 200, 40], [40, 40, 40],
                                            [40, 40, 40]])


def test_errors():
    ev = make_events([5], [0], [1], [0])
    for f in (event_count_image, event_frame_rgb):
        with pytest.raises(RepresentationError, match="outside the 4x1 sensor"):
            f(ev, 4, 1)
    with pytest.raises(RepresentationError, match="tau_ns"):
        time_surface(ev, 8, 1, tau_ns=0)
    with pytest.raises(RepresentationError, match="dtype"):
        event_count_image(ev, 8, 1, dtype=np.float32)
    with pytest.raises(RepresentationError, match="on_color"):
        event_frame_rgb(ev, 8, 1, on_color=(0, 0))
