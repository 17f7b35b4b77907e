"""Tracks of the classical backend with a still camera (issue 12, item 3; ``still_pin``): the
background does not move, so its points stay exactly where they are whatever flow DIS's coarse
levels or noise events leave on it, a background point that an object passes over is reported
occluded and found again where it was, and points on a moving object still follow it.

Synthetic scene: a still camera sees a 36 px square of random dots moving right at 20 px per
output (600 px/s) across the middle of a 320x120 frame; a dot fires events only while it moves
(as on an event camera: the still background fires none), plus uniform noise events.
"""

import numpy as np
from support.tracks import run_tracks

from teto_ros.events.types import EVENT_DTYPE

W, H = 320, 120
SIZE = 36.0
Y0 = 42.0  # the square's top row: it covers rows 42-78
V = np.array([600.0, 0.0])


def _x0(t_s, start_s, rest=-30.0):
    """The square's left column at ``t_s`` (at rest at ``rest`` until ``start_s``)."""
    return rest + V[0] * np.maximum(t_s - start_s, 0.0)


def _events(duration=0.6, start_s=0.0, rate=1.5e6, noise=3_000.0, seed=0, y0=(Y0,),
            rest=-30.0):
    """Events of a square of dots for each top row in ``y0`` (the first one at rest at column
    ``rest`` until ``start_s``, the others moving from -30 at 0 s on) and of the noise."""
    rng = np.random.default_rng(seed)
    n_dots = 500
    ts, xys = [], []
    for j, y in enumerate(y0):
        s0, x_rest = (start_s, rest) if j == 0 else (0.0, -30.0)
        p0 = rng.uniform(0, SIZE, size=(n_dots, 2))
        n = int(rate * duration)
        t = np.sort(rng.uniform(0.0, duration, n))
        k = rng.integers(0, n_dots, n)
        xy = np.stack([_x0(t, s0, x_rest) + p0[k, 0], y + p0[k, 1]], 1)
        xy = np.rint(xy + rng.normal(0.0, 0.35, size=(n, 2)))
        keep = (t >= s0) & (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
        ts.append(t[keep])
        xys.append(xy[keep])
    n_noise = int(noise * duration)
    ts.append(rng.uniform(0.0, duration, n_noise))
    xys.append(np.stack([rng.integers(0, W, n_noise), rng.integers(0, H, n_noise)], 1))
    tt = np.concatenate(ts)
    xx = np.concatenate(xys).astype(np.int64)
    order = np.argsort(tt, kind="stable")
    ev = np.zeros(order.size, EVENT_DTYPE)
    ev["x"], ev["y"] = xx[order, 0], xx[order, 1]
    ev["polarity"] = rng.integers(0, 2, ev.size)
    ev["t"] = (tt[order] * 1e9).astype(np.int64)
    return ev


def _run(ev, queries, n_outputs, **opts):
    xy, vis, times = run_tracks(ev, queries, W, H, n_outputs, 2, **opts)
    return xy, vis, times * 1e-9


def _background():
    """Points off the square's path (rows < 30 or > 90) and one in it."""
    gx, gy = np.meshgrid(np.linspace(10.0, 310.0, 11), [12.0, 24.0, 98.0, 110.0])
    return np.concatenate([[[100.0, 60.0]], np.stack([gx.ravel(), gy.ravel()], 1)])


def test_still_background_points_stay_put_and_visible():
    q = _background()
    xy, vis, t_s = _run(_events(), q, 15)
    off = np.abs(xy[1:] - q[1:, None]).max()
    assert off == 0.0  # not a fraction of a pixel
    assert vis[1:].all()


def test_background_point_under_the_object_is_occluded_then_found_where_it_was():
    q = _background()
    xy, vis, t_s = _run(_events(), q, 15)
    left = _x0(t_s, 0.0)
    # under the square's inside (8 px from its edges), then the square's trailing edge 10 px
    # beyond the point (its events are in the 11 x 11 box before)
    covered = (left + 8 <= q[0, 0]) & (q[0, 0] < left + SIZE - 8)
    passed = left > q[0, 0] + 10
    assert covered.sum() >= 1 and passed.sum() >= 5
    assert not vis[0, covered].any()
    assert vis[0, passed].all()
    assert np.abs(xy[0] - q[0]).max() <= 1.0  # never carried away (20 px per output)


def test_without_still_pin_the_object_carries_the_point_away():
    q = _background()
    xy, _, _ = _run(_events(), q, 15, still_pin=False)
    assert np.linalg.norm(xy[0, -1] - q[0]) > 8.0


def test_points_on_the_object_follow_it_also_when_it_starts_from_rest():
    # the square is at rest (no events) until 0.2 s, then moves, while a second one moves
    # below it all along (a still view with events): its points are not pinned, they move as
    # without still_pin (the flow's own lag at the start is the same either way)
    start = 0.2
    q = np.array([[30.0, 2.0 + 10.0], [45.0, 2.0 + 25.0]])  # inside (columns 20-56 at rest)
    ev = _events(start_s=start, y0=(2.0, 80.0), rest=20.0)
    xy, vis, t_s = _run(ev, q, 15)
    ref, _, _ = _run(ev, q, 15, still_pin=False)
    assert np.abs(xy - ref).max() < 1.5
    assert (xy[:, -1, 0] - xy[:, -5, 0]).min() > 60.0  # 80 px in 4 outputs
    assert vis[:, -5:].all()


def test_a_moving_camera_is_not_changed():
    # the background fires events everywhere (not a still view): nothing is pinned or stopped
    rng = np.random.default_rng(3)
    dots = rng.uniform([-60, 0], [W, H], size=(4000, 2))
    n = 600_000
    t = np.sort(rng.uniform(0.0, 0.5, n))
    k = rng.integers(0, dots.shape[0], n)
    xy = np.rint(dots[k] + np.array([60.0, 0.0]) * t[:, None])
    keep = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
    ev = np.zeros(int(keep.sum()), EVENT_DTYPE)
    ev["x"], ev["y"] = xy[keep, 0], xy[keep, 1]
    ev["polarity"] = rng.integers(0, 2, ev.size)
    ev["t"] = (t[keep] * 1e9).astype(np.int64)
    q = _background()[1:]
    a, va, _ = _run(ev, q, 12)
    b, vb, _ = _run(ev, q, 12, still_pin=False)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(va, vb)
    assert np.median(np.abs(a[:, -1, 0] - q[:, 0] - 22.0)) < 2.0  # 2 px per output
