"""Track visibility of the classical backend with a moving camera (issue 12, item 3): points
of a scene without occluders stay visible, and a seeded track dies about where it is reported
occluded. (A still camera's points under a passing object: test_classical_still_camera.py.
With a moving camera the occluder still carries a covered background point away: the occlusion
hold meant to fix that cost more than it gained and was removed, docs/benchmarks.md.)

Synthetic event scenes: random dots (each firing events, random polarity, uniform times, on
the pixel it covers) on a translating background.
"""

import numpy as np
from support.tracks import run_tracks

from teto_ros.events.types import EVENT_DTYPE
from teto_ros.motion.base import get_backend

W, H = 160, 120
V_BG = np.array([60.0, 0.0])  # px/s: 2 px per output


def _events(rate: float, duration: float, v_bg=V_BG, seed: int = 0):
    """Events of 2500 background dots moving at ``v_bg``."""
    rng = np.random.default_rng(seed)
    n_bg = 2500
    p0 = rng.uniform([-40, -10], [W + 10, H + 10], size=(n_bg, 2))
    n = int(rate * duration)
    t = np.sort(rng.uniform(0.0, duration, n))
    k = rng.integers(0, n_bg, n)
    xy = np.rint(p0[k] + np.asarray(v_bg, float)[None] * t[:, None]
                 + rng.normal(0.0, 0.35, size=(n, 2)))
    keep = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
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
