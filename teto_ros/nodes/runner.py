"""The ``main()`` life cycle shared by the teto_ros nodes.

``run_node`` initialises rclpy, builds the node, spins it, and always tears down in the same
order (the node's own ``close`` step, ``destroy_node``, ``rclpy.try_shutdown``). Exit codes:
0 on a normal end or SIGINT/SIGTERM (also when the signal arrives while the node is still
being built), 2 with one ``PROG: error: ...`` line for invalid user input, 1 when the
close step fails (e.g. a bag that could not be written).
"""

from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException

# rclpy's own exception types for out-of-range / wrong-type parameters
_PARAMETER_ERRORS = ("InvalidParameterValueException", "InvalidParameterTypeException",
                     "ParameterException", "ParameterUninitializedException")


def run_node(prog: str, argv, make_node: Callable, spin: Callable, close: Callable | None = None,
             user_errors: tuple = (ValueError,)) -> int:
    rclpy.init(args=argv)
    node = None
    rc = 0
    try:
        node = make_node()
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
