"""Colour-wheel flow rendering and track overlays."""

import numpy as np
import pytest

from teto_ros.motion.base import TrackSet
from teto_ros.motion.flowviz import (FlowVizError, TrackHistory, _flow_to_rgb_numpy, _kernel,
                                     color_wheel, draw_tracks, flow_to_rgb, track_colors)


def test_color_wheel_layout():
    wheel = color_wheel()
    assert wheel.shape == (55, 3)
    np.testing.assert_allclose(wheel[0], [1, 0, 0])  # red
    np.testing.assert_allclose(wheel[15], [1, 1, 0])  # yellow after 15 (RY)
    np.testing.assert_allclose(wheel[21], [0, 1, 0])  # green after 6 (YG)
    np.testing.assert_allclose(wheel[25], [0, 1, 1])  # cyan after 4 (GC)
    np.testing.assert_allclose(wheel[36], [0, 0, 1])  # blue after 11 (CB)
    np.testing.assert_allclose(wheel[49], [1, 0, 1])  # magenta after 13 (BM)


def test_flow_to_rgb_known_colours():
    f = np.zeros((1, 6, 2), np.float32)
    f[0, 1] = [1, 0]  # right, full magnitude: red
    f[0, 2] = [0.5, 0]  # half saturation
    f[0, 3] = [2, 0]  # beyond max: darkened
    f[0, 4] = [-1, 0]  # left: wheel index 27 (cyan-blue)
    f[0, 5] = [np.nan, 0]
    rgb = flow_to_rgb(f, max_mag=1.0)
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 6, 3)
    np.testing.assert_array_equal(rgb[0, 0], [255, 255, 255])
    np.testing.assert_array_equal(rgb[0, 1], [255, 0, 0])
    np.testing.assert_array_equal(rgb[0, 2], [255, 128, 128])
    np.testing.assert_array_equal(rgb[0, 3], [191, 0, 0])
    np.testing.assert_array_equal(rgb[0, 4], [0, round(255 * 9 / 11), 255])
    np.testing.assert_array_equal(rgb[0, 5], [0, 0, 0])
    # max_mag=None normalises by the largest magnitude: (2, 0) becomes pure red
    np.testing.assert_array_equal(flow_to_rgb(f[:, :4])[0, 3], [255, 0, 0])
    with pytest.raises(FlowVizError):
        flow_to_rgb(np.zeros((3, 3)))
    with pytest.raises(FlowVizError):
        flow_to_rgb(f, max_mag=0)


@pytest.mark.parametrize("max_mag", [None, 2.0])
def test_flow_to_rgb_kernel_equals_numpy_definition(max_mag):
    if _kernel() is None:
        pytest.skip("numba unavailable: flow_to_rgb is the numpy definition itself")
    rng = np.random.default_rng(3)
    f = (rng.standard_normal((61, 83, 2)) * 3).astype(np.float32)
    f[5, 5, 0], f[6, 6, 1], f[7, 7] = np.nan, np.inf, 0.0
    f[8, 8] = [1.0, 0.0]  # exact wheel entries and the saturation boundary
    f[9, 9] = [0.0, -2.0]
    for flow in (f, f[::2, ::3]):  # contiguous and strided
        a, b = flow_to_rgb(flow, max_mag), _flow_to_rgb_numpy(flow, max_mag)
        d = np.abs(a.astype(int) - b.astype(int))
        assert (a.dtype == np.uint8 and a.shape == b.shape and d.max() <= 1
                and (d > 0).mean() < 1e-3)
    assert flow_to_rgb(np.zeros((0, 4, 2), np.float32)).shape == (0, 4, 3)
    np.testing.assert_array_equal(flow_to_rgb(np.zeros((2, 2, 2), np.float32)),
                                  np.full((2, 2, 3), 255, np.uint8))


def test_draw_tracks_dots_and_trails():
    img = np.zeros((20, 30, 3), np.uint8)
    t0 = TrackSet(ids=[5, 6], xy=[[5, 5], [20, 10]], visible=[True, True], confidence=[1, 1],
                  age=[0, 0])
    t1 = TrackSet(ids=[5, 6], xy=[[15, 5], [22, 12]], visible=[True, False], confidence=[1, 0],
                  age=[1, 1])
    hist = TrackHistory(maxlen=5)
    hist.push(t0)
    hist.push(t1)
    out = draw_tracks(img, t1, history=hist, radius=2)
    assert img.max() == 0  # input untouched
    c5 = track_colors([5])[0]
    np.testing.assert_array_equal(out[5, 15], c5)  # dot
    np.testing.assert_array_equal(out[5, 10], c5)  # trail between (5, 5) and (15, 5)
    np.testing.assert_array_equal(out[12, 22], [128, 128, 128])  # occluded: grey
    assert out[0, 0].max() == 0
    s, e, ids = hist.segments()
    np.testing.assert_array_equal(ids, [5])  # track 6 became invisible: no segment
    # the same trail from a {id: positions} mapping
    out2 = draw_tracks(img, t1, history={5: np.array([[5, 5], [15, 5]], np.float32)}, radius=2)
    np.testing.assert_array_equal(out2[5, 10], c5)
    grey = draw_tracks(np.zeros((20, 30), np.uint8), t1)
    assert grey.shape == (20, 30, 3)
    with pytest.raises(FlowVizError):
        draw_tracks(np.zeros((2, 2, 4), np.uint8), t1)
