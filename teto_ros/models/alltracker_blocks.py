"""Building blocks of the AllTracker architecture (own implementation).

Module attribute names and parameter shapes follow the published AllTracker model
(``nets/blocks.py`` of aharley/alltracker) so that a state dict of the official
checkpoint loads strictly into :class:`teto_ros.models.alltracker.AllTracker`:

- ``ConvNeXtEncoder`` -> ``cnn.features.{0..5}`` (stem ``0.0`` conv 4x4/4 + ``0.1``
  LayerNorm2d; stages ``1``, ``3``, ``5`` of ConvNeXt blocks; ``2`` = LN + 2x2/2 conv;
  ``4`` = LN + 3x3 dilation-2 conv, which keeps the 1/8 stride).
- ``ConvNeXtBlock2d`` -> ``block.{0,2,3,5}`` + ``layer_scale`` (dim, 1, 1).
- ``BasicEncoder`` -> ``fnet.{conv1, layer1..4.{0,1}.{conv1,conv2,downsample.0}, conv2,
  conv3}``: the residual CNN of the AllTracker-tiny layout (``Net(16,
  use_basicencoder=True, no_split=True)``, ``alltracker_tiny.pth``); its instance norms
  carry no parameters.
- ``TemporalAttnBlock`` -> ``block.{norm1,attn.{to_q,to_kv,to_out},norm2,mlp.{fc1,fc2}}``
  + ``layer_scale`` (dim, 1): pixel-aligned attention over the frames of a window.
- ``MotionEncoder`` -> ``convc1, convc2, convf1, convf2, conv``.
- ``UpdateBlock`` -> ``motion_encoder, compressor, refine.{0..5}, final_conv``.

Everything is batched torch; no per-pixel Python loops.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = [
    "LayerNorm2d",
    "Permute",
    "ConvNeXtBlock2d",
    "ConvNeXtEncoder",
    "ResidualBlock",
    "BasicEncoder",
    "TemporalAttention",
    "TemporalAttnBlock",
    "TemporalBlock1d",
    "MotionEncoder",
    "UpdateBlock",
    "CorrPyramid",
    "Padder",
    "sincos_time_embedding",
]


class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over the channel axis of an (N, C, H, W) tensor."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.permute(0, 2, 3, 1)
        x = F.layer_norm(x, self.normalized_shape, self.weight, self.bias, self.eps)
        return x.permute(0, 3, 1, 2)


class Permute(nn.Module):
    """``x.permute(*dims)`` as a module (for ``nn.Sequential``).

    Args:
        dims: the permutation.
    """
    def __init__(self, dims) -> None:
        super().__init__()
        self.dims = list(dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.permute(*self.dims)


class ConvNeXtBlock2d(nn.Module):
    """Depthwise 7x7 conv, LayerNorm, 4x MLP (GELU), layer scale, residual."""

    def __init__(self, dim: int, layer_scale: float = 1e-6) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv2d(dim, dim, kernel_size=7, padding=3, groups=dim, bias=True),
            Permute([0, 2, 3, 1]),
            nn.LayerNorm(dim, eps=1e-6),
            nn.Linear(dim, 4 * dim),
            nn.GELU(),
            nn.Linear(4 * dim, dim),
            Permute([0, 3, 1, 2]),
        )
        self.layer_scale = nn.Parameter(torch.full((dim, 1, 1), float(layer_scale)))

    def forward(self, x: torch.Tensor, S: int | None = None) -> torch.Tensor:
        return x + self.layer_scale * self.block(x)


class ConvNeXtEncoder(nn.Module):
    """ConvNeXt feature extractor at 1/8 stride: [96->192, 3], [192->384, 3], [384, 9].

    ``in_channels`` is 3 for RGB / ConcentrationNet output, or B (e.g. 10) for the
    paper's "w/o ConcentNet" variant (whose stem conv is then zero-initialised by TETO).
    """

    def __init__(self, in_channels: int = 3, widths=(96, 192, 384), depths=(3, 3, 9),
                 layer_scale: float = 1e-6):
        super().__init__()
        c0, c1, c2 = widths
        layers: list[nn.Module] = [
            nn.Sequential(nn.Conv2d(in_channels, c0, kernel_size=4, stride=4, padding=0,
                                    bias=True), LayerNorm2d(c0, eps=1e-6)),
            nn.Sequential(*[ConvNeXtBlock2d(c0, layer_scale) for _ in range(depths[0])]),
            nn.Sequential(LayerNorm2d(c0, eps=1e-6), nn.Conv2d(c0, c1, kernel_size=2, stride=2)),
            nn.Sequential(*[ConvNeXtBlock2d(c1, layer_scale) for _ in range(depths[1])]),
            # stride-1 dilated 3x3 instead of the usual 2x2/2 downsampling: stays at 1/8
            nn.Sequential(LayerNorm2d(c1, eps=1e-6),
                          nn.Conv2d(c1, c2, kernel_size=3, stride=1, padding=2, dilation=2)),
            nn.Sequential(*[ConvNeXtBlock2d(c2, layer_scale) for _ in range(depths[2])]),
        ]
        self.features = nn.Sequential(*layers)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)


class ResidualBlock(nn.Module):
    """Two 3x3 convs with (parameter-free) instance norms and ReLU, residual; a strided
    block downsamples the shortcut with a 1x1 conv + norm (``downsample.0/1``)."""

    def __init__(self, in_planes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.norm1 = nn.InstanceNorm2d(planes)
        self.norm2 = nn.InstanceNorm2d(planes)
        self.downsample = None
        if stride != 1:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_planes, planes, kernel_size=1, stride=stride),
                nn.InstanceNorm2d(planes),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class BasicEncoder(nn.Module):
    """The residual CNN encoder of AllTracker-tiny (RAFT-style, multi-scale fusion).

    7x7/2 stem to ``output_dim/2`` channels, four stages of two :class:`ResidualBlock`
    (widths d/2, 3d/4, d, d at strides 2, 4, 8, 16), every stage resized bilinearly
    (``align_corners=True``) to 1/``stride`` and concatenated (3d + d/4 channels), a 3x3
    conv to 2d, instance norm, ReLU, a 1x1 conv to d. ``output_dim=128`` is the
    published tiny layout; smaller widths give the narrower CPU students.
    """

    def __init__(self, input_dim: int = 3, output_dim: int = 128, stride: int = 8) -> None:
        super().__init__()
        if output_dim % 8:
            raise ValueError(f"BasicEncoder: output_dim must be a multiple of 8, got {output_dim}")
        self.stride = int(stride)
        d = int(output_dim)
        self.in_planes = d // 2
        self.norm1 = nn.InstanceNorm2d(self.in_planes)
        self.norm2 = nn.InstanceNorm2d(2 * d)
        self.conv1 = nn.Conv2d(input_dim, self.in_planes, kernel_size=7, stride=2, padding=3)
        self.relu1 = nn.ReLU(inplace=True)
        self.layer1 = self._make_layer(d // 2, stride=1)
        self.layer2 = self._make_layer(d // 4 * 3, stride=2)
        self.layer3 = self._make_layer(d, stride=2)
        self.layer4 = self._make_layer(d, stride=2)
        self.conv2 = nn.Conv2d(3 * d + d // 4, 2 * d, kernel_size=3, padding=1)
        self.relu2 = nn.ReLU(inplace=True)
        self.conv3 = nn.Conv2d(2 * d, d, kernel_size=1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def _make_layer(self, dim: int, stride: int) -> nn.Sequential:
        layers = (ResidualBlock(self.in_planes, dim, stride=stride), ResidualBlock(dim, dim))
        self.in_planes = dim
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, _, H, W = x.shape
        x = self.relu1(self.norm1(self.conv1(x)))
        a = self.layer1(x)  # N, d/2, H/2, W/2
        b = self.layer2(a)  # N, 3d/4, H/4, W/4
        c = self.layer3(b)  # N, d, H/8, W/8
        d = self.layer4(c)  # N, d, H/16, W/16
        size = (H // self.stride, W // self.stride)
        feats = [F.interpolate(f, size, mode="bilinear", align_corners=True) for f in (a, b, c, d)]
        x = self.relu2(self.norm2(self.conv2(torch.cat(feats, dim=1))))
        return self.conv3(x)  # N, d, H/8, W/8


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class TemporalAttention(nn.Module):
    """Multi-head self attention (q and kv projections with bias)."""

    def __init__(self, dim: int, num_heads: int = 8) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.dim_head = dim // num_heads
        inner = self.dim_head * num_heads
        self.to_q = nn.Linear(dim, inner, bias=True)
        self.to_kv = nn.Linear(dim, 2 * inner, bias=True)
        self.to_out = nn.Linear(inner, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (N, S, C)
        n, s, _ = x.shape
        h, d = self.num_heads, self.dim_head
        q = self.to_q(x).view(n, s, h, d).transpose(1, 2)
        k, v = self.to_kv(x).chunk(2, dim=-1)
        k = k.reshape(n, s, h, d).transpose(1, 2)
        v = v.reshape(n, s, h, d).transpose(1, 2)
        out = F.scaled_dot_product_attention(q, k, v)  # scale 1/sqrt(d)
        return self.to_out(out.transpose(1, 2).reshape(n, s, h * d))


class TemporalAttnBlock(nn.Module):
    """Pre-norm transformer block (non-affine LayerNorms, 4x tanh-GELU MLP)."""

    def __init__(self, dim: int, num_heads: int = 8, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = TemporalAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = _Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class TemporalBlock1d(nn.Module):
    """Pixel-aligned temporal attention: every pixel attends over the S frames of the window."""

    def __init__(self, dim: int, layer_scale: float = 1e-6) -> None:
        super().__init__()
        self.block = TemporalAttnBlock(dim, num_heads=8, mlp_ratio=4)
        self.layer_scale = nn.Parameter(torch.full((dim, 1), float(layer_scale)))

    def forward(self, x: torch.Tensor, S: int) -> torch.Tensor:
        bs, c, h, w = x.shape
        b = bs // S
        # (b s) c h w -> (b h w) c s
        seq = x.view(b, S, c, h, w).permute(0, 3, 4, 2, 1).reshape(b * h * w, c, S)
        res = self.layer_scale * self.block(seq.transpose(1, 2)).transpose(1, 2)
        seq = seq + res
        return seq.view(b, h, w, c, S).permute(0, 4, 3, 1, 2).reshape(bs, c, h, w)


class MotionEncoder(nn.Module):
    """Encodes correlation features (405-d) and the current flow (2-d) into ``dim`` channels."""

    def __init__(self, corr_channels: int, dim: int = 128, pdim: int = 2) -> None:
        super().__init__()
        if pdim not in (2, 4):
            raise ValueError(f"MotionEncoder: pdim must be 2 or 4, got {pdim}")
        self.pdim = pdim
        self.convc1 = nn.Conv2d(corr_channels, dim * 4, 1, padding=0)
        self.convc2 = nn.Conv2d(dim * 4, dim + dim // 2, 3, padding=1)
        self.convf1 = nn.Conv2d(pdim, dim * 2, 5, padding=2)
        self.convf2 = nn.Conv2d(dim * 2, dim // 2, 3, padding=1)
        self.conv = nn.Conv2d(dim * 2, dim - pdim, 3, padding=1)

    def forward(self, flow: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        c = F.relu(self.convc2(F.relu(self.convc1(corr))))
        f = F.relu(self.convf2(F.relu(self.convf1(flow))))
        out = F.relu(self.conv(torch.cat([c, f], dim=1)))
        return torch.cat([out, flow], dim=1)


class UpdateBlock(nn.Module):
    """Recurrent refinement: motion encoder, 1x1 compressor, then ``num_blocks`` x
    (temporal attention block, 2D ConvNeXt block), then a 1x1 output conv. The hidden
    state ``flowfeat`` (hdim=128 channels) is carried across the K iterations."""

    def __init__(self, corr_channels: int, num_blocks: int = 3, cdim: int = 128, hdim: int = 128,
                 pdim: int = 2):
        super().__init__()
        self.motion_encoder = MotionEncoder(corr_channels, dim=hdim, pdim=pdim)
        self.compressor = nn.Conv2d(2 * cdim + hdim + 2, hdim, kernel_size=1)
        refine: list[nn.Module] = []
        for _ in range(num_blocks):
            refine.append(TemporalBlock1d(hdim))
            refine.append(ConvNeXtBlock2d(hdim))
        self.refine = nn.ModuleList(refine)
        self.final_conv = nn.Conv2d(hdim, cdim, kernel_size=1)

    def forward(self, flowfeat, ctxfeat, visconf, corr, flow, S: int) -> torch.Tensor:
        motion = self.motion_encoder(flow, corr)
        x = self.compressor(torch.cat([flowfeat, ctxfeat, motion, visconf], dim=1))
        for blk in self.refine:
            x = blk(x, S)
        return self.final_conv(x)


class CorrPyramid:
    """All-pairs correlation of query features against target features, ``levels`` scales
    (the targets are area-downsampled by 2 per level), looked up in a (2r+1)^2 window
    around given coordinates: ``levels * (2r+1)^2`` channels (5 * 81 = 405)."""

    def __init__(self, fmap1: torch.Tensor, fmap2: torch.Tensor, levels: int = 5,
                 radius: int = 4) -> None:
        self.levels = levels
        self.radius = radius
        n, c, h, w = fmap1.shape
        f1 = fmap1.reshape(n, c, h * w).transpose(1, 2)  # n, hw, c
        scale = 1.0 / math.sqrt(c)
        self.pyramid = []
        f2 = fmap2
        for _ in range(levels):
            h2, w2 = f2.shape[-2:]
            corr = torch.bmm(f1, f2.reshape(n, c, h2 * w2)) * scale  # n, hw, h2*w2
            self.pyramid.append(corr.reshape(n * h * w, 1, h2, w2))
            # area downsampling by 2 (as the reference); sizes stop at 1 for tiny inputs,
            # where the reference would fail
            f2 = F.adaptive_avg_pool2d(f2, (max(1, h2 // 2), max(1, w2 // 2)))
        self.shape = (n, h, w)

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        """coords (N, 2, H, W) absolute (x, y) at 1/8 resolution -> (N, 405, H, W) float32."""
        r = self.radius
        n, h, w = self.shape
        xy = coords.permute(0, 2, 3, 1).reshape(n * h * w, 1, 1, 2)
        d = torch.arange(-r, r + 1, device=coords.device, dtype=coords.dtype)
        # offset[i, j] = (d_i, d_j) added to (x, y): the first window axis moves along x
        offs = torch.stack(torch.meshgrid(d, d, indexing="ij"),
                           dim=-1).view(1, 2 * r + 1, 2 * r + 1, 2)
        out = []
        for i, corr in enumerate(self.pyramid):
            h2, w2 = corr.shape[-2:]
            pts = xy / (2**i) + offs
            norm = torch.tensor([2.0 / max(w2 - 1, 1), 2.0 / max(h2 - 1, 1)],
                                device=coords.device, dtype=pts.dtype)
            grid = (pts * norm - 1).to(corr.dtype)
            s = F.grid_sample(corr, grid, mode="bilinear", padding_mode="border",
                              align_corners=True)
            out.append(s.view(n, h, w, -1))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2).contiguous().float()


class Padder:
    """Replicate-pads (..., H, W) to multiples of 64, split
    evenly (the reference's "sintel" mode)."""

    def __init__(self, height: int, width: int, multiple: int = 64) -> None:
        self.ht, self.wd = int(height), int(width)
        ph = (-self.ht) % multiple
        pw = (-self.wd) % multiple
        self.pad_ = [pw // 2, pw - pw // 2, ph // 2, ph - ph // 2]
        self.padded = (self.ht + ph, self.wd + pw)

    def pad(self, x: torch.Tensor) -> torch.Tensor:
        if not any(self.pad_):
            return x
        shape = x.shape
        x4 = x.reshape(-1, *shape[-3:]) if x.ndim != 4 else x
        out = F.pad(x4, self.pad_, mode="replicate")
        return out.reshape(*shape[:-2], *out.shape[-2:])

    def unpad(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        return x[..., self.pad_[2] : h - self.pad_[3], self.pad_[0] : w - self.pad_[1]]


def sincos_time_embedding(dim: int, length: int) -> torch.Tensor:
    """(1, length, dim) float32: [sin(t * w_k), cos(t * w_k)], w_k = 10000^(-k / (dim/2))."""
    if dim % 2:
        raise ValueError(f"time embedding dim must be even, got {dim}")
    pos = torch.arange(length, dtype=torch.float64)
    omega = torch.arange(dim // 2, dtype=torch.float64) / (dim / 2.0)
    omega = 1.0 / 10000**omega
    out = pos[:, None] * omega[None, :]
    return torch.cat([torch.sin(out), torch.cos(out)], dim=1)[None].float()
