"""Sequences in the BS-ERGB / HS-ERGB layouts, written by the tests (datasets, train)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

W, H = 8, 6


def _frame(i: int) -> np.ndarray:
    """An RGB frame whose channels differ (so that a BGR/RGB swap shows)."""
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 10 + i  # R
    img[..., 1] = 100
    img[..., 2] = 200  # B
    return img


def write_ergb(root: Path, layout: str, n_frames: int, t0_us: int = 1_000_000,
               dt_us: int = 1000, events: dict | None = None) -> Path:
    """A sequence folder: frames, timestamp.txt, one npz per interval in the layout's numbering.

    ``events``: {interval i: (x32, y32, t_us, p)} raw arrays; default one event per interval.
    """
    img_dir, ev_dir, keys, off = {
        "bs_ergb": ("images", "events", ("x", "y", "timestamp", "polarity"), 0),
        "hs_ergb": ("images_corrected", "events_aligned", ("x", "y", "t", "p"), 1),
    }[layout]
    (root / img_dir).mkdir(parents=True)
    (root / ev_dir).mkdir()
    times = [t0_us + k * dt_us for k in range(n_frames)]
    for k in range(n_frames):
        cv2.imwrite(str(root / img_dir / f"{k:06d}.png"), _frame(k)[..., ::-1])
    (root / img_dir / "timestamp.txt").write_text("".join(f"{t:.1f}\n" for t in times))
    events = events or {}
    files = range(n_frames) if off else range(n_frames - 1)  # HS: file 0 = before frame 0
    for n in files:
        i = n - off
        j = max(i, 0)
        x, y, t, p = events.get(i, ([j % W * 32], [j % H * 32], [t0_us + i * dt_us + 10], [1]))
        np.savez(root / ev_dir / f"{n:06d}.npz", **{
            keys[0]: np.asarray(x, np.uint16), keys[1]: np.asarray(y, np.uint16),
            keys[2]: np.asarray(t, np.int64), keys[3]: np.asarray(p, np.int8)})
    return root


def write_sim_as_ergb(root: Path, layout: str, res) -> Path:
    """A simulator result in an ERGB layout: its frames, and its events ×32 per interval."""
    ft_us = res.frame_times_ns // 1000
    ev = {}
    for i in range(len(ft_us) - 1):
        lo, hi = np.searchsorted(res.events["t"], res.frame_times_ns[i:i + 2])
        e = res.events[lo:hi]
        ev[i] = (e["x"].astype(np.int64) * 32, e["y"].astype(np.int64) * 32, e["t"] // 1000,
                 e["polarity"])
    img_dir = {"bs_ergb": "images", "hs_ergb": "images_corrected"}[layout]
    write_ergb(root, layout, len(ft_us), events=ev)
    for k, f in enumerate(res.frames):
        cv2.imwrite(str(root / img_dir / f"{k:06d}.png"), f[..., ::-1])
    (root / img_dir / "timestamp.txt").write_text("".join(f"{t}\n" for t in ft_us))
    return root
