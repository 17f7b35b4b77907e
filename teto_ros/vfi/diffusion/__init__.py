"""TETO-VFI: the diffusion backend of frame interpolation.

The paper's Sec. "Motion-aware video frame interpolation" and its appendix:
Wan2.1-Fun-V1.1-1.3B-InP in diffusers' ``WanTransformer3DModel`` (:mod:`.config`, key
conversion and strict loading in :mod:`.convert`), trajectory-guided attention supervision
(:mod:`.attention`), LoRA on the attention projections (:mod:`.lora`).

This package needs the optional packages of ``requirements-vfi.txt`` (diffusers, peft,
transformers, safetensors); importing it does not import them, so the weight-free backends
never depend on them. :func:`require` says clearly what is missing.
"""

from __future__ import annotations

import importlib.util

#: The optional packages this backend needs (pinned in requirements-vfi.txt).
REQUIRED = ("diffusers", "peft", "transformers", "safetensors")


def require() -> None:
    """Raise a clear error when an optional package of the diffusion backend is missing.

    Raises:
        ImportError: naming the missing packages and the requirements file.
    """
    missing = [m for m in REQUIRED if importlib.util.find_spec(m) is None]
    if missing:
        raise ImportError(
            f"the diffusion (TETO-VFI) backend needs {', '.join(missing)}: "
            "pip install -r requirements-vfi.txt"
        )
