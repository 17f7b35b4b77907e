"""Benchmarks behind ``teto bench NAME --json``.

Each module here defines ``register(subparsers)`` for one ``teto bench`` target and
prints one JSON object.
"""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere): figures
    from two machines differ, and a VM host can change between runs."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def host_info() -> dict:
    """What a benchmark JSON records about the machine it ran on."""
    import numpy as np

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "loadavg_1min_at_start": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg")
        else None,
    }


MIB = 1 << 20  # every bench reports memory in MiB (2**20 bytes)


def mib(nbytes: float) -> float:
    """Bytes -> MiB (2**20 bytes), the memory unit of every bench JSON."""
    return float(nbytes) / MIB


def parse_sizes(text: str, min_side: int = 8, what: str = "--sizes") -> list[tuple[int, int]]:
    """``"640x480,1280x720"`` -> ``[(640, 480), (1280, 720)]``: every bench takes sizes as
    WIDTHxHEIGHT.

    Args:
        text: comma-separated ``WxH`` items.
        min_side: the smallest width or height accepted.
        what: the option's name in error messages.

    Returns:
        ``(width, height)`` pairs in the order given.

    Raises:
        ValueError: an item that is not ``WxH``, too small, or no item at all.
    """
    sizes = []
    for part in str(text).split(","):
        part = part.strip().lower()
        if not part:
            continue
        try:
            w, h = (int(v) for v in part.split("x"))
        except ValueError:
            raise ValueError(f"{what}: {part!r} is not WIDTHxHEIGHT (e.g. 640x480)") from None
        if w < min_side or h < min_side:
            raise ValueError(f"{what}: {part!r} is too small (at least {min_side}x{min_side})")
        sizes.append((w, h))
    if not sizes:
        raise ValueError(f"{what}: no size given")
    return sizes


def add_sim_case_args(p, duration: float, queries: int = 96) -> None:
    """The arguments of a simulated accuracy case (``teto bench track``, ``teto eval``):
    scene, seed, timing, backend and its options, stack, queries.

    Args:
        p: an argparse parser or argument group.
        duration: the default of ``--duration`` (seconds of outputs).
        queries: the default of ``--queries`` (grid queries per query frame).
    """
    p.add_argument("--scene", default="ego_objects", help="scene preset (default ego_objects)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=duration,
                   help=f"seconds of outputs (default {duration:g})")
    p.add_argument("--warmup", type=float, default=0.1,
                   help="seconds simulated before the first output")
    p.add_argument("--rate", type=float, default=30.0, help="output rate in Hz (default 30)")
    p.add_argument("--backend", default="classical", help="motion backend (default classical)")
    p.add_argument("--opt", action="append", metavar="KEY=VALUE",
                   help="backend option (JSON value), repeatable")
    p.add_argument("--n-events", type=int, default=300_000,
                   help="events per stack (default 300000)")
    p.add_argument("--bins", type=int, default=10, help="stack bins (default 10)")
    p.add_argument("--queries", type=int, default=queries,
                   help=f"grid queries per query frame (default {queries})")
