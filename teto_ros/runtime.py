"""Process-level settings for the live path (ROS-free): memory reuse and OpenCV threads.

``keep_freed_memory()``: by default glibc's malloc gives freed memory back to the kernel
(heap trimming above ``M_TRIM_THRESHOLD``; big blocks as their own ``mmap``), so each new
multi-MB buffer of an output (a 640x480 flow is 2.4 MB; images, CDR messages and the
estimator's intermediates are similar) is faulted in page by page again, at every output.
On these VMs a page fault is expensive (the CPU cost per message with and without the
setting is in docs/benchmarks.md, design measurements). Keeping it costs resident memory up to the
peak the process reached, which a real-time process wants anyway (no allocation stalls later).

The settings are glibc's ``mallopt`` parameters, applied to this process and exported as
``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` so that child processes (the
estimator process of :mod:`teto_ros.motion.remote`) start with them. Values the user
exported already are kept. Elsewhere than glibc it does nothing and says so.

``CV_THREADS_ENV``: the estimator process applies ``cv2.setNumThreads`` from this variable
(the node's ``cv_threads`` parameter sets it for its children).

``redeliver_swallowed_interrupts()``: the stop-signal handlers of the ``teto`` commands
(:class:`teto_ros.cli.StopRequest`) and of the nodes (:mod:`teto_ros.nodes.runner`) unwind by
raising ``KeyboardInterrupt`` wherever the main thread is. Where Python cannot propagate an
exception (a ctypes callback such as numba's compiler, a ``__del__``, a weakref callback) it
prints a traceback and carries on, so the stop was lost. The hook silences that report and
delivers the same signal to the main thread again; the handlers raise once more
(:func:`take_redelivery`) at the next point where the exception can travel.

``stop_with_parent()``: on Linux, ask the kernel to send this process SIGTERM when its parent
ends (``prctl(PR_SET_PDEATHSIG)``). ``ros2 launch`` answers its own SIGTERM by cancelling its
event loop without stopping the processes it started ("using SIGTERM can result in orphaned
processes", launch's ``LaunchService``): the nodes would keep running, publishing and holding
their estimator processes. With the request, they get SIGTERM once launch is gone and stop
cleanly like on any other stop signal. Environment ``TETO_STOP_WITH_PARENT=0`` turns it off
(a node meant to outlive the shell that started it, e.g. under ``nohup``).
"""

from __future__ import annotations

import _thread
import ctypes
import os
import signal
import sys
import threading

__all__ = ["CV_THREADS_ENV", "KEEP_MMAP_THRESHOLD", "KEEP_TRIM_THRESHOLD", "STOP_WITH_PARENT_ENV",
           "apply_cv_threads_env", "keep_freed_memory", "redeliver_swallowed_interrupts",
           "stop_with_parent", "take_redelivery"]

# glibc <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc's largest allowed value on 64-bit: blocks below it come from the heap
KEEP_MMAP_THRESHOLD = 32 << 20
KEEP_TRIM_THRESHOLD = 512 << 20  # the heap is trimmed only when this much is free at its top
CV_THREADS_ENV = "TETO_CV_THREADS"
STOP_WITH_PARENT_ENV = "TETO_STOP_WITH_PARENT"
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _libc():
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt  # noqa: B018 - glibc only
    except (OSError, AttributeError):
        return None
    return libc


def keep_freed_memory() -> tuple[bool, str]:
    """Make malloc keep freed memory for reuse in this process and its future children.

    Returns (applied, a one-line description for the log)."""
    libc = _libc()
    if libc is None:
        return False, "keep_freed_memory: not glibc, malloc left as it is"
    wanted = {}
    for var, opt, default in (("MALLOC_MMAP_THRESHOLD_", _M_MMAP_THRESHOLD, KEEP_MMAP_THRESHOLD),
                              ("MALLOC_TRIM_THRESHOLD_", _M_TRIM_THRESHOLD, KEEP_TRIM_THRESHOLD)):
        raw = os.environ.get(var)
        try:
            value = int(raw) if raw is not None else default
        except ValueError:
            return False, (f"keep_freed_memory: {var}={raw!r} is not an integer, "
                           "malloc left as it is")
        if libc.mallopt(ctypes.c_int(opt), ctypes.c_int(value)) != 1:
            return False, (f"keep_freed_memory: glibc refused {var[:-1]}={value}, "
                           "malloc left as it is")
        os.environ[var] = str(value)
        wanted[var[7:-1].lower()] = value
    return True, ("keep_freed_memory: malloc keeps freed memory (" +
                  ", ".join(f"{k} {v >> 20} MB" for k, v in wanted.items()) + ")")


def apply_cv_threads_env() -> int | None:
    """``cv2.setNumThreads`` from ``$TETO_CV_THREADS`` when set (an integer >= 0); returns it."""
    raw = os.environ.get(CV_THREADS_ENV)
    if raw is None or raw == "":
        return None
    n = int(raw)
    if n < 0:
        raise ValueError(f"{CV_THREADS_ENV} must be an integer >= 0, got {raw!r}")
    import cv2

    cv2.setNumThreads(n)
    return n


_REDELIVERY = {"pending": False}


def redeliver_swallowed_interrupts() -> None:
    """Install the ``sys.unraisablehook`` that re-delivers swallowed stop interrupts.

    A ``KeyboardInterrupt`` that Python could not propagate (module docstring) is not
    printed; its signal (the exception's ``signum``, else SIGINT) is delivered to the main
    thread again, a moment later and from another thread, with ``_thread.interrupt_main``,
    which calls the Python-level handler of that signal: the handler must stay installed
    (not ``SIG_IGN``) while a stop unwinds. Other unraisable exceptions go to the hook that
    was there before. Installing twice does nothing.
    """
    prev = sys.unraisablehook
    if getattr(prev, "teto_redeliver", False):
        return

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, KeyboardInterrupt):
            _REDELIVERY["pending"] = True
            signum = int(getattr(exc, "signum", None) or signal.SIGINT)
            # from another thread, a moment later: delivered from here, the handler would run
            # (and raise) inside this hook, where the exception would be swallowed again
            threading.Timer(0.005, _thread.interrupt_main, (signum,)).start()
            return
        prev(unraisable)

    hook.teto_redeliver = True
    sys.unraisablehook = hook


def take_redelivery() -> bool:
    """Whether the signal being handled re-delivers a swallowed interrupt (and forget it).

    Returns:
        True once after :func:`redeliver_swallowed_interrupts` re-delivered a stop.
    """
    pending = _REDELIVERY["pending"]
    _REDELIVERY["pending"] = False
    return pending


def stop_with_parent(signum: int = signal.SIGTERM) -> bool:
    """Have the kernel send ``signum`` to this process when its parent ends (Linux only).

    The request is made for the parent this process has now (``os.getppid()``); a process
    whose parent is already init (1) has nothing to follow. If the parent ended between
    reading its id and the request, the signal is sent at once. Off where
    ``TETO_STOP_WITH_PARENT`` is 0 / false / no / off.

    Args:
        signum: the signal to get (default SIGTERM: the nodes' clean stop).

    Returns:
        Whether the request is in place.
    """
    if os.environ.get(STOP_WITH_PARENT_ENV, "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    if not sys.platform.startswith("linux"):
        return False
    parent = os.getppid()
    if parent <= 1:
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent:  # the parent ended before the request took effect
        os.kill(os.getpid(), int(signum))
    return True
