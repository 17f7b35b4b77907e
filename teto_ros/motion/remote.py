"""Run a motion backend in its own process: :class:`ProcessEstimator` (ROS-free).

Why: in the live node the event intake (rclpy take, CDR parse, decode: about a thousand
messages/s) and the estimator share one interpreter. Measured on the 2-core machine
(docs/nodes.md): every estimator stage, the pure-C OpenCV DIS included, ran markedly slower
inside the node than alone, while an identical estimator in a *separate* process kept its isolated
speed next to the running node. So the node runs the estimator in a child process and its worker
thread only waits for it (without holding the GIL).

:class:`ProcessEstimator` is an :class:`~teto_ros.motion.base.Estimator` like any other:
the pipeline calls ``reset`` / ``step`` / ``add_queries`` as usual and gets the same
:class:`MotionOutput` the in-process backend returns (bit-identical: the same code runs on
the same inputs; tested). Transport: the child is ``python -m teto_ros.motion.remote``
started with ``subprocess`` (no re-import of the caller's ``__main__``) and connected by a
socket pair carrying small pickled commands; events, stacks and flows travel through
anonymous shared memory (``memfd``, passed as file descriptors: nothing named to leak), so
per step only the event window is copied in and the flow copied out.

Faults: an exception in the backend comes back as the same exception type where it is one
of ours (``MotionInputError``, ``BackendError``), else as ``BackendError`` naming it; the
child keeps running. A child that dies (killed, crashed) is reported as ``BackendError``
once and restarted on the next call (``restarts`` counts it); the stream state of the
estimator (previous image, tracks) restarts with it. The child ignores SIGINT (a terminal's
Ctrl-C goes to the whole process group; the parent decides) and exits when the socket
closes, so it never outlives its parent.
"""

from __future__ import annotations

import mmap
import os
import pickle
import signal
import socket
import struct
import subprocess
import sys
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from teto_ros.events.types import EVENT_DTYPE
from teto_ros.motion.base import BackendError, BackendOptionError, Estimator, MotionInputError
from teto_ros.motion.base import MotionOutput, StackSpec, TrackSet

__all__ = ["ProcessEstimator"]

_ERRORS = {"MotionInputError": MotionInputError, "BackendError": BackendError,
           "BackendOptionError": BackendOptionError}


# --------------------------------------------------------------------------- commands
# what the parent sends; the child answers ("ok", reply) or ("error", (type name, message))


@dataclass(frozen=True)
class Init:
    """Build the estimator (reply: ``{"events_only": bool, "name": str}``)."""

    backend: str
    options: dict
    query_cfg: dict


@dataclass(frozen=True)
class Reset:
    """Reset to a stream of ``width`` x ``height``; with an fd,
    map the output buffer of ``out_size`` bytes."""

    width: int
    height: int
    out_size: int


@dataclass(frozen=True)
class MapBuffer:
    """Map the shared buffer ``which`` ("_ev" events, "_stack") of ``size`` bytes (fd attached)."""

    which: str
    size: int


@dataclass(frozen=True)
class EventsNeeded:
    """``est.events_needed(n, nbins)`` (reply: int)."""

    n: int
    nbins: int


@dataclass(frozen=True)
class Step:
    """One step on what the shared buffers hold (reply: times, timing and tracks; the flows
    are written to the output buffer)."""

    t_ns: int
    n_events: int
    has_events: bool
    stack_shape: tuple | None
    stack_spec: StackSpec | None
    want_flow_ref: bool


@dataclass(frozen=True)
class AddQueries:
    """``est.add_queries(xy, t_ns)`` (reply: ids)."""

    xy: np.ndarray
    t_ns: int | None


@dataclass(frozen=True)
class RemoveQueries:
    """``est.remove_queries(ids)`` (reply: count)."""

    ids: np.ndarray


@dataclass(frozen=True)
class Close:
    """Stop serving and exit."""
_HDR = struct.Struct("<Q")


# --------------------------------------------------------------------------- framing


def _send(sock: socket.socket, obj: Any, fds: list[int] | None = None) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    head = _HDR.pack(len(data))
    if fds:
        socket.send_fds(sock, [head], fds)
    else:
        sock.sendall(head)
    sock.sendall(data)


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise EOFError("peer closed the connection")
        got += k
    return bytes(buf)


