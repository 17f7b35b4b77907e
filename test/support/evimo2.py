"""A sequence in the EVIMO2 npz layout with ETAP tracks, written by the tests (datasets)."""

from __future__ import annotations

import h5py
import numpy as np


def write_evimo2(root, n=1000, with_tracks=True):
    """``n`` random events at 640x480 over 1 s (and ``dataset_tracks.h5``); (t s, xy)."""
    root.mkdir()
    rng = np.random.default_rng(2)
    t = np.sort(rng.uniform(10.0, 11.0, n))
    xy = np.stack([rng.integers(0, 640, n), rng.integers(0, 480, n)], 1).astype(np.uint16)
    np.save(root / "dataset_events_xy.npy", xy)
    np.save(root / "dataset_events_t.npy", t)
    np.save(root / "dataset_events_p.npy", rng.integers(0, 2, n).astype(np.uint8))
    meta = np.array({"meta": {"res_x": 640, "res_y": 480}}, dtype=object)
    np.savez(root / "dataset_info.npz", meta=meta)
    if with_tracks:
        with h5py.File(root / "dataset_tracks.h5", "w") as f:
            f["times"] = np.array([10.0, 10.5, 11.0])
            f["tracks"] = np.array([[[1, 2], [5, 5]], [[2, 3], [6, 5]], [[3, 4], [7, 5]]], float)
            f["occlusions"] = np.array([[False, True], [False, False], [True, False]])
    return t, xy
