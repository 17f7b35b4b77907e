"""IEI analysis, feature age / tracking error and flow outlier rates on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from teto_ros.eval.feature_tracks import feature_track_metrics
from teto_ros.eval.flow import flow_metrics
from teto_ros.eval.iei import IeiAccumulator, iei_compare, iei_density, inter_event_intervals
from teto_ros.events.types import make_events


def test_iei_per_pixel_across_chunks():
    ev = make_events([0, 1, 1, 0, 0], [0, 0, 0, 0, 0], [1, 0, 1, 0, 1], [0, 5, 6, 10, 30])
    assert sorted(inter_event_intervals(ev, 4, 2).tolist()) == [1, 10, 20]
    acc = IeiAccumulator(4, 2)
    assert acc.add(ev[:2]).tolist() == []
    assert sorted(acc.add(ev[2:]).tolist()) == [1, 10, 20]  # 5 -> 6 and 0 -> 10 cross chunks
    assert acc.n_events == 5 and sorted(acc.intervals().tolist()) == [1, 10, 20]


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


def test_feature_age_and_error_hand_computed():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    gt = np.concatenate([np.stack([np.full(4, k), t, t * 2, np.zeros(4)], 1) for k in (1, 2, 3)])
    # errors 0, 1, 6, 0: lost at sample 2
    p1 = np.stack([np.ones(4), t, t * 2 + [0, 1, 6, 0], np.zeros(4)], 1)
    p3 = gt[gt[:, 0] == 3]
    r = feature_track_metrics(gt, np.concatenate([p1, p3]))  # track 2 has no prediction
    per = {p["id"]: p for p in r["per_track"]}
    assert per[1]["age_s"] == 1.0 and per[1]["age_norm"] == pytest.approx(1 / 3)
    assert per[1]["error_px"] == pytest.approx(0.5)
    assert per[2]["age_s"] == 0.0 and not per[2]["predicted"]
    assert per[3]["age_norm"] == 1.0 and per[3]["error_px"] == 0.0
    assert r["feature_age_norm"] == pytest.approx(4 / 9)
    assert r["expected_feature_age"] == pytest.approx(4 / 9 * 2 / 3)
    assert r["tracking_error_px"] == pytest.approx(0.25)
    assert (r["n_gt_tracks"], r["n_predicted"], r["n_stable"]) == (3, 2, 2)
    # a prediction that ends early: lost where it stops covering the ground-truth times
    short = feature_track_metrics(gt[gt[:, 0] == 3], p3[:2])
    assert short["per_track"][0]["age_s"] == 1.0


def test_flow_outlier_rates_1_2_3_px():
    gt = np.zeros((1, 4, 2))
    pred = np.zeros((1, 4, 2))
    pred[0, :, 0] = [0.5, 1.5, 2.5, 3.5]
    m = flow_metrics(pred, gt)
    assert (m["out_1px_pct"], m["out_2px_pct"], m["out_3px_pct"]) == (75.0, 50.0, 25.0)
    assert m["epe"] == pytest.approx(2.0)
