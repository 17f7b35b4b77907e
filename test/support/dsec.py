"""Sequences in the DSEC layout, written by the tests (datasets, train)."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import hdf5plugin
import numpy as np
import yaml

#: the rectified event camera of the calibrations written here: [fx, fy, cx, cy]
K_RECT0 = [500.0, 500.0, 319.5, 239.5]
#: frame pixels per event pixel of :func:`write_sim_as_dsec` (1440 / 640)
FRAME_SCALE = 2.25


def write_dsec_events(path, x, y, t_rel_us, p, t_offset_us):
    """``events.h5`` as DSEC writes it: Blosc datasets, ``ms_to_idx`` and ``t_offset``."""
    t_rel_us = np.asarray(t_rel_us, np.int64)
    n_ms = int(t_rel_us.max() // 1000) + 2 if t_rel_us.size else 1
    ms_to_idx = np.searchsorted(t_rel_us, np.arange(n_ms) * 1000, side="left")
    with h5py.File(path, "w") as f:
        blosc = hdf5plugin.Blosc(cname="zstd", clevel=1)
        for k, v, dt in (("x", x, np.uint16), ("y", y, np.uint16), ("t", t_rel_us, np.uint32),
                         ("p", p, np.uint8)):
            f.create_dataset(f"events/{k}", data=np.asarray(v, dt), **blosc)
        f.create_dataset("ms_to_idx", data=ms_to_idx.astype(np.uint64))
        f.create_dataset("t_offset", data=np.int64(t_offset_us))


def write_calibration(seq: Path, k_rect1, r_rect0=None, r_rect1=None, t_10=None) -> Path:
    """``calibration/cam_to_cam.yaml`` with the keys DSEC's file holds (the ones read here)."""
    eye = np.eye(3).tolist()
    calib = {
        "intrinsics": {"camRect0": {"camera_matrix": list(K_RECT0), "resolution": [640, 480]},
                       "camRect1": {"camera_matrix": list(k_rect1), "resolution": [1440, 1080]}},
        "extrinsics": {"R_rect0": r_rect0 or eye, "R_rect1": r_rect1 or eye,
                       "T_10": t_10 or np.eye(4).tolist()},
    }
    path = seq / "calibration" / "cam_to_cam.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(calib))
    return path


def scaled_k_rect1(scale: float = FRAME_SCALE) -> list[float]:
    """camRect1 intrinsics that see camRect0's view ``scale`` times larger (pixel centres kept:
    event pixel u maps to ``scale (u + 0.5) - 0.5``)."""
    fx, fy, cx, cy = K_RECT0
    return [scale * fx, scale * fy, scale * (cx + 0.5) - 0.5, scale * (cy + 0.5) - 0.5]


def write_frames(seq: Path, frames_rgb, times_us) -> None:
    """``images/left/rectified/%06d.png`` and ``images/timestamps.txt``."""
    d = seq / "images" / "left" / "rectified"
    d.mkdir(parents=True, exist_ok=True)
    for i, rgb in enumerate(frames_rgb):
        cv2.imwrite(str(d / f"{i:06d}.png"), np.ascontiguousarray(rgb[..., ::-1]))
    (seq / "images" / "timestamps.txt").write_text("".join(f"{int(t)}\n" for t in times_us))


def write_sim_as_dsec(seq: Path, res, t_offset_us: int = 50_000) -> Path:
    """A 640x480 simulator result as a DSEC sequence: its events (identity rectify map), its
    frames enlarged to 1440x1080 as the frame camera and a calibration that maps them back."""
    left = seq / "events" / "left"
    left.mkdir(parents=True)
    ev = res.events
    write_dsec_events(left / "events.h5", ev["x"], ev["y"], ev["t"] // 1000 - t_offset_us,
                      ev["polarity"], t_offset_us)
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    with h5py.File(left / "rectify_map.h5", "w") as f:
        f.create_dataset("rectify_map", data=np.stack([xx, yy], -1))
    big = [cv2.resize(f, (1440, 1080), interpolation=cv2.INTER_LINEAR) for f in res.frames]
    write_frames(seq, big, res.frame_times_ns // 1000)
    write_calibration(seq, scaled_k_rect1())
    return seq
