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


def test_no_test_module_imports_another():
    """Shared test code lives in ``test/support`` (not collected); a test module imported by its
    bare name from another would run its tests' set-up twice and hide an import error."""
    import re

    pattern = re.compile(r"^\s*(from|import)\s+test_\w+", re.M)
    offenders = [str(p.relative_to(REPO)) for p in sorted((REPO / "test").rglob("*.py"))
                 if pattern.search(p.read_text())]
    assert not offenders, f"move the shared helpers into test/support: {offenders}"
