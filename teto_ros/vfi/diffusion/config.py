"""Explicit configurations of the TETO-VFI diffusion backbone and its fixed hyper-parameters.

The backbone is Wan2.1-Fun-V1.1-1.3B-InP in diffusers' ``WanTransformer3DModel``. Its
configuration is written out here instead of being read from the checkpoint folder or guessed
by diffusers' single-file loader (which, offline, picks a text-to-video configuration with 16
input channels for this checkpoint). The 36 input channels are, in this order: the noisy
latents (16), the known-frame mask (4) and the masked-video latents (16) of the Fun-InP layout.

The values of the paper's appendix (TETO-VFI) are named constants below.
"""

from __future__ import annotations

from typing import Any

#: Channels of the VAE latent space (Wan2.1 VAE).
LATENT_CHANNELS = 16
#: Channels of the known-frame mask in the Fun-InP input layout.
MASK_CHANNELS = 4
#: Input channels of the InP transformer: noise + mask + masked-video latents.
IN_CHANNELS = LATENT_CHANNELS + MASK_CHANNELS + LATENT_CHANNELS
#: Text tokens the cross-attention expects: diffusers' WanAttnProcessor splits the context
#: into image tokens and the last 512 text tokens, so text embeddings are padded to 512.
TEXT_LEN = 512

#: Trajectory-guided attention: layer and heads (0-based) of the appendix ("Layer 18",
#: "heads 5, 8 and 10").
ATTN_LAYER = 18
ATTN_HEADS = (5, 8, 10)
#: Weight of the attention loss next to the flow-matching loss (appendix: lambda = 0.01).
ATTN_LOSS_WEIGHT = 0.01
#: LoRA rank of the appendix.
LORA_RANK = 32
#: Learning rate, training resolution (H, W) and interpolation ratios of the appendix.
LEARNING_RATE = 1e-4
TRAIN_SIZE = (480, 832)
TRAIN_RATIOS = (1, 3, 6, 14)

#: Wan2.1-Fun-V1.1-1.3B-InP in diffusers' WanTransformer3DModel terms (dim 1536 = 12 heads x
#: 128, 30 layers, FFN 8960, umT5-XXL text features 4096, CLIP ViT-H/14 image features 1280).
WAN_FUN_13B_INP: dict[str, Any] = {
    "patch_size": (1, 2, 2),
    "num_attention_heads": 12,
    "attention_head_dim": 128,
    "in_channels": IN_CHANNELS,
    "out_channels": LATENT_CHANNELS,
    "text_dim": 4096,
    "freq_dim": 256,
    "ffn_dim": 8960,
    "num_layers": 30,
    "cross_attn_norm": True,
    "qk_norm": "rms_norm_across_heads",
    "eps": 1e-6,
    "image_dim": 1280,
    "added_kv_proj_dim": 1536,
    "rope_max_seq_len": 1024,
    "pos_embed_seq_len": None,
}


def tiny_transformer_config(
    num_layers: int = 19, heads: int = 12, head_dim: int = 12, text_dim: int = 16,
    image_dim: int = 8,
) -> dict[str, Any]:
    """A tiny random-weight configuration with the InP channel layout, for CPU tests.

    It keeps enough layers and heads for the layer-18 / heads 5, 8, 10 hook to exist.

    Args:
        num_layers: transformer blocks (>= 19 to reach layer 18).
        heads: attention heads (>= 11 to reach head 10).
        head_dim: channels per head (a multiple of 6 keeps the 3-axis RoPE split even).
        text_dim: text-feature width.
        image_dim: image-feature width.

    Returns:
        Keyword arguments of ``WanTransformer3DModel``.
    """
    cfg = dict(WAN_FUN_13B_INP)
    cfg.update(
        num_attention_heads=heads, attention_head_dim=head_dim, text_dim=text_dim,
        freq_dim=16, ffn_dim=32, num_layers=num_layers, image_dim=image_dim,
        added_kv_proj_dim=heads * head_dim,
    )
    return cfg


def check_transformer_config(cfg: dict[str, Any]) -> None:
    """Refuse a configuration that cannot carry the TETO-VFI input layout or attention hook.

    Args:
        cfg: keyword arguments of ``WanTransformer3DModel``.

    Raises:
        ValueError: naming the key that is wrong.
    """
    if cfg.get("in_channels") != IN_CHANNELS:
        raise ValueError(
            f"transformer config: in_channels must be {IN_CHANNELS} (noise {LATENT_CHANNELS}"
            f" + mask {MASK_CHANNELS} + masked video {LATENT_CHANNELS}), got "
            f"{cfg.get('in_channels')}"
        )
    if cfg.get("num_layers", 0) <= ATTN_LAYER:
        raise ValueError(
            f"transformer config: num_layers {cfg.get('num_layers')} has no layer {ATTN_LAYER}"
            " for the trajectory-guided attention"
        )
    if cfg.get("num_attention_heads", 0) <= max(ATTN_HEADS):
        raise ValueError(
            f"transformer config: num_attention_heads {cfg.get('num_attention_heads')} has no "
            f"head {max(ATTN_HEADS)} for the trajectory-guided attention"
        )
