"""Nodes stop when the process that started them goes away (``ros2 launch`` stopped by SIGTERM
exits without stopping its processes): ``runtime.stop_with_parent`` asks the kernel for a
SIGTERM at the parent's death, and the node entry points make that request (issue 10, "clean
stops"; launch's orphans).

A reaper process (``PR_SET_CHILD_SUBREAPER``) starts a launcher, which starts the child and is
then killed with SIGKILL; the orphaned child is re-parented to the reaper, which can wait for
it and report its exit status."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# argv: timeout_s, the child's "ready" marker, then the child's command line.
# Prints {"status", "after_s", "ready", "output"}.
_REAPER = r"""
import ctypes, json, os, signal, subprocess, sys, time
ctypes.CDLL(None).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER: orphans come to us
timeout_s, marker, child = float(sys.argv[1]), sys.argv[2].encode(), sys.argv[3:]
r, w = os.pipe()
launcher = subprocess.Popen(
    [sys.executable, "-c",
     "import os, subprocess, sys, time\n"
     "p = subprocess.Popen(sys.argv[2:], stdout=int(sys.argv[1]), stderr=subprocess.STDOUT,"
     " pass_fds=(int(sys.argv[1]),))\n"
     "print(p.pid, flush=True)\n"
     "time.sleep(600)\n",
     str(w), *child], stdout=subprocess.PIPE, pass_fds=(w,), text=True)
os.close(w)
pid = int(launcher.stdout.readline())
out = os.fdopen(r, "rb")
ready, t_end = b"", time.monotonic() + timeout_s
while marker not in ready and time.monotonic() < t_end:
    line = out.readline()
    if not line:
        break
    ready += line
launcher.kill()          # SIGKILL: the launcher cannot stop its child
launcher.wait()
t0 = time.monotonic()
status = None
while time.monotonic() < t0 + timeout_s:
    got, st = os.waitpid(pid, os.WNOHANG)
    if got == pid:
        status = os.waitstatus_to_exitcode(st)
        break
    time.sleep(0.05)
if status is None:
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
rest = out.read().decode(errors="replace")
print(json.dumps({"status": status, "after_s": time.monotonic() - t0,
                  "ready": marker in ready, "output": ready.decode(errors="replace") + rest}))
"""

# the child: the request, then a SIGTERM handler that reports and exits 0
_CHILD = r"""
import signal, sys, time
from teto_ros.runtime import stop_with_parent
def on_term(signum, frame):
    print("SIGTERM", flush=True)
    sys.exit(0)
signal.signal(signal.SIGTERM, on_term)
print("requested", stop_with_parent(), flush=True)
print("READY", flush=True)
time.sleep(60)
print("timed out", flush=True)
sys.exit(5)
"""


def _reap(child: list[str], env: dict, timeout_s: float, marker: str = "READY") -> dict:
    r = subprocess.run([sys.executable, "-c", _REAPER, str(timeout_s), marker, *child], env=env,
                       capture_output=True, text=True, timeout=3 * timeout_s + 30)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _env(**extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "TETO_STOP_WITH_PARENT"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra)
    return env


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux only")
def test_a_child_gets_sigterm_when_its_parent_is_killed():
    res = _reap([sys.executable, "-c", _CHILD], _env(), 30.0)
    assert res["ready"], res
    assert res["status"] == 0, res
    assert "requested True" in res["output"] and "SIGTERM" in res["output"], res
    assert "timed out" not in res["output"], res
    assert res["after_s"] < 10.0, res


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux only")
def test_stop_with_parent_can_be_turned_off():
    # the child outlives its parent (status None: still running after the wait; the reaper
    # then kills it)
    res = _reap([sys.executable, "-c", _CHILD], _env(TETO_STOP_WITH_PARENT="0"), 3.0)
    assert res["ready"], res
    assert "requested False" in res["output"] and "SIGTERM" not in res["output"], res
    assert res["status"] is None, res


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux only")
def test_bag_player_stops_cleanly_when_its_launcher_is_killed():
    """The real entry point (as ``ros2 launch`` / ``ros2 run`` start it): the node exits 0 with
    no traceback once the process that started it is gone."""
    pytest.importorskip("rclpy", reason="rclpy is not importable (source install/teto_env.sh)")
    from support.ros import node_env

    # a looping bag: the player would run forever; ready once it says what it plays
    res = _reap([sys.executable, "-m", "teto_ros.nodes.entry", "bag_player", "--ros-args",
                 "-p", f"bag:={ROOT / 'bags' / 'sample'}", "-p", "loop:=true"],
                node_env(83), 120.0, marker="playing ")
    assert res["ready"], res
    assert res["status"] == 0, res
    assert "Traceback" not in res["output"], res["output"]
    assert res["after_s"] < 60.0, res
