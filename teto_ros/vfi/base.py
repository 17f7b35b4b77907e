"""Frame-interpolation interface: intervals, the interpolator base class and its registry.

An :class:`Interval` is one pair of consecutive input frames with the events between them;
an :class:`Interpolator` turns it into frames at any target times inside it::

    interp = make_interpolator("splat")
    frames = interp.interpolate(interval, targets_ns)   # one (H, W, 3) uint8 per target
    interp.close()

Backends register a factory with :func:`register_interpolator`. The ``diffusion`` backend
(TETO-VFI, :mod:`teto_ros.vfi.diffusion`) and the weight-free ones are imported lazily by
name (``_LAZY``), so a missing optional dependency of one (diffusers) never breaks the others;
its import error is reported when that backend is asked for.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from teto_ros.events.types import EVENT_DTYPE

__all__ = [
    "VfiError",
    "Interval",
    "Interpolator",
    "register_interpolator",
    "make_interpolator",
    "available_interpolators",
    "target_times",
    "check_targets",
]


class VfiError(ValueError):
    """Bad input to frame interpolation (frames, stamps, events) or a backend that cannot run
    (unknown name, missing weights); the message names what was wrong and where."""


def _check_frame(frame, what: str) -> np.ndarray:
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        raise VfiError(f"{what}: frames must be uint8, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise VfiError(f"{what}: expected an (H, W, 3) or (H, W) frame, got shape {a.shape}")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise VfiError(f"{what}: frame of shape {a.shape} is too small")
    return a


def _check_events(ev, what: str) -> np.ndarray:
    if ev is None:
        return np.zeros(0, EVENT_DTYPE)
    ev = np.asarray(ev)
    if ev.dtype != np.dtype(EVENT_DTYPE):
        raise VfiError(f"{what}: events must have EVENT_DTYPE {EVENT_DTYPE}, got {ev.dtype}")
    if ev.ndim != 1:
        raise VfiError(f"{what}: events must be a 1-D array, got shape {ev.shape}")
    if ev.size > 1 and bool(np.any(np.diff(ev["t"]) < 0)):
        i = int(np.flatnonzero(np.diff(ev["t"]) < 0)[0])
        raise VfiError(
            f"{what}: event times are not sorted (event {i + 1} at {int(ev['t'][i + 1])} ns "
            f"follows {int(ev['t'][i])} ns)"
        )
    return ev


@dataclass
class Interval:
    """One pair of consecutive input frames and the events between them.

    Attributes:
        frame0: (H, W, 3) uint8 (or (H, W) mono) frame at ``t0_ns``, in the input's channel
            order (rgb8 or bgr8: backends treat channels alike and return the same order).
        frame1: the frame at ``t1_ns``, same shape.
        t0_ns: time of ``frame0`` (ns) in the clock of the events.
        t1_ns: time of ``frame1`` (ns), ``> t0_ns``.
        events: ``EVENT_DTYPE`` events with ``t`` in ``[t0_ns, t1_ns]``, time-sorted, in image
            coordinates (the frames' pixel grid).
        width: image width (the frames' and the events' geometry).
        height: image height.
        events_before: optional context, the events just before ``t0_ns`` (oldest first; a
            few window lengths are enough). Used for the event images and masks at the
            boundary; ``None`` (live use: nothing before the stream) is allowed.
        events_after: optional context, the events just after ``t1_ns``.
    """

    frame0: np.ndarray
    frame1: np.ndarray
    t0_ns: int
    t1_ns: int
    events: np.ndarray
    width: int
    height: int
    events_before: np.ndarray | None = None
    events_after: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.frame0 = _check_frame(self.frame0, "interval frame0")
        self.frame1 = _check_frame(self.frame1, "interval frame1")
        self.t0_ns, self.t1_ns = int(self.t0_ns), int(self.t1_ns)
        self.width, self.height = int(self.width), int(self.height)
        if self.frame0.shape != self.frame1.shape:
            raise VfiError(
                f"interval at {self.t0_ns} ns: frame sizes differ: {self.frame0.shape} "
                f"and {self.frame1.shape}"
            )
        if self.frame0.shape[:2] != (self.height, self.width):
            raise VfiError(
                f"interval at {self.t0_ns} ns: frames are {self.frame0.shape[1]}x"
                f"{self.frame0.shape[0]} but the events' geometry is {self.width}x{self.height}"
            )
        if self.t1_ns <= self.t0_ns:
            raise VfiError(
                f"interval: frame stamps must increase, got t0 {self.t0_ns} ns and "
                f"t1 {self.t1_ns} ns"
            )
        where = f"interval [{self.t0_ns}, {self.t1_ns}] ns"
        self.events = _check_events(self.events, f"{where} events")
        self.events_before = _check_events(self.events_before, f"{where} events_before")
        self.events_after = _check_events(self.events_after, f"{where} events_after")
        for name in ("events", "events_before", "events_after"):
            ev = getattr(self, name)
            if ev.size and (int(ev["x"].max()) >= self.width or int(ev["y"].max()) >= self.height):
                raise VfiError(
                    f"{where} {name}: event outside the {self.width}x{self.height} image "
                    f"(max x {int(ev['x'].max())}, max y {int(ev['y'].max())})"
                )
        ev = self.events
        if ev.size and (int(ev["t"][0]) < self.t0_ns or int(ev["t"][-1]) > self.t1_ns):
            raise VfiError(
                f"{where}: events span [{int(ev['t'][0])}, {int(ev['t'][-1])}] ns, "
                "outside the interval"
            )

    @property
    def mono(self) -> bool:
        """True for single-channel frames."""
        return self.frame0.ndim == 2

    @property
    def duration_ns(self) -> int:
        """``t1_ns - t0_ns``."""
        return self.t1_ns - self.t0_ns

    def all_events(self) -> np.ndarray:
        """``events_before + events + events_after``, time-sorted (the context included)."""
        parts = [p for p in (self.events_before, self.events, self.events_after) if p.size]
        if not parts:
            return np.zeros(0, EVENT_DTYPE)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def tau(self, t_ns) -> np.ndarray:
        """Normalised time ``(t - t0) / (t1 - t0)`` of each target (float64 array)."""
        return (np.asarray(t_ns, np.float64) - self.t0_ns) / float(self.duration_ns)


def target_times(t0_ns: int, t1_ns: int, factor: int) -> list[int]:
    """The ``factor - 1`` new frame times strictly between two frames: ``t0 + i (t1 - t0) / K``
    for i = 1 .. K - 1, rounded down to whole ns (integer arithmetic, exact).

    Args:
        t0_ns: first frame time.
        t1_ns: second frame time (> t0_ns).
        factor: K >= 1 (1: no new frames).

    Returns:
        The target times in increasing order.
    """
    k = int(factor)
    if k < 1:
        raise VfiError(f"interpolation factor must be >= 1, got {factor}")
    t0, t1 = int(t0_ns), int(t1_ns)
    return [t0 + (i * (t1 - t0)) // k for i in range(1, k)]


def check_targets(interval: Interval, targets_ns: Sequence[int]) -> np.ndarray:
    """Validate target times (inside ``[t0, t1]``, increasing) and return them as int64.

    Args:
        interval: the interval the targets belong to.
        targets_ns: target times in ns.

    Returns:
        (K,) int64 array.
    """
    t = np.asarray(list(targets_ns), dtype=np.int64).reshape(-1)
    if t.size and (int(t.min()) < interval.t0_ns or int(t.max()) > interval.t1_ns):
        raise VfiError(
            f"target times [{int(t.min())}, {int(t.max())}] ns are outside the interval "
            f"[{interval.t0_ns}, {interval.t1_ns}] ns"
        )
    if t.size > 1 and bool(np.any(np.diff(t) <= 0)):
        raise VfiError("target times must be strictly increasing")
    return t


class Interpolator(ABC):
    """Base class of every interpolation backend.

    ``interpolate`` returns one frame per target time, each with the shape, dtype (uint8)
    and channel order of the interval's frames. A target equal to ``t0_ns`` / ``t1_ns`` gives
    that input frame. ``close`` releases resources (models, pools); the default does nothing.
    """

    name: str = "base"

    @abstractmethod
    def interpolate(self, interval: Interval, targets_ns: Sequence[int]) -> list[np.ndarray]:
        """The frames at ``targets_ns`` (increasing, inside the interval).

        Args:
            interval: the two boundary frames and the events between them.
            targets_ns: target times (ns, the events' clock).

        Returns:
            One uint8 frame per target, shaped like ``interval.frame0``.
        """

    def close(self) -> None:
        """Release resources (default: nothing)."""


_REGISTRY: dict[str, Callable[..., Interpolator]] = {}
_LAZY: dict[str, str] = {
    "splat": "teto_ros.vfi.splat",
    "blend": "teto_ros.vfi.splat",
    "frame_flow": "teto_ros.vfi.splat",
    "nearest": "teto_ros.vfi.splat",
    "diffusion": "teto_ros.vfi.diffusion",
}
_IMPORT_ERRORS: dict[str, str] = {}


def register_interpolator(name: str, factory: Callable[..., Interpolator] | None = None):
    """Register ``factory(**options) -> Interpolator`` under ``name``.

    Usable directly (``register_interpolator("x", make_x)``) or as a class decorator
    (``@register_interpolator("x")``).

    Args:
        name: the backend name (``--backend``).
        factory: a callable taking the backend's keyword options.

    Returns:
        The factory (so that the decorator form leaves the class unchanged).
    """

    def deco(f):
        _REGISTRY[name] = f
        if isinstance(f, type) and getattr(f, "name", "base") == "base":
            f.name = name
        return f

    return deco if factory is None else deco(factory)


def _try_import(name: str) -> None:
    if name in _REGISTRY or name not in _LAZY:
        return
    try:
        importlib.import_module(_LAZY[name])
    except Exception as exc:  # a broken optional backend must not break the others
        _IMPORT_ERRORS[name] = f"{type(exc).__name__}: {exc}"


def available_interpolators() -> list[str]:
    """Names of the known backends (registered or importable on demand)."""
    return sorted(set(_REGISTRY) | set(_LAZY))


def make_interpolator(name: str, **options) -> Interpolator:
    """Construct the interpolation backend ``name``.

    Args:
        name: ``splat``, ``blend``, ``frame_flow``, ``nearest``, ``diffusion`` or a
            registered name.
        **options: the backend's keyword options.

    Returns:
        The interpolator.
    """
    _try_import(name)
    if name not in _REGISTRY:
        if name in _IMPORT_ERRORS:
            raise VfiError(
                f"interpolation backend {name!r} failed to import: {_IMPORT_ERRORS[name]}"
            )
        raise VfiError(
            f"unknown interpolation backend {name!r}; "
            f"known: {', '.join(available_interpolators())}"
        )
    return _REGISTRY[name](**options)
