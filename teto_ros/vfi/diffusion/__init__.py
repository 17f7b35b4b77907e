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
import re

#: The optional packages this backend needs (pinned in requirements-vfi.txt).
REQUIRED = ("diffusers", "peft", "transformers", "safetensors")
#: The oldest diffusers release with what the backend uses (``WanTransformer3DModel`` with
#: the I2V image projections, ``AttentionModuleMixin`` processors); the tests run against
#: the release pinned in requirements-vfi.txt.
MIN_DIFFUSERS = (0, 35)


def _release(version: str) -> tuple[int, ...]:
    """The leading numeric release of a version string (``"0.42.1.dev0"`` -> (0, 42, 1))."""
    m = re.match(r"\d+(?:\.\d+)*", version.strip())
    return tuple(int(v) for v in m.group(0).split(".")) if m else ()


def require() -> None:
    """Raise a clear error when an optional package of the diffusion backend is missing, or
    diffusers is older than ``MIN_DIFFUSERS``.

    Raises:
        ImportError: naming the missing packages (or the old diffusers version) and the
            requirements file.
    """
    missing = [m for m in REQUIRED if importlib.util.find_spec(m) is None]
    if missing:
        raise ImportError(
            f"the diffusion (TETO-VFI) backend needs {', '.join(missing)}: "
            "pip install -r requirements-vfi.txt"
        )
    from importlib.metadata import version

    have = version("diffusers")
    if _release(have) < MIN_DIFFUSERS:
        need = ".".join(str(v) for v in MIN_DIFFUSERS)
        raise ImportError(
            f"the diffusion (TETO-VFI) backend needs diffusers >= {need}, found {have}: "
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
