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

#: layout name -> (marker paths inside a sequence folder, opener returning a DatasetSource)
DATASET_LAYOUTS: dict[str, tuple[str, ...]] = {
    "bs_ergb": ("images", "events"),
    "hs_ergb": ("images_corrected", "events_aligned"),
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
        if all((p / m).exists() for m in markers):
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
    raise DatasetError(f"unknown dataset layout {layout!r}; choose one of "
                       f"{', '.join(sorted(DATASET_LAYOUTS))}")
