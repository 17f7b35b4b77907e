"""IEI analysis, feature age / tracking error and flow outlier rates on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from teto_ros.eval.feature_tracks import feature_track_metrics
from teto_ros.eval.flow import flow_metrics
from teto_ros.eval.iei import (
    IeiAccumulator,
    iei_compare,
    iei_density,
    iei_log_density,
    iei_shape,
    iei_stats,
    inter_event_intervals,
    simulate_matched,
)
from teto_ros.events.types import make_events


def test_iei_per_pixel_across_chunks():
    ev = make_events([0, 1, 1, 0, 0], [0, 0, 0, 0, 0], [1, 0, 1, 0, 1], [0, 5, 6, 10, 30])
    assert sorted(inter_event_intervals(ev, 4, 2).tolist()) == [1, 10, 20]
    acc = IeiAccumulator(4, 2)
    assert acc.add(ev[:2]).tolist() == []
    assert sorted(acc.add(ev[2:]).tolist()) == [1, 10, 20]  # 5 -> 6 and 0 -> 10 cross chunks
    assert acc.n_events == 5 and sorted(acc.intervals().tolist()) == [1, 10, 20]


def test_iei_log_density_and_pixel_activity():
    edges, dens = iei_log_density([1, 10, 100, 5000], 1, 1000, bins=3)
    assert np.allclose(edges, [1, 10, 100, 1000])
    assert np.allclose(dens, [0.25, 0.25, 0.25])  # one of 4 values per decade; 5000 outside
    # 100 active pixels: one with 11 events (10 intervals), 99 with 2 (1 interval each)
    x = np.r_[np.zeros(11, int), np.repeat(np.arange(1, 100), 2)]
    t = np.r_[np.arange(11) * 10, np.tile([0, 7], 99)]
    order = np.argsort(t, kind="stable")
    acc = IeiAccumulator(100, 1)
    acc.add(make_events(x[order], np.zeros(x.size, int), np.ones(x.size, int), t[order]))
    a = acc.activity(top=0.01)
    assert a["active_pixels"] == 100 and a["active_fraction"] == 1.0
    assert a["top_share"] == pytest.approx(10 / 109)
    assert acc.counts[0] == 11 and acc.counts[1:].tolist() == [2] * 99
    # the hot pixel's intervals are 10 ns, the others' 7 ns: all short; a slow pixel added
    acc.add(make_events([5], [0], [1], [5_000_000]))  # pixel 5: 7 -> 5 ms, not short
    assert acc.short_counts[0] == 10 and acc.short_counts[5] == 1
    assert acc.activity()["short_fraction_rest"] == pytest.approx(99 / 100)


def test_simulate_matched_finds_the_rate():
    """The simulator's speed is searched until its event rate is a recording's (here: another
    simulator run's at speed 0.3, 160x120, 0.2 s)."""
    from teto_ros.sim import make_scene, simulate

    ref = simulate(make_scene("ego_objects", 160, 120, seed=4, speed=0.3), 0.2,
                   render_frames=False, noise_rate_hz=0.0)
    n = ref.events.shape[0]
    res, info = simulate_matched("ego_objects", 160, 120, 0.2, n, seed=4)
    assert len(info["runs"]) <= 4 and info["rate"] == res.events.shape[0] / 0.2
    assert n > 2000 and abs(info["rate"] / (n / 0.2) - 1.0) < 0.15
    assert info["noise_hz"] <= 0.25 * (n / 0.2) / (160 * 120) + 1e-12


def test_iei_density_normalisation_and_compare():
    edges, dens = iei_density([1, 10, 20], bins=2, iei_max=20)
    assert edges.tolist() == [0, 10, 20]
    assert dens.tolist() == pytest.approx([1 / 30, 2 / 30])
    assert (dens * 10).sum() == pytest.approx(1.0)
    r = iei_compare({"real": np.array([1000, 3000]), "sim": np.array([50_000])}, bins=4)
    assert r["iei_max_us"] == 50.0 and len(r["edges_us"]) == 5
    assert r["sets"]["real"]["mean"] == pytest.approx(2.0)
    assert r["mean_ratio"]["sim"] == pytest.approx(25.0)
    for s in r["sets"].values():
        assert sum(s["density"]) * 12.5 == pytest.approx(1.0)
    cut = iei_compare({"a": np.array([1000, 3000, 9000])}, iei_max_us=5.0)
    assert cut["sets"]["a"]["outside_fraction"] == pytest.approx(1 / 3)


def test_iei_shape_and_burst_fraction():
    v = np.array([1.0, 1.0, 98.0, 100.0])  # mean 50: two intervals below 1 % of it
    edges, dens = iei_shape(v, bins=10, rel_range=(1e-2, 1e1))
    assert (dens * np.diff(np.log10(edges))).sum() == pytest.approx(1.0)
    assert iei_stats(v)["below_1pct_mean"] == 0.0  # 1 is exactly 2 % of 50
    assert iei_stats([0.1, 0.1, 99.8])["below_1pct_mean"] == pytest.approx(2 / 3)


def _track(k, xs, t=None):
    t = np.arange(len(xs), dtype=float) if t is None else np.asarray(t, float)
    return np.stack([np.full(len(xs), k), t, np.asarray(xs, float), np.zeros(len(xs))], 1)


def test_feature_age_and_error_hand_computed():
    """The benchmark's protocol (compute_tracking_errors, synchronous), by hand."""
    x = np.arange(5.0)
    gt = np.concatenate([_track(k, x) for k in (1, 2, 3, 4, 5)])
    pred = np.concatenate([
        _track(1, x + [0, 1, 2, 7, 0]),  # errors e1..e4 = 1, 2, 7, 0: first > 5 px at j = 2
        _track(2, x),  # perfect: age 1, error mean(e2..e4) = 0
        _track(3, x[:3]),  # ends at t = 2: ground truth cropped to t <= 2, age 1 of that
        _track(4, x + [0, 9, 9, 9, 9]),  # lost at once: age 0, no error
        _track(6, x),  # no ground truth: ignored; gt track 5 has no prediction: not scored
    ])
    r = feature_track_metrics(gt, pred)
    per = {p["id"]: p for p in r["per_track"]}
    assert sorted(per) == [1, 2, 3, 4] and r["n_scored"] == 4 and r["n_gt_tracks"] == 5
    # track 1: idx_end = j - 1 = 1 -> t_end = 1 of a 4 s track; error = mean(e[1:2]) = 2
    assert per[1]["feature_age"] == pytest.approx(0.25) and per[1]["error_px"] == 2.0
    assert per[2]["feature_age"] == 1.0 and per[2]["error_px"] == 0.0
    assert per[3]["feature_age"] == 1.0
    assert per[4]["feature_age"] == 0.0 and per[4]["error_px"] is None
    assert r["inlier_ratio"] == 0.75 and r["n_inliers"] == 3
    assert r["feature_age"] == pytest.approx(0.75)  # mean over the inliers
    assert r["tracking_error_px"] == pytest.approx(2 / 3)
    # expected age: mean over 1..31 px of inliers x age; track 1 is lost at j = 1 for 1 px
    # (age 0), at j = 2 for 2..6 px (0.25), never from 7 px; track 4 is lost below 9 px
    want = (0.5 * 1.0 + 5 * 0.75 * 0.75 + 2 * 0.75 * 1.0 + 23 * 1.0) / 31
    assert r["expected_feature_age"] == pytest.approx(want)
    assert len(r["expected_age_per_threshold"]) == 31
    # the prediction is interpolated, and extrapolated linearly, at the ground-truth times
    sparse = _track(1, [1.0, 3.0, 4.0], t=[1.0, 3.0, 4.0])  # t = 0 extrapolated, 2 interpolated
    r2 = feature_track_metrics(_track(1, x), sparse)  # x = t everywhere
    assert r2["per_track"][0]["feature_age"] == 1.0 and r2["per_track"][0]["error_px"] == 0.0


def test_flow_outlier_rates_1_2_3_px():
    gt = np.zeros((1, 4, 2))
    pred = np.zeros((1, 4, 2))
    pred[0, :, 0] = [0.5, 1.5, 2.5, 3.5]
    m = flow_metrics(pred, gt)
    assert (m["out_1px_pct"], m["out_2px_pct"], m["out_3px_pct"]) == (75.0, 50.0, 25.0)
    assert m["epe"] == pytest.approx(2.0)
