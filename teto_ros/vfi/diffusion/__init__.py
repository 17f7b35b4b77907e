"""TETO-VFI: the diffusion backend of frame interpolation.

The paper's Sec. "Motion-aware video frame interpolation" and its appendix:
Wan2.1-Fun-V1.1-1.3B-InP in diffusers' ``WanTransformer3DModel`` (:mod:`.config`, key
conversion and strict loading in :mod:`.convert`), trajectory-guided attention supervision
(:mod:`.attention`), LoRA on the attention projections (:mod:`.lora`).

Importing this package registers the ``diffusion`` interpolator
(``make_interpolator("diffusion", model_dir=...)``, :mod:`.interpolator`). It needs the
optional packages of ``requirements-vfi.txt`` (diffusers, peft,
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


def _make_interpolator(**options):
    """Build the ``diffusion`` backend (imports the heavy modules only when asked for)."""
    from teto_ros.vfi.diffusion.interpolator import DiffusionInterpolator

    return DiffusionInterpolator(**options)


def _register() -> None:
    from teto_ros.vfi.base import register_interpolator

    register_interpolator("diffusion", _make_interpolator)


_register()
