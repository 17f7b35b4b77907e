"""EDS / EC feature-tracking layout: events (h5 or txt) with ground-truth feature tracks.

The benchmark of event-based feature tracking (EC: Mueggler et al. 2017, EDS: Hidalgo-Carrió
et al. 2022, as evaluated by the data-driven tracker of Messikommer et al. 2023) gives, per
sequence::

    events.h5      datasets x, y, t, p at the file's top level, t in µs (EDS, as the EDS
                   release and the benchmark loaders read it; /events/{x,y,t,p} is accepted
                   too), or
    events.txt     one event a line "t x y p", t in seconds (EC)
    <name>.gt.txt  ground-truth tracks, one sample a line "id t x y" (t in seconds)
    images/        the frames (EDS: frame_%010d.png of the beam-split frame camera; EC:
                   frame_%08d.png of the DAVIS's own APS), with
    images_timestamps.txt   (EDS) one time a line in µs, or
    images.txt              (EC) "t [path]" a line, t in seconds

The benchmark's ground-truth tracks live in the *undistorted* image (EDS: undistorted and
warped onto the frame camera; EC: undistorted with ``calib.txt``); the benchmark code first
writes ``events_corrected.h5`` / ``events_corrected.txt`` in that frame. When such a file is
in the folder it is read instead of the raw one (``seq.events_path`` says which), and the
frames are then read from ``images_corrected/`` (the benchmark's frames in that frame),
otherwise from ``images/``. EDS's raw frames and raw events come from two sensors behind a
beam splitter, each with its own lens distortion: only the corrected pair is pixel-aligned.

:func:`read_tracks_txt` reads ``id t x y`` files (ground truth or a prediction in the same
form); :mod:`teto_ros.eval.feature_tracks` scores them (feature age, tracking error, both
with the 5 px threshold). Text events are read in blocks, never whole.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from teto_ros.datasets.frames import FrameFolder, check_count, frame_list, read_time_column
from teto_ros.datasets.source import DEFAULT_PACKET_NS, DatasetError, DatasetSource
from teto_ros.events.types import EVENT_DTYPE
from teto_ros.io.atomic import atomic_file

__all__ = ["EdsError", "FeatureTrackSequence", "read_tracks_txt", "write_tracks_txt"]

TXT_BLOCK_LINES = 500_000


class EdsError(DatasetError):
    """An EDS/EC file that cannot be read."""


def read_tracks_txt(path: str | os.PathLike) -> np.ndarray:
    """Feature tracks from an ``id t x y`` text file.

    Args:
        path: whitespace- or comma-separated rows; ``#`` lines ignored.

    Returns:
        (N, 4) float64 rows ``(id, t_s, x, y)`` sorted by (id, t).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"track file not found: {p}")
    with open(p) as f:
        head = f.read(500)
    try:
        a = np.loadtxt(p, comments="#", delimiter="," if "," in head else None, ndmin=2)
    except ValueError as exc:
        raise EdsError(f"{p}: not rows of 'id t x y' numbers ({exc})") from None
    if a.size == 0:
        return np.zeros((0, 4))
    if a.shape[1] != 4:
        raise EdsError(f"{p}: rows have {a.shape[1]} columns, expected 4 (id t x y)")
    return a[np.lexsort((a[:, 1], a[:, 0]))]


def write_tracks_txt(path: str | os.PathLike, rows) -> Path:
    """Write ``(id, t_s, x, y)`` rows as an ``id t x y`` text file (atomically)."""
    rows = np.asarray(rows, np.float64).reshape(-1, 4)
    with atomic_file(path, "w") as f:
        for r in rows:
            f.write(f"{int(r[0])} {r[1]:.9f} {r[2]:.4f} {r[3]:.4f}\n")
    return Path(path)


