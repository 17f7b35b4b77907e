"""Temporaries left by killed writers are removed by the next writer (issue 10, item 9)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from teto_ros.io.atomic import LEGACY_STALE_S, atomic_file, remove_stale_temps, temp_prefix
from teto_ros.io.bags import BagWriter


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temps_of_dead_writers_are_removed(tmp_path):
    target = tmp_path / "out.mcap"
    dead = _dead_pid()
    stale_dir = tmp_path / f"out.mcap.tmp-{dead}-abcd"
    stale_dir.mkdir()
    (stale_dir / "bag_0.mcap").write_bytes(b"x" * 100)
    stale_file = tmp_path / f".out.mcap.tmp-{dead}-efgh.tmp"
    stale_file.write_bytes(b"y")
    live = tmp_path / f"out.mcap.tmp-{os.getpid()}-live"  # a live writer's (ours)
    live.mkdir()
    legacy_old = tmp_path / "out.mcap.tmp-oldfmt"
    legacy_old.mkdir()
    old = time.time() - LEGACY_STALE_S - 10
    os.utime(legacy_old, (old, old))
    legacy_new = tmp_path / "out.mcap.tmp-newfmt"
    legacy_new.mkdir()
    other = tmp_path / f"other.mcap.tmp-{dead}-abcd"  # another target's: untouched
    other.mkdir()
    removed = remove_stale_temps(target)
    assert sorted(removed) == sorted([stale_dir, stale_file, legacy_old])
    assert live.is_dir() and legacy_new.is_dir() and other.is_dir()


def test_writers_clean_up_before_they_start(tmp_path):
    dead = _dead_pid()
    for name in ("bag", "f.json"):
        (tmp_path / f"{name}.tmp-{dead}-zz").mkdir()
    with BagWriter(tmp_path / "bag") as w:
        w.add_topic("/x", "std_msgs/msg/String", qos="reliable")
        assert any(p.name.startswith(temp_prefix(tmp_path / "bag")) for p in tmp_path.iterdir())
    with atomic_file(tmp_path / "f.json", "w") as f:
        f.write("{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "f.json"]


@pytest.mark.slow
def test_sigkilled_teto_track_leaves_a_temp_the_next_run_removes(tmp_path, repo_root):
    out = tmp_path / "o.mcap"
    env = {**os.environ, "PYTHONPATH": str(repo_root)}
    cmd = [sys.executable, "-m", "teto_ros", "track", str(repo_root / "bags/sample"), "--out",
           str(out), "--no-progress"]
    p = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end and not list(tmp_path.glob("o.mcap.tmp-*")):
        time.sleep(0.05)
    p.kill()
    p.wait()
    assert list(tmp_path.glob("o.mcap.tmp-*")), "the killed run left its temporary"
    r = subprocess.run(cmd + ["--max-outputs", "2"], env=env, cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.mcap"]
