"""Reading torch files with ``weights_only=True``: the one way this package loads weights.

Used by the TETO / AllTracker checkpoints (:mod:`teto_ros.models.checkpoint`), the training
state (:mod:`teto_ros.train.trainer`) and the metric networks (:mod:`teto_ros.eval.vfi`),
each wrapping :class:`WeightsFileError` in its own error type.
"""

from __future__ import annotations

import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

__all__ = ["WeightsFileError", "load_weights_only", "refusal"]


class WeightsFileError(ValueError):
    """A file that is not a readable weights-only torch file (the message is one line)."""


# what torch's weights-only unpickler names when it refuses an object
_GLOBAL_RE = re.compile(r"unsupported (?:GLOBAL|global:?)\s*(?:GLOBAL\s*)?([\w.]+)", re.I)


def refusal(exc: Exception) -> str:
    """One line saying why a weights-only load failed.

    torch's message runs to several lines and suggests ``weights_only=False`` ("will likely
    succeed"), which would run whatever code the file carries: never repeated here.

    Args:
        exc: what ``torch.load`` raised.

    Returns:
        The reason, without a trailing full stop.
    """
    text = str(exc)
    if isinstance(exc, pickle.UnpicklingError) or "Weights only load failed" in text:
        m = _GLOBAL_RE.search(text)
        what = f"the Python object {m.group(1)}" if m else "a Python object"
        return (f"refused: the file holds {what}, not only tensors and plain containers; "
                "a weights-only load never runs such code (use a checkpoint written by "
                "teto_ros or torch.save of a state dict)")
    first = text.strip().splitlines()[0] if text.strip() else ""
    first = first.split(". ")[0]
    return f"not a readable torch file ({type(exc).__name__}: {first})"


def load_weights_only(path: str | os.PathLike, map_location: Any = "cpu",
                      mmap: bool = False) -> Any:
    """``torch.load(path, map_location, weights_only=True)`` with one-line errors.

    Args:
        path: the file.
        map_location: torch's ``map_location``.
        mmap: map the tensors' storage instead of reading it (cheap when only the small
            objects beside the tensors are wanted, e.g. a checkpoint's header); a file in
            torch's legacy (non-zip) format is read whole.

    Returns:
        What the file holds (tensors and plain containers only).

    Raises:
        FileNotFoundError: no such file (the message names it).
        WeightsFileError: ``"<path>: <why>"`` (see :func:`refusal`).
    """
    import torch

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p} not found")
    try:
        return torch.load(p, map_location=map_location, weights_only=True,
                          mmap=mmap and zipfile.is_zipfile(p))
    except Exception as exc:  # unpickling errors, truncated files, non-tensor objects
        raise WeightsFileError(f"{p}: {refusal(exc)}") from None
