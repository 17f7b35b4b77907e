"""``teto track`` under real SIGTERM and a double SIGINT: like ``ros2 bag record``, it finishes
the message at hand, writes the outputs it completed (atomically, marked as interrupted in its
JSON and in one stderr line), exits 0 with no traceback, and leaves no temporary behind
(issue 10, items 4 and 9)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from teto_ros.io.bags import open_bag


def _start(tmp_path, repo_root):
    env = {**os.environ, "PYTHONPATH": str(repo_root)}
    # 1000 outputs/s of event time: ~1000 outputs from the 1 s sample, many seconds of work
    cmd = [sys.executable, "-m", "teto_ros", "track", str(repo_root / "bags/sample"), "--out",
           str(tmp_path / "o.mcap"), "--no-progress", "--json", "--rate", "1000"]
    return subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _written(tmp_path) -> int:
    """Bytes written so far into the run's temporary output."""
    return sum(f.stat().st_size for d in tmp_path.glob("o.mcap.tmp-*") for f in d.rglob("*")
               if f.is_file())


@pytest.mark.slow
def test_sigterm_and_double_sigint_stop_teto_track_cleanly(tmp_path, repo_root):
    for sigs in ((signal.SIGTERM,), (signal.SIGINT, signal.SIGINT)):
        for f in tmp_path.glob("o.mcap"):
            f.unlink()
        p = _start(tmp_path, repo_root)
        t_end = time.monotonic() + 180
        # wait until outputs are being written: 10 MB, more than the camera images (0.9 MB
        # each) that go out before the first flow (2.4 MB) when the loaded machine delays
        # the estimator's results (3 MB were seen with no flow yet at load 16)
        while time.monotonic() < t_end and p.poll() is None and _written(tmp_path) < 10_000_000:
            time.sleep(0.05)
        assert p.poll() is None, p.communicate()
        for s in sigs:
            p.send_signal(s)
            time.sleep(0.02)
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and "Traceback" not in err, err
        d = json.loads(out)
        i = d["interrupted"]
        assert i["signal"] == sigs[0].name and i["messages_read"] > 0
        assert 0 < d["outputs"] < 900, d["outputs"]  # stopped early, with outputs written
        assert lines[0].startswith(f"teto track: interrupted by {sigs[0].name} after "
                                   f"{i['messages_read']} messages, {i['bag_offset_s']:.3f} s "
                                   "into the bag; ")
        assert 0 <= i["bag_offset_s"] < 1.1  # the sample is ~1 s long
        assert f"wrote {d['outputs']} outputs completed before it to " in lines[0]
        with open_bag(tmp_path / "o.mcap") as r:  # complete and readable
            flows = [t for _, _, t, _ in r.messages(["/tracker_node/flow"])]
        assert len(flows) == d["outputs"] and flows[-1] == i["ros_time_reached_ns"]
        assert sorted(q.name for q in tmp_path.iterdir()) == ["o.mcap"], "a temporary is left"
