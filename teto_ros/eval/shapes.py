"""Shape checks shared by the metrics: a reference array of (x, y) pairs and its prediction."""

from __future__ import annotations

import numpy as np

__all__ = ["xy_pair"]


def xy_pair(a, b, a_name: str, b_name: str, dims: tuple[str, ...], where: str,
            error: type[Exception]) -> tuple[np.ndarray, np.ndarray]:
    """``a`` and ``b`` as float64 arrays of shape ``(*dims, 2)``, ``b`` shaped as ``a``.

    Args:
        a: the array whose shape is checked (flow (H, W, 2), tracks (N, T, 2), ...).
        b: the array that must have the shape of ``a``.
        a_name: ``a`` as the error message names it.
        b_name: ``b`` as the error message names it.
        dims: the names of the leading dimensions, e.g. ``("H", "W")``.
        where: the function named first in the error message.
        error: the exception type raised.

    Returns:
        ``(a, b)`` as float64 arrays.

    Raises:
        error: ``a`` has the wrong rank or last dimension, or ``b`` another shape.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != len(dims) + 1 or a.shape[-1] != 2:
        raise error(f"{where}: {a_name} must be ({', '.join(dims)}, 2), got {a.shape}")
    if b.shape != a.shape:
        raise error(f"{where}: {b_name} shape {b.shape} != {a_name} {a.shape}")
    return a, b
