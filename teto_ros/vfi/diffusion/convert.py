"""Key conversion between the original Wan / VideoX-Fun transformer and diffusers' layout.

The Wan2.1-Fun InP checkpoints keep the names of the original Wan code (``blocks.N.self_attn.q``,
``cross_attn.k_img``, ``norm3``, ``head.head``, ``img_emb.proj.1``, ...); diffusers has no
converter for the Fun-InP variant, so this module owns the renaming in both directions and the
strict load into :class:`diffusers.WanTransformer3DModel` with the explicit configuration of
:mod:`teto_ros.vfi.diffusion.config`. Nothing is auto-detected: a key that has no rule, a
missing key or a shape that differs from the configuration is an error naming it.

Note the swap of the two affine-free / affine norms: the original block's ``norm3`` is the
(affine) cross-attention norm, which diffusers calls ``norm2``; the original ``norm2`` (the FFN
norm) has no parameters.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Mapping

import torch

# (original, diffusers) name pieces; "{i}" is a block index. Whole-key prefix rules; the rest of
# the key (".weight", ".bias") is kept.
_BLOCK_RULES: tuple[tuple[str, str], ...] = (
    ("self_attn.q", "attn1.to_q"),
    ("self_attn.k", "attn1.to_k"),
    ("self_attn.v", "attn1.to_v"),
    ("self_attn.o", "attn1.to_out.0"),
    ("self_attn.norm_q", "attn1.norm_q"),
    ("self_attn.norm_k", "attn1.norm_k"),
    ("cross_attn.q", "attn2.to_q"),
    ("cross_attn.k", "attn2.to_k"),
    ("cross_attn.v", "attn2.to_v"),
    ("cross_attn.o", "attn2.to_out.0"),
    ("cross_attn.norm_q", "attn2.norm_q"),
    ("cross_attn.norm_k", "attn2.norm_k"),
    ("cross_attn.k_img", "attn2.add_k_proj"),
    ("cross_attn.v_img", "attn2.add_v_proj"),
    ("cross_attn.norm_k_img", "attn2.norm_added_k"),
    ("norm3", "norm2"),
    ("ffn.0", "ffn.net.0.proj"),
    ("ffn.2", "ffn.net.2"),
    ("modulation", "scale_shift_table"),
)
_TOP_RULES: tuple[tuple[str, str], ...] = (
    ("patch_embedding", "patch_embedding"),
    ("text_embedding.0", "condition_embedder.text_embedder.linear_1"),
    ("text_embedding.2", "condition_embedder.text_embedder.linear_2"),
    ("time_embedding.0", "condition_embedder.time_embedder.linear_1"),
    ("time_embedding.2", "condition_embedder.time_embedder.linear_2"),
    ("time_projection.1", "condition_embedder.time_proj"),
    ("head.head", "proj_out"),
    ("head.modulation", "scale_shift_table"),
    ("img_emb.proj.0", "condition_embedder.image_embedder.norm1"),
    ("img_emb.proj.1", "condition_embedder.image_embedder.ff.net.0.proj"),
    ("img_emb.proj.3", "condition_embedder.image_embedder.ff.net.2"),
    ("img_emb.proj.4", "condition_embedder.image_embedder.norm2"),
)
#: Prefixes some redistributions put in front of every key (ComfyUI, wrapped models).
_WRAPPER_PREFIXES = ("model.diffusion_model.", "diffusion_model.", "model.")
_BLOCK_KEY = re.compile(r"^blocks\.(\d+)\.(.+)$")
_SUFFIX = re.compile(r"^(.*?)((?:\.(?:weight|bias))?)$")


def _rename(key: str, top: Mapping[str, str], block: Mapping[str, str]) -> str | None:
    m = _BLOCK_KEY.match(key)
    if m:
        idx, rest = m.groups()
        stem, suffix = _SUFFIX.match(rest).groups()
        new = block.get(stem)
        return None if new is None else f"blocks.{idx}.{new}{suffix}"
    stem, suffix = _SUFFIX.match(key).groups()
    new = top.get(stem)
    return None if new is None else f"{new}{suffix}"


def _convert(state: Mapping[str, torch.Tensor], forward: bool) -> dict[str, torch.Tensor]:
    top = dict(_TOP_RULES) if forward else {d: o for o, d in _TOP_RULES}
    block = dict(_BLOCK_RULES) if forward else {d: o for o, d in _BLOCK_RULES}
    out: dict[str, torch.Tensor] = {}
    unknown = []
    for key, value in state.items():
        new = _rename(key, top, block)
        if new is None:
            unknown.append(key)
            continue
        if new in out:
            raise ValueError(f"key conversion: two keys map to {new!r} (second: {key!r})")
        out[new] = value
    if unknown:
        side = "original Wan / VideoX-Fun" if forward else "diffusers"
        raise ValueError(
            f"key conversion: {len(unknown)} key(s) have no {side} rule, e.g. "
            f"{', '.join(sorted(unknown)[:5])} (is this a Wan2.1-Fun InP transformer?)"
        )
    return out


def strip_wrapper_prefix(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Drop a prefix that every key carries (``model.diffusion_model.`` and similar).

    Args:
        state: a state dict.

    Returns:
        The same tensors under the unprefixed names (unchanged when no prefix is shared).
    """
    for prefix in _WRAPPER_PREFIXES:
        if state and all(k.startswith(prefix) for k in state):
            return {k[len(prefix):]: v for k, v in state.items()}
    return dict(state)