class FeatureTrackSequence:
    """An EDS (events.h5) or EC (events.txt) sequence.

    Args:
        root: the sequence folder.
        width: sensor width (EDS 640, EC 240).
        height: sensor height (EDS 480, EC 180).
        gt_tracks: the ground-truth file (default: the folder's only ``*.gt.txt``, if any).
    """

    def __init__(self, root: str | os.PathLike, width: int, height: int,
                 gt_tracks: str | os.PathLike | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"sequence folder not found: {self.root}")
        self.width, self.height = int(width), int(height)
        self._h5 = self._txt = None
        for stem in ("events_corrected", "events"):
            if (self.root / f"{stem}.h5").is_file():
                self._h5 = self.root / f"{stem}.h5"
                break
            if (self.root / f"{stem}.txt").is_file():
                self._txt = self.root / f"{stem}.txt"
                break
        if self._h5 is None and self._txt is None:
            raise EdsError(f"{self.root}: no events.h5, events.txt or events_corrected.*")
        self.events_path = self._h5 or self._txt
        if gt_tracks is None:
            cands = sorted(self.root.glob("*.gt.txt"))
            gt_tracks = cands[0] if len(cands) == 1 else None
        self.gt_path = Path(gt_tracks) if gt_tracks else None

    def gt_tracks(self) -> np.ndarray:
        """The ground-truth ``(id, t_s, x, y)`` rows."""
        if self.gt_path is None:
            raise EdsError(f"{self.root}: no ground-truth track file (*.gt.txt)")
        return read_tracks_txt(self.gt_path)

    def _h5_chunks(self, chunk: int):
        import h5py
        import hdf5plugin  # noqa: F401

        try:
            f = h5py.File(self._h5, "r")
        except OSError as exc:
            raise EdsError(f"{self._h5}: not a readable HDF5 file ({exc})") from None
        with f:
            group = "events/" if "events" in f and "t" not in f else ""
            missing = [k for k in "xytp" if f"{group}{k}" not in f]
            if missing:
                raise EdsError(f"{self._h5}: no datasets {', '.join(missing)} (neither /x, /y, "
                               f"/t, /p nor /events/*; keys: {sorted(f.keys())})")
            ds = {k: f[f"{group}{k}"] for k in "xytp"}
            n = ds["t"].shape[0]
            for i in range(0, n, chunk):
                j = min(i + chunk, n)
                ev = np.empty(j - i, EVENT_DTYPE)
                ev["x"], ev["y"] = ds["x"][i:j], ds["y"][i:j]
                ev["polarity"] = np.asarray(ds["p"][i:j]) > 0
                ev["t"] = np.asarray(ds["t"][i:j], np.int64) * 1000
                yield ev

    def _txt_chunks(self, chunk: int):
        with open(self._txt) as f:
            line_no = 0
            while True:
                lines = [ln for _, ln in zip(range(chunk), f)]
                if not lines:
                    return
                try:
                    a = np.loadtxt(lines, ndmin=2)
                except ValueError as exc:
                    raise EdsError(f"{self._txt}: lines {line_no + 1}-{line_no + len(lines)}: "
                                   f"not 't x y p' ({exc})") from None
                line_no += len(lines)
                if a.shape[1] != 4:
                    raise EdsError(f"{self._txt}: {a.shape[1]} columns, expected 4 (t x y p)")
                ev = np.empty(a.shape[0], EVENT_DTYPE)
                ev["t"] = np.rint(a[:, 0] * 1e9).astype(np.int64)
                ev["x"], ev["y"] = a[:, 1], a[:, 2]
                ev["polarity"] = a[:, 3] > 0
                yield ev

    def iter_chunks(self, chunk: int = TXT_BLOCK_LINES):
        """The event stream in chunks (EVENT_DTYPE, t in ns)."""
        if self._h5 is not None:
            yield from self._h5_chunks(chunk)
        else:
            yield from self._txt_chunks(chunk)

    def events_between(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """Events with t in [t0_ns, t1_ns) (streams the file up to t1)."""
        out = []
        for ev in self.iter_chunks():
            if ev.shape[0] and ev["t"][0] >= t1_ns:
                break
            out.append(ev[(ev["t"] >= t0_ns) & (ev["t"] < t1_ns)])
        return np.concatenate(out) if out else np.zeros(0, EVENT_DTYPE)

    def frames(self) -> tuple[FrameFolder | None, str | None]:
        """The sequence's frames (paired with the events read), or why there are none.

        Returns:
            ``(FrameFolder or None, reason or None)``: ``images_corrected/`` beside corrected
            events, else ``images/``; times from ``images_timestamps.txt`` (µs, EDS) or
            ``images.txt`` (seconds, EC). A frame folder that is present but cannot be read
            raises :class:`EdsError`.
        """
        corrected = self.events_path.stem == "events_corrected"
        folder = self.root / ("images_corrected" if corrected else "images")
        if not folder.is_dir():
            return None, (f"{self.root}: no {folder.name}/ frame folder (read beside "
                          f"{self.events_path.name})")
        for name, scale in (("images_timestamps.txt", 1000.0), ("images.txt", 1e9)):
            times_path = self.root / name
            if times_path.is_file():
                break
        else:
            raise EdsError(f"{self.root}: {folder.name}/ has no times: neither "
                           "images_timestamps.txt (EDS, µs) nor images.txt (EC, s)")
        paths = frame_list(folder, EdsError)
        times, _ = read_time_column(times_path, EdsError, scale, "image time stamps")
        check_count(paths, times, times_path, EdsError)
        return FrameFolder(paths, times, EdsError), None

    def as_source(self, packet_ns: int = DEFAULT_PACKET_NS, frames: bool = False
                  ) -> DatasetSource:
        """The events (and with ``frames``, the frames of :meth:`frames`) as a bag-like source.

        Args:
            packet_ns: event time per EventPacket message.
            frames: also stream the frames on ``/camera/image`` when the folder has them.

        Returns:
            A :class:`DatasetSource`.
        """
        ff, why = self.frames() if frames else (None, None)
        return DatasetSource(self.root, self.width, self.height, self.iter_chunks,
                             ff.stream if ff is not None else None,
                             n_images=len(ff) if ff is not None else 0,
                             packet_ns=packet_ns, no_images_reason=why)
