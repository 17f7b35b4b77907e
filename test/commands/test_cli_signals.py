"""``teto track`` under SIGTERM and a double SIGINT: one line, no traceback, exit 128 + signal,
nothing left behind (issue 10, items 4 and 9)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time


def _start(tmp_path, repo_root):
    env = {**os.environ, "PYTHONPATH": str(repo_root)}
    cmd = [sys.executable, "-m", "teto_ros", "track", str(repo_root / "bags/sample"), "--out",
           str(tmp_path / "o.mcap"), "--no-progress"]
    return subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_sigterm_and_double_sigint_stop_teto_track_cleanly(tmp_path, repo_root):
    for sigs, rc_want in (((signal.SIGTERM,), 143), ((signal.SIGINT, signal.SIGINT), 130)):
        p = _start(tmp_path, repo_root)
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and not list(tmp_path.glob("o.mcap.tmp-*")):
            time.sleep(0.05)
        time.sleep(0.5)
        for s in sigs:
            p.send_signal(s)
            time.sleep(0.02)
        out, err = p.communicate(timeout=60)
        assert p.returncode == rc_want, err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert lines == [f"teto track: interrupted by {sigs[0].name}; unfinished outputs were "
                         "discarded"], err
        assert list(tmp_path.iterdir()) == [], "no output, no temporary left"
