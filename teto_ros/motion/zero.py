"""``zero`` backend: the zero-motion baseline (no flow, tracks stay where they were given).

The floor a motion estimator has to beat on a benchmark (``teto bench track --backend
zero``): flow and ``flow_ref`` are zero everywhere, every query keeps its position, is
visible and has confidence 1. Reads no events (``events_only`` with 0 events needed).
"""

from __future__ import annotations

import numpy as np

from teto_ros.motion.base import Estimator, MotionOutput, Timer, register_backend

__all__ = ["ZeroEstimator"]


@register_backend("zero")
class ZeroEstimator(Estimator):
    """Zero flow and stationary tracks (a baseline, not an estimator).

    Args:
        queries: a QueryManager (else one from ``query_cfg``).
        **query_cfg: QueryManager options.
    """

    name = "zero"
    events_only = True

    def reset(self, width: int, height: int) -> None:
        """Start a stream of the given geometry."""
        super().reset(width, height)
        self.t_ref_ns: int | None = None
        self._zero = np.zeros((self.height, self.width, 2), np.float32)

    def events_needed(self, n: int, nbins: int) -> int:
        """No events are read."""
        return 0

    def step(self, stack, t_ns: int, events=None, stack_spec=None) -> MotionOutput:
        """Zero flow at ``t_ns``; queries unchanged (visible, confidence 1)."""
        self._require_reset()
        timer = Timer()
        if self.t_ref_ns is None:
            self.t_ref_ns = int(t_ns)
        q = self.queries
        if len(q):
            q.update(q.xy, np.ones(len(q), bool), np.ones(len(q), np.float32))
        q.reseed(t_ns=t_ns)
        flow_ref = self._zero.copy() if self.want_flow_ref else None
        return MotionOutput(
            t_ns=int(t_ns),
            flow=self._zero.copy(),
            flow_ref=flow_ref,
            t_ref_ns=int(self.t_ref_ns),
            tracks=q.trackset(),
            timing=timer.finish(),
        )
