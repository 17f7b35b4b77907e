"""A refused checkpoint gets one line saying what and why, never torch's hint to load with
``weights_only=False`` (issue 10, item 15)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from teto_ros.models.checkpoint import CheckpointError, load_alltracker_state_dict


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def test_code_carrying_checkpoint_is_refused_in_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    p = tmp_path / "evil.pth"
    torch.save({"model": _Evil()}, p)
    with pytest.raises(CheckpointError) as ei:
        load_alltracker_state_dict(p)
    msg = str(ei.value)
    assert "\n" not in msg and "weights_only" not in msg and "likely succeed" not in msg
    assert msg.startswith(f"{p}: refused: the file holds the Python object ")
    assert "system" in msg and not (tmp_path / "PWNED").exists()
    assert ei.value.__cause__ is None and ei.value.__suppress_context__


def test_truncated_checkpoint_is_one_line(tmp_path):
    p = tmp_path / "cut.pth"
    torch.save({"model": {"w": torch.zeros(3)}}, p)
    p.write_bytes(p.read_bytes()[:40])
    with pytest.raises(CheckpointError) as ei:
        load_alltracker_state_dict(p)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(f"{p}: not a readable torch file (")


@pytest.mark.slow
def test_teto_track_with_a_malicious_checkpoint_prints_one_line(tmp_path, repo_root):
    p = tmp_path / "evil.pth"
    torch.save({"model": _Evil()}, p)
    r = subprocess.run([sys.executable, "-m", "teto_ros", "track", str(repo_root / "bags/sample"),
                        "--out", str(tmp_path / "o.mcap"), "--backend", "teto", "--checkpoint",
                        str(p), "--no-progress"], capture_output=True, text=True, cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": str(repo_root)},
                       timeout=300)
    assert r.returncode == 1, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "refused" in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "PWNED").exists() and not (tmp_path / "o.mcap").exists()
