"""The issue-12 accuracy sweep: scenes in px/s, the cell cache, scoring, the peer runner."""

import json

import numpy as np
import pytest

from teto_ros.bench import sweep
from teto_ros.sim import SceneError, make_sweep_scene
from teto_ros.sim.groundtruth import GroundTruth


def test_sweep_scene_moves_at_the_requested_speed():
    sc = make_sweep_scene(320, 240, seed=3, speed=600.0)
    gt = GroundTruth(sc, 0, 0, 10**9)
    f = gt.flow(500_000_000, 500_000_000 + 10_000_000)  # 10 ms
    speed = np.linalg.norm(f[100:140, 140:180], axis=2).mean() / 0.01
    assert 600 * 0.85 <= speed <= 600 * 1.15  # the +-15 % wobble
    assert sc.meta["sweep"]["speed"] == 600.0


def test_sweep_scene_objects_cross_at_their_speed():
    sc = make_sweep_scene(320, 240, seed=0, speed=0.0, n_objects=2, object_speed=900.0)
    assert [lay.kind for lay in sc.layers] == ["background", "object", "object"]
    peak = 0.0
    for lay in sc.objects:
        m = lay.motion
        tau = np.linspace(0, 2, 401)
        dx, dy, _, _ = m.params(tau)
        v = np.hypot(np.gradient(dx, tau), np.gradient(dy, tau))
        peak = max(peak, float(v.max()))
    assert 900 * 0.97 <= peak <= 900 * 1.03
    with pytest.raises(SceneError, match="n_objects"):
        make_sweep_scene(64, 48, n_objects=16)
    with pytest.raises(SceneError, match="texture_cell"):
        make_sweep_scene(64, 48, texture_cell=0)


def test_cell_cache_round_trip(tmp_path):
    a = sweep.simulate_cell("ego150", 64, 48, 0, 0.2, 0.05, 30.0, tmp_path)
    b = sweep.simulate_cell("ego150", 64, 48, 0, 0.2, 0.05, 30.0, tmp_path)
    assert not a["cached"] and b["cached"]
    assert np.array_equal(a["events"], b["events"])
    assert np.array_equal(a["times"], b["times"])
    assert len(list(tmp_path.iterdir())) == 1
    with pytest.raises(sweep.SweepError, match="unknown cell"):
        sweep.simulate_cell("nope", 64, 48, 0, 0.2, 0.05, 30.0, None)


def test_score_baselines_by_hand():
    # two points moving 1 px per frame along x; the second leaves the frame after frame 1
    class _GT:
        def tracks(self, xy0, t0, times):
            k = np.arange(len(times))
            xy = xy0[:, None, :] + np.stack([k, 0 * k], axis=1)[None]
            vis = np.array([[True, True, True], [True, True, False]])
            return xy.astype(np.float32), vis

    xy0 = np.array([[10.0, 10.0], [20.0, 20.0]])
    times = np.array([0, 1, 2])
    gxy, _ = _GT().tracks(xy0, 0, times)
    s = sweep.score(_GT(), xy0, 0, times, gxy, np.array([[1, 1, 1], [1, 1, 0]], bool))
    assert s["tap"]["delta_avg"] == pytest.approx(1.0) and s["tap"]["oa"] == pytest.approx(1.0)
    assert s["always_visible_oa"] == pytest.approx(3 / 4)  # 4 evaluated entries, one occluded
    # standing still: 1 px off at frame 1 (inside 2, 4, 8, 16), 2 px at frame 2 (inside 4, 8, 16)
    assert s["zero_motion"]["delta_avg"] == pytest.approx((2 * 4 / 5 + 3 / 5) / 3)


def test_query_classes_by_hand():
    # four background points of a 30x30 frame moving 1 px per output along x: one always
    # visible, one covered at output 1, one leaving the frame at output 2 (not covered), and
    # one that is on a moving object at the query time
    class _GT:
        def tracks(self, xy0, t0, times):
            k = np.arange(len(times))
            xy = xy0[:, None, :] + np.stack([k, 0 * k], axis=1)[None]
            vis = np.ones((len(xy0), len(times)), bool)
            vis[1, 1] = False  # covered, inside the frame
            vis[2, 2] = False  # outside the frame (x = 29.5)
            return xy.astype(np.float32), vis

    xy0 = np.array([[5.0, 5.0], [10.0, 10.0], [27.5, 20.0], [15.0, 15.0]])
    cls = sweep.query_classes(_GT(), xy0, 0, np.array([0, 1, 2]),
                              np.array([False, False, False, True]), 30, 30)
    assert set(cls) == set(sweep.QUERY_CLASSES)
    assert cls["background"].tolist() == [True, False, True, False]
    assert cls["background_covered"].tolist() == [False, True, False, False]
    assert cls["object"].tolist() == [False, False, False, True]


