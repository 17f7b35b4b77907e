"""Shared pytest fixtures (keep minimal)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (the folder holding package.xml)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` beside the repository; skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA} (CI lays shared/ beside the repo "
                    "clone)")
    return SHARED_DATA


@pytest.fixture(params=["numpy", "numba"])
def decode_backend(request, monkeypatch):
    """Run a test on both decoder backends (switches the default backend); the codec test
    modules use it for every test with ``pytestmark =
    pytest.mark.usefixtures("decode_backend")``."""
    from teto_ros.events import codec_common, codec_kernels

    if request.param == "numba" and not codec_kernels.available():
        pytest.skip(f"numba backend unavailable: {codec_kernels.error()}")
    monkeypatch.setattr(codec_common, "DEFAULT_BACKEND", request.param)
    return request.param