def _recv(sock: socket.socket, max_fds: int = 0) -> tuple[Any, list[int]]:
    fds: list[int] = []
    if max_fds:
        head, fds, _, _ = socket.recv_fds(sock, _HDR.size, max_fds)
        if not head:
            raise EOFError("peer closed the connection")
        if len(head) < _HDR.size:
            head += _recv_exact(sock, _HDR.size - len(head))
    else:
        head = _recv_exact(sock, _HDR.size)
    (n,) = _HDR.unpack(head)
    return pickle.loads(_recv_exact(sock, n)), list(fds)


class _Shm:
    """An anonymous shared mapping (memfd) of ``size`` bytes; ``fd`` is passed to the child."""

    def __init__(self, size: int, fd: int | None = None) -> None:
        self.size = max(int(size), mmap.PAGESIZE)
        if fd is None:
            fd = os.memfd_create("teto_estimator", os.MFD_CLOEXEC)
            os.ftruncate(fd, self.size)
        self.fd = fd
        self.map = mmap.mmap(fd, self.size)

    def array(self, dtype, count: int, offset: int = 0) -> np.ndarray:
        return np.frombuffer(self.map, dtype=dtype, count=int(count), offset=int(offset))

    def close(self) -> None:
        try:
            self.map.close()
        except BufferError:  # a view is still alive somewhere: the mapping goes with it
            pass
        try:
            os.close(self.fd)
        except OSError:
            pass


# --------------------------------------------------------------------------- parent side


