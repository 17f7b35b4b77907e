"""Latency statistics of the pipeline stages (rolling windows with percentiles)."""

from __future__ import annotations

import collections

import numpy as np

from teto_ros.contract.diagnostics import LATENCY_STAGES

__all__ = ["LATENCY_STAGES", "LatencyWindow"]


class LatencyWindow:
    """Rolling window of durations (seconds) with percentiles."""

    def __init__(self, size: int = 1000) -> None:
        self._d: collections.deque[float] = collections.deque(maxlen=size)
        self.count = 0

    def add(self, seconds: float) -> None:
        self._d.append(float(seconds))
        self.count += 1

    def percentile(self, q: float) -> float:
        if not self._d:
            return float("nan")
        return float(np.percentile(np.fromiter(self._d, float), q))

    def summary_ms(self) -> dict[str, float]:
        return {"p50_ms": self.percentile(50) * 1e3, "p95_ms": self.percentile(95) * 1e3,
                "n": self.count}
