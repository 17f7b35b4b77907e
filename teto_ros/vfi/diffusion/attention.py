"""Trajectory-guided attention supervision (TETO-VFI, paper Sec. "Trajectory-guided attention").

A stateful attention processor for one self-attention layer of the DiT (appendix: layer 18,
heads 5, 8, 10). Its output is the stock ``WanAttnProcessor``'s output, computed by the stock
processor itself; while trajectory queries are set it also records the normalised query and key
projections (forward hooks on ``norm_q`` / ``norm_k``, which the stock processor calls anyway)
and, for the selected heads only, recomputes the attention softmax at the sampled query tokens
against the keys of every frame, one softmax per frame (never the full token-by-token map).
The soft-argmax of each per-frame distribution is the predicted correspondence, compared with
the trajectory by a Huber loss at the frames where the trajectory is visible, except the query
frame; forward (queries in the first boundary frame) and backward (queries in the last one)
directions are averaged, then the heads.

Positions are in token units of the post-patch grid: token (x, y) covers pixels
``[x * s, (x + 1) * s)`` with ``s = vae_scale * patch`` (16 for Wan2.1), so a pixel position
``u`` is token position ``(u + 0.5) / s - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from teto_ros.vfi.diffusion.config import ATTN_HEADS, ATTN_LAYER

#: Huber transition, in tokens.
HUBER_DELTA = 1.0


@dataclass
class TrajectoryQueries:
    """Query tokens and the trajectories they should attend along.

    Attributes:
        grid: (frames, height, width) of the post-patch token grid.
        token: (N,) flat token index ``f * h * w + y * w + x`` of each query.
        target: (N, F, 2) trajectory position (x, y) in token units at every frame.
        visible: (N, F) bool, the trajectory is visible at that frame.
        direction: (N,) 0 for queries in the first frame (forward), 1 for the last (backward).
        batch: (N,) batch element of each query (default all 0).
    """

    grid: tuple[int, int, int]
    token: torch.Tensor
    target: torch.Tensor
    visible: torch.Tensor
    direction: torch.Tensor
    batch: torch.Tensor | None = None

    @property
    def frame(self) -> torch.Tensor:
        """(N,) the query frame of each query."""
        return self.token // (self.grid[1] * self.grid[2])


def queries_from_tracks(
    tracks_px: torch.Tensor, visible: torch.Tensor, query_frame: torch.Tensor,
    grid: tuple[int, int, int], stride: int, direction: torch.Tensor,
) -> TrajectoryQueries:
    """Build :class:`TrajectoryQueries` from pixel trajectories.

    Args:
        tracks_px: (N, F, 2) trajectory (x, y) in pixels of the model-resolution frames.
        visible: (N, F) bool.
        query_frame: (N,) frame index whose position is the query.
        grid: (frames, height, width) of the token grid.
        stride: pixels per token (VAE spatial factor x patch size).
        direction: (N,) 0 forward / 1 backward.

    Returns:
        The queries; a query whose position falls off the grid is dropped.
    """
    n_f, gh, gw = grid
    tok = (tracks_px.float() + 0.5) / stride - 0.5  # N,F,2 in token units
    idx = torch.arange(tok.shape[0])
    q = tok[idx, query_frame]  # N,2
    qx, qy = q[:, 0].round().long(), q[:, 1].round().long()
    keep = (qx >= 0) & (qx < gw) & (qy >= 0) & (qy < gh) & visible[idx, query_frame]
    token = query_frame * gh * gw + qy.clamp(0, gh - 1) * gw + qx.clamp(0, gw - 1)
    return TrajectoryQueries(
        grid=(n_f, gh, gw), token=token[keep], target=tok[keep], visible=visible[keep].bool(),
        direction=direction[keep].long(),
    )


def _rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate interleaved pairs (x[2i], x[2i+1]) by the angles whose cos / sin are given."""
    pairs = x.unflatten(-1, (-1, 2))
    re, im = pairs[..., 0], pairs[..., 1]
    c, s = cos[..., 0::2], sin[..., 1::2]
    return torch.stack((re * c - im * s, re * s + im * c), dim=-1).flatten(-2)


def soft_argmax_correspondence(
    q: torch.Tensor, k: torch.Tensor, grid: tuple[int, int, int],
) -> torch.Tensor:
    """Per-frame soft-argmax positions of query features against one sequence of keys.

    Args:
        q: (N, Hs, d) query features (RoPE applied).
        k: (L, Hs, d) key features (RoPE applied), L = F * h * w tokens.
        grid: (F, h, w).

    Returns:
        (N, Hs, F, 2) expected (x, y) in token units under the softmax over each frame.
    """
    n_f, gh, gw = grid
    logits = torch.einsum("nhd,lhd->nhl", q, k) / q.shape[-1] ** 0.5  # N,Hs,L
    prob = logits.unflatten(-1, (n_f, gh * gw)).softmax(dim=-1)  # N,Hs,F,hw
    ys, xs = torch.meshgrid(
        torch.arange(gh, dtype=prob.dtype, device=prob.device),
        torch.arange(gw, dtype=prob.dtype, device=prob.device), indexing="ij",
    )
    coords = torch.stack((xs.reshape(-1), ys.reshape(-1)), dim=-1)  # hw,2
    return prob @ coords  # N,Hs,F,2


