"""EVIMO2 (Burner et al., 2022; npz release "EVIMO2v2") events with ETAP's point-track annotations.

One sequence folder (e.g. ``samsung_mono/imo/eval/scene13_dyn_test_00_000000``) holds::

    dataset_events_xy.npy   (N, 2) x, y              (memory-mapped, never loaded whole)
    dataset_events_t.npy    (N,) float64 seconds, sorted
    dataset_events_p.npy    (N,) polarity (0/1 or -1/1; inverted for the Samsung camera)
    dataset_info.npz        'meta' (pickled dict; resolution under meta['meta']['res_x'/'res_y'])
    dataset_tracks.h5       ETAP's annotations: /times (T,) seconds on the event clock,
                            /tracks (T, N, 2) x, y, /occlusions (T, N) bool (True = occluded)

The tracks are evaluated as ETAP does: each track's query is its first visible frame
(TAP-Vid "query first"), at native resolution, over a time window per sequence (ETAP's
``config/misc/evimo2/val_samples.csv``: ``name, t_start, t_end`` in seconds, frames with
``t_start <= time <= t_end``; :func:`read_etap_samples`). ETAP's file stores NaN positions
where a point was never projected (always occluded there); they are never scored as visible.
``dataset_info.npz`` stores a pickled dict: it is read only when ``width``/``height`` are not
given (``allow_pickle`` on a file of the data set itself; pass the geometry to avoid it).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from teto_ros.datasets.source import (
    DEFAULT_PACKET_NS,
    DatasetError,
    DatasetSource,
    read_lines,
)
from teto_ros.events.types import EVENT_DTYPE

__all__ = ["Evimo2Error", "Evimo2Sequence", "Evimo2Tracks", "open_evimo2",
           "read_etap_samples"]

CHUNK_EVENTS = 1_000_000


class Evimo2Error(DatasetError):
    """An EVIMO2 / ETAP file that cannot be read."""


def _column(a: np.ndarray) -> np.ndarray:
    """(N, 1) -> (N,) (the EVIMO2 docs describe t and p as (NUM_EVENTS, 1)); a view."""
    return a.reshape(-1) if a.ndim == 2 and a.shape[1] == 1 else a


def _load_npy(path: Path) -> np.ndarray:
    if not path.is_file():
        raise Evimo2Error(f"{path}: missing")
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise Evimo2Error(f"{path}: not a readable .npy ({type(exc).__name__}: {exc})") from None


def read_etap_samples(path: str | os.PathLike) -> list[tuple[str, float, float]]:
    """ETAP's EVIMO2 evaluation list (``name,t_start,t_end`` with a header line).

    Args:
        path: the csv (e.g. ETAP's ``config/misc/evimo2/val_samples.csv``).

    Returns:
        ``[(sequence path relative to the data root, t_start_s, t_end_s), ...]``.
    """
    p = Path(path)
    lines = read_lines(p, Evimo2Error, "the ETAP sample list")
    out = []
    for n, line in enumerate(lines, 1):
        parts = [v.strip() for v in line.split(",")]
        if not line.strip() or (n == 1 and parts[0] == "name"):
            continue
        try:
            out.append((parts[0], float(parts[1]), float(parts[2])))
        except (IndexError, ValueError):
            raise Evimo2Error(f"{p}:{n}: expected 'name,t_start,t_end', got {line[:60]!r}") \
                from None
    if not out:
        raise Evimo2Error(f"{p}: no samples")
    return out


class Evimo2Tracks:
    """ETAP's ``dataset_tracks.h5``: ``times_ns`` (T,), ``tracks`` (N, T, 2),
    ``visible`` (N, T), ``query_frames`` (N,) (first visible frame of each track).

    Args:
        path: the ``dataset_tracks.h5`` file.
        window_s: optional ``(t_start, t_end)`` in seconds: keep the frames with
            ``t_start <= time <= t_end`` (ETAP's evaluation windows); tracks never visible
            in the window are dropped and queries taken at the first visible frame in it.
    """

    def __init__(self, path: str | os.PathLike,
                 window_s: tuple[float, float] | None = None) -> None:
        import h5py

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"ETAP track file not found: {path}")
        try:
            with h5py.File(path, "r") as f:
                missing = [k for k in ("times", "tracks", "occlusions") if k not in f]
                if missing:
                    raise Evimo2Error(f"{path}: no /{', /'.join(missing)} (keys: "
                                      f"{sorted(f.keys())})")
                times_raw = np.asarray(f["times"])
                tracks = np.asarray(f["tracks"], np.float32)
                occ = np.asarray(f["occlusions"]).astype(bool)
        except OSError as exc:
            raise Evimo2Error(f"{path}: not a readable HDF5 file ({exc})") from None
        t = times_raw.shape[0]
        if tracks.ndim != 3 or tracks.shape[0] != t or tracks.shape[2] != 2:
            raise Evimo2Error(f"{path}: /tracks is {tracks.shape}, expected ({t}, N, 2)")
        if occ.shape != tracks.shape[:2]:
            raise Evimo2Error(f"{path}: /occlusions is {occ.shape}, expected {tracks.shape[:2]}")
        self.path = path
        self.window_s = None if window_s is None else (float(window_s[0]), float(window_s[1]))
        times = times_raw.astype(np.float64)
        if window_s is not None:
            # compared in the file's dtype (float32 in ETAP's files), as ETAP's loader does
            lo, hi = (np.asarray(v, times_raw.dtype) for v in window_s)
            sel = (times_raw >= lo) & (times_raw <= hi)
            if not sel.any():
                raise Evimo2Error(f"{path}: no frame time in the window [{window_s[0]}, "
                                  f"{window_s[1]}] s (times {times[0]:.3f} .. {times[-1]:.3f})")
            times, tracks, occ = times[sel], tracks[sel], occ[sel]
        self.times_ns = np.rint(times * 1e9).astype(np.int64)
        self.tracks = np.ascontiguousarray(tracks.transpose(1, 0, 2))
        self.visible = np.ascontiguousarray(~occ.T)
        has = self.visible.any(axis=1)
        if not has.all():  # a track never visible cannot be queried
            self.tracks, self.visible = self.tracks[has], self.visible[has]
        self.query_frames = np.argmax(self.visible, axis=1).astype(np.int64)

    @property
    def queries_xy(self) -> np.ndarray:
        """(N, 2) positions at the query frames."""
        return self.tracks[np.arange(self.tracks.shape[0]), self.query_frames]


class Evimo2Sequence:
    """An EVIMO2 npz-release sequence (use :func:`open_evimo2`).

    Args:
        root: the sequence folder.
        width: sensor width (default from dataset_info.npz).
        height: sensor height (default from dataset_info.npz).
        window_s: the tracks' evaluation window (seconds).
        invert_polarity: flip polarity (EVIMO2's docs: "Samsung event polarity is inverted
            compared to Prophesee"); default: True under a ``samsung*`` camera folder.
    """

    def __init__(self, root: str | os.PathLike, width: int | None = None,
                 height: int | None = None,
                 window_s: tuple[float, float] | None = None,
                 invert_polarity: bool | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"EVIMO2 sequence folder not found: {self.root}")
        self._xy = _load_npy(self.root / "dataset_events_xy.npy")
        self._t = _column(_load_npy(self.root / "dataset_events_t.npy"))
        self._p = _column(_load_npy(self.root / "dataset_events_p.npy"))
        if invert_polarity is None:  # the EVIMO2 docs: Samsung's polarity is inverted
            invert_polarity = any(part.lower().startswith("samsung")
                                  for part in self.root.resolve().parts)
        self.invert_polarity = bool(invert_polarity)
        n = self._t.shape[0]
        if self._xy.ndim != 2 or self._xy.shape != (n, 2) or self._p.shape != (n,):
            raise Evimo2Error(f"{self.root}: events_xy {self._xy.shape}, events_t {self._t.shape},"
                              f" events_p {self._p.shape} do not agree (want (N, 2), (N,), (N,))")
        self.n_events = int(n)
        if width is None or height is None:
            width, height = self._geometry()
        self.width, self.height = int(width), int(height)
        tp = self.root / "dataset_tracks.h5"
        self.tracks = Evimo2Tracks(tp, window_s) if tp.is_file() else None

    def _geometry(self) -> tuple[int, int]:
        p = self.root / "dataset_info.npz"
        try:
            with np.load(p, allow_pickle=True) as z:
                meta = z["meta"].item()
            m = meta.get("meta", meta)
            return int(m["res_x"]), int(m["res_y"])
        except (OSError, KeyError, ValueError, AttributeError, TypeError) as exc:
            raise Evimo2Error(f"{p}: no resolution (meta/meta/res_x, res_y) ({exc}); pass "
                              "width= and height=") from None

    def __len__(self) -> int:
        return self.n_events

    def _read(self, i0: int, i1: int) -> np.ndarray:
        ev = np.empty(max(i1 - i0, 0), EVENT_DTYPE)
        xy = np.asarray(self._xy[i0:i1])
        ev["x"], ev["y"] = xy[:, 0], xy[:, 1]
        ev["polarity"] = (np.asarray(self._p[i0:i1]) > 0) != self.invert_polarity
        ev["t"] = np.rint(np.asarray(self._t[i0:i1], np.float64) * 1e9).astype(np.int64)
        return ev

    def events_between(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """EVENT_DTYPE events with t in [t0_ns, t1_ns) (the file's seconds × 1e9)."""
        i0, i1 = np.searchsorted(self._t, [t0_ns * 1e-9, t1_ns * 1e-9], side="left")
        return self._read(int(i0), int(i1))

    def iter_chunks(self, chunk: int = CHUNK_EVENTS):
        """The whole stream in chunks of ``chunk`` events."""
        for i in range(0, self.n_events, chunk):
            yield self._read(i, min(i + chunk, self.n_events))

    def no_frames_reason(self) -> str:
        """Why this reader streams no frames (what the folder's ``dataset_classical.npz`` holds).

        EVIMO2's npz release keeps classical frames only in the ``flea3_7`` camera's folders
        (``classical_%010d`` keys); an event camera's folder holds the key ``empty`` there.
        """
        p = self.root / "dataset_classical.npz"
        if not p.is_file():
            return f"{p}: missing (EVIMO2's event-camera folders have no classical frames)"
        try:
            with np.load(p, allow_pickle=False) as z:
                keys = list(z.files)
        except (OSError, ValueError, EOFError) as exc:
            return f"{p}: not a readable npz ({exc})"
        if not any(k.startswith("classical_") for k in keys):
            return (f"{p}: holds no frames (keys {keys[:3]}): EVIMO2's event cameras record no "
                    "frames; its RGB frames are in the flea3_7 folders, another sensor")
        return (f"{p}: frames of another camera (flea3_7) with no event stream of its own; "
                "no calibrated map onto an event camera is read here")

    def as_source(self, packet_ns: int = DEFAULT_PACKET_NS) -> DatasetSource:
        """The events as a bag-like source (no frames: :meth:`no_frames_reason`)."""
        span = (0, 0) if not self.n_events else (int(self._t[0] * 1e9), int(self._t[-1] * 1e9))
        return DatasetSource(self.root, self.width, self.height, self.iter_chunks,
                             span_ns=span, packet_ns=packet_ns,
                             no_images_reason=self.no_frames_reason())


def open_evimo2(root: str | os.PathLike, width: int | None = None,
                height: int | None = None,
                window_s: tuple[float, float] | None = None,
                invert_polarity: bool | None = None) -> Evimo2Sequence:
    """Open an EVIMO2 npz-release sequence folder (with ETAP tracks if present).

    Args:
        root: the sequence folder.
        width: sensor width (default: dataset_info.npz).
        height: sensor height (default: dataset_info.npz).
        window_s: the tracks' evaluation window ``(t_start, t_end)`` in seconds.
        invert_polarity: see :class:`Evimo2Sequence` (default: by camera folder).

    Returns:
        An :class:`Evimo2Sequence`.
    """
    return Evimo2Sequence(root, width, height, window_s, invert_polarity)
