"""Run the classical backend over a synthetic event stream and collect its tracks (motion
tests)."""

from __future__ import annotations

import numpy as np

from teto_ros.motion.base import get_backend

PERIOD_NS = int(round(1e9 / 30.0))


def run_tracks(ev, queries, width: int, height: int, n_outputs: int, first: int, **opts):
    """Outputs at 30 Hz from ``first`` periods on, the queries given at the first one, the
    newest 300 000 events as the stack's; ``opts`` are classical options (no seeded tracks).

    Returns:
        ``(xy (Q, T, 2), visible (Q, T), output times (T,) ns)``.
    """
    est = get_backend("classical", max_queries=0, **opts)
    est.reset(width, height)
    times = PERIOD_NS * np.arange(first, first + n_outputs, dtype=np.int64)
    xy, vis, ids = [], [], None
    for k, t in enumerate(times):
        if k == 0:
            ids = est.add_queries(queries, t_ns=int(t))
        window = ev[: int(np.searchsorted(ev["t"], t, side="right"))][-300_000:]
        out = est.step(None, int(t), events=window, stack_spec=(300_000, 10, "sum"))
        idx = out.tracks.index_of(ids)
        xy.append(out.tracks.xy[idx])
        vis.append(out.tracks.visible[idx])
    return np.stack(xy, 1), np.stack(vis, 1), times
