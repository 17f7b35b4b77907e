"""TETO-VFI model bundle, conditioning and sampler (shared by inference and training).

A local model folder holds (nothing is downloaded)::

    MODEL_DIR/
      transformer/ or the folder itself: the Wan2.1-Fun-V1.1-1.3B-InP transformer weights under
          the original Wan / VideoX-Fun names (diffusion_pytorch_model*.safetensors), converted
          on load (:mod:`.convert`) into the explicit configuration (:mod:`.config`)
      vae/            diffusers AutoencoderKLWan (config.json + weights), the Wan2.1 VAE
      text_encoder/   transformers UMT5EncoderModel;  tokenizer/  its tokenizer
      image_encoder/  transformers CLIPVisionModel (ViT-H/14 for the real model)

The VAE, text and image encoders are read in the diffusers / transformers layouts (as in the
Wan2.1 "-Diffusers" releases, which carry the same encoders); the original ``Wan2.1_VAE.pth`` /
``models_t5_*.pth`` / ``models_clip_*.pth`` files of the Fun release are not converted here.

One clip is ``[I0, targets..., I1]`` (T = K + 2 latent frames). Flow matching follows
diffusers' Wan convention: ``x_s = (1 - s) z + s eps``, the model predicts ``eps - z``, the
timestep is ``1000 s``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from teto_ros.vfi.diffusion.config import TEXT_LEN
from teto_ros.vfi.diffusion.latents import (
    LatentCodec,
    flow_to_latent,
    inp_condition,
    mask_images,
    warped_prior,
)

#: CLIP image normalisation (OpenAI CLIP / open-clip ViT-H).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
#: Fraction of the area-downscaled motion mask above which a model pixel counts as moving.
MASK_DOWNSCALE_THRESHOLD = 0.25
#: Flow shift of the sampler's sigma schedule (Wan's value for 480p).
FLOW_SHIFT = 3.0

_SUBFOLDERS = ("vae", "text_encoder", "tokenizer", "image_encoder")


@dataclass
class VfiModel:
    """The loaded TETO-VFI components.

    Attributes:
        transformer: ``WanTransformer3DModel`` (36 input channels).
        codec: per-frame VAE coder owning the latent normalisation.
        text_embeds: (1, 512, text_dim) prompt embedding, zero-padded to 512 tokens.
        image_encoder: CLIP vision model (frozen).
        device: where everything runs.
        dtype: transformer / encoder dtype.
    """

    transformer: Any
    codec: LatentCodec
    text_embeds: torch.Tensor
    image_encoder: Any
    device: torch.device
    dtype: torch.dtype

    @property
    def stride(self) -> int:
        """Pixels per token: VAE spatial factor x transformer patch size."""
        return self.codec.scale * int(self.transformer.config.patch_size[1])


def check_model_dir(model_dir: str | Path) -> Path:
    """Refuse a model folder that lacks a component, naming what is missing.

    Args:
        model_dir: the local folder.

    Returns:
        The folder as a Path.

    Raises:
        FileNotFoundError: the folder or a component is missing (all named in one message).
    """
    from teto_ros.vfi.diffusion.convert import transformer_files

    p = Path(model_dir)
    if not p.is_dir():
        raise FileNotFoundError(
            f"TETO-VFI needs local weights: model folder {p} does not exist (see "
            "docs/vfi_diffusion.md for its layout; nothing is downloaded)"
        )
    missing = [f"{s}/" for s in _SUBFOLDERS if not (p / s).is_dir()]
    try:
        transformer_files(p)
    except FileNotFoundError:
        missing.insert(0, "transformer weights (transformer/*.safetensors)")
    if missing:
        raise FileNotFoundError(f"TETO-VFI model folder {p} lacks: {', '.join(missing)}")
    return p


@torch.no_grad()
def encode_prompt(text_encoder, tokenizer, prompt: str, device) -> torch.Tensor:
    """umT5 prompt embedding, cut at the prompt's length and zero-padded to 512 tokens.

    Args:
        text_encoder: a transformers UMT5EncoderModel.
        tokenizer: its tokenizer.
        prompt: the text.
        device: target device.

    Returns:
        (1, 512, d) float tensor.
    """
    tok = tokenizer([prompt], padding="max_length", max_length=TEXT_LEN, truncation=True,
                    add_special_tokens=True, return_attention_mask=True, return_tensors="pt")
    ids, mask = tok.input_ids.to(device), tok.attention_mask.to(device)
    hidden = text_encoder(ids, attention_mask=mask).last_hidden_state.float()
    n = int(mask.sum())
    out = torch.zeros(1, TEXT_LEN, hidden.shape[-1], device=device)
    out[:, :n] = hidden[:, :n]
    return out


@torch.no_grad()
def clip_features(image_encoder, frame: torch.Tensor) -> torch.Tensor:
    """CLIP image tokens of one frame (penultimate layer, as Wan's I2V conditioning).

    Args:
        image_encoder: a transformers CLIPVisionModel.
        frame: (3, H, W) in [-1, 1].

    Returns:
        (1, tokens, width) features.
    """
    size = int(image_encoder.config.image_size)
    x = F.interpolate(frame[None].float(), size=(size, size), mode="bicubic",
                      align_corners=False).clamp(-1, 1)
    mean = torch.tensor(CLIP_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(CLIP_STD, device=x.device).view(1, 3, 1, 1)
    x = ((x + 1) / 2 - mean) / std
    dtype = next(image_encoder.parameters()).dtype
    out = image_encoder(pixel_values=x.to(dtype), output_hidden_states=True)
    return out.hidden_states[-2].float()


def load_vfi_model(model_dir: str | Path, device: str | torch.device = "cpu",
                   dtype: torch.dtype = torch.float32, prompt: str = "",
                   transformer_config: dict | None = None) -> VfiModel:
    """Load every component from a local folder (frozen; no network access).

    Args:
        model_dir: the folder (layout in the module docstring).
        device: target device.
        dtype: parameter dtype of the transformer and encoders (the VAE runs in float32).
        prompt: the text prompt (encoded once; the appendix trains with a fixed one).
        transformer_config: ``WanTransformer3DModel`` arguments (default:
            Wan2.1-Fun-V1.1-1.3B-InP; tests pass a tiny one).

    Returns:
        The :class:`VfiModel`.

    Raises:
        FileNotFoundError: no weights (named).
        ValueError: weights that do not fit the configuration (named).
    """
    from diffusers import AutoencoderKLWan
    from transformers import AutoTokenizer, CLIPVisionModel, UMT5EncoderModel

    from teto_ros.vfi.diffusion.convert import load_transformer

    p = check_model_dir(model_dir)
    dev = torch.device(device)
    transformer = load_transformer(p, transformer_config, dtype=dtype).to(dev)
    transformer.requires_grad_(False)
    vae = AutoencoderKLWan.from_pretrained(p / "vae", local_files_only=True).to(dev)
    text_encoder = UMT5EncoderModel.from_pretrained(p / "text_encoder", local_files_only=True)
    tokenizer = AutoTokenizer.from_pretrained(p / "tokenizer", local_files_only=True)
    text_embeds = encode_prompt(text_encoder.to(dev).eval(), tokenizer, prompt, dev)
    del text_encoder  # only the fixed prompt's embedding is needed
    image_encoder = CLIPVisionModel.from_pretrained(p / "image_encoder", local_files_only=True)
    image_encoder = image_encoder.to(dev, dtype).eval().requires_grad_(False)
    return VfiModel(transformer, LatentCodec(vae), text_embeds.to(dtype), image_encoder, dev,
                    dtype)


def frames_to_tensor(frames: np.ndarray, size: tuple[int, int], device) -> torch.Tensor:
    """uint8 frames to model input.

    Args:
        frames: (N, H, W, 3) or (N, H, W) uint8.
        size: (H', W') model size (multiples of the stride).
        device: target device.

    Returns:
        (N, 3, H', W') in [-1, 1].
    """
    a = torch.from_numpy(np.ascontiguousarray(frames)).to(device)
    if a.ndim == 3:
        a = a[..., None].expand(-1, -1, -1, 3)
    x = a.permute(0, 3, 1, 2).float() / 127.5 - 1
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False,
                          antialias=True)
    return x


def resize_flows(flow: np.ndarray, size: tuple[int, int], device) -> torch.Tensor:
    """(K, H, W, 2) pixel flows to (K, H', W', 2) at the model size (vectors rescaled)."""
    f = torch.from_numpy(np.ascontiguousarray(flow, dtype=np.float32)).to(device)
    k, h, w, _ = f.shape
    if (h, w) == tuple(size):
        return f
    g = F.interpolate(f.permute(0, 3, 1, 2), size=size, mode="bilinear", align_corners=False)
    g = g * torch.tensor([size[1] / w, size[0] / h], device=device).view(1, 2, 1, 1)
    return g.permute(0, 2, 3, 1)


def resize_masks(masks: np.ndarray, size: tuple[int, int], device) -> torch.Tensor:
    """(K, H, W) bool masks to the model size (area fraction above a threshold)."""
    m = torch.from_numpy(np.ascontiguousarray(masks)).to(device).float()[:, None]
    if tuple(m.shape[-2:]) != tuple(size):
        m = F.interpolate(m, size=size, mode="area") > MASK_DOWNSCALE_THRESHOLD
    return m[:, 0].bool()


@dataclass
class ClipInputs:
    """What the transformer needs for one clip ``[I0, targets..., I1]``.

    Attributes:
        prior: (1, C, T, h, w) initial latents (boundary latents at the ends, warped prior).
        cond: (1, 20, T, h, w) InP condition channels.
        image_embeds: (1, tokens, width) CLIP features of I0.
        known: (1, C, 2, h, w) the boundary latents (frames 0 and T - 1).
    """

    prior: torch.Tensor
    cond: torch.Tensor
    image_embeds: torch.Tensor
    known: torch.Tensor


def prepare_clip(vm: VfiModel, frame0: torch.Tensor, frame1: torch.Tensor, tau: torch.Tensor,
                 flow_0t: torch.Tensor, flow_1t: torch.Tensor,
                 masks: torch.Tensor) -> ClipInputs:
    """Encode the boundaries and masks, warp the prior, assemble the InP condition.

    Args:
        vm: the model.
        frame0: (3, H, W) in [-1, 1] at the model size.
        frame1: likewise.
        tau: (K,) normalised target times.
        flow_0t: (K, H, W, 2) pixel flow from frame 0 to each target, model size.
        flow_1t: (K, H, W, 2) from frame 1.
        masks: (K, H, W) bool event motion masks at the targets, model size.

    Returns:
        The :class:`ClipInputs`.
    """
    z01 = vm.codec.encode(torch.stack([frame0, frame1])[None])[0]  # C,2,h,w
    z0, z1 = z01[:, 0], z01[:, 1]
    h, w = z0.shape[-2:]
    zm = vm.codec.encode(mask_images(masks)[None])[0].transpose(0, 1)  # K,C,h,w
    prior_t = warped_prior(z0, z1, flow_to_latent(flow_0t, (h, w)),
                           flow_to_latent(flow_1t, (h, w)), tau)  # K,C,h,w
    prior = torch.cat([z0[:, None], prior_t.transpose(0, 1), z1[:, None]], 1)[None]
    cond = inp_condition(z0, z1, zm)[None]
    img = clip_features(vm.image_encoder, frame0)
    return ClipInputs(prior, cond, img, z01[None])


def predict_velocity(vm: VfiModel, x: torch.Tensor, cond: torch.Tensor, sigma: torch.Tensor,
                     image_embeds: torch.Tensor) -> torch.Tensor:
    """One transformer call: velocity ``eps - z`` at noise level ``sigma``.

    Args:
        vm: the model.
        x: (B, C, T, h, w) noisy latents.
        cond: (B, 20, T, h, w).
        sigma: (B,) noise levels in [0, 1].
        image_embeds: (B, tokens, width).

    Returns:
        (B, C, T, h, w) float velocity.
    """
    inp = torch.cat([x, cond], 1).to(vm.dtype)
    b = x.shape[0]
    out = vm.transformer(
        hidden_states=inp, timestep=(sigma * 1000).to(vm.dtype),
        encoder_hidden_states=vm.text_embeds.expand(b, -1, -1),
        encoder_hidden_states_image=image_embeds.to(vm.dtype), return_dict=False,
    )[0]
    return out.float()


def sigma_schedule(steps: int, strength: float, shift: float = FLOW_SHIFT) -> torch.Tensor:
    """Decreasing noise levels from ``strength`` to 0 with Wan's flow shift.

    Args:
        steps: denoising steps.
        strength: starting noise level in (0, 1] (1: from pure noise; smaller keeps more of
            the warped prior).
        shift: the flow shift.

    Returns:
        (steps + 1,) sigmas, the last 0.
    """
    s = torch.linspace(float(strength), 0.0, int(steps) + 1, dtype=torch.float64)
    return (shift * s / (1 + (shift - 1) * s)).float()


@torch.no_grad()
def sample(vm: VfiModel, clip: ClipInputs, steps: int, strength: float,
           generator: torch.Generator | None = None) -> torch.Tensor:
    """Euler flow-matching sampling from the noised warped prior.

    The boundary frames are reset to their known latents (noised to the current level)
    after every step.

    Args:
        vm: the model.
        clip: from :func:`prepare_clip`.
        steps: denoising steps.
        strength: starting noise level (see :func:`sigma_schedule`).
        generator: noise generator (CPU).

    Returns:
        (1, C, T, h, w) denoised latents.
    """
    sig = sigma_schedule(steps, strength)
    noise = torch.randn(clip.prior.shape, generator=generator).to(vm.device)
    x = (1 - sig[0]) * clip.prior + sig[0] * noise

    def _pin(x, s):
        x[:, :, [0, -1]] = (1 - s) * clip.known + s * noise[:, :, [0, -1]]
        return x

    x = _pin(x, sig[0])
    for i in range(int(steps)):
        v = predict_velocity(vm, x, clip.cond, sig[i].view(1).to(vm.device), clip.image_embeds)
        x = _pin(x + (sig[i + 1] - sig[i]) * v, sig[i + 1])
    return x
