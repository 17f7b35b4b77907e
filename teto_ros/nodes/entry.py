"""The executables' entry points (setup.py ``console_scripts``): stop signals from the start.

A node's module imports rclpy, numpy, OpenCV and the pipeline, seconds under load, before its
``main()`` installs the stop handlers (:mod:`teto_ros.nodes.runner`); a SIGINT or SIGTERM in
that window killed the process by the signal's default action (``ros2 launch``: "process has
died ... exit code -15"). These functions install a handler first, then import the node:
a stop signal before the node's own handlers are in place ends the start-up with exit 0.
They also ask the kernel for a SIGTERM when the parent process ends
(:func:`teto_ros.runtime.stop_with_parent`): ``ros2 launch`` stopped by SIGTERM exits without
stopping its nodes, which then stop cleanly on that signal instead of running on as orphans.
This module imports only the standard library and :mod:`teto_ros.runtime`.
"""

from __future__ import annotations

import importlib
import signal
import sys
import threading

from teto_ros.runtime import redeliver_swallowed_interrupts, stop_with_parent, take_redelivery

_EARLY = {"signals": 0}


def _on_early_signal(signum, frame) -> None:
    _EARLY["signals"] += 1
    if _EARLY["signals"] == 1 or take_redelivery():
        raise KeyboardInterrupt


def _run(module: str) -> int:
    """Import ``teto_ros.nodes.MODULE`` and run its ``main()`` under the early handler."""
    if threading.current_thread() is threading.main_thread():
        redeliver_swallowed_interrupts()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _on_early_signal)
        stop_with_parent(signal.SIGTERM)  # after the handler: the signal may come at once
    try:
        main = importlib.import_module(f"teto_ros.nodes.{module}").main
        return main()
    except KeyboardInterrupt:
        # stopped while starting: nothing was running yet. Ignore what follows (ros2 launch's
        # second SIGINT): Python resets its handlers to the default action at exit.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        return 0


def tracker_node() -> int:
    """``tracker_node`` (:func:`teto_ros.nodes.tracker_node.main`)."""
    return _run("tracker_node")


def bag_player() -> int:
    """``bag_player`` (:func:`teto_ros.nodes.bag_player.main`)."""
    return _run("bag_player")


def interpolation_node() -> int:
    """``interpolation_node`` (:func:`teto_ros.nodes.interpolation_node.main`)."""
    return _run("interpolation_node")


if __name__ == "__main__":
    sys.exit(_run(sys.argv.pop(1)))
