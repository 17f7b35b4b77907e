"""The ``teto`` command line.

Every module in :mod:`teto_ros.commands` that defines ``register(subparsers)``
adds its subcommand(s); the parser stores the function to run as ``func``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import pkgutil
import signal
import sys
import threading

from teto_ros import __version__
from teto_ros.runtime import redeliver_swallowed_interrupts, take_redelivery


def build_parser() -> argparse.ArgumentParser:
    """The ``teto`` argument parser, with every subcommand of :mod:`teto_ros.commands`.

    Returns:
        The parser.
    """
    parser = argparse.ArgumentParser(
        prog="teto", description="TETO event-camera motion estimation tools (offline side of "
                                 "teto_ros)."
    )
    parser.add_argument("--version", action="version", version=f"teto_ros {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    import teto_ros.commands as commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"teto_ros.commands.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived: unwind (writers abort, temporaries go) and exit."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopRequest:
    """How a command stops on SIGINT / SIGTERM (``set_defaults(stop_request=...)``).

    One mechanism for every command: the first stop signal is recorded here and the stop
    signals are ignored from then on (a second Ctrl-C, ``ros2 launch``'s SIGINT after the
    terminal's, a SIGTERM that follows must not cut the clean-up short). What the first
    signal does depends on where the command is:

    - inside a *polled* section (a command with ``StopRequest()``: all of it; with
      ``StopRequest(polled=False)``: only inside :meth:`polled`) nothing happens at once:
      the command checks :attr:`requested` between units of work (``teto track``: after each
      message; ``teto train``: after each step), finishes the current one, writes what it
      completed and returns normally;
    - elsewhere it raises :class:`Interrupted` where the main thread is: writers abort, their
      temporaries go (:mod:`teto_ros.io.atomic`), nothing partial is left at an output path.

    Either way the command exits 0 with one line on stderr and no traceback (:func:`main`).
    """

    def __init__(self, polled: bool = True) -> None:
        self.signum: int | None = None
        self._polled = 1 if polled else 0

    @property
    def requested(self) -> bool:
        """Whether SIGINT or SIGTERM arrived."""
        return self.signum is not None

    @property
    def name(self) -> str | None:
        """``"SIGINT"`` / ``"SIGTERM"``, or None."""
        return None if self.signum is None else signal.Signals(self.signum).name

    def set(self, signum: int) -> None:
        """Record the first stop signal (later ones change nothing)."""
        if self.signum is None:
            self.signum = int(signum)

    @contextlib.contextmanager
    def polled(self):
        """A section that checks :attr:`requested` itself: a signal inside only sets it.

        A signal that arrived before the section is seen at its first check.
        """
        self._polled += 1
        try:
            yield self
        finally:
            self._polled -= 1

    def on_signal(self, signum, frame=None) -> None:
        """The SIGINT / SIGTERM handler :func:`main` installs.

        It stays installed: later signals do nothing, except the re-delivery of an
        interrupt that Python had to swallow (:func:`teto_ros.runtime.take_redelivery`).
        """
        first = self.signum is None
        self.set(signum)
        again = take_redelivery()
        if (first or again) and not self._polled:
            raise Interrupted(self.signum)


def main(argv: list[str] | None = None) -> int:
    """Run one ``teto`` command.

    Args:
        argv: the arguments (default ``sys.argv[1:]``).

    Returns:
        The exit status: the command's, 1 for a user error (one line on stderr). SIGINT and
        SIGTERM stop every command cleanly (:class:`StopRequest`): exit 0, one line on
        stderr, no traceback. ``teto track``, ``interpolate`` and ``train`` finish the
        message or step at hand and write what they completed (marked as interrupted); the
        others discard the outputs they were writing (each output is written atomically:
        none is left half-written, no temporary stays behind).
    """
    handlers = {}
    stop = StopRequest(polled=False)  # until the command says otherwise: a signal unwinds
    if threading.current_thread() is threading.main_thread():
        redeliver_swallowed_interrupts()
        for sig in (signal.SIGINT, signal.SIGTERM):  # before the (slow) imports of the commands
            handlers[sig] = signal.signal(sig, stop.on_signal)
    name, interrupted = "teto", False
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        name = f"teto {args.command}"
        func = getattr(args, "func", None)
        if func is None:
            parser.print_help()
            return 2
        wanted = getattr(args, "stop_request", None)
        if isinstance(wanted, StopRequest):  # the command stops at its own checks
            wanted.signum = None  # (one parser's default object serves every in-process call)
            stop = wanted
            for sig in handlers:
                signal.signal(sig, stop.on_signal)
        rc = func(args)
    except KeyboardInterrupt as exc:
        interrupted = True
        signum = getattr(exc, "signum", None) or stop.signum or signal.SIGINT
        print(f"{name}: interrupted by {signal.Signals(signum).name}; stopped cleanly, "
              "outputs not yet complete were discarded", file=sys.stderr)
        return 0
    except (FileNotFoundError, ValueError) as exc:  # user errors: one clear line, no traceback
        print(f"{name}: error: {exc}", file=sys.stderr)
        rc = 1
    finally:
        if interrupted or stop.requested:
            _ignore_stop_signals()
        else:
            for sig, h in handlers.items():
                signal.signal(sig, h)
    return int(rc or 0)


def _ignore_stop_signals() -> None:
    """Ignore SIGINT and SIGTERM from here on: the stop is done, and a Python-level handler
    would be reset to the default action while the interpreter shuts down (a second Ctrl-C
    then killed the finished process: exit -2)."""
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)


if __name__ == "__main__":
    sys.exit(main())
