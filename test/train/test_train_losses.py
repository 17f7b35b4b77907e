"""Distillation losses on hand-computed cases (paper Eqs. 2-3, appendix)."""

import math

import pytest
import torch

from teto_ros.train.losses import (
    LossConfig,
    confidence_loss,
    distillation_loss,
    flow_loss,
    gather_points,
    iteration_weights,
    track_loss,
    visibility_loss,
)


def _pt(x, y):
    return torch.tensor([[[[x, y]]]], dtype=torch.float32)  # (1, 1, 1, 2)


def test_iteration_weights():
    assert iteration_weights(3, 0.8) == pytest.approx([0.64, 0.8, 1.0])
    assert iteration_weights(1, 0.5) == [1.0]
    with pytest.raises(ValueError):
        iteration_weights(0, 0.8)


def test_track_loss_hand_computed():
    target = _pt(0.0, 0.0)
    preds = [_pt(1.0, 2.0), _pt(0.5, 0.0)]  # L1 3 and 0.5
    one = torch.ones(1, 1, 1)
    # gamma 0.5: 0.5 * 3 + 1 * 0.5 = 2.0 for a visible, confident point
    assert float(track_loss(preds, target, one, one, gamma=0.5)) == pytest.approx(2.0)
    # occluded point (v = 0): weight 1/5
    assert float(track_loss(preds, target, 0 * one, one, gamma=0.5)) == pytest.approx(0.4)
    # soft weights: w = v c = 0.25 -> 0.25 + 0.2 * 0.75 = 0.4 -> 0.8
    assert float(track_loss(preds, target, 0.5 * one, 0.5 * one, gamma=0.5)) == pytest.approx(0.8)
    # alpha scales
    assert float(track_loss(preds, target, one, one, gamma=0.5, alpha=3.0)) == pytest.approx(6.0)


def test_track_loss_means_over_points_and_frames():
    target = torch.zeros(1, 2, 2, 2)
    pred = torch.zeros(1, 2, 2, 2)
    pred[0, 1, 0] = torch.tensor([4.0, 0.0])  # one of four entries off by 4
    vis = torch.ones(1, 2, 2)
    assert float(track_loss([pred], target, vis, vis)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shape"):
        track_loss([pred[:, :1]], target, vis, vis)
    with pytest.raises(ValueError, match="no predictions"):
        track_loss([], target, vis, vis)


def test_flow_loss_hand_computed():
    teacher = torch.tensor([[1.0, -2.0], [0.0, 1.0]]).view(1, 1, 2, 1, 2)  # pixels: (1,0), (-2,1)
    zero = torch.zeros_like(teacher)
    # per-pixel L1: 1 and 3 -> mean 2
    assert float(flow_loss([zero], teacher)) == pytest.approx(2.0)
    # gamma decay: 0.8 * 2 + 1 * 0
    assert float(flow_loss([zero, teacher.clone()], teacher, gamma=0.8)) == pytest.approx(1.6)
    w = torch.tensor([[1.0, 0.0]]).view(1, 1, 1, 2)
    assert float(flow_loss([zero], teacher, weight=w)) == pytest.approx(0.5)


def test_visibility_loss():
    target = torch.tensor([[[1.0, 0.0, 0.5]]])
    assert float(visibility_loss([torch.zeros(1, 1, 3)], target)) == pytest.approx(math.log(2))
    big = torch.tensor([[[30.0, -30.0, 0.0]]])
    # only the soft 0.5 target keeps a loss: ln 2 / 3 entries
    assert float(visibility_loss([big], target)) == pytest.approx(math.log(2) / 3, abs=1e-6)


def test_confidence_loss_targets_from_distance():
    target = torch.zeros(1, 1, 2, 2)
    tracks = torch.tensor([[[[3.0, 4.0], [12.0, 5.0]]]])  # distances 5 (<= 12) and 13 (> 12)
    logit = torch.full((1, 1, 2), math.log(3.0))  # p = 0.75
    one = torch.ones(1, 1, 2)
    got = float(confidence_loss([logit], [tracks], target, one, one))
    assert got == pytest.approx((-math.log(0.75) - math.log(0.25)) / 2)
    # weighted by v * c: the second point with weight 0 -> mean of (-ln .75, 0)
    w = torch.tensor([[[1.0, 0.0]]])
    got = float(confidence_loss([logit], [tracks], target, w, one))
    assert got == pytest.approx(-math.log(0.75) / 2)


def test_gather_points():
    maps = torch.arange(2 * 3 * 4, dtype=torch.float32).view(1, 1, 2, 3, 4)  # C=2, H=3, W=4
    xy = torch.tensor([[[0, 0], [3, 2], [1, 1]]])
    got = gather_points(maps, xy)  # 1, 1, 3, 2
    assert got[0, 0].tolist() == [[0.0, 12.0], [11.0, 23.0], [5.0, 17.0]]


def test_distillation_loss_perfect_student_and_lambda():
    H, W, T = 8, 8, 3
    tflow = torch.randn(1, T, 2, H, W)
    vis = torch.ones(1, T, H, W)
    q = torch.tensor([[[1, 2], [5, 7]]])
    logits = torch.full((1, T, 2, H, W), 30.0)  # vis and conf ~1
    loss, terms = distillation_loss([tflow.clone()], [logits], tflow, vis, vis, q)
    assert terms["track"] == pytest.approx(0.0, abs=1e-6)
    assert terms["flow"] == pytest.approx(0.0, abs=1e-6)
    assert terms["total"] == pytest.approx(0.0, abs=1e-5)
    # a constant 1 px x-error: track L1 = 1, flow L1 = 1, total = 1 + 0.01 * 1 (+ ~0 BCE)
    off = tflow.clone()
    off[:, :, 0] += 1.0
    loss, terms = distillation_loss([off], [logits], tflow, vis, vis, q, LossConfig())
    assert terms["track"] == pytest.approx(1.0)
    assert terms["flow"] == pytest.approx(1.0)
    assert float(loss) == pytest.approx(1.01, abs=1e-4)
