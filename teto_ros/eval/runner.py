"""Run a motion backend over an event array at given output times, with given queries.

The estimator sees what the pipeline gives it (the ``n_events`` newest events before each
output time, stacked with :class:`~teto_ros.events.stack.ExpStacker`): the streaming,
sliding path. Used by ``teto eval oats`` (queries from the event mask ∩ object masks).
"""

from __future__ import annotations

import numpy as np

__all__ = ["run_queries"]


def run_queries(backend: str, cfg: dict, events: np.ndarray, width: int, height: int,
                times_ns, xy0, n_events: int = 300_000, bins: int = 10):
    """Tracks of queries added at ``times_ns[0]``, read at every time.

    Args:
        backend: backend name (``teto_ros.motion.base.get_backend``).
        cfg: backend options.
        events: time-sorted EVENT_DTYPE array.
        width: sensor width.
        height: sensor height.
        times_ns: (T,) output times.
        xy0: (N, 2) query positions at ``times_ns[0]``.
        n_events: events per stack.
        bins: stack bins.

    Returns:
        ``(tracks (N, T, 2) float32 with NaN where the track is gone, visible (N, T) bool)``.
    """
    from teto_ros.events.buffer import EventBuffer
    from teto_ros.events.stack import ExpStacker
    from teto_ros.motion.base import get_backend

    times = np.asarray(times_ns, np.int64).reshape(-1)
    xy0 = np.asarray(xy0, np.float32).reshape(-1, 2)
    est = get_backend(backend, **cfg)
    est.reset(width, height)
    stacker = ExpStacker(width, height, n=n_events, bins=bins)
    buf = EventBuffer(capacity=max(2 * n_events, 1_000_000))
    tracks = np.full((xy0.shape[0], times.shape[0], 2), np.nan, np.float32)
    vis = np.zeros((xy0.shape[0], times.shape[0]), bool)
    pos = 0
    ids = None
    for k, t in enumerate(times):
        end = int(np.searchsorted(events["t"], t, side="right"))
        if end > pos:
            buf.append(events[pos:end])
            pos = end
        if k == 0:
            ids = est.add_queries(xy0, t_ns=int(t))
        window = buf.window_before(int(t), n_events)
        out = est.step(stacker(window, end=buf.position(int(t))), int(t), events=window)
        tr = out.tracks
        if len(tr):
            idx = tr.index_of(ids)
            ok = idx >= 0
            tracks[ok, k] = tr.xy[idx[ok]]
            vis[ok, k] = tr.visible[idx[ok]]
    return tracks, vis


def _checkpoint_clip(checkpoint: str, events: np.ndarray, width: int, height: int, times_ns):
    """The checkpoint's model and its (T, B, H, W) stacks: one per time, its N newest events."""
    import torch

    from teto_ros.events.stack import ExpStacker
    from teto_ros.models.checkpoint import load_teto_checkpoint

    model = load_teto_checkpoint(checkpoint).eval()
    cfg = model.config
    stacker = ExpStacker(width, height, n=cfg.N, bins=cfg.B)
    t_ev = events["t"]
    stacks = []
    for t in np.asarray(times_ns, np.int64):
        end = int(np.searchsorted(t_ev, t, side="right"))
        stacks.append(np.array(stacker(events[max(0, end - cfg.N):end])).transpose(2, 0, 1))
    return model, torch.from_numpy(np.stack(stacks)).float()


def run_checkpoint_queries(checkpoint: str, events: np.ndarray, width: int, height: int,
                           times_ns, queries, mode: str = "sliding", device: str = "cpu"):
    """Tracks of a TETO checkpoint over a whole clip, offline (all stacks at once).

    Args:
        checkpoint: a TETO checkpoint file (loaded weights-only).
        events: time-sorted EVENT_DTYPE array.
        width: sensor width.
        height: sensor height.
        times_ns: (T,) frame times: one stack of the checkpoint's N events, B bins each.
        queries: (Q, 3) rows ``(frame, x, y)``.
        mode: ``"sliding"`` (reference ``forward_sliding``) or ``"clip"`` (reference
            ``Net.forward`` over the whole clip, as AllTracker's evaluation runs it).
        device: torch device.

    Returns:
        ``(tracks (Q, T, 2), visible (Q, T) bool)``.
    """
    from teto_ros.models.inference import track_queries

    model, frames = _checkpoint_clip(checkpoint, events, width, height, times_ns)
    tr, vis, _ = track_queries(model, frames, queries, iters=model.config.iters, device=device,
                               mode=mode)
    return tr.transpose(1, 0, 2), vis.T


def run_checkpoint_flows(checkpoint: str, events: np.ndarray, width: int, height: int,
                         times_ns, mode: str = "sliding", device: str = "cpu") -> np.ndarray:
    """Dense flows of a TETO checkpoint from the first time to every time, offline.

    Args:
        checkpoint: a TETO checkpoint file (loaded weights-only).
        events: time-sorted EVENT_DTYPE array.
        width: sensor width.
        height: sensor height.
        times_ns: (T,) frame times (T >= 2).
        mode: ``"sliding"`` or ``"clip"`` (see :func:`run_checkpoint_queries`).
        device: torch device.

    Returns:
        (T, H, W, 2) flows from frame 0.
    """
    from teto_ros.models.inference import dense_flows

    model, frames = _checkpoint_clip(checkpoint, events, width, height, times_ns)
    return dense_flows(model, frames, iters=model.config.iters, device=device, mode=mode)
