"""The ``teto`` command line.

Every module in :mod:`teto_ros.commands` that defines ``register(subparsers)``
adds its subcommand(s); the parser stores the function to run as ``func``.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from teto_ros import __version__


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="teto", description="TETO event-camera motion estimation tools (offline side of teto_ros)."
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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        rc = func(args)
    except KeyboardInterrupt:
        return 130
    except (FileNotFoundError, ValueError) as exc:  # user errors: one clear line, no traceback
        print(f"teto {args.command}: error: {exc}", file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
