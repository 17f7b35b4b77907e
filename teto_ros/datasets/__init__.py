"""Readers for public event-camera data sets, each streamed and memory-bounded.

Every reader can hand its sequence to the tools as a bag-like source
(:class:`teto_ros.datasets.source.DatasetSource`): ``teto track dataset:LAYOUT:FOLDER`` (or
a folder whose layout is recognised) runs the same core as on a bag. ``docs/datasets.md``
lists the layouts and which were checked only on files the tests write themselves.
"""

from __future__ import annotations

import os
from pathlib import Path

from teto_ros.datasets.source import DatasetError, DatasetSource, open_source

__all__ = ["DATASET_LAYOUTS", "DatasetError", "DatasetSource", "detect_layout",
           "open_dataset_source", "open_source"]

#: layout name -> paths inside a sequence folder that mark it (empty: only named explicitly)
DATASET_LAYOUTS: dict[str, tuple[str, ...]] = {
    "bs_ergb": ("images", "events"),
    "hs_ergb": ("images_corrected", "events_aligned"),
    "dsec": ("events/left/events.h5",),
    "dsec_rect": (),  # named only: DSEC events moved through rectify_map.h5 (flow GT's frame)
    "evimo2": ("dataset_events_t.npy", "dataset_events_xy.npy"),
    "eds": (),  # events.h5 / events.txt: named only (dataset:eds:FOLDER, 640x480)
    "ec": (),  # events.txt: named only (dataset:ec:FOLDER, 240x180)
}


def detect_layout(folder: str | os.PathLike) -> str | None:
    """The dataset layout of a sequence folder, from the sub-folders it holds (None: unknown).

    Args:
        folder: a sequence folder.

    Returns:
        A key of :data:`DATASET_LAYOUTS` or None.
    """
    p = Path(folder)
    for name, markers in DATASET_LAYOUTS.items():
        if markers and all((p / m).exists() for m in markers):
            return name
    return None


def open_dataset_source(folder: str | os.PathLike, layout: str) -> DatasetSource:
    """Open a dataset sequence as a bag-like source.

    Args:
        folder: the sequence folder.
        layout: a key of :data:`DATASET_LAYOUTS`.

    Returns:
        A :class:`DatasetSource`.
    """
    if layout in ("bs_ergb", "hs_ergb"):
        from teto_ros.datasets.ergb import open_ergb

        return open_ergb(folder, layout).as_source()
    if layout in ("dsec", "dsec_rect"):
        from teto_ros.datasets.dsec import DsecEvents, dsec_frames

        left = Path(folder) / "events" / "left"
        rmap = left / "rectify_map.h5"
        rect = layout == "dsec_rect"
        ev = DsecEvents(left / "events.h5", rmap if rmap.is_file() or rect else None,
                        rectified=rect)
        frames, why = dsec_frames(folder, rect)
        return ev.as_source(frames=frames, no_frames=why)
    if layout == "evimo2":
        from teto_ros.datasets.evimo2 import open_evimo2

        return open_evimo2(folder).as_source()
    if layout in ("eds", "ec"):
        from teto_ros.datasets.eds import FeatureTrackSequence

        w, h = (640, 480) if layout == "eds" else (240, 180)
        return FeatureTrackSequence(folder, w, h).as_source(frames=True)
    raise DatasetError(f"unknown dataset layout {layout!r}; choose one of "
                       f"{', '.join(sorted(DATASET_LAYOUTS))}")
