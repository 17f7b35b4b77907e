"""Frame folders of the data sets: PNG frames with their times, read one at a time.

A data set whose camera frames come from another sensor than its events maps them onto the
event camera's pixel grid when read (``remap``: for every event pixel, the frame pixel it
sees), so that the frames a :class:`~teto_ros.datasets.source.DatasetSource` streams on
``/camera/image`` share the events' pixel grid (``teto train`` then needs no sensor map).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from teto_ros.datasets.source import read_lines

__all__ = ["FrameFolder", "check_count", "frame_list", "read_time_column"]


def read_time_column(path: str | os.PathLike, error: type[Exception], scale_ns: float,
                     what: str = "frame times") -> tuple[np.ndarray, list[str]]:
    """Times from the first column of a text file (comma or space separated, ``#`` skipped).

    Args:
        path: the file.
        error: the reader's error class.
        scale_ns: ns per unit of the file (1000 for µs, 1e9 for seconds).
        what: what the file holds (for the message).

    Returns:
        ``(times (N,) int64 ns, second column per row or "" when there is none)``.
    """
    p = Path(path)
    times, names = [], []
    for n, line in enumerate(read_lines(p, error, what), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        try:
            v = float(parts[0])
        except ValueError:
            if not times:
                continue  # a header line
            raise error(f"{p}:{n}: not a time: {s[:40]!r}") from None
        if not np.isfinite(v):
            raise error(f"{p}:{n}: not a finite time: {s[:40]!r}")
        times.append(int(round(v * scale_ns)))
        names.append(parts[1] if len(parts) > 1 else "")
    if not times:
        raise error(f"{p}: no {what}")
    t = np.asarray(times, np.int64)
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise error(f"{p}: {what} not increasing (row {k + 2})")
    return t, names


class FrameFolder:
    """PNG frames with times, read one at a time as RGB (optionally moved onto another grid).

    Args:
        paths: the PNG files, in time order.
        times_ns: their times (same length).
        error: the reader's error class (messages name the file).
        remap: optional ``(map_x, map_y)`` float32 (H, W): output pixel (y, x) takes the frame
            at ``(map_x[y, x], map_y[y, x])`` (bilinear, black outside the frame).
        prescale: shrink each frame by this factor (area averaging) before ``remap``, whose
            maps are then in the shrunk frame's pixels (avoids aliasing on a big reduction).
    """

    def __init__(self, paths: Sequence[Path], times_ns: np.ndarray, error: type[Exception],
                 remap: tuple[np.ndarray, np.ndarray] | None = None,
                 prescale: float = 1.0) -> None:
        if len(paths) != len(times_ns):
            raise error(f"{len(paths)} frames but {len(times_ns)} frame times")
        self.paths = [Path(p) for p in paths]
        self.times_ns = np.asarray(times_ns, np.int64)
        self._error = error
        self._remap = remap
        self.prescale = float(prescale)
        self._size: tuple[int, int] | None = None

    def __len__(self) -> int:
        return len(self.paths)

    def _read(self, path: Path) -> np.ndarray:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)  # grey frames become 3 equal channels
        if img is None:
            raise self._error(f"{path}: not a readable PNG image (missing, truncated or "
                              "corrupted)")
        if self._size is None:
            self._size = (img.shape[1], img.shape[0])
        elif (img.shape[1], img.shape[0]) != self._size:
            raise self._error(f"{path}: frame is {img.shape[1]}x{img.shape[0]}, the first was "
                              f"{self._size[0]}x{self._size[1]}")
        return img

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as (H, W, 3) uint8 RGB (on the output grid when remapped)."""
        bgr = self._read(self.paths[int(i)])
        if self.prescale > 1.0:
            w = max(1, int(round(bgr.shape[1] / self.prescale)))
            h = max(1, int(round(bgr.shape[0] / self.prescale)))
            bgr = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA)
        if self._remap is not None:
            bgr = cv2.remap(bgr, self._remap[0], self._remap[1], cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return np.ascontiguousarray(bgr[..., ::-1])

    def stream(self) -> Iterator[tuple[int, np.ndarray]]:
        """``(t_ns, rgb)`` for every frame, one file in memory at a time."""
        for i in range(len(self)):
            yield int(self.times_ns[i]), self.image(i)


def frame_list(folder: Path, error: type[Exception]) -> list[Path]:
    """The sorted ``*.png`` of a folder, or ``error`` when there are none."""
    if not folder.is_dir():
        raise error(f"{folder}: no such folder")
    paths = sorted(folder.glob("*.png"))
    if not paths:
        raise error(f"{folder}: no .png frames")
    return paths


def check_count(paths: list[Path], times: np.ndarray, times_file: Path,
                error: type[Exception]) -> None:
    """Refuse a frame folder whose file count differs from its time-stamp rows."""
    if len(paths) != times.shape[0]:
        raise error(f"{paths[0].parent}: {len(paths)} PNG frames but {times.shape[0]} rows in "
                    f"{times_file.name}")