class ProcessEstimator(Estimator):
    """``backend`` (a registered name) built with ``options`` and a QueryManager made from
    ``query_cfg``, running in a child process. Same interface and outputs as the backend."""

    def __init__(self, backend: str, options: dict | None = None, query_cfg: dict | None = None,
                 python: str | None = None) -> None:
        # the queries live in the child; this QueryManager only keeps the interface complete
        super().__init__(**(query_cfg or {}))
        self.backend = str(backend)
        self.options = dict(options or {})
        self.query_cfg = dict(query_cfg or {})
        self.python = python or sys.executable
        self.name = self.backend
        self.restarts = 0
        self._lock = threading.RLock()
        self._proc: subprocess.Popen | None = None
        self._sock: socket.socket | None = None
        self._ev: _Shm | None = None
        self._out: _Shm | None = None
        self._stack: _Shm | None = None
        self._needed: dict = {}
        self.events_only = False
        self._start()

    # ------------------------------------------------------------------ process
    def _start(self) -> None:
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        try:
            self._proc = subprocess.Popen(
                [self.python, "-m", "teto_ros.motion.remote", str(child.fileno())],
                pass_fds=(child.fileno(),), env=env, stdin=subprocess.DEVNULL)
        finally:
            child.close()
        self._sock = parent
        self._needed = {}
        try:
            info = self._call(Init(self.backend, self.options, self.query_cfg))
        except BaseException:  # e.g. an unknown backend or bad options: no child left behind
            self._kill()
            raise
        self.events_only = bool(info["events_only"])
        self.name = str(info["name"])
        self._ev = self._out = self._stack = None  # the new child has none mapped
        if self.width is not None:
            self._reset_child(self.width, self.height)

    def _died(self) -> BackendError:
        code = self._proc.poll() if self._proc is not None else None
        self._kill()
        self.restarts += 1
        return BackendError(f"estimator process for backend {self.backend!r} died (exit code "
                            f"{code}); it restarts at the next step")

    def _call(self, cmd: Any, fds: list[int] | None = None) -> Any:
        with self._lock:
            if self._sock is None:
                self._start()
            try:
                _send(self._sock, cmd, fds)
                reply, _ = _recv(self._sock)
            except (EOFError, OSError) as exc:
                raise self._died() from exc
            status, payload = reply
            if status == "ok":
                return payload
            kind, message = payload
            raise _ERRORS.get(kind, BackendError)(message if kind in _ERRORS
                                                  else f"{kind}: {message}")

    def _kill(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.kill()
            try:
                self._proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:  # pragma: no cover
                pass
            self._proc = None
        for shm in (self._ev, self._out, self._stack):
            if shm is not None:
                shm.close()
        self._ev = self._out = self._stack = None

    def close(self) -> None:
        """Stop the child (asks it to exit, kills it after 5 s)."""
        with self._lock:
            if self._sock is not None and self._proc is not None and self._proc.poll() is None:
                try:
                    _send(self._sock, Close())
                    self._proc.wait(timeout=5.0)
                except (OSError, subprocess.TimeoutExpired):
                    pass
            self._kill()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self._kill()
        except Exception:
            pass

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    # ------------------------------------------------------------------ interface
    def reset(self, width: int, height: int) -> None:
        super().reset(width, height)
        with self._lock:
            if self._sock is None:
                self._start()  # maps the buffers and resets the child
            else:
                self._reset_child(self.width, self.height)

    def _reset_child(self, width: int, height: int) -> None:
        out_bytes = width * height * 2 * 4 * 2  # flow + flow_ref
        fds = []
        if self._out is None or self._out.size < out_bytes:
            if self._out is not None:
                self._out.close()
            self._out = _Shm(out_bytes)
            fds.append(self._out.fd)
        self._call(Reset(width, height, out_bytes if fds else 0), fds)

    def _ensure(self, which: str, nbytes: int) -> None:
        shm = getattr(self, which)
        if shm is not None and shm.size >= nbytes:
            return
        if shm is not None:
            shm.close()
        shm = _Shm(max(int(nbytes * 1.25), 1 << 20))
        setattr(self, which, shm)
        self._call(MapBuffer(which, shm.size), [shm.fd])

    def events_needed(self, n: int, nbins: int) -> int:
        key = (int(n), int(nbins))
        if key not in self._needed:
            self._needed[key] = int(self._call(EventsNeeded(key[0], key[1])))
        return self._needed[key]

    def step(self, stack: np.ndarray | None, t_ns: int, events: np.ndarray | None = None,
             stack_spec: StackSpec | None = None) -> MotionOutput:
        self._require_reset()
        with self._lock:
            if self._sock is None:  # died last time: a fresh child, reset to this stream
                self._start()
            n_ev = 0
            if events is not None:
                if events.dtype != EVENT_DTYPE:
                    raise MotionInputError(f"{self.name}.step: events must have EVENT_DTYPE, got "
                                           f"{events.dtype}")
                n_ev = int(events.shape[0])
                self._ensure("_ev", n_ev * EVENT_DTYPE.itemsize)
                # as bytes: numpy copies the packed 13-byte dtype field by field (far slower)
                ev_bytes = self._ev.array(np.uint8, n_ev * EVENT_DTYPE.itemsize)
                ev_bytes[:] = np.ascontiguousarray(events).view(np.uint8)
            stack_shape = None
            if stack is not None:
                stack = np.ascontiguousarray(stack, dtype=np.float32)
                stack_shape = stack.shape
                self._ensure("_stack", stack.nbytes)
                self._stack.array(np.float32, stack.size).reshape(stack.shape)[:] = stack
            r = self._call(Step(int(t_ns), n_ev, events is not None, stack_shape,
                                None if stack_spec is None else StackSpec(*stack_spec),
                                bool(self.want_flow_ref)))
            w, h = self.width, self.height
            npx2 = w * h * 2
            flow = self._out.array(np.float32, npx2).reshape(h, w, 2).copy()
            flow_ref = (self._out.array(np.float32, npx2, offset=npx2 * 4).reshape(h, w, 2).copy()
                        if r["has_flow_ref"] else None)
        ids, xy, vis, conf, age = r["tracks"]
        return MotionOutput(t_ns=r["t_ns"], flow=flow, flow_ref=flow_ref, t_ref_ns=r["t_ref_ns"],
                            tracks=TrackSet(ids, xy, vis, conf, age), timing=r["timing"])

    def add_queries(self, xy, t_ns: int | None = None) -> np.ndarray:
        return np.asarray(self._call(AddQueries(np.asarray(xy, np.float32), t_ns)), np.uint32)

    def remove_queries(self, ids) -> int:
        return int(self._call(RemoveQueries(np.asarray(ids, np.uint32))))


# --------------------------------------------------------------------------- child side


class _Server:
    """The child: one estimator, the shared buffers, one handler per command type."""

    def __init__(self) -> None:
        self.est: Estimator | None = None
        self.maps: dict[str, _Shm] = {}
        self.handlers = {Init: self.init, Reset: self.reset, MapBuffer: self.map,
                         EventsNeeded: self.events_needed,
                         Step: self.step, AddQueries: self.add_queries,
                         RemoveQueries: self.remove_queries}

    def _map(self, which: str, size: int, fd: int) -> None:
        if which in self.maps:
            self.maps[which].close()
        self.maps[which] = _Shm(size, fd)

    def init(self, cmd: Init, fds: list[int]) -> Any:
        from teto_ros.motion.base import get_backend
        from teto_ros.motion.queries import QueryManager

        self.est = get_backend(cmd.backend, queries=QueryManager(**cmd.query_cfg), **cmd.options)
        self.est.warmup()  # kernels loaded and compiled now, not at the first live output
        return {"events_only": bool(self.est.events_only), "name": self.est.name}

    def reset(self, cmd: Reset, fds: list[int]) -> Any:
        if fds:
            self._map("_out", cmd.out_size, fds[0])
        self.est.reset(cmd.width, cmd.height)

    def map(self, cmd: MapBuffer, fds: list[int]) -> Any:
        self._map(cmd.which, cmd.size, fds[0])

    def events_needed(self, cmd: EventsNeeded, fds: list[int]) -> Any:
        return int(self.est.events_needed(cmd.n, cmd.nbins))

    def step(self, cmd: Step, fds: list[int]) -> Any:
        est, maps = self.est, self.maps
        events = maps["_ev"].array(EVENT_DTYPE, cmd.n_events) if cmd.has_events else None
        stack = None
        if cmd.stack_shape is not None:
            stack = maps["_stack"].array(np.float32,
                                         int(np.prod(cmd.stack_shape))).reshape(cmd.stack_shape)
        est.want_flow_ref = cmd.want_flow_ref
        out = est.step(stack, cmd.t_ns, events=events, stack_spec=cmd.stack_spec)
        h, w = est.height, est.width
        npx2 = w * h * 2
        maps["_out"].array(np.float32, npx2).reshape(h, w, 2)[:] = out.flow
        if out.flow_ref is not None:
            maps["_out"].array(np.float32, npx2,
                               offset=npx2 * 4).reshape(h, w, 2)[:] = out.flow_ref
        tr = out.tracks
        return {"t_ns": int(out.t_ns), "t_ref_ns": int(out.t_ref_ns),
                "has_flow_ref": out.flow_ref is not None,
                "timing": dict(out.timing), "tracks": (tr.ids, tr.xy, tr.visible, tr.confidence,
                                                       tr.age)}

    def add_queries(self, cmd: AddQueries, fds: list[int]) -> Any:
        return self.est.add_queries(cmd.xy, t_ns=cmd.t_ns)

    def remove_queries(self, cmd: RemoveQueries, fds: list[int]) -> Any:
        return self.est.remove_queries(cmd.ids)

    def serve(self, sock: socket.socket) -> None:
        while True:
            try:
                cmd, fds = _recv(sock, max_fds=4)
            except EOFError:
                return
            if isinstance(cmd, Close):
                return
            try:
                handler = self.handlers.get(type(cmd))
                if handler is None:
                    raise BackendError(f"unknown command {type(cmd).__name__}")
                reply = handler(cmd, fds)
                _send(sock, ("ok", reply))
            except Exception as exc:  # report and keep serving
                _send(sock, ("error", (type(exc).__name__, str(exc))))


def _serve(sock: socket.socket) -> None:
    _Server().serve(sock)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when we stop
    from teto_ros.runtime import apply_cv_threads_env

    apply_cv_threads_env()  # the node's cv_threads (malloc settings come with the environment)
    sock = socket.socket(fileno=int(argv[0]))
    try:
        _serve(sock)
    except (BrokenPipeError, ConnectionResetError):
        pass
    finally:
        sock.close()
    return 0


if __name__ == "__main__":
    # run the imported module's server, not this __main__ copy: the commands the parent pickles
    # are teto_ros.motion.remote's classes, and the handlers are looked up by class
    from teto_ros.motion import remote

    sys.exit(remote.main())
