"""The ``teto`` command line.

Every module in :mod:`teto_ros.commands` that defines ``register(subparsers)``
adds its subcommand(s); the parser stores the function to run as ``func``.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import signal
import sys
import threading

from teto_ros import __version__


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
    """A stop signal for a command that stops cleanly (``set_defaults(stop_request=...)``).

    The command checks :attr:`requested` between units of work (``teto track``: after each
    message), finishes the current one, writes what it completed and returns normally.
    """

    def __init__(self) -> None:
        self.signum: int | None = None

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


def _on_stop_signal(signum, frame) -> None:
    # the first signal unwinds; more (a second Ctrl-C, launch's SIGTERM) must not cut the
    # clean-up short
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    raise Interrupted(signum)


def main(argv: list[str] | None = None) -> int:
    """Run one ``teto`` command.

    Args:
        argv: the arguments (default ``sys.argv[1:]``).

    Returns:
        The exit status: the command's, 1 for a user error (one line on stderr). A command
        with a ``stop_request`` default (:class:`StopRequest`: ``teto track``, ``teto
        interpolate``) handles SIGINT and SIGTERM itself: it finishes the current message,
        writes what it completed (marked as interrupted) and exits with its own status. For
        the others SIGINT / SIGTERM give 128 + the signal number (130 / 143; one line, no
        traceback; outputs being written are discarded).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    handlers = {}
    stop = getattr(args, "stop_request", None)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            on_signal = _on_stop_signal
            if isinstance(stop, StopRequest):
                on_signal = lambda signum, frame, stop=stop: stop.set(signum)  # noqa: E731
            handlers[sig] = signal.signal(sig, on_signal)
    try:
        rc = func(args)
    except KeyboardInterrupt as exc:
        # the stop signals stay ignored: a second Ctrl-C must not kill the exit
        signum = getattr(exc, "signum", signal.SIGINT)
        print(f"teto {args.command}: interrupted by {signal.Signals(signum).name}; "
              "unfinished outputs were discarded", file=sys.stderr)
        return 128 + int(signum)
    except (FileNotFoundError, ValueError) as exc:  # user errors: one clear line, no traceback
        print(f"teto {args.command}: error: {exc}", file=sys.stderr)
        rc = 1
    for sig, h in handlers.items():
        signal.signal(sig, h)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
