"""The lint gate: ``ruff check`` over the repository (rules and limits in ruff.toml)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _ruff() -> str | None:
    # the venv's ruff (requirements-dev.txt) first, then PATH
    return shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")


def test_ruff_check_passes():
    ruff = _ruff()
    if ruff is None:
        pytest.skip("ruff is not installed: pip install -r requirements-dev.txt "
                    "(scripts/setup.sh does)")
    proc = subprocess.run([ruff, "check", "--no-cache", "--output-format", "concise", "."],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    version = subprocess.run([ruff, "--version"], capture_output=True, text=True).stdout.strip()
    assert proc.returncode == 0, (f"`ruff check` failed ({version}, config ruff.toml); fix "
                                  "the lines below, then run `make lint`:\n"
                                  f"{proc.stdout}{proc.stderr}")
