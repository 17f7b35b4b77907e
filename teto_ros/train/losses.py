"""Distillation losses of TETO (paper Sec. "Training objectives", Eqs. 2-3; appendix "Training").

The student predicts, at every refinement iteration k = 1..K, dense flows from frame 0
(``F^k``) and visibility / confidence logits. Tracks of query points p of frame 0 are
``T^k_t(p) = p + F^k_t(p)``; the teacher gives ``T_T``, ``F_T`` and, per point and frame,
a visibility ``v_T`` and a confidence ``c_T`` in [0, 1].

- :func:`track_loss` (Eq. 2): ``alpha * sum_k gamma^(K-k) (1_occ / 5 + 1_vis) |T^k - T_T|_1``
  with the teacher's ``v_T * c_T`` as a soft ``1_vis`` (appendix: "we use the teacher's
  visibility and confidence outputs as soft weights"; no hard threshold).
- :func:`flow_loss` (Eq. 3): ``sum_k gamma^(K-k) |F^k - F_T|_1`` over every pixel.
- :func:`visibility_loss`, :func:`confidence_loss`: the visibility and confidence terms of
  the AllTracker objective the student inherits (binary cross-entropy against the
  teacher's visibility; confidence = "the track is within 12 px of the target"), soft
  weighted by ``v_T * c_T`` for the confidence term.
- :func:`distillation_loss`: ``L = L_track + lambda L_flow + w_vis L_vis + w_conf L_conf``
  with ``lambda = 0.01`` (appendix).

Query points come from :func:`teto_ros.train.curation.allocate_queries` (the appendix's
allocation: 90 % from the object motion mask, 10 % uniform, from the configured step on).

Every loss is a mean over its entries (batch, frames, points or pixels), so a global
batch split over DDP ranks or gradient-accumulation micro-batches of equal size gives
the same gradient. ``|.|_1`` is the L1 norm of the 2-vector (|dx| + |dy|).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = [
    "LossConfig",
    "iteration_weights",
    "track_loss",
    "flow_loss",
    "visibility_loss",
    "confidence_loss",
    "distillation_loss",
    "gather_points",
]

GAMMA = 0.8  # iteration decay gamma (AllTracker / RAFT training value; the paper gives none)
OCC_WEIGHT = 0.2  # Eq. 2: occluded / uncertain points weigh 1/5
LAMBDA_FLOW = 0.01  # appendix "Training": flow loss weight
CONF_DIST_PX = 12.0  # AllTracker's confidence target: the track is within 12 px


@dataclass
class LossConfig:
    """Weights of :func:`distillation_loss` (defaults: the paper's values)."""

    gamma: float = GAMMA
    occ_weight: float = OCC_WEIGHT
    alpha: float = 1.0
    lambda_flow: float = LAMBDA_FLOW
    w_vis: float = 1.0
    w_conf: float = 1.0
    conf_dist_px: float = CONF_DIST_PX


def iteration_weights(K: int, gamma: float) -> list[float]:
    """``gamma^(K-k)`` for k = 1..K (the last iteration weighs 1).

    Args:
        K: number of refinement iterations.
        gamma: decay factor in (0, 1].

    Returns:
        K floats, oldest iteration first.
    """
    if K < 1:
        raise ValueError(f"iteration_weights: K must be >= 1, got {K}")
    return [float(gamma) ** (K - k) for k in range(1, K + 1)]


def _check_preds(preds: Sequence[torch.Tensor], target: torch.Tensor, where: str) -> None:
    if len(preds) == 0:
        raise ValueError(f"{where}: no predictions (need one per iteration)")
    for i, p in enumerate(preds):
        if p.shape != target.shape:
            raise ValueError(
                f"{where}: prediction {i} has shape {tuple(p.shape)}, target {tuple(target.shape)}"
            )


def track_loss(
    pred_tracks: Sequence[torch.Tensor],
    teacher_tracks: torch.Tensor,
    teacher_vis: torch.Tensor,
    teacher_conf: torch.Tensor,
    gamma: float = GAMMA,
    occ_weight: float = OCC_WEIGHT,
    alpha: float = 1.0,
) -> torch.Tensor:
    """Trajectory loss, paper Eq. 2: ``alpha sum_k gamma^(K-k) (1_occ/5 + 1_vis) |T^k - T_T|_1``.

    ``1_vis`` is soft: ``w = v_T * c_T`` (teacher visibility times confidence, the
    appendix's soft weights), ``1_occ = 1 - w``; the per-entry weight is
    ``w + occ_weight * (1 - w)``. Mean over all (batch, frame, point) entries.

    Args:
        pred_tracks: K tensors (Bt, T, N, 2), the student's tracks per iteration.
        teacher_tracks: (Bt, T, N, 2) pseudo-label tracks.
        teacher_vis: (Bt, T, N) teacher visibility in [0, 1].
        teacher_conf: (Bt, T, N) teacher confidence in [0, 1].
        gamma: iteration decay.
        occ_weight: weight of occluded / uncertain points (1/5).
        alpha: trajectory loss weight.

    Returns:
        Scalar loss.
    """
    _check_preds(pred_tracks, teacher_tracks, "track_loss")
    w = (teacher_vis * teacher_conf).clamp(0.0, 1.0)
    weight = w + occ_weight * (1.0 - w)  # Bt, T, N
    total = teacher_tracks.new_zeros(())
    for wk, pred in zip(iteration_weights(len(pred_tracks), gamma), pred_tracks):
        l1 = (pred - teacher_tracks).abs().sum(-1)  # Bt, T, N
        total = total + wk * (weight * l1).mean()
    return alpha * total


def flow_loss(
    pred_flows: Sequence[torch.Tensor],
    teacher_flow: torch.Tensor,
    gamma: float = GAMMA,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Dense flow loss, paper Eq. 3: ``sum_k gamma^(K-k) |F^k - F_T|_1`` (mean over pixels).

    Args:
        pred_flows: K tensors (Bt, T, 2, H, W), the student's flows from frame 0.
        teacher_flow: (Bt, T, 2, H, W) teacher flow.
        gamma: iteration decay.
        weight: optional (Bt, T, H, W) per-pixel weights (Eq. 3 has none: default).

    Returns:
        Scalar loss.
    """
    _check_preds(pred_flows, teacher_flow, "flow_loss")
    total = teacher_flow.new_zeros(())
    for wk, pred in zip(iteration_weights(len(pred_flows), gamma), pred_flows):
        l1 = (pred - teacher_flow).abs().sum(2)  # Bt, T, H, W
        total = total + wk * (l1 if weight is None else l1 * weight).mean()
    return total


def visibility_loss(
    pred_vis_logits: Sequence[torch.Tensor], teacher_vis: torch.Tensor
) -> torch.Tensor:
    """Visibility term: mean over iterations of BCE(sigmoid(logit), v_T) (soft targets).

    As AllTracker's stage-2 ``vis_loss`` (binary cross-entropy per iteration, averaged),
    with the teacher's visibility as the (soft) target.

    Args:
        pred_vis_logits: K tensors (Bt, T, N) visibility logits of the student.
        teacher_vis: (Bt, T, N) teacher visibility in [0, 1].

    Returns:
        Scalar loss.
    """
    _check_preds(pred_vis_logits, teacher_vis, "visibility_loss")
    target = teacher_vis.clamp(0.0, 1.0)
    losses = [F.binary_cross_entropy_with_logits(p, target) for p in pred_vis_logits]
    return torch.stack(losses).mean()


def confidence_loss(
    pred_conf_logits: Sequence[torch.Tensor],
    pred_tracks: Sequence[torch.Tensor],
    teacher_tracks: torch.Tensor,
    teacher_vis: torch.Tensor,
    teacher_conf: torch.Tensor,
    dist_px: float = CONF_DIST_PX,
) -> torch.Tensor:
    """Confidence term: BCE(sigmoid(logit_k), 1[|T^k - T_T|_2 <= 12 px]) weighted by v_T c_T.

    AllTracker's ``sequence_prob_loss`` (the confidence says whether the iteration's track
    lies within 12 px of the target; the track is detached), averaged over iterations;
    entries are weighted by the teacher's ``v_T * c_T`` as in :func:`track_loss`.

    Args:
        pred_conf_logits: K tensors (Bt, T, N) confidence logits.
        pred_tracks: K tensors (Bt, T, N, 2) tracks of the same iterations.
        teacher_tracks: (Bt, T, N, 2).
        teacher_vis: (Bt, T, N).
        teacher_conf: (Bt, T, N).
        dist_px: distance threshold in pixels.

    Returns:
        Scalar loss.
    """
    _check_preds(pred_tracks, teacher_tracks, "confidence_loss")
    _check_preds(pred_conf_logits, teacher_vis, "confidence_loss")
    w = (teacher_vis * teacher_conf).clamp(0.0, 1.0)
    losses = []
    for logit, tr in zip(pred_conf_logits, pred_tracks):
        err2 = ((tr.detach() - teacher_tracks) ** 2).sum(-1)
        target = (err2 <= dist_px * dist_px).to(logit.dtype)
        bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
        losses.append((w * bce).mean())
    return torch.stack(losses).mean()


def gather_points(maps: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Values of per-frame maps at integer query pixels of frame 0.

    Args:
        maps: (Bt, T, C, H, W).
        xy: (Bt, N, 2) integer (x, y) pixel coordinates.

    Returns:
        (Bt, T, N, C).
    """
    bt, t, c, h, w = maps.shape
    idx = xy[..., 1].long() * w + xy[..., 0].long()  # Bt, N
    flat = maps.reshape(bt, t, c, h * w)
    idx = idx[:, None, None, :].expand(bt, t, c, idx.shape[-1])
    return torch.gather(flat, 3, idx).permute(0, 1, 3, 2)


def distillation_loss(
    flow_preds: Sequence[torch.Tensor],
    visconf_preds: Sequence[torch.Tensor],
    teacher_flow: torch.Tensor,
    teacher_vis: torch.Tensor,
    teacher_conf: torch.Tensor,
    queries: torch.Tensor,
    cfg: LossConfig | None = None,
) -> tuple[torch.Tensor, dict]:
    """The total objective ``L_track + lambda L_flow + w_vis L_vis + w_conf L_conf``.

    Args:
        flow_preds: K tensors (Bt, T, 2, H, W), student flows from frame 0 per iteration.
        visconf_preds: K tensors (Bt, T, 2, H, W), visibility / confidence LOGITS.
        teacher_flow: (Bt, T, 2, H, W).
        teacher_vis: (Bt, T, H, W).
        teacher_conf: (Bt, T, H, W).
        queries: (Bt, N, 2) integer (x, y) query pixels of frame 0.
        cfg: loss weights (paper defaults).

    Returns:
        (loss, terms) with the float value of every term (``track``, ``flow``, ``vis``,
        ``conf``, ``total``).
    """
    cfg = cfg or LossConfig()
    q = queries.to(teacher_flow.dtype)[:, None]  # Bt, 1, N, 2
    tt = q + gather_points(teacher_flow, queries)  # Bt, T, N, 2
    tv = gather_points(teacher_vis[:, :, None], queries)[..., 0]
    tc = gather_points(teacher_conf[:, :, None], queries)[..., 0]
    tracks = [q + gather_points(f, queries) for f in flow_preds]
    vcs = [gather_points(v, queries) for v in visconf_preds]  # Bt, T, N, 2
    l_track = track_loss(tracks, tt, tv, tc, cfg.gamma, cfg.occ_weight, cfg.alpha)
    l_flow = flow_loss(flow_preds, teacher_flow, cfg.gamma)
    l_vis = visibility_loss([v[..., 0] for v in vcs], tv)
    l_conf = confidence_loss([v[..., 1] for v in vcs], tracks, tt, tv, tc, cfg.conf_dist_px)
    total = l_track + cfg.lambda_flow * l_flow + cfg.w_vis * l_vis + cfg.w_conf * l_conf
    terms = {
        "track": float(l_track.detach()),
        "flow": float(l_flow.detach()),
        "vis": float(l_vis.detach()),
        "conf": float(l_conf.detach()),
        "total": float(total.detach()),
    }
    return total, terms
