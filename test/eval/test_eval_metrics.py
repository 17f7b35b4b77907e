"""Flow and TAP-Vid metrics against hand-computed cases."""

import math

import numpy as np
import pytest

from teto_ros.eval.flow import (
    FlowMetricError,
    angular_error,
    endpoint_error,
    flow_metrics,
    flow_report,
    mean_reports,
)
from teto_ros.eval.tap import TapMetricError, tap_metrics, tap_metrics_mean


def test_epe_and_angle_known_values():
    gt = np.zeros((1, 3, 2))
    pred = np.array([[[3.0, 4.0], [0.0, 0.0], [1.0, 0.0]]])
    np.testing.assert_allclose(endpoint_error(pred, gt), [[5.0, 0.0, 1.0]])
    # angle between (1, 0, 1) and (0, 0, 1) is 45 degrees; (3, 4, 1) vs (0, 0, 1): acos(1/sqrt(26))
    ae = angular_error(pred, gt)
    np.testing.assert_allclose(ae, [[math.degrees(math.acos(1 / math.sqrt(26))), 0.0, 45.0]],
                               atol=1e-9)


def test_angular_error_is_symmetric_and_zero_for_equal():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 5, 2)) * 3
    b = rng.normal(size=(4, 5, 2)) * 3
    np.testing.assert_allclose(angular_error(a, b), angular_error(b, a))
    assert np.abs(angular_error(a, a)).max() < 1e-4  # arccos near 1 loses precision


def test_flow_metrics_outliers_and_mask():
    gt = np.zeros((2, 2, 2))
    pred = np.zeros((2, 2, 2))
    pred[0, 0] = [0.5, 0.0]  # epe 0.5
    pred[0, 1] = [2.0, 0.0]  # epe 2
    pred[1, 0] = [0.0, 4.0]  # epe 4
    m = flow_metrics(pred, gt)
    assert m["n"] == 4
    assert m["epe"] == pytest.approx((0.5 + 2 + 4 + 0) / 4)
    assert m["out_1px_pct"] == pytest.approx(50.0)
    assert m["out_3px_pct"] == pytest.approx(25.0)
    ae = [math.degrees(math.atan(0.5)), math.degrees(math.atan(2.0)),
          math.degrees(math.atan(4.0)), 0.0]
    assert m["ae_deg"] == pytest.approx(np.mean(ae))
    mask = np.array([[False, True], [True, False]])
    rep = flow_report(pred, gt, mask=mask)
    assert rep["mask"]["n"] == 2
    assert rep["mask"]["epe"] == pytest.approx(3.0)
    assert rep["mask"]["out_1px_pct"] == pytest.approx(100.0)
    assert rep["mask"]["out_3px_pct"] == pytest.approx(50.0)
    empty = flow_metrics(pred, gt, valid=np.zeros((2, 2), bool))
    assert empty["n"] == 0 and math.isnan(empty["epe"])
    merged = mean_reports([rep["all"], rep["mask"]])
    assert merged["n"] == 6 and merged["epe"] == pytest.approx((6.5 + 6.0) / 6)