def trajectory_loss(pred: torch.Tensor, queries: TrajectoryQueries) -> torch.Tensor:
    """Huber loss of predicted correspondences, visible frames except the query frame.

    Args:
        pred: (N, Hs, F, 2) from :func:`soft_argmax_correspondence`.
        queries: the queries (their ``target``, ``visible``, ``direction``).

    Returns:
        Scalar: per head and direction the mean over valid (query, frame) pairs, then the mean
        over the directions present, then over heads. Zero (with grad) when nothing is valid.
    """
    n_f = queries.grid[0]
    frames = torch.arange(n_f, device=pred.device)
    valid = queries.visible & (frames[None, :] != queries.frame[:, None])  # N,F
    err = F.huber_loss(
        pred, queries.target[:, None].to(pred.dtype).expand_as(pred), reduction="none",
        delta=HUBER_DELTA,
    ).sum(-1)  # N,Hs,F
    per_dir = []
    for d in (0, 1):
        m = (valid & (queries.direction[:, None] == d)).to(pred.dtype)  # N,F
        if m.sum() > 0:
            per_dir.append((err * m[:, None]).sum(dim=(0, 2)) / m.sum())  # Hs
    if not per_dir:
        return pred.sum() * 0.0
    return torch.stack(per_dir).mean(0).mean()


class TrajectoryAttnProcessor:
    """Stock Wan attention output plus the trajectory-guided attention loss of chosen heads.

    Set the queries with :meth:`set_queries` before a forward pass; afterwards
    :attr:`loss` holds that pass's loss (``None`` when no queries were set). The output is
    always exactly the wrapped stock processor's.

    Args:
        heads: the supervised heads (appendix: 5, 8, 10).
        base: the processor whose output is returned (default: diffusers' WanAttnProcessor).
    """

    def __init__(self, heads: tuple[int, ...] = ATTN_HEADS, base=None):
        if base is None:
            from diffusers.models.transformers.transformer_wan import WanAttnProcessor

            base = WanAttnProcessor()
        self.base = base
        self.heads = tuple(int(h) for h in heads)
        self.queries: TrajectoryQueries | None = None
        self.loss: torch.Tensor | None = None

    def set_queries(self, queries: TrajectoryQueries | None) -> None:
        """Queries for the next forward passes (``None`` switches the loss off).

        Args:
            queries: the trajectory queries.
        """
        self.queries = queries
        self.loss = None

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None,
                 rotary_emb=None, **kwargs):
        """Run the stock processor; record the selected heads' loss when queries are set."""
        if self.queries is None or encoder_hidden_states is not None:
            return self.base(attn, hidden_states, encoder_hidden_states, attention_mask,
                             rotary_emb, **kwargs)
        captured: dict[str, torch.Tensor] = {}
        hooks = [
            attn.norm_q.register_forward_hook(lambda m, i, o: captured.__setitem__("q", o)),
            attn.norm_k.register_forward_hook(lambda m, i, o: captured.__setitem__("k", o)),
        ]
        try:
            out = self.base(attn, hidden_states, None, attention_mask, rotary_emb, **kwargs)
        finally:
            for h in hooks:
                h.remove()
        self.loss = self._loss(attn.heads, captured["q"], captured["k"], rotary_emb)
        return out

    def _loss(self, n_heads: int, q_all: torch.Tensor, k_all: torch.Tensor, rotary_emb):
        qs = self.queries
        n_f, gh, gw = qs.grid
        if q_all.shape[1] != n_f * gh * gw:
            raise ValueError(
                f"trajectory attention: queries are for a {qs.grid} token grid "
                f"({n_f * gh * gw} tokens), the layer sees {q_all.shape[1]}"
            )
        heads = torch.tensor(self.heads, device=q_all.device)
        cos, sin = rotary_emb if rotary_emb is not None else (None, None)
        batch = qs.batch if qs.batch is not None else torch.zeros_like(qs.token)
        preds = []
        order = []
        for b in batch.unique().tolist():
            sel = (batch == b).nonzero().squeeze(1)
            tok = qs.token[sel]
            q = q_all[b, tok].float().unflatten(-1, (n_heads, -1))[:, heads]  # n,Hs,d
            k = k_all[b].float().unflatten(-1, (n_heads, -1))[:, heads]  # L,Hs,d
            if cos is not None:
                q = _rope(q, cos[0, tok].float(), sin[0, tok].float())
                k = _rope(k, cos[0].float(), sin[0].float())
            preds.append(soft_argmax_correspondence(q, k, qs.grid))
            order.append(sel)
        pred = torch.cat(preds)[torch.argsort(torch.cat(order))]
        return trajectory_loss(pred, qs)


def install_trajectory_processor(model, layer: int = ATTN_LAYER,
                                 heads: tuple[int, ...] = ATTN_HEADS) -> TrajectoryAttnProcessor:
    """Put a :class:`TrajectoryAttnProcessor` on ``model.blocks[layer].attn1``.

    Args:
        model: a ``WanTransformer3DModel``.
        layer: block index (appendix: 18).
        heads: supervised heads (appendix: 5, 8, 10).

    Returns:
        The installed processor (it wraps the processor that was there).

    Raises:
        ValueError: the model has no such layer or head.
    """
    if layer >= len(model.blocks):
        raise ValueError(f"trajectory attention: the model has {len(model.blocks)} layers, "
                         f"no layer {layer}")
    attn = model.blocks[layer].attn1
    if max(heads) >= attn.heads:
        raise ValueError(f"trajectory attention: layer {layer} has {attn.heads} heads, "
                         f"no head {max(heads)}")
    current = attn.processor
    if isinstance(current, TrajectoryAttnProcessor):
        current = current.base
    proc = TrajectoryAttnProcessor(heads, base=current)
    attn.set_processor(proc)
    return proc
