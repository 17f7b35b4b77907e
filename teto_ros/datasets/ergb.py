"""BS-ERGB and HS-ERGB (event + RGB frame-interpolation data sets) sequence reader.

Both store one sequence as a folder of PNG frames, a text file of frame times (µs, one per
line) and one ``%06d.npz`` event file per inter-frame interval, the events remapped into the
frame's geometry with sub-pixel precision. BS-ERGB stores x and y in ×32 fixed point as
16-bit integers (slightly negative coordinates wrap around; public loaders divide by 32, e.g.
``x / (19968 · W / H) · (W - 1)`` with 19968 = 32 · 624 for its 970x625 frames). For HS-ERGB
the data set's README says to divide by 32, while the public loaders (TimeLens' own sample
loader, TimeLens-XL and others) use the stored values as pixels; the scale is therefore taken
from the data: floating-point coordinates are pixels, integer ones are ×32 when the values
run past twice the frame size, pixels otherwise (decided once per sequence, on the first
event file read; ``coord_scale=`` fixes it). They differ in names and, importantly, in which
interval a file holds:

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
public BS-ERGB and HS-ERGB loaders exclude) are skipped: their interval reads as empty and is
listed in ``seq.skipped``. Any other file that cannot be read raises :class:`ErgbError` naming it.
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

__all__ = ["ErgbError", "ErgbSequence", "KNOWN_BROKEN", "LAYOUTS", "open_ergb", "FIXED_POINT",
           "guess_coord_scale"]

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
    coord_scale: int | None  # stored units per pixel (None: from the data, see above)


LAYOUTS = {
    "bs_ergb": _Layout("images", "events", ("x", "y", "timestamp", "polarity"), 0, FIXED_POINT),
    "hs_ergb": _Layout("images_corrected", "events_aligned", ("x", "y", "t", "p"), 1, None),
}

#: files skipped as known broken, by layout and sequence folder name (the lists public
#: evaluation loaders exclude: TimeLens-XL's BS-ERGB loader skips every sample that touches the
#: BS-ERGB files below; the HS-ERGB lists are those of public HS-ERGB loaders; file 000000 of
#: HS-ERGB holds the time before the first frame, which no interval uses anyway)
KNOWN_BROKEN: dict[str, dict[str, tuple[int, ...]]] = {
    "bs_ergb": {
        "basket_09": (31, 32, 33, 34),
        "may29_rooftop_handheld_02": (17, 70),
        "may29_rooftop_handheld_03": (306,),
        "may29_rooftop_handheld_05": (121,),
    },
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


def decode_fixed_point(raw: np.ndarray, scale: int = FIXED_POINT) -> np.ndarray:
    """Pixel coordinates (int64) from fixed-point values.

    Args:
        raw: stored coordinates; unsigned 16-bit values of 2^15 and above are negative
            numbers that wrapped (two's complement), signed ones are taken as they are.
        scale: stored units per pixel (32; 1 for values already in pixels).

    Returns:
        ``rint(v / scale)`` as int64 (may be negative or beyond the frame).
    """
    v = np.asarray(raw)
    if v.dtype == np.uint16:
        v = v.view(np.int16)
    return np.rint(v.astype(np.float64) / scale).astype(np.int64)


def guess_coord_scale(x: np.ndarray, y: np.ndarray, width: int, height: int) -> int:
    """Stored units per pixel of one event file: 1 for floats, 32 for integers that run past
    twice the frame (×32 fixed point), else 1.

    Args:
        x: stored x.
        y: stored y.
        width: frame width.
        height: frame height.

    Returns:
        1 or :data:`FIXED_POINT`.
    """
    if np.asarray(x).dtype.kind == "f" or np.asarray(x).size == 0:
        return 1
    xi, yi = decode_fixed_point(x, 1), decode_fixed_point(y, 1)
    return FIXED_POINT if xi.max() >= 2 * width or yi.max() >= 2 * height else 1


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
                 known_broken: dict[str, tuple[int, ...]] | None = None,
                 coord_scale: int | None = None) -> None:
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
        #: stored coordinate units per pixel (None until the first event file is read)
        self.coord_scale = coord_scale or self._lay.coord_scale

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
        if self.coord_scale is None:
            self.coord_scale = self._probe_scale(x, y)
        scale = self.coord_scale
        if x.dtype.kind == "f":
            xi = np.rint(np.asarray(x, np.float64) / scale).astype(np.int64)
            yi = np.rint(np.asarray(y, np.float64) / scale).astype(np.int64)
        else:
            xi, yi = decode_fixed_point(x, scale), decode_fixed_point(y, scale)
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

    def _probe_scale(self, x: np.ndarray, y: np.ndarray, n_files: int = 5) -> int:
        """Coordinate units per pixel from this file and up to ``n_files`` spread over the
        sequence (32 if any of them runs past twice the frame, see :func:`guess_coord_scale`).
        """
        if guess_coord_scale(x, y, self.width, self.height) == FIXED_POINT:
            return FIXED_POINT
        if x.dtype.kind == "f":
            return 1
        files = sorted(self._ev_dir.glob("*.npz"))
        kx, ky = self._lay.keys[:2]
        for f in files[::max(1, len(files) // n_files)][:n_files]:
            if f.stem.isdigit() and int(f.stem) in self._broken:
                continue
            try:
                with np.load(f, allow_pickle=False) as z:
                    fx, fy = z[kx], z[ky]
            except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError):
                continue  # the read of that interval reports it
            if guess_coord_scale(fx, fy, self.width, self.height) == FIXED_POINT:
                return FIXED_POINT
        return 1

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
              known_broken: dict[str, tuple[int, ...]] | None = None,
              coord_scale: int | None = None) -> ErgbSequence:
    """Open one BS-ERGB (``layout="bs_ergb"``) or HS-ERGB (``"hs_ergb"``) sequence folder.

    Args:
        root: the sequence folder (holding ``images/`` + ``events/`` or ``images_corrected/``
            + ``events_aligned/``).
        layout: ``"bs_ergb"`` or ``"hs_ergb"``.
        known_broken: ``{sequence folder name: (file numbers, ...)}`` to skip instead of
            :data:`KNOWN_BROKEN`.
        coord_scale: stored coordinate units per pixel (default: 32 for BS-ERGB, from the
            data for HS-ERGB).

    Returns:
        An :class:`ErgbSequence`.
    """
    return ErgbSequence(root, layout, known_broken, coord_scale)
