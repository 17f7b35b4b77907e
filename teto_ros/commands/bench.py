"""``teto bench TARGET``: benchmarks that print JSON (targets live in teto_ros.bench)."""

from __future__ import annotations

import importlib
import pkgutil


def register(sub) -> None:
    """Add the ``bench`` subcommand.

    Args:
        sub: the argparse subparsers action to add it to.

    Each module of :mod:`teto_ros.bench` with a ``register`` adds its target.
    """
    p = sub.add_parser("bench", help="run a benchmark and print one JSON object")
    targets = p.add_subparsers(dest="target", metavar="TARGET", required=True)
    import teto_ros.bench as bench

    for info in sorted(pkgutil.iter_modules(bench.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"teto_ros.bench.{info.name}")
        reg = getattr(module, "register", None)
        if reg is not None:
            reg(targets)
