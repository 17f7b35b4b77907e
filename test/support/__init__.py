"""Helpers shared by the tests (a package, not collected: no test_*.py files here).

The test tree mirrors the package (``test/events/`` for ``teto_ros/events/``, ...); pytest puts
``test/`` on ``sys.path`` (rootdir conftest), so tests import ``from support import ...`` and
``from support.ros import ...`` (the ROS harness, imported only after the tests' rclpy skip).
"""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


class StopAfter:
    """A stop request (like :class:`teto_ros.cli.StopRequest`) that arrives after ``n``
    checks: ``teto track`` checks once after each message, ``teto interpolate`` once before
    each."""

    def __init__(self, n: int, name: str = "SIGINT") -> None:
        self.n = n
        self.name = name

    @property
    def requested(self) -> bool:
        self.n -= 1
        return self.n < 0