def test_flow_metrics_bad_shapes():
    with pytest.raises(FlowMetricError, match="ground-truth"):
        flow_metrics(np.zeros((2, 2, 2)), np.zeros((2, 3, 2)))
    with pytest.raises(FlowMetricError, match=r"\(H, W, 2\)"):
        flow_metrics(np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(FlowMetricError, match="mask"):
        flow_report(np.zeros((2, 2, 2)), np.zeros((2, 2, 2)), mask=np.ones((3, 3), bool))


def _one_track_case():
    # one query at frame 0, 5 frames; frames 1..4 are evaluated (query frame excluded)
    gt = np.zeros((1, 5, 2))
    gt_vis = np.array([[True, True, True, False, True]])
    pred = np.zeros((1, 5, 2))
    pred[0, 0] = [100.0, 0.0]  # query frame: must be ignored
    pred[0, 1] = [0.5, 0.0]  # d = 0.5
    pred[0, 2] = [3.0, 0.0]  # d = 3
    pred[0, 3] = [0.0, 0.0]  # GT occluded
    pred[0, 4] = [0.0, 10.0]  # d = 10
    pred_vis = np.array([[False, True, True, True, False]])
    return gt, gt_vis, pred, pred_vis


def test_tap_metrics_hand_computed():
    gt, gt_vis, pred, pred_vis = _one_track_case()
    m = tap_metrics([0], gt, gt_vis, pred, pred_vis)
    # evaluated frames 1..4; visible GT at 1, 2, 4 (3 entries)
    assert m["n_eval"] == 4 and m["n_visible"] == 3
    # delta_d = #(visible & d < thr) / 3: distances 0.5, 3, 10
    assert m["delta_1"] == pytest.approx(1 / 3)
    assert m["delta_2"] == pytest.approx(1 / 3)
    assert m["delta_4"] == pytest.approx(2 / 3)
    assert m["delta_8"] == pytest.approx(2 / 3)
    assert m["delta_16"] == pytest.approx(1.0)
    assert m["delta_avg"] == pytest.approx((1 / 3 + 1 / 3 + 2 / 3 + 2 / 3 + 1) / 5)
    # OA: pred vis T,T,T,F vs gt T,T,F,T -> matches at frames 1, 2 -> 2/4
    assert m["oa"] == pytest.approx(0.5)
    # Jaccard: pred visible at 1, 2, 3. frame 3 is FP (GT occluded); frame 4 is FN (pred occluded).
    # thr 1: TP {1}, FP {2 (d>=1), 3} -> 1 / (3 + 2)
    # thr 2: same -> 1/5 ; thr 4: TP {1,2}, FP {3} ->
    # 2/4 ; thr 8: 2/4 ; thr 16: TP {1,2}, FP {3} -> 2/4
    assert m["jaccard_1"] == pytest.approx(1 / 5)
    assert m["jaccard_2"] == pytest.approx(1 / 5)
    assert m["jaccard_4"] == pytest.approx(0.5)
    assert m["jaccard_16"] == pytest.approx(0.5)
    assert m["aj"] == pytest.approx((0.2 + 0.2 + 0.5 + 0.5 + 0.5) / 5)


def test_tap_threshold_is_strict_and_query_frame_excluded():
    gt = np.zeros((2, 3, 2))
    pred = np.zeros((2, 3, 2))
    pred[:, :, 0] = 1.0  # exactly 1 px off everywhere: not within the 1 px threshold
    vis = np.ones((2, 3), bool)
    m = tap_metrics([0, 2], gt, vis, pred, vis)
    # track 0: frames 1, 2 evaluated; track 1 queried at the last frame: nothing evaluated
    assert m["n_eval"] == 2
    assert m["delta_1"] == 0.0 and m["delta_2"] == 1.0
    s = tap_metrics([0, 2], gt, vis, pred, vis, mode="strided")
    assert s["n_eval"] == 4


def test_tap_perfect_and_scaling_and_mean():
    rng = np.random.default_rng(1)
    gt = rng.uniform(0, 100, size=(6, 8, 2))
    vis = rng.uniform(size=(6, 8)) > 0.2
    q = rng.integers(0, 4, size=6)
    m = tap_metrics(q, gt, vis, gt.copy(), vis.copy())
    assert (m["aj"] == pytest.approx(1.0) and m["delta_avg"] == pytest.approx(1.0)
            and m["oa"] == pytest.approx(1.0))
    # a 3 px error at 512 px width is 1.5 px at 256: inside 2 px, outside 1 px
    pred = gt.copy()
    pred[..., 0] += 3.0
    s = tap_metrics(q, gt, vis, pred, vis, image_size=(512, 512), eval_size=(256, 256))
    assert s["delta_1"] == 0.0 and s["delta_2"] == pytest.approx(1.0)
    mean = tap_metrics_mean([m, s])
    assert mean["delta_1"] == pytest.approx(0.5) and mean["n_eval"] == m["n_eval"] * 2


def test_tap_bad_shapes():
    with pytest.raises(TapMetricError, match="pred_tracks"):
        tap_metrics([0], np.zeros((1, 3, 2)), np.ones((1, 3)), np.zeros((1, 4, 2)),
                    np.ones((1, 3)))
    with pytest.raises(TapMetricError, match="query frames"):
        tap_metrics([5], np.zeros((1, 3, 2)), np.ones((1, 3)), np.zeros((1, 3, 2)),
                    np.ones((1, 3)))