def test_evaluate_cell_splits_the_grid_queries_by_class(tmp_path):
    # objects swinging over a moving background: every class has queries; they add up
    case = sweep.simulate_cell("ego150_occluders600", 96, 72, 0, 0.3, 0.05, 30.0, tmp_path)
    out = sweep.evaluate_cell(case, "classical", [{}], 300_000, 10, 16, 4, peer=False)
    o = out["ours"][0]
    cls = o["tap_classes"]
    assert set(cls) == set(sweep.QUERY_CLASSES)
    n = sum(c["n_queries"] for c in cls.values() if c)
    assert n == 2 * (5 * 3 + 4)  # two query frames: a 5 x 3 grid (16 asked) + 4 on objects
    assert cls["object"]["n_queries"] >= 2 * 4
    vis = sum(c["tap"]["n_visible"] for c in cls.values() if c)
    assert vis == o["tap"]["tap"]["n_visible"]


def test_evaluate_cell_reports_every_metric(tmp_path):
    case = sweep.simulate_cell("ego150", 96, 72, 0, 0.3, 0.05, 30.0, tmp_path)
    out = sweep.evaluate_cell(case, "classical", [{}, {"window": "bins"}], 300_000, 10, 16, 0,
                              peer=False)
    json.dumps(out, allow_nan=True)
    assert [o["backend_options"] for o in out["ours"]] == [{}, {"window": "bins"}]
    for o in out["ours"]:
        assert set(o["flow"]["all"]) >= {"epe", "ae_deg", "out_1px_pct", "out_3px_pct"}
        assert 0 < o["gain"] < 2 and o["zero_flow_epe"] > 0
        assert set(o["tap"]) == {"tap", "always_visible_oa", "zero_motion"}
        assert 0 <= o["tap"]["tap"]["delta_avg"] <= 1
        # no moving objects: every grid query is background, never covered, scored as the grid
        cls = o["tap_classes"]
        assert cls["object"] is None and cls["background_covered"] is None
        assert cls["background"]["tap"]["delta_avg"] == pytest.approx(o["tap"]["tap"]["delta_avg"])
    assert out["n_outputs"] == 10 and "peer" not in out


def test_peer_runner_scores_dv_processing(tmp_path):
    pytest.importorskip("dv_processing", reason="dv-processing is a benchmark-only dependency")
    case = sweep.simulate_cell("ego150", 96, 72, 0, 0.3, 0.05, 30.0, tmp_path)
    p = sweep.run_peer(case, [3])
    assert p["batches"], "the tracker found no corners"
    b = p["batches"][0]
    assert b["xy"].shape == (len(b["xy0"]), len(case["times"]) - 3, 2)
    assert b["vis"][:, 0].all()
    assert (b["xy0"] >= 0).all() and (b["xy0"][:, 0] <= 95).all() and (b["xy0"][:, 1] <= 71).all()


def test_step_cpu_reports_each_variant():
    from teto_ros.bench.track import step_cpu

    res = step_cpu("classical", [{}, {"anchor_steps": 0}], [(96, 72)], outputs=4)
    rows = res["96x72"]
    assert [r["backend_options"] for r in rows] == [{}, {"anchor_steps": 0}]
    assert all(r["cpu_ms_median"] > 0 and r["cpu_ms_max"] >= r["cpu_ms_median"] for r in rows)


def test_gain_is_split_between_moving_objects_and_the_rest():
    # 1 px/step background flow exactly right, a 4 px/step object seen at half its motion:
    # the all-pixel slope is dominated by the object's |g|^2, the split shows both
    g = np.zeros((4, 5, 2))
    g[..., 0] = 1.0
    mov = np.zeros((4, 5), bool)
    mov[:2, :2] = True
    g[mov] = [4.0, 0.0]
    f = g.copy()
    f[mov] *= 0.5
    num, den, num_m, den_m = sweep.gain_sums(f, g, mov)
    assert num_m / den_m == pytest.approx(0.5)
    assert (num - num_m) / (den - den_m) == pytest.approx(1.0)
    assert num / den == pytest.approx((16 * 1.0 + 4 * 8.0) / (16 * 1.0 + 4 * 16.0))
    assert sweep.gain_sums(f, g, None)[2:] == (0.0, 0.0)
