"""One lazy loader for the optional numba kernels (decoders, stacks, splatting, flow colours).

A kernel module builds its compiled functions in a ``build()`` function (numba imported
there, so importing the module does not pay for numba) and exposes them through a
:class:`LazyKernels`: the first :meth:`~LazyKernels.load` builds (and optionally warms) them,
later calls return the same dict; a failure (numba missing, or failing on this platform) is
remembered as a one-line reason in :meth:`~LazyKernels.error` and the caller falls back to
its numpy path.

Compiled with ``cache=True``: the cache lives in ``__pycache__`` beside the kernel module, or,
when the package directory is not writable, in ``$NUMBA_CACHE_DIR`` (set by
:func:`ensure_cache_dir` to ``~/.cache/teto_ros/numba`` if the variable is unset).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

__all__ = ["LazyKernels", "ensure_cache_dir", "jit"]


def ensure_cache_dir() -> None:
    """Give numba a writable cache dir when the package directory is read-only."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = os.path.dirname(os.path.abspath(__file__))
    pyc = os.path.join(here, "__pycache__")
    if os.access(pyc if os.path.isdir(pyc) else here, os.W_OK):
        return
    fallback = os.path.join(os.path.expanduser("~"), ".cache", "teto_ros", "numba")
    try:
        os.makedirs(fallback, exist_ok=True)
        os.environ["NUMBA_CACHE_DIR"] = fallback
    except OSError:
        pass  # numba falls back to its own user-wide locator (or no cache)


def _sync_numba_cache_dir() -> None:
    """numba reads ``$NUMBA_CACHE_DIR`` once, on import: tell an already imported numba."""
    numba = sys.modules.get("numba")
    want = os.environ.get("NUMBA_CACHE_DIR")
    if numba is not None and want and numba.config.CACHE_DIR != want:
        numba.config.CACHE_DIR = want


def jit(fn: Callable) -> Callable:
    """``numba.njit(cache=True, nogil=True)``, without the cache where no locator works.

    Args:
        fn: the Python function to compile.

    Returns:
        The compiled dispatcher.
    """
    from numba import njit

    try:
        return njit(cache=True, nogil=True)(fn)
    except Exception:  # no usable cache locator: compile without cache
        return njit(cache=False, nogil=True)(fn)


class LazyKernels:
    """Kernels built on first use; the result, or why it failed, is kept.

    Args:
        build: returns the kernels (any object, usually a dict of compiled functions).
        warm: called once with the kernels after ``build`` (compile every specialisation the
            callers use), counted in :meth:`compile_seconds`.
    """

    def __init__(self, build: Callable[[], Any],
                 warm: Callable[[Any], None] | None = None) -> None:
        self._build = build
        self._warm = warm
        #: ``kernels`` (None until loaded), ``error`` (why not), ``compile_s`` (first load)
        self.state: dict[str, Any] = {"kernels": None, "error": None, "compile_s": None}

    def load(self) -> Any:
        """The kernels, or None when they cannot be built (see :meth:`error`)."""
        st = self.state
        if st["kernels"] is None and st["error"] is None:
            t0 = time.perf_counter()
            try:
                ensure_cache_dir()
                _sync_numba_cache_dir()
                kernels = self._build()
                if self._warm is not None:
                    self._warm(kernels)
            except Exception as exc:  # ImportError, or numba failing on this platform
                st["error"] = f"{type(exc).__name__}: {exc}"
                return None
            st["compile_s"] = time.perf_counter() - t0
            st["kernels"] = kernels
        return st["kernels"]

    def error(self) -> str | None:
        """Why the kernels are unavailable (None when they loaded or were not tried)."""
        return self.state["error"]

    def compile_seconds(self) -> float | None:
        """Seconds the first successful :meth:`load` took (import, compile or cache, warm-up)."""
        return self.state["compile_s"]
