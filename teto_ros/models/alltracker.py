"""The AllTracker architecture (Harley et al., ICCV 2025), own implementation.

Parameter names and shapes equal those of the official checkpoint
(``torch.load("alltracker.pth")["model"]``, model ``Net(16)``), so it loads strictly::

    model = AllTracker()
    model.load_state_dict(torch.load(path, weights_only=True)["model"], strict=True)

Layout: ``cnn`` (ConvNeXt encoder, 1/8 stride) -> ``dot_conv`` (384 -> 2*128: flow
features and context features); per window of S=16 frames the query-frame (anchor)
features are correlated against every frame (5-level pyramid, radius 4 -> 405-d), and
``update_block`` refines flow/visibility/confidence at 1/8 resolution for K iterations;
``flow_head`` / ``visconf_head`` give the updates and ``upsample_weight`` the convex
8x upsampling masks. ``time_emb`` (1, 16, 128) is a buffer stored in the checkpoint.

The AllTracker-tiny layout (``Net(16, use_basicencoder=True, no_split=True)``,
``alltracker_tiny.pth``) is ``AllTracker(encoder="basic", no_split=True)``: ``fnet`` (a
residual CNN, :class:`~teto_ros.models.alltracker_blocks.BasicEncoder`) gives ``dim``
features used both as flow and context features (no ``cnn`` / ``dot_conv``). ``dim`` /
``hdim`` / ``num_blocks`` / ``corr_levels`` / ``corr_radius`` narrow the model further
(CPU-trainable students); the published layouts are the defaults.

Inputs of :meth:`forward_sliding` are RGB frames in [0, 255] (normalised with the
ImageNet mean/std and replicate-padded to multiples of 64, as the reference does).
:meth:`track_fmaps` runs the same sliding-window computation on already encoded
features; TETO (``teto_ros.models.teto``) uses it with its own front end.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from teto_ros.models.alltracker_blocks import (
    BasicEncoder,
    ConvNeXtEncoder,
    CorrPyramid,
    Padder,
    UpdateBlock,
    sincos_time_embedding,
)

__all__ = [
    "AllTracker", "ENCODERS", "IMAGENET_MEAN", "IMAGENET_STD", "VIS_THRESHOLD", "window_starts",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# the reference evaluation (test_dense_on_sparse.py): visible = visibility * confidence > 0.6
VIS_THRESHOLD = 0.6
ENCODERS = ("convnext", "basic")
STRIDES = (8, 4)  # feature stride: 8 (the published layouts) or 4 (basic encoder only)


def window_starts(T: int, S: int = 16, stride: int = 8) -> list[int]:
    """Start frames of the sliding windows covering T frames (last one may need padding)."""
    starts = [0]
    while starts[-1] + S < T:
        starts.append(starts[-1] + stride)
    return starts


class AllTracker(nn.Module):
    """The AllTracker network (see the module docstring for the layouts).

    Args:
        seqlen: window length S (stride S/2).
        in_channels: encoder input channels (3 for RGB / ConcentrationNet output).
        corr_levels: correlation pyramid levels.
        corr_radius: correlation lookup radius.
        num_blocks: (temporal, spatial) block pairs of the update block.
        dim: feature / context width.
        hdim: hidden width of the update block.
        encoder: ``"convnext"`` (``cnn`` + ``dot_conv``, the default layout) or ``"basic"``
            (``fnet``, the tiny layout).
        no_split: the encoder gives ``dim`` channels used as both flow and context
            features (the tiny layout) instead of ``2 * dim`` split in two.
        stride: feature stride (8; 4 with the basic encoder).
        match_radius: 0 (the published layouts) or R >= 1: a window that starts from zero
            motion starts instead from the local matching flow (:meth:`match_flow`, the
            soft-argmax of the level-0 correlation over a (2R+1)^2 window; no parameters).
    """

    def __init__(
        self,
        seqlen: int = 16,
        in_channels: int = 3,
        corr_levels: int = 5,
        corr_radius: int = 4,
        num_blocks: int = 3,
        dim: int = 128,
        hdim: int = 128,
        encoder: str = "convnext",
        no_split: bool = False,
        stride: int = 8,
        match_radius: int = 0,
    ) -> None:
        super().__init__()
        if int(match_radius) < 0:
            raise ValueError(f"AllTracker: match_radius must be >= 0, got {match_radius}")
        self.match_radius = int(match_radius)
        if encoder not in ENCODERS:
            raise ValueError(f"AllTracker: encoder must be one of {ENCODERS}, got {encoder!r}")
        if stride not in STRIDES or (stride != 8 and encoder != "basic"):
            raise ValueError(f"AllTracker: feature stride must be one of {STRIDES} (4 only with "
                             f"the basic encoder), got {stride} with {encoder!r}")
        self.stride = int(stride)
        # training switch (not part of the layout): cut the encoder's gradient through the
        # anchor features used as flow / context features, so that the encoder learns from the
        # correlation alone (as RAFT's separate feature encoder does); see docs/training.md
        self.detach_context = False
        self.encoder = encoder
        self.no_split = bool(no_split)
        self.seqlen = int(seqlen)
        self.in_channels = int(in_channels)
        self.dim = int(dim)
        self.hdim = int(hdim)
        self.corr_levels = int(corr_levels)
        self.corr_radius = int(corr_radius)
        self.corr_channels = self.corr_levels * (2 * self.corr_radius + 1) ** 2
        fdim = dim if self.no_split else 2 * dim
        if encoder == "basic":
            self.fnet = BasicEncoder(input_dim=self.in_channels, output_dim=fdim,
                                     stride=self.stride)
        else:
            self.cnn = ConvNeXtEncoder(in_channels=self.in_channels)
            self.dot_conv = nn.Conv2d(384, fdim, kernel_size=1)
        self.upsample_weight = nn.Sequential(
            nn.Conv2d(dim, 2 * dim, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * dim, self.stride * self.stride * 9, 1, padding=0)
        )
        self.flow_head = nn.Sequential(
            nn.Conv2d(dim, 2 * dim, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * dim, 2, 3, padding=1)
        )
        self.visconf_head = nn.Sequential(
            nn.Conv2d(dim, 2 * dim, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(2 * dim, 2, 3, padding=1)
        )
        self.update_block = UpdateBlock(self.corr_channels, num_blocks, cdim=dim, hdim=hdim,
                                        pdim=2)
        self.register_buffer("time_emb", sincos_time_embedding(dim, self.seqlen))

    # ------------------------------------------------------------------ front end
    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 255] (..., 3, H, W) -> ImageNet-normalised."""
        shape = [1] * (images.ndim - 3) + [3, 1, 1]
        mean = torch.as_tensor(IMAGENET_MEAN, device=images.device, dtype=images.dtype).view(shape)
        std = torch.as_tensor(IMAGENET_STD, device=images.device, dtype=images.dtype).view(shape)
        return (images / 255.0 - mean) / std

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Padded encoder input (N, C, Hp, Wp) -> features (N, 2*dim or dim, Hp/8, Wp/8)."""
        if self.encoder == "basic":
            return self.fnet(x)
        return self.dot_conv(self.cnn(x))

    @property
    def stem(self) -> nn.Conv2d:
        """The encoder's first convolution (the one that sees the input channels)."""
        return self.fnet.conv1 if self.encoder == "basic" else self.cnn.features[0][0]

    def encode_images(self, images: torch.Tensor, padder: Padder) -> torch.Tensor:
        """RGB [0, 255] (N, 3, H, W) -> features."""
        return self.encode(padder.pad(self.normalize(images)))

    # ------------------------------------------------------------------ core
    def fetch_time_embed(self, t: int, dtype) -> torch.Tensor:
        S = self.time_emb.shape[1]
        if t == S:
            return self.time_emb.to(dtype)
        if t == 1:
            return self.time_emb[:, 1:2].to(dtype)
        emb = F.interpolate(self.time_emb.float().permute(0, 2, 1), size=t,
                            mode="linear").permute(0, 2, 1)
        return emb.to(dtype)

    @staticmethod
    def coords_grid(n: int, h: int, w: int, device, dtype) -> torch.Tensor:
        ys, xs = torch.meshgrid(
            torch.arange(h, device=device, dtype=dtype),
            torch.arange(w, device=device, dtype=dtype), indexing="ij"
        )
        return torch.stack([xs, ys], dim=0)[None].expand(n, 2, h, w)

    @staticmethod
    def upsample_data(data: torch.Tensor, mask: torch.Tensor, factor: int = 8) -> torch.Tensor:
        """(N, 2, h, w) -> (N, 2, f h, f w), f = ``factor`` (the feature stride): convex
        combination of 3x3 neighbours (of f * data)."""
        n, c, h, w = data.shape
        s = int(factor)
        m = torch.softmax(mask.view(n, 1, 9, s, s, h, w), dim=2)
        up = F.unfold(s * data, [3, 3], padding=1).view(n, c, 9, 1, 1, h, w)
        up = torch.sum(m * up, dim=2)  # n, c, s, s, h, w
        return up.permute(0, 1, 4, 2, 5, 3).reshape(n, c, s * h, s * w).to(data.dtype)

    def match_logits(self, corr_fn: CorrPyramid, radius: int | None = None):
        """The level-0 correlation of every anchor cell with the (2R+1)^2 target cells around
        it: (logits (N, h*w, K), dx (K,), dy (K,)) with R = ``radius`` (default
        ``match_radius``) and K = (2R+1)^2 offsets; offsets that leave the map are -inf.
        A softmax over the last axis is the matching distribution of :meth:`match_flow`."""
        n, h, w = corr_fn.shape
        r = self.match_radius if radius is None else int(radius)
        corr0 = corr_fn.pyramid[0].reshape(n, h * w, h * w)
        dev = corr0.device
        d = torch.arange(-r, r + 1, device=dev)
        dy, dx = torch.meshgrid(d, d, indexing="ij")
        dy, dx = dy.reshape(-1), dx.reshape(-1)  # K offsets
        ys, xs = torch.meshgrid(torch.arange(h, device=dev), torch.arange(w, device=dev),
                                indexing="ij")
        ty = ys.reshape(-1, 1) + dy  # hw, K
        tx = xs.reshape(-1, 1) + dx
        valid = (ty >= 0) & (ty < h) & (tx >= 0) & (tx < w)
        idx = (ty.clamp(0, h - 1) * w + tx.clamp(0, w - 1))
        c = torch.gather(corr0, 2, idx[None].expand(n, -1, -1))  # n, hw, K
        return c.float().masked_fill(~valid[None], float("-inf")), dx, dy

    def match_flow(self, corr_fn: CorrPyramid, radius: int | None = None) -> torch.Tensor:
        """Local matching flow (N, 2, h, w) at 1/stride: for every anchor cell, the softmax-
        weighted mean displacement over the (2R+1)^2 target cells around it (R =
        ``radius``, default ``match_radius``; cells outside the map take no weight), from the
        level-0 all-pairs correlation of ``corr_fn`` (:meth:`match_logits`). Uninformative
        features give a flat softmax and so ~zero motion (the published start); features
        whose correlation peaks at the true displacement give it. Differentiable in the
        features, so that the flow loss on it trains the encoder to match from the first step
        (GMFlow's global matching, kept local here so that a flat softmax does not pull
        towards the image centre).
        """
        n, h, w = corr_fn.shape
        c, dx, dy = self.match_logits(corr_fn, radius)
        p = torch.softmax(c, dim=-1)
        fx = (p * dx.to(p.dtype)).sum(-1)
        fy = (p * dy.to(p.dtype)).sum(-1)
        return torch.stack([fx, fy], dim=1).reshape(n, 2, h, w)

    def forward_window(self, fmap_anchor, fmaps2, visconfs8, flows8, iters: int = 4,
                       keep_all: bool = False, match: bool = False):
        """One window: anchor features (B, C, h, w) vs window features (B, S, C, h, w).

        ``flows8`` / ``visconfs8`` (B*S, 2, h, w) initialise the 1/8 estimates. Returns
        (flow_predictions, visconf_predictions (logits) at padded full resolution, one per
        iteration if ``keep_all`` else only the last, flows8, visconfs8).

        ``match`` (the caller's zero-motion start; used when ``match_radius`` > 0): the
        1/8 flow starts from :meth:`match_flow` instead of ``flows8``, and with ``keep_all``
        the predictions start with that matching flow (bilinearly upsampled; its
        visibility / confidence entry is the start's, ``visconfs8`` upsampled), so that the
        losses' iteration decay supervises it as iteration 0.
        """
        B, S, C, h, w = fmaps2.shape
        dtype = fmaps2.dtype
        fmap1 = fmap_anchor.unsqueeze(1).expand(B, S, C, h, w).reshape(B * S, C, h, w)
        fmap2 = fmaps2.reshape(B * S, C, h, w)
        corr_fn = CorrPyramid(fmap1, fmap2, self.corr_levels, self.corr_radius)
        coords1 = self.coords_grid(B * S, h, w, fmap1.device, dtype)
        ctx_in = fmap1.detach() if self.detach_context else fmap1
        if self.no_split:
            flowfeat, ctxfeat = ctx_in, ctx_in
        else:
            flowfeat, ctxfeat = torch.split(ctx_in, [self.dim, self.dim], dim=1)
        temb = self.fetch_time_embed(S, ctxfeat.dtype).reshape(1, S, self.dim, 1, 1).expand(
            B, S, self.dim, 1, 1)
        ctxfeat = ctxfeat + temb.reshape(B * S, self.dim, 1, 1)
        visconfs8 = visconfs8.reshape(B * S, 2, h, w)
        flows8 = flows8.reshape(B * S, 2, h, w)
        flow_preds, visconf_preds = [], []
        if match and self.match_radius > 0:
            flows8 = self.match_flow(corr_fn).to(dtype)
            if keep_all:
                st = self.stride
                flow_preds.append(st * F.interpolate(flows8, scale_factor=st, mode="bilinear",
                                                     align_corners=False))
                visconf_preds.append(F.interpolate(visconfs8, scale_factor=st, mode="bilinear",
                                                   align_corners=False))
        for it in range(iters):
            flows8 = flows8.detach()
            coords2 = (coords1 + flows8).detach()
            corr = corr_fn(coords2).to(dtype)
            flowfeat = self.update_block(flowfeat, ctxfeat, visconfs8, corr, flows8, S)
            flows8 = flows8 + self.flow_head(flowfeat)
            visconfs8 = visconfs8 + self.visconf_head(flowfeat)
            if keep_all or it == iters - 1:
                weight = 0.25 * self.upsample_weight(flowfeat)
                flow_preds.append(self.upsample_data(flows8, weight, self.stride))
                visconf_preds.append(self.upsample_data(visconfs8, weight, self.stride))
        return flow_preds, visconf_preds, flows8, visconfs8

    # ------------------------------------------------------------------ sliding windows
    def track_fmaps(self, fmaps: torch.Tensor, padder: Padder, iters: int = 4,
                    stride: int | None = None,
                    keep_all: bool = False, mode: str = "sliding"):
        """Sliding-window tracking from the first frame, on encoded features.

        ``fmaps`` (B, T, C, h, w), T >= 2. Semantics of the reference ``forward_sliding``:
        windows of S frames every ``stride`` (= S/2) frames; each window starts from the
        previous window's 1/8 estimates (its second half, then the last one repeated); a
        frame's output comes from the first window that covers it; the tail is padded with
        the last frame. T == 2 is two-frame optical flow. Returns (flows (B, T, 2, H, W),
        visconfs (B, T, 2, H, W) after the sigmoid; channel 0 visibility, 1 confidence)
        and, when ``keep_all``, the list of per-window, per-iteration predictions.

        ``mode="clip"`` is the reference ``Net.forward`` over the whole clip (what AllTracker's
        ``test_dense_on_sparse.py`` evaluates with): the same windows and initialisation (its
        nearest-visited fill of the 1/8 estimates is the shift above), but a later window
        overwrites the frames it shares with the previous one, so overlap frames come from
        the *last* window covering them. The two differ on overlap frames only.
        """
        if mode not in ("sliding", "clip"):
            raise ValueError("AllTracker.track_fmaps: mode must be 'sliding' or 'clip', got "
                             f"{mode!r}")
        B, T, C, h, w = fmaps.shape
        S = self.seqlen
        stride = S // 2 if stride is None else int(stride)
        if stride != S // 2:
            raise ValueError(
                f"AllTracker.track_fmaps: stride must be S/2 = {S // 2}, got {stride}")
        if T < 2:
            raise ValueError(f"AllTracker.track_fmaps: need at least 2 frames, got {T}")
        H, W = padder.ht, padder.wd
        dtype = fmaps.dtype
        dev = fmaps.device
        anchor = fmaps[:, 0]
        all_preds = []
        if T == 2:
            zeros = torch.zeros((B, 2, h, w), dtype=dtype, device=dev)
            fp, vp, _, _ = self.forward_window(anchor, fmaps[:, 1:2], zeros, zeros, iters,
                                               keep_all, match=True)
            flows = padder.unpad(fp[-1]).reshape(B, 1, 2, H, W)
            vis = padder.unpad(torch.sigmoid(vp[-1])).reshape(B, 1, 2, H, W)
            zero_flow = torch.zeros_like(flows)
            one_vis = torch.ones_like(vis)
            if keep_all:
                all_preds.append((fp, vp))
            out = (torch.cat([zero_flow, flows], 1), torch.cat([one_vis, vis], 1))
            return (*out, all_preds) if keep_all else out
        starts = window_starts(T, S, stride)
        Tpad = starts[-1] + S
        if Tpad > T:
            fmaps = torch.cat([fmaps, fmaps[:, -1:].expand(B, Tpad - T, C, h, w)], dim=1)
        full_flows = torch.zeros((B, Tpad, 2, H, W), dtype=dtype, device=dev)
        full_vis = torch.zeros((B, Tpad, 2, H, W), dtype=dtype, device=dev)
        flows8 = visconfs8 = None
        filled = 0
        for ii, ind in enumerate(starts):
            if ii == 0:
                flows8 = torch.zeros((B, S, 2, h, w), dtype=dtype, device=dev)
                visconfs8 = torch.zeros((B, S, 2, h, w), dtype=dtype, device=dev)
            else:
                flows8, visconfs8 = self.shift_init(flows8, visconfs8, stride)
            fp, vp, f8, v8 = self.forward_window(anchor, fmaps[:, ind : ind + S], visconfs8,
                                                 flows8, iters, keep_all, match=ii == 0)
            flows8 = f8.reshape(B, S, 2, h, w)
            visconfs8 = v8.reshape(B, S, 2, h, w)
            if keep_all:
                all_preds.append((fp, vp))
            fl = padder.unpad(fp[-1]).reshape(B, S, 2, H, W)
            vc = padder.unpad(torch.sigmoid(vp[-1])).reshape(B, S, 2, H, W)
            new = S if mode == "clip" else ind + S - filled  # clip: this window overwrites
            full_flows[:, ind + S - new : ind + S] = fl[:, S - new :]
            full_vis[:, ind + S - new : ind + S] = vc[:, S - new :]
            filled = ind + S
        out = (full_flows[:, :T], full_vis[:, :T])
        return (*out, all_preds) if keep_all else out

    def shift_init(self, flows8: torch.Tensor, visconfs8: torch.Tensor, stride: int):
        """Initial 1/8 estimates of the next window from the previous one's (B, S, 2, h, w)."""
        S = self.seqlen
        half = S // 2

        def shift(x):
            return torch.cat([x[:, stride : stride + half],
                              x[:, stride + half - 1 : stride
                                + half].expand(-1, half, -1, -1, -1)], 1)

        return shift(flows8), shift(visconfs8)

    def forward_sliding(self, images: torch.Tensor, iters: int = 4, keep_all: bool = False,
                        mode: str = "sliding"):
        """RGB video (B, T, 3, H, W) in [0, 255] -> (flows, visconfs)
        from frame 0 (see :meth:`track_fmaps`)."""
        B, T, C, H, W = images.shape
        if C != 3:
            raise ValueError(f"AllTracker.forward_sliding: expected 3 colour channels, got {C}")
        padder = Padder(H, W)
        fmaps = self.encode_images(images.reshape(B * T, C, H, W), padder)
        fmaps = fmaps.reshape(B, T, *fmaps.shape[1:])
        return self.track_fmaps(fmaps, padder, iters, keep_all=keep_all, mode=mode)

    def forward_clip(self, images: torch.Tensor, iters: int = 4, keep_all: bool = False):
        """The reference ``Net.forward`` over a whole RGB clip
        (``mode="clip"`` of :meth:`track_fmaps`)."""
        return self.forward_sliding(images, iters, keep_all, mode="clip")

    def forward(self, images: torch.Tensor, iters: int = 4):
        return self.forward_sliding(images, iters)
