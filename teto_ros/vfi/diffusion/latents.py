"""Latent space of TETO-VFI: per-frame VAE coding, flow warping of latents, the InP condition.

* :class:`LatentCodec` encodes every frame alone (VAE temporal compression 1, appendix
  "Arbitrary-timestep generation"): a (B, T) clip becomes B*T one-frame videos, so any number of
  target times fits one pass. It is the one place that owns the latent normalisation
  ``(z - mean) / std`` with the VAE's ``latents_mean`` / ``latents_std``.
* :func:`warped_prior` builds the initial latents of the target frames: the boundary latents
  forward-splatted to each target time by the event flow (downscaled to latent resolution) and
  blended by temporal proximity, weighted by splat coverage; where neither covers, the plain
  cross-fade of the two boundary latents fills in.
* :func:`inp_condition` builds the 20 condition channels of the Fun-InP layout for the clip
  ``[I0, targets..., I1]``: 4 known-frame mask channels (1 at the two boundary frames, 0 at
  the targets, as Fun's ``1 - mask``) and 16 masked-video latent channels (the boundary
  latents at the boundary frames; at each target frame the VAE latent of the event motion mask
  rendered as an image, +1 moving / -1 static): the mask is VAE-encoded and concatenated on the
  channels without changing the 36-channel input.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from teto_ros.vfi.diffusion.config import MASK_CHANNELS

#: Splat coverage below this (sum of bilinear weights) counts as a hole.
MIN_COVERAGE = 1e-3


class LatentCodec:
    """Per-frame VAE encoder / decoder with the latent normalisation.

    Args:
        vae: a diffusers ``AutoencoderKLWan`` (frozen here).
        chunk: frames per VAE call.
    """

    def __init__(self, vae, chunk: int = 8):
        self.vae = vae.eval().requires_grad_(False)
        cfg = vae.config
        self.mean = torch.tensor(cfg.latents_mean, dtype=torch.float32).view(1, -1, 1, 1, 1)
        self.std = torch.tensor(cfg.latents_std, dtype=torch.float32).view(1, -1, 1, 1, 1)
        self.scale = int(getattr(cfg, "scale_factor_spatial", None) or 8)
        self.channels = int(cfg.z_dim)
        self.chunk = int(chunk)

    def normalize(self, z: torch.Tensor) -> torch.Tensor:
        """VAE latents (B, C, T, h, w) to the model's normalised latents."""
        return (z - self.mean.to(z)) / self.std.to(z)

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`normalize`."""
        return z * self.std.to(z) + self.mean.to(z)

    @torch.no_grad()
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Encode each frame alone.

        Args:
            frames: (B, T, 3, H, W) in [-1, 1], H and W multiples of the VAE scale.

        Returns:
            (B, C, T, H / s, W / s) normalised latents (the posterior mean).
        """
        b, t = frames.shape[:2]
        dtype = next(self.vae.parameters()).dtype
        x = frames.flatten(0, 1).unsqueeze(2).to(dtype)  # B*T,3,1,H,W
        z = torch.cat([self.vae.encode(c).latent_dist.mode() for c in x.split(self.chunk)])
        z = z[:, :, 0].float().unflatten(0, (b, t)).transpose(1, 2)  # B,C,T,h,w
        return self.normalize(z)

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Decode each latent frame alone.

        Args:
            latents: (B, C, T, h, w) normalised latents.

        Returns:
            (B, T, 3, H, W) in [-1, 1].
        """
        b, _, t = latents.shape[:3]
        dtype = next(self.vae.parameters()).dtype
        z = self.denormalize(latents.float()).transpose(1, 2).flatten(0, 1).unsqueeze(2)
        x = torch.cat([self.vae.decode(c.to(dtype)).sample for c in z.split(self.chunk)])
        return x[:, :, 0].float().unflatten(0, (b, t)).clamp(-1, 1)


def flow_to_latent(flow: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Downscale pixel flows to latent resolution (area average, displacements rescaled).

    Args:
        flow: (K, H, W, 2) flow (dx, dy) in pixels of the frames.
        size: (h, w) of the latent grid.

    Returns:
        (K, 2, h, w) flow in latent pixels.
    """
    k, hh, ww, _ = flow.shape
    h, w = size
    f = F.interpolate(flow.permute(0, 3, 1, 2).float(), size=(h, w), mode="area")
    scale = torch.tensor([w / ww, h / hh], dtype=f.dtype, device=f.device).view(1, 2, 1, 1)
    return f * scale


