"""Fixtures of the frame-interpolation tests (scenes in vfi_support.py)."""

from __future__ import annotations

import pytest
from vfi_support import ego_occlusion_scene, occlusion_scene, translating_scene

from teto_ros.sim import simulate


@pytest.fixture(scope="session")
def translating_sim():
    """0.1 s of a translating texture (frames at 20 Hz: 0, 50, 100 ms)."""
    return simulate(translating_scene(), 0.1, frame_rate=20.0)


@pytest.fixture(scope="session")
def occlusion_sim():
    """0.1 s of the occlusion scene (frames at 20 Hz)."""
    return simulate(occlusion_scene(), 0.1, frame_rate=20.0)


@pytest.fixture(scope="session")
def ego_occlusion_sim():
    """0.1 s of the occlusion scene over a translating background (frames at 20 Hz)."""
    return simulate(ego_occlusion_scene(), 0.1, frame_rate=20.0)
