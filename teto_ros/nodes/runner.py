"""The ``main()`` life cycle shared by the teto_ros nodes.

``run_node`` initialises rclpy, builds the node, spins it, and always tears down in the same
order (the node's own ``close`` step, ``destroy_node``, ``rclpy.try_shutdown``). Exit codes:
0 on a normal end or SIGINT/SIGTERM (also when the signal arrives while the node is still
being built), 2 with one ``PROG: error: ...`` line for invalid user input, 1 when the
close step fails (e.g. a bag that could not be written).
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException

from teto_ros.runtime import redeliver_swallowed_interrupts, take_redelivery

# rclpy's own exception types for out-of-range / wrong-type parameters
_PARAMETER_ERRORS = ("InvalidParameterValueException", "InvalidParameterTypeException",
                     "ParameterException", "ParameterUninitializedException")


def _ignore_stop_signals() -> None:
    """Ignore SIGINT and SIGTERM from here on (teardown runs once, to its end)."""
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)


_STATE = {"signals": 0, "spinning": False}


def _on_stop_signal(signum, frame) -> None:
    """The Python-level SIGINT/SIGTERM handler (rclpy's own handler runs first, then this).

    rclpy's handler shuts the context down, which ends the spin. While the node is still
    being built the first signal also raises KeyboardInterrupt, so a long construction (the
    estimator process starting) is cut short; any further signal does nothing: Python's
    default raised KeyboardInterrupt wherever the main thread was, a second Ctrl-C
    (``ros2 launch`` sends two) landed in teardown or in a ``__del__`` (traceback, exit -2).
    The first one raised inside a ctypes callback (numba compiling while the node is built)
    is not lost nor printed: :func:`teto_ros.runtime.redeliver_swallowed_interrupts`.
    """
    _STATE["signals"] += 1
    again = take_redelivery()  # the first one was raised where Python had to swallow it
    if (_STATE["signals"] == 1 or again) and not _STATE["spinning"]:
        raise KeyboardInterrupt


def _quiet_stop_signals() -> None:
    """Install :func:`_on_stop_signal` for SIGINT and SIGTERM (before ``rclpy.init``)."""
    _STATE.update(signals=0, spinning=False)
    if threading.current_thread() is threading.main_thread():
        redeliver_swallowed_interrupts()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _on_stop_signal)


def accept_integers_for_doubles(node, names) -> None:
    """Let an integer override (``-p rate:=2``, a launch argument ``rate:=2``) set a double.

    rclpy types parameters strictly and refuses an INTEGER override of a parameter declared
    with a float default; ``ros2 param set`` users and launch files write ``2`` as often as
    ``2.0``. Call before declaring the parameters.

    Args:
        node: the node, after ``Node.__init__`` and before ``declare_parameter``.
        names: the names of its double parameters.
    """
    from rclpy.parameter import Parameter

    overrides = getattr(node, "_parameter_overrides", None)
    if not isinstance(overrides, dict):
        return
    for name in names:
        p = overrides.get(name)
        if p is not None and p.type_ == Parameter.Type.INTEGER:
            overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(p.value))


def run_node(prog: str, argv, make_node: Callable, spin: Callable, close: Callable | None = None,
             user_errors: tuple = (ValueError,)) -> int:
    """Run one node from ``main()``: init, build, spin, close, destroy, shut down.

    Args:
        prog: the executable's name for error lines.
        argv: command-line arguments (ROS arguments included).
        make_node: builds the node (called after ``rclpy.init``).
        spin: spins it until it is done.
        close: the node's own close step (called once, with stop signals ignored).
        user_errors: exception types printed as one ``PROG: error:`` line (exit 2).

    Returns:
        The exit status (see the module docstring).
    """
    _quiet_stop_signals()
    rclpy.init(args=argv)
    node = None
    rc = 0
    try:
        node = make_node()
        _STATE["spinning"] = True
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except user_errors as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        rc = 2
    except Exception as exc:
        if not rclpy.ok():
            pass  # a signal shut the context down (while building or spinning): a clean stop
        elif type(exc).__name__ in _PARAMETER_ERRORS:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            rc = 2
        else:
            raise
    finally:
        _ignore_stop_signals()  # a second Ctrl-C (ros2 launch sends two) must not cut teardown
        if node is not None:
            if close is not None:
                try:
                    close(node)
                except Exception as exc:
                    print(f"{prog}: error: {exc}", file=sys.stderr)
                    rc = 1
            try:
                node.destroy_node()
            except Exception:
                pass
        rclpy.try_shutdown()
    return rc