def forward_splat(z: torch.Tensor, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear forward splatting (summation, then normalised by the splatted weight).

    Args:
        z: (K, C, h, w) source latents.
        flow: (K, 2, h, w) displacement of each source position, latent pixels.

    Returns:
        ``(warped, coverage)``: (K, C, h, w) latents at the destinations (0 in holes) and
        (K, 1, h, w) the sum of bilinear weights that landed on each destination.
    """
    k, c, h, w = z.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, device=z.device, dtype=torch.float32),
        torch.arange(w, device=z.device, dtype=torch.float32), indexing="ij",
    )
    tx = xs[None] + flow[:, 0].float()  # K,h,w
    ty = ys[None] + flow[:, 1].float()
    x0, y0 = tx.floor(), ty.floor()
    acc = torch.zeros(k, c + 1, h * w, device=z.device, dtype=torch.float32)
    src = torch.cat([z.float(), torch.ones(k, 1, h, w, device=z.device)], 1).flatten(2)
    for dx in (0, 1):
        for dy in (0, 1):
            cx, cy = x0 + dx, y0 + dy
            wgt = (1 - (tx - cx).abs()) * (1 - (ty - cy).abs())  # K,h,w
            ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h) & (wgt > 0)
            idx = (cy.clamp(0, h - 1) * w + cx.clamp(0, w - 1)).long().flatten(1)  # K,hw
            wv = (wgt * ok).flatten(1)[:, None]  # K,1,hw
            acc.scatter_add_(2, idx[:, None].expand(-1, c + 1, -1), src * wv)
    cov = acc[:, c:].unflatten(2, (h, w))
    warped = acc[:, :c].unflatten(2, (h, w)) / cov.clamp_min(MIN_COVERAGE)
    return torch.where(cov > MIN_COVERAGE, warped, torch.zeros_like(warped)), cov


def warped_prior(z0: torch.Tensor, z1: torch.Tensor, flow_0t: torch.Tensor,
                 flow_1t: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """Initial latents of the targets: both boundary latents warped to t and blended.

    Args:
        z0: (C, h, w) latent of the first boundary frame.
        z1: (C, h, w) latent of the second.
        flow_0t: (K, 2, h, w) latent-resolution flow from frame 0 to each target.
        flow_1t: (K, 2, h, w) from frame 1 to each target.
        tau: (K,) normalised target times in [0, 1].

    Returns:
        (K, C, h, w): ``(a0 z_{0->t} + a1 z_{1->t}) / (a0 + a1)`` with ``a0 = (1 - tau) c0``,
        ``a1 = tau c1`` (``c`` the splat coverage clipped to 1); the cross-fade
        ``(1 - tau) z0 + tau z1`` where both coverages are empty.
    """
    k = tau.shape[0]
    w0, c0 = forward_splat(z0[None].expand(k, -1, -1, -1), flow_0t)
    w1, c1 = forward_splat(z1[None].expand(k, -1, -1, -1), flow_1t)
    t = tau.float().view(k, 1, 1, 1).to(z0.device)
    a0 = (1 - t) * c0.clamp(max=1.0)
    a1 = t * c1.clamp(max=1.0)
    den = a0 + a1
    fade = (1 - t) * z0[None].float() + t * z1[None].float()
    mixed = (a0 * w0 + a1 * w1) / den.clamp_min(MIN_COVERAGE)
    return torch.where(den > MIN_COVERAGE, mixed, fade)


def mask_images(masks: torch.Tensor) -> torch.Tensor:
    """Event motion masks as 3-channel images for the VAE.

    Args:
        masks: (K, H, W) bool.

    Returns:
        (K, 3, H, W) float: +1 where moving, -1 elsewhere.
    """
    return (masks.float() * 2 - 1)[:, None].expand(-1, 3, -1, -1)


def inp_condition(z0: torch.Tensor, z1: torch.Tensor, mask_latents: torch.Tensor) -> torch.Tensor:
    """The 20 InP condition channels of the clip ``[I0, targets..., I1]``.

    Args:
        z0: (C, h, w) first boundary latent.
        z1: (C, h, w) second boundary latent.
        mask_latents: (K, C, h, w) normalised latents of the target times' motion masks.

    Returns:
        (4 + C, K + 2, h, w): known-frame mask (1 at the boundaries) then masked-video latents.
    """
    k, c, h, w = mask_latents.shape
    known = torch.zeros(MASK_CHANNELS, k + 2, h, w, dtype=z0.dtype, device=z0.device)
    known[:, 0] = 1
    known[:, -1] = 1
    video = torch.cat([z0[:, None], mask_latents.transpose(0, 1).to(z0), z1[:, None]], 1)
    return torch.cat([known, video], 0)
