"""LoRA (peft) on the attention projections of the TETO-VFI transformer.

The appendix fine-tunes the DiT with LoRA of rank 32 and keeps everything else frozen. The
adapters go on the query / key / value / output projections of the self-attention (``attn1``)
and the cross-attention (``attn2``) of every block, and nowhere else (not the image key/value
projections, FFNs, embeddings or the head).
"""

from __future__ import annotations

import torch

from teto_ros.vfi.diffusion.config import LORA_RANK

#: Module names that receive an adapter (peft matches the whole module name).
LORA_TARGETS = r"blocks\.\d+\.attn[12]\.(to_q|to_k|to_v|to_out\.0)"
ADAPTER_NAME = "teto_vfi"


def attach_lora(model, rank: int = LORA_RANK, alpha: float | None = None) -> list[str]:
    """Freeze ``model`` and add trainable LoRA adapters on its attention projections.

    Args:
        model: a ``WanTransformer3DModel``.
        rank: LoRA rank (appendix: 32).
        alpha: LoRA alpha (default: equal to the rank, a scale of 1).

    Returns:
        The names of the modules that received an adapter.
    """
    from peft import LoraConfig

    model.requires_grad_(False)
    config = LoraConfig(
        r=rank, lora_alpha=rank if alpha is None else alpha, lora_dropout=0.0,
        init_lora_weights=True, target_modules=LORA_TARGETS,
    )
    model.add_adapter(config, adapter_name=ADAPTER_NAME)
    return lora_modules(model)


def lora_modules(model) -> list[str]:
    """Names of the modules of ``model`` that carry a LoRA adapter.

    Args:
        model: a model after :func:`attach_lora`.

    Returns:
        Sorted module names.
    """
    return sorted(
        name for name, mod in model.named_modules()
        if hasattr(mod, "lora_A") and ADAPTER_NAME in getattr(mod, "lora_A", {})
    )


def lora_state_dict(model) -> dict[str, torch.Tensor]:
    """The trainable adapter tensors of ``model`` (detached CPU copies), by parameter name.

    Args:
        model: a model after :func:`attach_lora`.

    Returns:
        ``{name: tensor}`` of every ``lora_`` parameter.
    """
    return {
        n: p.detach().cpu().clone() for n, p in model.named_parameters() if ".lora_" in n
    }


def load_lora_state_dict(model, state: dict[str, torch.Tensor], where: str = "checkpoint") -> None:
    """Load adapter tensors into ``model`` with a strict key and shape check.

    Args:
        model: a model after :func:`attach_lora` with the same rank.
        state: from :func:`lora_state_dict`.
        where: the file name for error messages.

    Raises:
        ValueError: missing / unexpected adapter tensors or a shape mismatch.
    """
    own = {n: p for n, p in model.named_parameters() if ".lora_" in n}
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(
            f"{where}: LoRA tensors do not match the model: {len(missing)} missing "
            f"(e.g. {missing[:2]}), {len(unexpected)} unexpected (e.g. {unexpected[:2]})"
        )
    with torch.no_grad():
        for name, p in own.items():
            if tuple(state[name].shape) != tuple(p.shape):
                raise ValueError(
                    f"{where}: {name} has shape {tuple(state[name].shape)}, the model has "
                    f"{tuple(p.shape)} (another LoRA rank?)"
                )
            p.copy_(state[name])
