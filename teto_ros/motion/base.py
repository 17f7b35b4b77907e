"""Estimator interface, output types and the backend registry.

Every motion backend (``classical``, ``teto``, ...) subclasses :class:`Estimator` and
registers itself with :func:`register_backend`. A caller does::

    est = get_backend("classical", **cfg)
    est.reset(width, height)
    ids = est.add_queries([[10.0, 20.0]], t_ns=t0)      # optional user queries
    out = est.step(stack, t_ns)                          # stack: (H, W, B) float32
    out.flow, out.flow_ref, out.tracks, out.timing

Contract (see docs/ARCHITECTURE.md and docs/motion.md):

- ``step`` is called with event stacks in increasing time order. ``out.flow`` is the
  dense flow (H, W, 2) float32 in pixels, (dx, dy), from the previous output time to
  ``out.t_ns`` (zeros on the first step). ``out.flow_ref`` is the flow accumulated from
  the reference time ``out.t_ref_ns`` to ``out.t_ns`` (``None`` when the backend does not
  provide one). ``out.tracks`` holds the current query set at ``out.t_ns``.
  ``out.timing`` maps stage names to seconds (at least ``"total"``).
- Queries are owned by a :class:`teto_ros.motion.queries.QueryManager` (``est.queries``);
  ``add_queries`` / ``remove_queries`` delegate to it and re-seeding is done by it.

Backends are imported lazily by name (``_LAZY_BACKENDS``) so a failing import of one
backend (e.g. the learned one without its torch model files) never breaks the others.
"""

from __future__ import annotations

import importlib
import inspect
import time
import types
import typing
from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import numpy as np

from teto_ros.motion.queries import QueryManager

__all__ = [
    "MotionInputError",
    "BackendError",
    "BackendOptionError",
    "TrackSet",
    "MotionOutput",
    "StackSpec",
    "Estimator",
    "register_backend",
    "get_backend",
    "check_backend",
    "available_backends",
    "ESTIMATORS_BUILT",
    "check_stack",
    "accumulate_flow",
    "Timer",
]


class MotionInputError(ValueError):
    """Bad input to an estimator (wrong stack shape/dtype, bad query coordinates, ...)."""


class BackendError(ValueError):
    """Unknown backend name, or a backend that failed to import / construct."""


class BackendOptionError(BackendError, MotionInputError):
    """A backend option that is unknown or out of range (every backend raises this one type;
    it is both a :class:`BackendError` and a :class:`MotionInputError`)."""


# --------------------------------------------------------------------------- types


