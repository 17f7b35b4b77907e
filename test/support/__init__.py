"""Helpers shared by the tests (a package, not collected: no test_*.py files here).

The test tree mirrors the package (``test/events/`` for ``teto_ros/events/``, ...); pytest puts
``test/`` on ``sys.path`` (rootdir conftest), so tests import ``from support import ...`` and
``from support.ros import ...`` (the ROS harness, imported only after the tests' rclpy skip).
"""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
