"""The trained checkpoint shipped with the package (``backend: teto`` without ``checkpoint``).

``teto_ros/models/weights/teto_tiny_cpu.pt``: the student of ``config/train/tiny_cpu.yaml``
trained on this project's simulator corpus with the weight-free ``frames`` teacher (what it
is exactly, and how it scores, is in its header's ``extra["bundle"]`` and in
``docs/training.md``). Absent in a checkout that does not ship it: callers then get None.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["BUNDLED_CHECKPOINT", "bundled_checkpoint"]

BUNDLED_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "teto_tiny_cpu.pt"


def bundled_checkpoint() -> Path | None:
    """The bundled TETO checkpoint's path, or None when the package carries none.

    Returns:
        The path or None.
    """
    return BUNDLED_CHECKPOINT if BUNDLED_CHECKPOINT.is_file() else None
