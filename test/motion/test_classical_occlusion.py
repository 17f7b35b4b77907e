"""Track visibility and occlusion of the classical backend with a moving camera (issue 12,
item 3): points of a scene without occluders stay visible, a seeded track dies about where it
is reported occluded, and a background point under a passing occluder keeps the background's
motion (``bg_hold``) instead of being carried away. (A still camera's points under a passing
object: test_classical_still_camera.py.)

Synthetic event scenes: random dots (each firing events, random polarity, uniform times, on
the pixel it covers) on a translating background and, optionally, on a square occluder that
moves differently and hides the background dots behind it.
"""

import numpy as np
import pytest
from support.tracks import run_tracks

from teto_ros.events.types import EVENT_DTYPE
from teto_ros.motion.base import get_backend

W, H = 160, 120
V_BG = np.array([60.0, 0.0])  # px/s: 2 px per output


OCC0 = np.array([70.0, -50.0])  # the occluder's top-left corner at t = 0
OCC_SIZE = 40.0
V_OCC = np.array([0.0, 300.0])  # 10 px per output, downwards across the frame


def _events(rate: float, duration: float, v_bg=V_BG, seed: int = 0, occluder: bool = False):
    """Events of 2500 background dots moving at ``v_bg`` and, with ``occluder``, of 400 dots
    on the occluder square (the background's events behind it removed)."""
    rng = np.random.default_rng(seed)
    n_bg, n_occ = 2500, 400 if occluder else 0
    p0 = np.concatenate([rng.uniform([-40, -10], [W + 10, H + 10], size=(n_bg, 2)),
                         rng.uniform(0, OCC_SIZE, size=(n_occ, 2))])
    n = int(rate * duration)
    t = np.sort(rng.uniform(0.0, duration, n))
    k = rng.integers(0, n_bg + n_occ, n)
    on_occ = k >= n_bg
    vel = np.where(on_occ[:, None], V_OCC[None], np.asarray(v_bg, float)[None])
    base = np.where(on_occ[:, None], OCC0[None] + p0[k], p0[k])
    xy = np.rint(base + vel * t[:, None] + rng.normal(0.0, 0.35, size=(n, 2)))
    keep = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
    if occluder:
        lo = OCC0[None] + V_OCC[None] * t[:, None]
        keep &= ~(((xy >= lo) & (xy < lo + OCC_SIZE)).all(axis=1) & ~on_occ)
    ev = np.zeros(int(keep.sum()), EVENT_DTYPE)
    ev["x"], ev["y"] = xy[keep, 0], xy[keep, 1]
    ev["polarity"] = rng.integers(0, 2, ev.size)
    ev["t"] = (t[keep] * 1e9).astype(np.int64)
    return ev


def _grid(n_x=8, n_y=6, margin=12.0, right=None):
    right = W - 1 - margin if right is None else right
    gx, gy = np.meshgrid(np.linspace(margin, right, n_x),
                         np.linspace(margin, H - 1 - margin, n_y))
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def _run(ev, queries, n_outputs, **opts):
    return run_tracks(ev, queries, W, H, n_outputs, 3, **opts)


def test_textured_scene_without_occluders_keeps_every_point_visible():
    for v in ([60.0, 0.0], [20.0, 10.0], [0.0, 0.0]):  # 2, 0.75 and 0 px per output
        ev = _events(1e6, 0.75, v_bg=v, seed=2)
        q = _grid(right=W - 60.0)  # stay inside over the sequence
        xy, vis, times = _run(ev, q, 20)
        assert vis.all(), v
        t_s = times * 1e-9
        truth = q[:, None] + np.asarray(v)[None, None] * (t_s - t_s[0])[None, :, None]
        assert np.median(np.linalg.norm(xy - truth, axis=2)) < 1.0


def test_confidence_falls_below_the_death_threshold_about_where_visibility_ends():
    # a seeded track dies when its confidence stays below min_confidence (0.3, the node's
    # default); with fb_sigma 1.5 that was at a forward-backward error of 2.3 px, less than
    # half the visibility threshold (5 px), and seeded tracks the report still counted as
    # visible died (demo sample OA 0.872 below always-visible 0.88, docs/benchmarks.md)
    est = get_backend("classical")
    conf = np.exp(-0.5 * (np.array([3.0, est.fb_thresh]) / est.fb_sigma) ** 2)
    assert conf[0] > 0.5 and 0.2 < conf[1] < 0.3


def _covered(p, t_s):
    lo = OCC0 + V_OCC * t_s
    return bool(((p >= lo) & (p < lo + OCC_SIZE)).all())


def _occluded_point(**opts):
    """The tracks of a background point in the occluder's path (and a grid): the error of the
    point against the truth at each output, and whether the occluder covers it then."""
    ev = _events(1e6, 0.75, occluder=True)
    target = np.array([[80.0, 60.0]])
    xy, vis, times = _run(ev, np.concatenate([target, _grid()]), 20, **opts)
    t_s = times * 1e-9
    truth = target[0][None] + V_BG[None] * (t_s - t_s[0])[:, None]
    covered = np.array([_covered(p, t) for p, t in zip(truth, t_s)])
    assert covered.sum() >= 3 and not covered[-4:].any()  # the case: covered, then passed
    return np.linalg.norm(xy[0] - truth, axis=1), covered


def test_a_point_under_a_passing_occluder_keeps_the_background_motion():
    # the default (bg_hold): the point agreed with the background's affine motion, so when
    # the flow at it turns to the occluder's (10 px per output) it moves by the background's
    # (the map fitted next to the occluder is biased by ~0.5 px per output along its path:
    # the point ends ~6 px off, against 47 px without the hold)
    err, covered = _occluded_point()
    assert err.max() < 8.0
    assert err[-1] < 7.0


def test_without_the_hold_the_occluder_carries_the_point_away():
    err, covered = _occluded_point(bg_hold=False)
    assert err[-1] > 30.0


def test_the_background_motion_is_fitted_despite_an_object():
    from teto_ros.motion.classical import _fit_affine

    h, w = 60, 80
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    a = np.array([[0.01, -0.02, 1.5], [0.015, 0.005, -0.75]], np.float32)
    flow = np.stack([a[0, 0] * xs + a[0, 1] * ys + a[0, 2],
                     a[1, 0] * xs + a[1, 1] * ys + a[1, 2]], axis=2)
    flow[10:40, 20:50] = (6.0, 3.0)  # an object covering 19 % of the field
    fit, share = _fit_affine(flow)
    np.testing.assert_allclose(fit, a, atol=1e-4)
    assert share == pytest.approx(1.0 - 30 * 30 / (h * w), abs=0.02)
