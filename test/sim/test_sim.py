"""Simulator, scenes and ground truth: hand-computed cases and consistency properties."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from teto_ros.events.types import EVENT_DTYPE
from teto_ros.sim import (
    AffineMotion,
    GroundTruth,
    GroundTruthError,
    Layer,
    Scene,
    SceneError,
    SimConfigError,
    load_ground_truth,
    make_scene,
    simulate,
)
from teto_ros.sim.render import Renderer

EXACT = dict(contrast_sigma=0.0, refractory_s=0.0, noise_rate_hz=0.0, frame_rate=0.0,
             sensor_t0_ns=0)


def edge_scene(v: float, w: int = 64, h: int = 4, lo: float = 0.2, hi: float = 0.8) -> Scene:
    """Grey vertical step edge (lo for x_ref <= 31, hi for
    x_ref >= 32 when w = 64), moving at v px/s."""
    bg = Layer(
        "background",
        "background",
        {"kind": "edge", "lo": lo, "hi": hi},
        AffineMotion(pivot=((w - 1) / 2, (h - 1) / 2), velocity=(v, 0.0)),
    )
    return Scene(w, h, [bg], name="edge")


def per_pixel(ev, w):
    pix = ev["y"].astype(np.int64) * w + ev["x"]
    order = np.lexsort((ev["t"], pix))
    return pix[order], ev[order]


# --------------------------------------------------------------------------- events


def test_step_edge_moving_right_fires_predicted_off_events():
    v, c, eps = 100.0, 0.2, 1e-3
    lo, hi = 0.2, 0.8
    res = simulate(edge_scene(v), 0.1, contrast_on=c, contrast_off=c, fixed_step_s=1e-4,
                   time_quantum_ns=1, log_eps=eps, **EXACT)
    ev = res.events
    n_per = math.floor((math.log(hi + eps) - math.log(lo + eps)) / c)
    assert n_per == 6
    assert np.all(ev["polarity"] == 0)  # bright -> dark: OFF
    assert np.all(np.diff(ev["t"]) >= 0)
    # the ramp (x_ref in [31, 32]) passes pixel x during
    # tau in [(x-32)/v, (x-31)/v]: x = 32..41 fully
    assert set(np.unique(ev["x"]).tolist()) == set(range(32, 42))
    for x in range(32, 42):
        sel = ev[(ev["x"] == x) & (ev["y"] == 1)]
        assert sel.size == n_per
        k = np.arange(1, n_per + 1)
        ik = np.exp(math.log(hi + eps) - k * c) - eps
        f = (ik - lo) / (hi - lo)  # position inside the ramp
        tau = (x - 31 - f) / v
        np.testing.assert_allclose(sel["t"] * 1e-9, tau, atol=1e-4)  # within one fine step
    assert ev.size == 10 * 4 * n_per


def test_step_edge_moving_left_fires_on_events():
    res = simulate(edge_scene(-100.0), 0.1, contrast_on=0.2, contrast_off=0.2, fixed_step_s=2e-4,
                   **EXACT)
    ev = res.events
    assert ev.size == 10 * 4 * 6
    assert np.all(ev["polarity"] == 1)
    assert set(np.unique(ev["x"]).tolist()) == set(range(22, 32))


def test_contrast_on_off_differ():
    # ON threshold 0.1 -> floor(1.3826/0.1) = 13 per pixel
    res = simulate(edge_scene(-100.0), 0.1, contrast_on=0.1, contrast_off=0.3, fixed_step_s=2e-4,
                   **EXACT)
    assert res.events.size == 10 * 4 * 13


def test_refractory_period_respected():
    kw = dict(EXACT, contrast_on=0.05, contrast_off=0.05, fixed_step_s=1e-4)
    free = simulate(edge_scene(100.0), 0.1, **kw).events
    kw["refractory_s"] = 1e-3
    ref = simulate(edge_scene(100.0), 0.1, **kw).events
    assert 0 < ref.size < free.size
    pix, ev = per_pixel(ref, 64)
    same = pix[1:] == pix[:-1]
    gaps = np.diff(ev["t"])[same]
    assert gaps.size > 0 and gaps.min() >= 1_000_000
    # the first event of every pixel is the unconstrained first crossing
    pf, evf = per_pixel(free, 64)
    firsts_ref = ev[np.r_[True, ~same]]
    firsts_free = evf[np.r_[True, pf[1:] != pf[:-1]]]
    np.testing.assert_array_equal(firsts_ref["t"], firsts_free["t"])


def test_refractory_with_default_quantum_still_holds_in_us():
    sc = make_scene("ego_objects", 96, 72, seed=3, speed=4.0)
    ev = simulate(sc, 0.1, refractory_s=200e-6, noise_rate_hz=0.0, frame_rate=0).events
    pix, e = per_pixel(ev, 96)
    gaps = np.diff(e["t"])[pix[1:] == pix[:-1]]
    assert gaps.size > 1000 and gaps.min() >= 200_000
    assert np.all(ev["t"] % 1000 == 0)


def test_noise_rate_on_static_scene():
    bg = Layer("background", "background", {"kind": "flat"}, AffineMotion(pivot=(31.5, 31.5)))
    sc = Scene(64, 64, [bg], seed=5)
    res = simulate(sc, 1.0, noise_rate_hz=5.0, contrast_sigma=0.0, refractory_s=0.0, frame_rate=0)
    n = res.events.size
    expected = 5.0 * 64 * 64 * 1.0
    assert abs(n - expected) < 5 * math.sqrt(expected)
    assert abs(res.events["polarity"].mean() - 0.5) < 0.03
    counts = np.bincount(res.events["y"].astype(np.int64) * 64 + res.events["x"],
                         minlength=64 * 64)
    assert abs(counts.mean() - 5.0) < 0.25 and counts.var() < 2 * 5.0  # Poisson-like per pixel
    assert np.all(np.diff(res.events["t"]) >= 0)


def test_event_count_matches_log_change_on_textured_scene():
    """Per pixel, (n_on * C_on - n_off * C_off) is within one threshold of L(end) - L(start)."""
    c_on, c_off = 0.2, 0.25
    sc = make_scene("ego_objects", 96, 72, seed=1, speed=4.0)
    res = simulate(sc, 0.15, contrast_on=c_on, contrast_off=c_off, log_eps=1e-3, **EXACT)
    ren = Renderer(sc)
    dl = (np.log(ren.render_lum(0.15) + np.float32(1e-3))
          - np.log(ren.render_lum(0.0) + np.float32(1e-3))).astype(np.float64)
    ev = res.events
    pix = ev["y"].astype(np.int64) * 96 + ev["x"]
    n_on = np.bincount(pix[ev["polarity"] == 1], minlength=96 * 72)
    n_off = np.bincount(pix[ev["polarity"] == 0], minlength=96 * 72)
    est = (n_on * c_on - n_off * c_off).reshape(72, 96)
    err = dl - est  # = L_end - ref, which lies in (-C_off, C_on)
    assert err.max() < c_on + 1e-5 and err.min() > -c_off - 1e-5
    assert ev.size > 5000
    assert res.stats["max_dlog_per_step"] <= 0.75 * min(c_on, c_off) + 1e-6


def test_determinism_by_seed():
    sc = make_scene("ego_objects", 80, 60, seed=7)
    a = simulate(sc, 0.05, frame_rate=40)
    b = simulate(make_scene("ego_objects", 80, 60, seed=7), 0.05, frame_rate=40)
    assert a.events.dtype == EVENT_DTYPE
    np.testing.assert_array_equal(a.events, b.events)
    np.testing.assert_array_equal(a.frames, b.frames)
    c = simulate(make_scene("ego_objects", 80, 60, seed=8), 0.05, frame_rate=40)
    assert c.events.size != a.events.size or not np.array_equal(c.events, a.events)
    assert a.frames.shape == (3, 60, 80, 3) and a.frames.dtype == np.uint8
    np.testing.assert_array_equal(a.frame_times_ns,
                                  100_000_000 + np.array([0, 25_000_000, 50_000_000]))
    assert a.gt.t_start_ns == 100_000_000 and a.gt.t_end_ns == 150_000_000
    assert a.events["t"].min() >= a.gt.t_start_ns and a.events["t"].max() <= a.gt.t_end_ns


def test_default_event_rate_is_realistic():
    """At 320x240 the default ego_objects scene gives ~1/4
    of the 640x480 rate (goal 1-5 M/s there)."""
    res = simulate(make_scene("ego_objects", 320, 240, seed=0), 0.05, frame_rate=0)
    assert 0.25e6 < res.stats["event_rate_hz"] < 1.5e6


def test_bad_parameters_raise_clear_errors():
    sc = make_scene("ego_only", 32, 24)
    with pytest.raises(SimConfigError, match="contrast_on"):
        simulate(sc, 0.01, contrast_on=0)
    with pytest.raises(SimConfigError, match="unknown parameter"):
        simulate(sc, 0.01, contrast=0.2)
    with pytest.raises(SimConfigError, match="t_start_s < t_end_s"):
        simulate(sc, 0.0)
    with pytest.raises(SceneError, match="unknown scene"):
        make_scene("nope")
    with pytest.raises(SceneError, match="unknown override"):
        make_scene("ego_only", bogus=1)


# --------------------------------------------------------------------------- scenes


def test_scene_presets_and_dict_round_trip():
    eo = make_scene("ego_objects", 640, 480, seed=0)
    assert 2 <= len(eo.objects) <= 3 and not eo.background.motion.is_static()
    eg = make_scene("ego_only", 640, 480, seed=0)
    assert len(eg.objects) == 0 and not eg.background.motion.is_static()
    ob = make_scene("objects_only", 640, 480, seed=0)
    assert 2 <= len(ob.objects) <= 3 and ob.background.motion.is_static()
    assert len(make_scene("ego_objects", seed=0, n_objects=5).objects) == 5
    sc2 = Scene.from_dict(eo.to_dict())
    for a, b in zip(eo.layers, sc2.layers):
        np.testing.assert_allclose(a.motion.matrix(0.37), b.motion.matrix(0.37))
        assert a.texture == b.texture and a.size == b.size
    np.testing.assert_allclose(eo.background.motion.matrix(0.0), np.eye(2, 3), atol=1e-12)


def test_scene_from_bad_dict_names_the_field():
    d = make_scene("ego_objects", 64, 48).to_dict()
    d["layers"][1]["kind"] = "blob"
    with pytest.raises(SceneError, match=r"layers\[1\]\.kind"):
        Scene.from_dict(d)
    d = make_scene("ego_objects", 64, 48).to_dict()
    d["layers"][0]["motion"]["velocity"] = [1.0]
    with pytest.raises(SceneError, match=r"motion\.velocity"):
        Scene.from_dict(d)


# --------------------------------------------------------------------------- ground truth


def _gt(scene, t_end_s=1.0, t0_ns=0):
    return GroundTruth(scene, t0_ns, t0_ns, t0_ns + int(t_end_s * 1e9))


def test_flow_equals_known_translation_and_rotation():
    w, h = 40, 30
    bg = Layer("background", "background", {"kind": "noise"},
               AffineMotion(pivot=(19.5, 14.5), velocity=(30.0, -10.0)))
    gt = _gt(Scene(w, h, [bg]))
    f = gt.flow(200_000_000, 700_000_000)
    assert f.shape == (h, w, 2) and f.dtype == np.float32
    np.testing.assert_allclose(f[..., 0], 15.0, atol=1e-4)
    np.testing.assert_allclose(f[..., 1], -5.0, atol=1e-4)

    om = 0.4
    bg = Layer("background", "background", {"kind": "noise"},
               AffineMotion(pivot=(10.0, 5.0), omega=om))
    gt = _gt(Scene(w, h, [bg]), t0_ns=1000)
    f = gt.flow(1000 + 100_000_000, 1000 + 600_000_000)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    a = om * 0.5
    ex = math.cos(a) * (xx - 10) - math.sin(a) * (yy - 5) + 10 - xx
    ey = math.sin(a) * (xx - 10) + math.cos(a) * (yy - 5) + 5 - yy
    np.testing.assert_allclose(f[..., 0], ex, atol=1e-4)
    np.testing.assert_allclose(f[..., 1], ey, atol=1e-4)


def _two_layer_scene():
    bg = Layer("background", "background", {"kind": "noise"},
               AffineMotion(pivot=(49.5, 39.5), velocity=(-5.0, 0.0)))
    obj = Layer(
        "box",
        "object",
        {"kind": "checker", "seed": 1, "cell": 4.0},
        AffineMotion(pivot=(30.0, 40.0), velocity=(40.0, 0.0)),
        center=(30.0, 40.0),
        size=(10.0, 8.0),
        shape_n=8.0,
        independent=True,
    )
    return Scene(100, 80, [bg, obj])


def test_flow_and_moving_mask_with_an_object():
    gt = _gt(_two_layer_scene())
    f = gt.flow(0, 500_000_000)
    m = gt.moving_mask(0)
    assert m[40, 30] and m[40, 38] and not m[40, 45] and not m[20, 30]
    np.testing.assert_allclose(f[m], np.broadcast_to([20.0, 0.0], f[m].shape), atol=1e-4)
    np.testing.assert_allclose(f[~m], np.broadcast_to([-2.5, 0.0], f[~m].shape), atol=1e-4)
    m2 = gt.moving_mask(500_000_000)  # the object moved 20 px right
    assert m2[40, 50] and not m2[40, 30]
    assert abs(int(m.sum()) - int(m2.sum())) <= 2


def test_flow_is_photometrically_consistent_with_rendered_frames():
    sc = make_scene("ego_only", 160, 120, seed=2)
    gt = _gt(sc)
    ren = Renderer(sc)
    t0, t1 = 0.1, 0.2
    f0 = ren.render_rgb(t0)
    f1 = ren.render_rgb(t1)
    fl = gt.flow(int(t0 * 1e9), int(t1 * 1e9))
    yy, xx = np.mgrid[0:120, 0:160].astype(np.float32)
    warped = cv2.remap(f1, xx + fl[..., 0], yy + fl[..., 1], cv2.INTER_LINEAR)
    err = np.abs(warped - f0)[10:-10, 10:-10].mean()
    assert float(np.abs(fl).max()) > 2.0  # it does move
    assert err < 0.01, err
    still = np.abs(f1 - f0)[10:-10, 10:-10].mean()
    assert still > 5 * err


def test_tracks_match_flow_and_compose():
    sc = make_scene("ego_objects", 160, 120, seed=4)
    gt = _gt(sc, t0_ns=50_000_000)
    t0, t1, t2 = 50_000_000 + 100_000_000, 50_000_000 + 250_000_000, 50_000_000 + 400_000_000
    rng = np.random.default_rng(0)
    xi = rng.integers(0, 160, 300)
    yi = rng.integers(0, 120, 300)
    xy0 = np.stack([xi, yi], 1).astype(np.float64)
    xy, vis = gt.tracks(xy0, t0, [t0, t1, t2])
    assert xy.shape == (300, 3, 2) and vis.shape == (300, 3)
    np.testing.assert_allclose(xy[:, 0], xy0, atol=1e-4)
    assert vis[:, 0].all()
    fl = gt.flow(t0, t1)
    np.testing.assert_allclose(xy[:, 1], xy0 + fl[yi, xi], atol=1e-3)
    # composition: tracking the t1 positions (where
    # visible) from t1 to t2 lands where t0 -> t2 does
    ok = vis[:, 1]
    assert ok.sum() > 100
    xy12, _ = gt.tracks(xy[ok, 1].astype(np.float64), t1, [t2])
    np.testing.assert_allclose(xy12[:, 0], xy[ok, 2], atol=1e-3)


def test_track_visibility_occlusion_and_frame_exit():
    bg = Layer("background", "background", {"kind": "noise"},
               AffineMotion(pivot=(49.5, 39.5), velocity=(-50.0, 0.0)))
    lower = Layer("lower", "object", {"kind": "blobs"}, AffineMotion(pivot=(50.0, 40.0)),
                  center=(50.0, 40.0), size=(6.0, 6.0), independent=True)
    upper = Layer(
        "upper", "object", {"kind": "checker"},
        AffineMotion(pivot=(20.0, 40.0), velocity=(60.0, 0.0)),
        center=(20.0, 40.0), size=(5.0, 5.0), shape_n=8.0, independent=True,
    )  # fmt: skip
    gt = _gt(Scene(100, 80, [bg, lower, upper]), t_end_s=1.5)
    times = np.array([0, 250_000_000, 500_000_000, 750_000_000, 1_500_000_000])
    # upper's centre at tau: 20 + 60 tau -> 35, 50, 65, 110: covers (50, 40) at 0.5 s only
    xy, vis = gt.tracks([[50.0, 40.0], [5.0, 10.0], [20.0, 40.0]], 0, times)
    np.testing.assert_allclose(xy[0], [[50, 40]] * 5, atol=1e-6)  # static object
    np.testing.assert_array_equal(vis[0], [True, True, False, True, True])
    # a background point at x=5 moves left at 50 px/s: out of frame after 0.11 s
    np.testing.assert_allclose(xy[1, :, 0], 5 - 50 * times * 1e-9, atol=1e-4)
    np.testing.assert_array_equal(vis[1], [True, False, False, False, False])
    # a point on the top object is never occluded; it leaves the frame at x >= 99.5
    np.testing.assert_allclose(xy[2, :, 0], 20 + 60 * times * 1e-9, atol=1e-4)
    np.testing.assert_array_equal(vis[2], [True, True, True, True, False])
    with pytest.raises(GroundTruthError, match=r"shape \(Q, 2\)"):
        gt.tracks(np.zeros((3, 3)), 0, times)


def test_ground_truth_save_load(tmp_path):
    res = simulate(make_scene("ego_objects", 64, 48, seed=9), 0.02, frame_rate=100)
    p = res.gt.save(tmp_path)
    assert p.name == "ground_truth.json"
    gt = load_ground_truth(tmp_path)
    assert (gt.width, gt.height, gt.t_start_ns,
            gt.t_end_ns) == (64, 48, res.gt.t_start_ns, res.gt.t_end_ns)
    np.testing.assert_array_equal(gt.frame_times_ns, res.frame_times_ns)
    a, b = res.gt.t_start_ns, res.gt.t_end_ns
    np.testing.assert_array_equal(gt.flow(a, b), res.gt.flow(a, b))
    np.testing.assert_array_equal(gt.moving_mask(b), res.gt.moving_mask(b))
    assert gt.sim_config["contrast_on"] == 0.2
    with pytest.raises(FileNotFoundError, match="no ground truth"):
        load_ground_truth(tmp_path / "missing")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(GroundTruthError, match="not valid JSON"):
        load_ground_truth(tmp_path / "bad.json")


# --------------------------------------------------------------------------- generator, by hand


def _gen(h=1, w=1, **kw):
    from teto_ros.sim.esim import EventGenerator, SimConfig

    cfg = SimConfig(**{**dict(contrast_sigma=0.0, refractory_s=0.0, noise_rate_hz=0.0),
                       **kw}).validate()
    return EventGenerator(h, w, cfg, np.random.default_rng(0))


def test_generator_multiple_crossings_per_step_hand_computed():
    g = _gen(contrast_on=0.2, contrast_off=0.2)
    g.reset(np.zeros(1), 0.0)
    idx, pol, t = g.step(np.array([1.0]), 1e-3)  # 5 ON crossings at 0.2, 0.4, ... 1.0 ms
    np.testing.assert_array_equal(pol, [1] * 5)
    np.testing.assert_allclose(t, [0.2e-3, 0.4e-3, 0.6e-3, 0.8e-3, 1.0e-3], atol=1e-12)
    g = _gen(contrast_on=0.2, contrast_off=0.2)
    g.reset(np.zeros(1), 0.0)
    _, pol, t = g.step(np.array([-0.5]), 1e-3)  # OFF at -0.2, -0.4: 0.4 ms, 0.8 ms; ref -> -0.4
    np.testing.assert_array_equal(pol, [0, 0])
    np.testing.assert_allclose(t, [0.4e-3, 0.8e-3], atol=1e-12)
    _, pol, t = g.step(np.array([0.0]), 2e-3)  # back up: ON at -0.2 (1.6 ms) and 0.0 (2.0 ms)
    np.testing.assert_array_equal(pol, [1, 1])
    np.testing.assert_allclose(t, [1.6e-3, 2.0e-3], atol=1e-12)
    _, _, t = g.step(np.array([0.15]), 3e-3)  # below the next level 0.2: nothing
    assert t.size == 0


def test_generator_refractory_hand_computed():
    # crossings every 0.1 ms over 1 ms (10 of them); refractory 0.25 ms keeps 0.1, 0.4, 0.7, 1.0 ms
    g = _gen(contrast_on=0.1, contrast_off=0.1, refractory_s=0.25e-3)
    g.reset(np.zeros(1), 0.0)
    _, _, t = g.step(np.array([1.0]), 1e-3)
    np.testing.assert_allclose(t, [0.1e-3, 0.4e-3, 0.7e-3, 1.0e-3], atol=1e-9)
    # the dead time carries over to the next step: next
    # crossings 1.1, 1.2, ...; first allowed >= 1.25 ms
    _, _, t = g.step(np.array([2.0]), 2e-3)
    np.testing.assert_allclose(t, [1.3e-3, 1.6e-3, 1.9e-3], atol=1e-9)


def test_per_pixel_contrast_spread():
    g = _gen(h=100, w=100, contrast_on=0.2, contrast_off=0.3, contrast_sigma=0.04)
    assert abs(g.c_on.mean() - 0.2) < 0.003 and abs(g.c_on.std() - 0.04) < 0.003
    assert abs(g.c_off.mean() - 0.3) < 0.003 and g.c_on.min() >= 0.01
    g.reset(np.zeros(10_000), 0.0)
    idx, pol, _ = g.step(np.ones(10_000), 1e-3)
    counts = np.bincount(idx, minlength=10_000)
    np.testing.assert_array_equal(counts, np.floor(1.0 / g.c_on))
    assert np.all(pol == 1)


def test_objects_only_events_fire_on_the_moving_objects():
    """Static background: (noise-free) events come only from where the GT mask says objects are."""
    sc = make_scene("objects_only", 160, 120, seed=1, speed=3.0)
    res = simulate(sc, 0.1, noise_rate_hz=0.0, frame_rate=0)
    gt = res.gt
    ev = res.events
    assert ev.size > 2000
    union = np.zeros((120, 160), bool)
    for t in np.linspace(gt.t_start_ns, gt.t_end_ns, 21).astype(np.int64):
        union |= gt.moving_mask(int(t))
    union = cv2.dilate(union.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    inside = union[ev["y"], ev["x"]].mean()
    assert inside > 0.995, inside
    assert union.mean() < 0.6


def test_tracks_with_per_query_times():
    sc = make_scene("ego_objects", 160, 120, seed=4)
    gt = _gt(sc)
    times = np.array([0, 300_000_000, 600_000_000])
    q = np.array([[300_000_000, 40.0, 30.0], [0, 80.0, 60.0], [300_000_000, 100.5, 20.25]])
    xy, vis = gt.tracks_queries(q, times)
    a, va = gt.tracks(q[[0, 2], 1:], 300_000_000, times)
    b, vb = gt.tracks(q[[1], 1:], 0, times)
    np.testing.assert_array_equal(xy[[0, 2]], a)
    np.testing.assert_array_equal(xy[[1]], b)
    np.testing.assert_array_equal(vis[[0, 2]], va)
    np.testing.assert_allclose(xy[0, 1], [40.0, 30.0], atol=1e-4)  # at its own query time
    with pytest.raises(GroundTruthError, match=r"\(Q, 3\)"):
        gt.tracks_queries(np.zeros((2, 2)), times)


def test_renderer_affine_grid_equals_torch():
    """The renderer's broadcast sampling grid is torch's ``affine_grid`` value for value."""
    import torch
    import torch.nn.functional as F

    from teto_ros.sim.render import _affine_grid

    rng = np.random.default_rng(3)
    for w, h in ((640, 480), (37, 91), (5, 3)):
        th = rng.normal(size=(2, 3)).astype(np.float32)
        ref = F.affine_grid(torch.from_numpy(th)[None], [1, 1, h, w], align_corners=True)
        assert torch.equal(_affine_grid(th, w, h), ref)