def original_to_diffusers(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename an original Wan / VideoX-Fun transformer state dict to diffusers' names.

    Args:
        state: tensors under the original names (a shared wrapper prefix is removed).

    Returns:
        The same tensors under ``WanTransformer3DModel`` names.

    Raises:
        ValueError: a key has no rule (named in the message).
    """
    return _convert(strip_wrapper_prefix(state), forward=True)


def diffusers_to_original(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename a ``WanTransformer3DModel`` state dict to the original Wan / VideoX-Fun names.

    Args:
        state: tensors under diffusers' names.

    Returns:
        The same tensors under the original names (the inverse of
        :func:`original_to_diffusers`).
    """
    return _convert(state, forward=False)


def transformer_files(path: str | Path) -> list[Path]:
    """The weight files of a transformer checkpoint: one file or the shards in a folder.

    A folder is searched for ``*.safetensors`` (the Fun release's
    ``diffusion_pytorch_model.safetensors`` or its shards), else ``*.pth`` / ``*.pt``; a
    ``transformer/`` sub-folder is looked into first.

    Args:
        path: a weight file or a folder.

    Returns:
        The files, sorted.

    Raises:
        FileNotFoundError: nothing to load there (the message names the path and what was
            looked for).
    """
    p = Path(path)
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise FileNotFoundError(f"TETO-VFI transformer weights not found: {p} does not exist")
    for folder in (p / "transformer", p):
        for pattern in ("*.safetensors", "*.pth", "*.pt"):
            files = sorted(folder.glob(pattern))
            if files:
                return files
    raise FileNotFoundError(
        f"TETO-VFI transformer weights not found in {p}: no *.safetensors / *.pth in it or in "
        f"{p / 'transformer'} (expected the Wan2.1-Fun-V1.1-1.3B-InP "
        "diffusion_pytorch_model.safetensors)"
    )


def read_state_dict(files: list[Path]) -> dict[str, torch.Tensor]:
    """Read and merge weight files (safetensors, or torch files with ``weights_only=True``).

    Args:
        files: from :func:`transformer_files`.

    Returns:
        All tensors by name.

    Raises:
        ValueError: a file is unreadable or two files hold the same key.
    """
    from safetensors.torch import load_file

    state: dict[str, torch.Tensor] = {}
    for f in files:
        try:
            if f.suffix == ".safetensors":
                part = load_file(str(f))
            else:
                part = torch.load(f, map_location="cpu", weights_only=True)
                if isinstance(part, dict) and isinstance(part.get("state_dict"), dict):
                    part = part["state_dict"]
        except Exception as exc:  # the loaders raise many types for a damaged file
            raise ValueError(f"{f}: not a readable weight file ({exc})") from None
        if not isinstance(part, dict):
            raise ValueError(f"{f}: holds {type(part).__name__}, not a state dict")
        dup = set(part) & set(state)
        if dup:
            raise ValueError(f"{f}: key {sorted(dup)[0]!r} is also in an earlier shard")
        state.update(part)
    return state


def check_state_dict(model: torch.nn.Module, state: Mapping[str, torch.Tensor]) -> None:
    """Strict key and shape check of a converted state dict against a model.

    Args:
        model: the target model.
        state: tensors under the model's names.

    Raises:
        ValueError: missing keys, unexpected keys or a shape mismatch, named.
    """
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(
            "transformer weights do not match the Wan2.1-Fun InP configuration: "
            f"{len(missing)} missing (e.g. {missing[:3]}), {len(unexpected)} unexpected "
            f"(e.g. {unexpected[:3]})"
        )
    for key, value in state.items():
        if tuple(value.shape) != tuple(own[key].shape):
            raise ValueError(
                f"transformer weights: {key} has shape {tuple(value.shape)}, the configuration "
                f"wants {tuple(own[key].shape)}"
            )


def load_transformer(
    path: str | Path, config: Mapping[str, Any] | None = None,
    dtype: torch.dtype = torch.float32,
):
    """Build ``WanTransformer3DModel`` from the explicit config and load original weights.

    Args:
        path: a Wan / VideoX-Fun transformer weight file or folder (see
            :func:`transformer_files`).
        config: keyword arguments of the model (default: Wan2.1-Fun-V1.1-1.3B-InP).
        dtype: parameter dtype after loading.

    Returns:
        The model in eval mode, weights loaded strictly.

    Raises:
        FileNotFoundError: no weights at ``path``.
        ValueError: the weights do not fit the configuration (named keys / shapes).
    """
    from diffusers import WanTransformer3DModel

    from teto_ros.vfi.diffusion.config import WAN_FUN_13B_INP, check_transformer_config

    cfg = dict(WAN_FUN_13B_INP if config is None else config)
    check_transformer_config(cfg)
    files = transformer_files(path)
    state = original_to_diffusers(read_state_dict(files))
    model = WanTransformer3DModel(**cfg)
    check_state_dict(model, state)
    model.load_state_dict(state, strict=True)
    cast_keeping_fp32(model, dtype)
    return model.eval()


def cast_keeping_fp32(model, dtype: torch.dtype) -> None:
    """Cast parameters to ``dtype`` except the modules diffusers keeps in float32.

    ``WanTransformer3DModel._keep_in_fp32_modules`` (RoPE, time embedder, modulation tables,
    norms) stay float32, as ``from_pretrained(torch_dtype=...)`` would keep them.

    Args:
        model: the transformer.
        dtype: the target dtype.
    """
    keep = set(getattr(model, "_keep_in_fp32_modules", None) or ())
    for name, p in list(model.named_parameters()) + list(model.named_buffers()):
        if p.is_floating_point() and not keep.intersection(name.split(".")):
            p.data = p.data.to(dtype)