@dataclass
class TrackSet:
    """Tracks of the current query set at one time.

    ids (N,) uint32, xy (N, 2) float32 (x = column, y = row, pixels), visible (N,) bool,
    confidence (N,) float32 in [0, 1], age (N,) uint32 (number of steps since the query
    was added).
    """

    ids: np.ndarray
    xy: np.ndarray
    visible: np.ndarray
    confidence: np.ndarray
    age: np.ndarray

    def __post_init__(self) -> None:
        self.ids = np.ascontiguousarray(self.ids, dtype=np.uint32).reshape(-1)
        n = self.ids.shape[0]
        self.xy = np.ascontiguousarray(self.xy, dtype=np.float32).reshape(n, 2)
        self.visible = np.ascontiguousarray(self.visible, dtype=bool).reshape(n)
        self.confidence = np.ascontiguousarray(self.confidence, dtype=np.float32).reshape(n)
        self.age = np.ascontiguousarray(self.age, dtype=np.uint32).reshape(n)

    @classmethod
    def empty(cls) -> "TrackSet":
        """A set with no tracks.

        Returns:
            A :class:`TrackSet` of length 0 with correctly typed, empty arrays.
        """
        return cls(
            ids=np.zeros(0, np.uint32),
            xy=np.zeros((0, 2), np.float32),
            visible=np.zeros(0, bool),
            confidence=np.zeros(0, np.float32),
            age=np.zeros(0, np.uint32),
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def select(self, ids) -> "TrackSet":
        """The subset with the given ids (in the order given; unknown ids are dropped).

        Args:
            ids: track ids (any integer array-like).

        Returns:
            A new :class:`TrackSet` (copies of the selected rows).
        """
        ids = np.asarray(ids, dtype=np.uint32).reshape(-1)
        idx = self.index_of(ids)
        idx = idx[idx >= 0]
        return TrackSet(self.ids[idx], self.xy[idx], self.visible[idx], self.confidence[idx],
                        self.age[idx])

    def index_of(self, ids) -> np.ndarray:
        """Positions of ``ids`` in this set.

        Args:
            ids: track ids (any integer array-like).

        Returns:
            (len(ids),) int64 row indices, -1 for ids not present.
        """
        ids = np.asarray(ids, dtype=np.uint32).reshape(-1)
        if len(self) == 0:
            return np.full(ids.shape[0], -1, np.int64)
        order = np.argsort(self.ids, kind="stable")
        p = np.clip(np.searchsorted(self.ids[order], ids), 0, len(self) - 1)
        idx = order[p]
        return np.where(self.ids[idx] == ids, idx, -1).astype(np.int64)

    def copy(self) -> "TrackSet":
        """A deep copy.

        Returns:
            A :class:`TrackSet` whose arrays are copies of this one's.
        """
        return TrackSet(self.ids.copy(), self.xy.copy(), self.visible.copy(),
                        self.confidence.copy(), self.age.copy())


@dataclass
class MotionOutput:
    """One estimator output (see module docstring for the meaning of each field)."""

    t_ns: int
    flow: np.ndarray
    flow_ref: np.ndarray | None
    t_ref_ns: int
    tracks: TrackSet
    timing: dict[str, float] = field(default_factory=dict)


class StackSpec(NamedTuple):
    """What stack the pipeline would have built: the newest ``n`` events in ``bins``
    exponential bins, accumulated by ``mode`` ("sum" or "latest"). An ``events_only``
    estimator gets this with the events instead of the stack."""

    n: int
    bins: int
    mode: str


# --------------------------------------------------------------------------- helpers


def check_stack(stack, width: int | None = None, height: int | None = None,
                where: str = "stack") -> np.ndarray:
    """Validate an event stack and return it as a (H, W, B) float32 array.

    A (H, W) array is accepted as a one-bin stack.

    Args:
        stack: the event stack (array-like, numeric).
        width: expected width; checked together with ``height`` when both are given.
        height: expected height.
        where: what to name in error messages.

    Returns:
        The stack as a (H, W, B) float32 array (no copy when it already is one).

    Raises:
        MotionInputError: wrong rank, no bins, a geometry other than ``width`` x ``height``,
            or a non-numeric dtype.
    """
    arr = np.asarray(stack)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3:
        raise MotionInputError(
            f"{where}: expected an (H, W, B) event stack, got shape {arr.shape}")
    if arr.shape[2] < 1:
        raise MotionInputError(f"{where}: event stack has no bins (shape {arr.shape})")
    if height is not None and width is not None and arr.shape[:2] != (height, width):
        raise MotionInputError(
            f"{where}: stack is {arr.shape[1]}x{arr.shape[0]} (WxH) but the estimator was reset "
            f"to {width}x{height}"
        )
    if not np.issubdtype(arr.dtype, np.number):
        raise MotionInputError(f"{where}: stack dtype {arr.dtype} is not numeric")
    return np.asarray(arr, dtype=np.float32)


def accumulate_flow(flow_ref: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Compose flow from the reference time with the newest step flow.

    ``flow_ref`` maps a pixel p at t_ref to p + flow_ref(p) at the previous output time;
    ``flow`` maps q at the previous output time to q + flow(q). The result maps p at t_ref
    to the current time: ``flow_ref(p) + flow(p + flow_ref(p))`` (bilinear sampling, with
    border clamping).

    Args:
        flow_ref: (H, W, 2) float32 flow from t_ref to the previous output time.
        flow: (H, W, 2) float32 flow from the previous output time to now.

    Returns:
        (H, W, 2) float32 flow from t_ref to now.

    Raises:
        MotionInputError: the two shapes differ or are not (H, W, 2).
    """
    import cv2

    flow = np.ascontiguousarray(flow, dtype=np.float32)
    flow_ref = np.ascontiguousarray(flow_ref, dtype=np.float32)
    if flow.shape != flow_ref.shape or flow.ndim != 3 or flow.shape[2] != 2:
        raise MotionInputError(f"accumulate_flow: shapes {flow_ref.shape} and {flow.shape} must "
                               "be equal (H, W, 2)")
    if hasattr(cv2, "WARP_RELATIVE_MAP"):  # OpenCV >= 4.10: map = offsets, no grid needed
        sampled = cv2.remap(
            flow, flow_ref, None, interpolation=cv2.INTER_LINEAR | cv2.WARP_RELATIVE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
    else:  # pragma: no cover - older OpenCV
        h, w = flow.shape[:2]
        gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
        sampled = cv2.remap(
            flow, gx + flow_ref[..., 0], gy + flow_ref[..., 1], interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
    return flow_ref + sampled


class Timer:
    """Collects stage timings: ``with timer("stage"): ...``; ``timer.timing`` dict (seconds)."""

    def __init__(self) -> None:
        self.timing: dict[str, float] = {}
        self._t0 = time.perf_counter()
        self._stage: str | None = None
        self._ts = 0.0

    def __call__(self, stage: str) -> "Timer":
        self._stage = stage
        return self

    def __enter__(self) -> "Timer":
        self._ts = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        assert self._stage is not None
        self.timing[self._stage] = (self.timing.get(self._stage, 0.0)
                                    + time.perf_counter() - self._ts)
        self._stage = None

    def finish(self) -> dict[str, float]:
        """Close the timing: ``"total"`` = seconds since the timer was made.

        Returns:
            The ``timing`` dict (stage name -> seconds), ``"total"`` included.
        """
        self.timing["total"] = time.perf_counter() - self._t0
        return self.timing


# --------------------------------------------------------------------------- interface


class Estimator(ABC):
    """Base class of every motion backend.

    Subclasses set ``name``, implement :meth:`reset` (calling ``super().reset``) and
    :meth:`step`. Query handling: ``self.queries`` is a :class:`QueryManager`; a backend
    propagates ``self.queries.xy`` each step, calls ``self.queries.update(...)`` with the
    new positions/visibility/confidence and then ``self.queries.reseed(...)``, and returns
    ``self.queries.trackset()``. Bad options or inputs raise :class:`MotionInputError`; a
    backend that cannot be built (missing weights, import failure) :class:`BackendError`.

    Args:
        queries: the query manager to use; None makes one from ``query_cfg``.
        **query_cfg: :class:`QueryManager` keyword arguments.
    """

    name: str = "base"
    # False: the caller does not use ``out.flow_ref`` (the live node never publishes it), so a
    # backend may skip composing it and return None; when it is wanted again the reference
    # restarts at that output. Backends that get it for free ignore this.
    want_flow_ref: bool = True
    # True: the backend builds what it needs from the events; the pipeline then calls
    # ``step(None, t_ns, events=..., stack_spec=StackSpec(...))`` and builds no stack
    events_only: bool = False

    #: the keyword options accepted through ``**kwargs`` of ``__init__`` (None: the
    #: QueryManager's, which the base ``__init__`` passes on); see :meth:`option_schema`
    extra_options: tuple[str, ...] | None = None

    def __init__(self, queries: QueryManager | None = None, **query_cfg) -> None:
        ESTIMATORS_BUILT[type(self).__name__] += 1
        self.queries: QueryManager = queries if queries is not None else QueryManager(**query_cfg)
        self.width: int | None = None
        self.height: int | None = None

    # -- options, checked without building anything
    @classmethod
    def option_schema(cls) -> dict[str, Any]:
        """The options ``__init__`` takes: name -> type hint (``Any`` where none is declared).

        Read from the signature: its named parameters (not ``queries`` / ``model``: objects,
        never options) and :attr:`extra_options` where it takes ``**kwargs``.

        Returns:
            ``{option name: type hint}``.
        """
        schema, var_kw = _signature_options(cls.__init__)
        schema.pop("queries", None)
        schema.pop("model", None)
        if var_kw:
            qm, _ = _signature_options(QueryManager.__init__)
            extra = tuple(qm) if cls.extra_options is None else cls.extra_options
            for k in extra:
                schema.setdefault(k, qm.get(k, Any))
        return schema

    @classmethod
    def check_options(cls, options: dict[str, Any]) -> None:
        """Refuse options this backend would refuse, cheaply and without building it.

        The base check: every name is in :meth:`option_schema` and every value fits its type
        hint (bool, int, float, str and their unions with None; other hints are not checked).
        A backend with further rules (value ranges, files) extends it.

        Args:
            options: the keyword options of a build.

        Raises:
            BackendOptionError: an unknown option or a value of the wrong type.
        """
        schema = cls.option_schema()
        unknown = sorted(k for k in options if k not in schema)
        if unknown:
            raise BackendOptionError(f"{cls.name}: unknown option(s) {', '.join(unknown)}")
        for k, v in options.items():
            if not _fits(v, schema[k]):
                raise BackendOptionError(
                    f"{cls.name}: option {k} must be {_hint_name(schema[k])}, got {v!r}")

    # -- lifecycle
    @abstractmethod
    def reset(self, width: int, height: int) -> None:
        """Forget all state for a new stream of the given geometry (keeps no queries).

        Args:
            width: image width in pixels (> 0).
            height: image height in pixels (> 0).

        Raises:
            MotionInputError: a bad geometry.
        """
        width, height = int(width), int(height)
        if width <= 0 or height <= 0:
            raise MotionInputError(f"{self.name}.reset: bad geometry {width}x{height}")
        self.width, self.height = width, height
        self.queries.reset(width, height)

    @abstractmethod
    def step(self, stack: np.ndarray | None, t_ns: int, events: np.ndarray | None = None,
             stack_spec: StackSpec | None = None) -> MotionOutput:
        """Process the event stack ending at ``t_ns`` and return the output for ``t_ns``.

        Args:
            stack: the (H, W, B) float32 event stack, or None for an ``events_only`` backend.
            t_ns: the output time (ns of sensor time), increasing from call to call.
            events: the stack's events (EVENT_DTYPE, oldest first), when the caller has them.
            stack_spec: with ``stack=None``: the stack the events stand for.

        Returns:
            The :class:`MotionOutput` at ``t_ns``.

        Raises:
            MotionInputError: bad input (shape, geometry, time order).
        """

    def close(self) -> None:
        """Release what the backend holds (a child process, device memory). Default: nothing."""

    def warmup(self) -> None:
        """Load / compile what the first real step would (kernels, OpenCV objects), so that
        the first output of a live stream is not late. May leave the estimator reset to a
        tiny stream: call :meth:`reset` before real use. Default: nothing."""

    def events_needed(self, n: int, nbins: int) -> int:
        """How many of the newest of the stack's ``n`` events ``step`` reads (``events=``).

        A backend that reads fewer (``classical``: its largest stack channel) says so, and the
        pipeline copies only those out of the buffer.

        Args:
            n: events in the stack.
            nbins: stack bins.

        Returns:
            The number of newest events read (``n`` by default).
        """
        return int(n)

    # -- queries
    def add_queries(self, xy, t_ns: int | None = None) -> np.ndarray:
        """Add user queries: kept until removed (reported ``visible=False`` while lost).

        Args:
            xy: (N, 2) query positions, (x, y) pixels.
            t_ns: the time they refer to (ns of sensor time), if known.

        Returns:
            (N,) uint32 ids of the new queries.

        Raises:
            QueryError: bad coordinates (shape, not finite, outside the image).
        """
        return self.queries.add(xy, t_ns=t_ns, user=True)

    def remove_queries(self, ids) -> int:
        """Remove queries by id (unknown ids are ignored).

        Args:
            ids: query ids (any integer array-like).

        Returns:
            How many queries were removed.
        """
        return self.queries.remove(ids)

    def _require_reset(self) -> None:
        if self.width is None or self.height is None:
            raise MotionInputError(f"{self.name}: step() called before reset(width, height)")


def _signature_options(fn: Callable) -> tuple[dict[str, Any], bool]:
    """``fn``'s named parameters after the first (``self``): name -> type hint (``Any`` where
    none is declared), and whether it takes ``**kwargs``."""
    try:
        hints = typing.get_type_hints(fn)
    except Exception:  # an annotation that does not resolve: names only
        hints = {}
    named: dict[str, Any] = {}
    var_kw = False
    for p in list(inspect.signature(fn).parameters.values())[1:]:
        if p.kind is p.VAR_KEYWORD:
            var_kw = True
        elif p.kind is not p.VAR_POSITIONAL:
            named[p.name] = hints.get(p.name, Any)
    return named, var_kw


def _fits(value: Any, hint: Any) -> bool:
    """Whether ``value`` (from JSON or YAML) fits the simple type ``hint``."""
    if hint is Any:
        return True
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return any(_fits(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return (isinstance(value, int) and not isinstance(value, bool)) or (
            isinstance(value, float) and value.is_integer())
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    return True  # tuples, lists, objects: the backend checks them when it builds


def _hint_name(hint: Any) -> str:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_hint_name(h) for h in typing.get_args(hint))
    return "null" if hint is type(None) else getattr(hint, "__name__", str(hint))


# --------------------------------------------------------------------------- registry

#: estimators constructed in this process, by class name (validation must build none)
ESTIMATORS_BUILT: Counter = Counter()

_REGISTRY: dict[str, Callable[..., Estimator]] = {}
# Backends imported on demand, by name -> module. A module registers itself on import.
_LAZY_BACKENDS: dict[str, str] = {
    "classical": "teto_ros.motion.classical",
    "teto": "teto_ros.motion.teto_backend",
    "zero": "teto_ros.motion.zero",
}
_IMPORT_ERRORS: dict[str, str] = {}


def register_backend(name: str):
    """Class/factory decorator: ``@register_backend("classical") class Classical(Estimator)``.

    Args:
        name: the backend name :func:`get_backend` will know it by; a class that keeps the
            base ``name`` gets this one.

    Returns:
        The decorator (it registers and returns the factory unchanged).
    """

    def deco(factory):
        _REGISTRY[name] = factory
        if isinstance(factory, type) and getattr(factory, "name", "base") == "base":
            factory.name = name
        return factory

    return deco


def _try_import(name: str) -> None:
    if name in _REGISTRY or name not in _LAZY_BACKENDS:
        return
    try:
        importlib.import_module(_LAZY_BACKENDS[name])
    except Exception as exc:  # a broken backend must not break the others
        _IMPORT_ERRORS[name] = f"{type(exc).__name__}: {exc}"


def available_backends() -> list[str]:
    """Names of the backends that import cleanly (tries every known lazy backend).

    Returns:
        The sorted names of the registered backends.
    """
    for name in _LAZY_BACKENDS:
        _try_import(name)
    return sorted(_REGISTRY)


def get_backend(name: str, **cfg) -> Estimator:
    """Construct the backend ``name``.

    Args:
        name: a registered backend ("classical", "teto", ...).
        **cfg: the backend's keyword configuration (options and ``queries``).

    Returns:
        The estimator (call :meth:`Estimator.reset` before stepping it).

    Raises:
        BackendError: unknown name or a backend that failed to import or to build.
        MotionInputError: bad options.
    """
    return _factory(name)(**cfg)


def _factory(name: str) -> Callable[..., Estimator]:
    _try_import(name)
    if name not in _REGISTRY:
        if name in _IMPORT_ERRORS:
            raise BackendError(f"motion backend {name!r} failed to import: {_IMPORT_ERRORS[name]}")
        known = sorted(set(_REGISTRY) | set(_LAZY_BACKENDS))
        raise BackendError(f"unknown motion backend {name!r}; known: {', '.join(known)}")
    return _REGISTRY[name]


def check_backend(name: str, options: dict[str, Any]) -> None:
    """Check a backend name and its options without building the backend.

    Args:
        name: a registered backend name.
        options: the keyword options :func:`get_backend` would get (not ``queries``).

    Raises:
        BackendError: unknown name, a backend that failed to import, or refused options
            (:class:`BackendOptionError`; see :meth:`Estimator.check_options`).
    """
    factory = _factory(name)
    if isinstance(factory, type) and issubclass(factory, Estimator):
        factory.check_options(dict(options))
