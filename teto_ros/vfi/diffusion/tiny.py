"""A tiny random TETO-VFI model folder, for CPU tests and the CPU benchmark.

Same layout and code paths as the real Wan2.1-Fun-V1.1-1.3B-InP folder
(:mod:`.pipeline`): the transformer is written under the original Wan / VideoX-Fun key names
and converted on load, the VAE, umT5 text encoder, tokenizer and CLIP image encoder are
built from small configurations here (no download). Random weights: the results mean nothing,
only shapes, code paths and timings of the tiny configuration.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from teto_ros.vfi.diffusion.config import LATENT_CHANNELS, tiny_transformer_config

#: Width of the tiny text features (the umT5 d_model) and image features (CLIP hidden size).
TINY_TEXT_DIM = 16
TINY_IMAGE_DIM = 8


def tiny_config() -> dict:
    """The tiny transformer configuration matching :func:`build_tiny_model_dir`'s encoders."""
    return tiny_transformer_config(text_dim=TINY_TEXT_DIM, image_dim=TINY_IMAGE_DIM)


def build_tiny_model_dir(root: str | Path, seed: int = 0) -> Path:
    """Write a tiny random model folder.

    Args:
        root: the folder to create.
        seed: random seed of the weights.

    Returns:
        The folder.
    """
    from diffusers import AutoencoderKLWan, WanTransformer3DModel
    from safetensors.torch import save_file
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        CLIPVisionConfig,
        CLIPVisionModel,
        PreTrainedTokenizerFast,
        UMT5Config,
        UMT5EncoderModel,
    )

    from teto_ros.vfi.diffusion.convert import diffusers_to_original

    root = Path(root)
    torch.manual_seed(seed)
    tr = WanTransformer3DModel(**tiny_config())
    (root / "transformer").mkdir(parents=True, exist_ok=True)
    sd = diffusers_to_original(tr.state_dict())
    save_file({k: v.contiguous() for k, v in sd.items()},
              str(root / "transformer" / "diffusion_pytorch_model.safetensors"))
    vae = AutoencoderKLWan(base_dim=8, z_dim=LATENT_CHANNELS, dim_mult=[1, 1, 1, 1],
                           num_res_blocks=1, temperal_downsample=[False, True, True])
    vae.save_pretrained(root / "vae")
    words = ["<pad>", "</s>", "<unk>", "a", "video", "of", "motion"]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>",
                            unk_token="<unk>").save_pretrained(root / "tokenizer")
    te = UMT5EncoderModel(UMT5Config(vocab_size=len(words), d_model=TINY_TEXT_DIM, d_kv=4,
                                     d_ff=32, num_layers=1, num_heads=2,
                                     relative_attention_num_buckets=8))
    te.save_pretrained(root / "text_encoder")
    clip = CLIPVisionModel(CLIPVisionConfig(hidden_size=TINY_IMAGE_DIM, intermediate_size=16,
                                            num_hidden_layers=2, num_attention_heads=2,
                                            image_size=28, patch_size=14))
    clip.save_pretrained(root / "image_encoder")
    (root / "tiny.json").write_text(json.dumps({"transformer_config": tiny_config()}))
    return root
