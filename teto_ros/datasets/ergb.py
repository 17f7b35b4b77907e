"""BS-ERGB and HS-ERGB (event + RGB frame-interpolation data sets) sequence reader.

Both store one sequence as a folder of PNG frames, a text file of frame times (µs, one per
line) and one ``%06d.npz`` event file per inter-frame interval, with x and y in ×32 fixed
point (the events were remapped into the frame's geometry with sub-pixel precision; stored as
16-bit, so slightly negative coordinates wrap around). They differ in names and, importantly,
in which interval a file holds:

============  ===================  ====================  ======================  ===============
layout        frames               events                npz keys                file ``n`` holds
============  ===================  ====================  ======================  ===============
``bs_ergb``   ``images/``          ``events/``           x, y, timestamp,        frames n → n+1
              ``timestamp.txt``                          polarity
``hs_ergb``   ``images_corrected`` ``events_aligned/``   x, y, t, p              frames n-1 → n
              ``/timestamp.txt``
============  ===================  ====================  ======================  ===============

(BS-ERGB: Tulyakov et al., "Time Lens++", CVPR 2022, where a sequence has one more frame
than event files; HS-ERGB: Tulyakov et al., "TimeLens", CVPR 2021, whose README says file n
holds the events between images n-1 and n, that x and y are to be divided by 32, and that
some folders have more frames than time stamps: the extra frames are ignored.)

:func:`open_ergb` gives an :class:`ErgbSequence`; ``seq.events_between(i)`` returns the
EVENT_DTYPE events between frame i and i+1 whatever the layout, decoded: x, y rounded from
the fixed point (``rint(v / 32)``, the published converters' rounding), events outside the
frame dropped, polarity 1 for ON, t in ns. Files listed in :data:`KNOWN_BROKEN` (files that
public HS-ERGB loaders exclude) are skipped: their interval reads as empty and is listed in
``seq.skipped``. Any other file that cannot be read raises :class:`ErgbError` naming it.
Nothing is cached: each call reads one file.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from teto_ros.datasets.source import DEFAULT_PACKET_NS, DatasetError, DatasetSource
from teto_ros.events.types import EVENT_DTYPE

__all__ = ["ErgbError", "ErgbSequence", "KNOWN_BROKEN", "LAYOUTS", "open_ergb", "FIXED_POINT"]

#: x and y are stored ×32 (5 fractional bits)
FIXED_POINT = 32


class ErgbError(DatasetError):
    """A BS-/HS-ERGB file that cannot be read (the message names the file and what is wrong)."""


@dataclass(frozen=True)
class _Layout:
    image_dir: str
    event_dir: str
    keys: tuple[str, str, str, str]  # x, y, t, polarity
    file_offset: int  # the file holding frames i -> i+1 is number i + file_offset


LAYOUTS = {
    "bs_ergb": _Layout("images", "events", ("x", "y", "timestamp", "polarity"), 0),
    "hs_ergb": _Layout("images_corrected", "events_aligned", ("x", "y", "t", "p"), 1),
}

#: files skipped as known broken, by layout and sequence folder name (the lists public
#: HS-ERGB evaluation loaders exclude; file 000000 of HS-ERGB holds the time before the first
#: frame, which no interval uses anyway)
KNOWN_BROKEN: dict[str, dict[str, tuple[int, ...]]] = {
    "bs_ergb": {},
    "hs_ergb": {
        "bridge_lake_01": (0,),
        "bridge_lake_03": (0,),
        "lake_01": (0,),
        "lake_03": (0,),
        "fountain_schaffhauserplatz_02": (0,),
        "spinning_umbrella": (0,),
        "confetti": (14, 16, 18, 39, 70, 75, 82, 132, 170, 346, 349),
        "water_bomb_floor_01": (66, 85, 92, 101),
        "water_bomb_eth_01": (
            2592, 2620, 2628, 2639, 2645, 2649, 2660, 2664, 2666, 2668, 2676, 2677, 2679, 2680,
            2681, 2683, 2686, 2687, 2688, 2693, 2695, 2699, 2702, 2703, 2706, 2711, 2716, 2717,
            2718, 2775, 2785, 2793, 2794, 2797, 2799, 2808, 2809, 2815, 2822, 2823, 2824, 2825,
            2826, 2827, 2829, 2831, 2832, 2834, 2838, 2841, 2843, 2844, 2848, 2855, 2857, 2862,
            2867, 2871, 2873, 2877, 2885, 2887, 2889, 2894, 2897, 2901, 2910, 2927, 2935, 2936,
            2942,
        ),
    },
}


def decode_fixed_point(raw: np.ndarray) -> np.ndarray:
    """Pixel coordinates (int64) from ×32 fixed-point values.

    Args:
        raw: stored coordinates; unsigned 16-bit values of 2^15 and above are negative
            numbers that wrapped (two's complement), signed ones are taken as they are.

    Returns:
        ``rint(v / 32)`` as int64 (may be negative or beyond the frame).
    """
    v = np.asarray(raw)
    if v.dtype == np.uint16:
        v = v.view(np.int16)
    return np.rint(v.astype(np.float64) / FIXED_POINT).astype(np.int64)


def _read_times(path: Path) -> np.ndarray:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ErgbError(f"{path}: cannot read frame times ({exc})") from None
    vals = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        try:
            vals.append(float(line.split()[0]))
        except ValueError:
            raise ErgbError(f"{path}:{n}: not a time stamp in µs: {line[:40]!r}") from None
    t = np.rint(np.asarray(vals, np.float64) * 1000.0).astype(np.int64)
    if t.size > 1 and np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ErgbError(f"{path}:{k + 2}: frame times do not increase ({t[k]} then {t[k + 1]} ns)")
    return t


class ErgbSequence:
    """One BS-ERGB or HS-ERGB sequence (use :func:`open_ergb`).

    Attributes: ``root``, ``layout``, ``width``, ``height``, ``times_ns`` (frame times),
    ``skipped`` (the event files skipped so far as known broken, by number).
    """

    def __init__(self, root: str | os.PathLike, layout: str = "bs_ergb",
                 known_broken: dict[str, tuple[int, ...]] | None = None) -> None:
        if layout not in LAYOUTS:
            raise ErgbError(f"unknown ERGB layout {layout!r}; choose one of {sorted(LAYOUTS)}")
        self.root = Path(root)
        self.layout = layout
        self._lay = LAYOUTS[layout]
        if not self.root.is_dir():
            raise FileNotFoundError(f"{layout} sequence folder not found: {self.root}")
        img_dir = self.root / self._lay.image_dir
        self._ev_dir = self.root / self._lay.event_dir
        for d in (img_dir, self._ev_dir):
            if not d.is_dir():
                raise ErgbError(f"{self.root}: no {d.name}/ folder (not a {layout} sequence)")
        self._images = sorted(img_dir.glob("*.png"))
        if not self._images:
            raise ErgbError(f"{img_dir}: no .png frames")
        ts = [img_dir / n for n in ("timestamp.txt", "timestamps.txt") if (img_dir / n).is_file()]
        if not ts:
            raise ErgbError(f"{img_dir}: no timestamp.txt")
        times = _read_times(ts[0])
        n = min(len(times), len(self._images))
        if n < 1:
            raise ErgbError(f"{ts[0]}: no frame times")
        self.times_ns = times[:n]
        first = self._read_png(self._images[0])
        self.height, self.width = int(first.shape[0]), int(first.shape[1])
        broken = KNOWN_BROKEN[layout] if known_broken is None else known_broken
        self._broken = frozenset(broken.get(self.root.name, ()))
        self.skipped: list[int] = []

    def __len__(self) -> int:
        return int(self.times_ns.shape[0])

    def __repr__(self) -> str:
        return f"ErgbSequence({str(self.root)!r}, {self.layout}, {len(self)} frames, " \
               f"{self.width}x{self.height})"

    def _index(self, i: int, n: int, what: str) -> int:
        i = int(i)
        if not 0 <= i < n:
            raise IndexError(f"{self.root}: {what} {i} out of range [0, {n - 1}]")
        return i

    def _read_png(self, path: Path) -> np.ndarray:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise ErgbError(f"{path}: not a readable PNG image (missing, truncated or corrupted)")
        return img

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as (H, W, 3) uint8 RGB."""
        path = self._images[self._index(i, len(self), "frame")]
        img = self._read_png(path)
        if img.shape[:2] != (self.height, self.width):
            raise ErgbError(f"{path}: frame is {img.shape[1]}x{img.shape[0]}, the sequence is "
                            f"{self.width}x{self.height}")
        return np.ascontiguousarray(img[..., ::-1])

    def image_time_ns(self, i: int) -> int:
        """Time of frame ``i`` in ns (the file's µs × 1000)."""
        return int(self.times_ns[self._index(i, len(self), "frame")])

    def event_file(self, i: int) -> Path:
        """The npz file that holds the events between frame ``i`` and ``i + 1``."""
        i = self._index(i, len(self) - 1, "interval")
        return self._ev_dir / f"{i + self._lay.file_offset:06d}.npz"

    def is_skipped(self, i: int) -> bool:
        """Whether interval ``i``'s file is a known-broken one (read as empty)."""
        return self._index(i, len(self) - 1, "interval") + self._lay.file_offset in self._broken

    def events_between(self, i: int) -> np.ndarray:
        """EVENT_DTYPE events between frame ``i`` and ``i + 1``, time-sorted.

        Args:
            i: interval number, 0 <= i < len(seq) - 1.

        Returns:
            The decoded events (empty for a known-broken file, which is added to ``skipped``).
        """
        path = self.event_file(i)
        number = i + self._lay.file_offset
        if number in self._broken:
            if number not in self.skipped:
                self.skipped.append(number)
            return np.zeros(0, EVENT_DTYPE)
        return self._read_events(path)

    def _read_events(self, path: Path) -> np.ndarray:
        kx, ky, kt, kp = self._lay.keys
        if not path.is_file():
            raise ErgbError(f"{path}: event file missing")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in (kx, ky, kt, kp) if k not in z.files]
                if missing:
                    raise ErgbError(f"{path}: no key(s) {', '.join(missing)} (keys: "
                                    f"{', '.join(z.files) or 'none'}; layout {self.layout})")
                x, y, t, p = (z[k] for k in (kx, ky, kt, kp))
        except ErgbError:
            raise
        except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
            why = f"{type(exc).__name__}: {exc}"
            raise ErgbError(f"{path}: corrupted event file ({why})") from None
        arrs = {kx: x, ky: y, kt: t, kp: p}
        for k, a in arrs.items():
            if a.ndim != 1:
                raise ErgbError(f"{path}: key {k} has shape {a.shape}, expected 1-D")
        lens = {k: a.shape[0] for k, a in arrs.items()}
        if len(set(lens.values())) != 1:
            raise ErgbError(f"{path}: keys have different lengths {lens}")
        xi, yi = decode_fixed_point(x), decode_fixed_point(y)
        keep = (xi >= 0) & (xi < self.width) & (yi >= 0) & (yi < self.height)
        ev = np.empty(int(keep.sum()), EVENT_DTYPE)
        ev["x"] = xi[keep]
        ev["y"] = yi[keep]
        ev["polarity"] = np.asarray(p)[keep] > 0
        ev["t"] = np.rint(np.asarray(t, np.float64)[keep] * 1000.0).astype(np.int64) \
            if t.dtype.kind == "f" else np.asarray(t, np.int64)[keep] * 1000
        if ev.shape[0] > 1 and np.any(ev["t"][1:] < ev["t"][:-1]):
            ev = ev[np.argsort(ev["t"], kind="stable")]
        return ev

    def iter_events(self):
        """Every interval's events in order (one file in memory at a time)."""
        for i in range(len(self) - 1):
            yield self.events_between(i)

    def as_source(self, packet_ns: int = DEFAULT_PACKET_NS, images: bool = True) -> DatasetSource:
        """The sequence as a bag-like source (events + frames), for ``teto track``.

        Args:
            packet_ns: event time per EventPacket message.
            images: also stream the frames on ``/camera/image``.

        Returns:
            A :class:`DatasetSource`.
        """
        n = len(self)

        def frames():
            for i in range(n):
                yield self.image_time_ns(i), self.image(i)

        return DatasetSource(self.root, self.width, self.height, self.iter_events,
                             frames if images else None,
                             span_ns=(int(self.times_ns[0]), int(self.times_ns[-1])),
                             n_images=n, packet_ns=packet_ns)


def open_ergb(root: str | os.PathLike, layout: str = "bs_ergb",
              known_broken: dict[str, tuple[int, ...]] | None = None) -> ErgbSequence:
    """Open one BS-ERGB (``layout="bs_ergb"``) or HS-ERGB (``"hs_ergb"``) sequence folder.

    Args:
        root: the sequence folder (holding ``images/`` + ``events/`` or ``images_corrected/``
            + ``events_aligned/``).
        layout: ``"bs_ergb"`` or ``"hs_ergb"``.
        known_broken: ``{sequence folder name: (file numbers, ...)}`` to skip instead of
            :data:`KNOWN_BROKEN`.

    Returns:
        An :class:`ErgbSequence`.
    """
    return ErgbSequence(root, layout, known_broken)
