"""run_node: a stop signal that lands where Python cannot raise (a ctypes callback, as in
numba's compiler while tracker_node is being built) still stops the node, silently: exit 0,
no traceback, construction cut short (issue 10, item 4)."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytest.importorskip("rclpy", reason="rclpy is not importable (source install/teto_env.sh)")

from support.ros import node_env  # noqa: E402

_NODE = """
import ctypes, signal, sys, time
import rclpy
from teto_ros.nodes.runner import run_node

def make():
    def callback():
        signal.raise_signal(signal.SIGTERM)  # rclpy's handler, then run_node's, raise here
        sum(range(1000))
    ctypes.CFUNCTYPE(None)(callback)()
    for _ in range(2000):  # a long construction: the stop must cut it short
        time.sleep(0.001)
    print("built", flush=True)
    return rclpy.create_node("stop_probe")

sys.exit(run_node("stop_probe", sys.argv, make, lambda node: print("spun", flush=True)))
"""


def test_a_stop_swallowed_in_a_callback_while_building_still_stops_the_node():
    r = subprocess.run([sys.executable, "-c", _NODE], env=node_env(81), capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "" and "Traceback" not in r.stderr and "Exception" not in r.stderr, (
        r.stdout, r.stderr)
