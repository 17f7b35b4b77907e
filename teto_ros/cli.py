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
        The exit status: the command's, 1 for a user error (one line on stderr), 128 + the
        signal number when SIGINT (130) or SIGTERM (143) stopped it (one line, no traceback;
        outputs being written are discarded).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            handlers[sig] = signal.signal(sig, _on_stop_signal)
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
