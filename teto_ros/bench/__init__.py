"""Benchmarks behind ``teto bench NAME --json``.

Each module here defines ``register(subparsers)`` for one ``teto bench`` target and
prints one JSON object.
"""

from __future__ import annotations

import os
import platform
import sys
import time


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
        "loadavg_1min_at_start": loadavg_1min(),
    }


def loadavg_1min() -> float | None:
    """The 1-minute load average, rounded to 0.01 (None where the OS has none): every timing
    a bench reports is read beside it."""
    return round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None


def pin_one_core() -> dict:
    """Run this process on one core: one thread for numpy's and torch's pools, the process
    pinned to the last CPU it may use.

    Returns:
        What was set, for the report's ``host``: ``threads_env``, ``torch_threads`` and
        ``pinned_cpu`` (or why not).
    """
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                "NUMEXPR_NUM_THREADS"):
        os.environ[var] = "1"
    info: dict = {"threads_env": 1}
    try:
        import torch

        torch.set_num_threads(1)
        info["torch_threads"] = torch.get_num_threads()
    except Exception as exc:  # pragma: no cover
        info["torch_threads"] = f"unavailable: {exc}"
    if hasattr(os, "sched_setaffinity"):
        try:
            cpus = sorted(os.sched_getaffinity(0))
            os.sched_setaffinity(0, {cpus[-1]})
            info["pinned_cpu"] = cpus[-1]
        except OSError as exc:  # pragma: no cover
            info["pinned_cpu"] = f"failed: {exc}"
    return info


def start_one_core(target: str) -> tuple[dict, float]:
    """Begin a one-core benchmark (:func:`pin_one_core`).

    Args:
        target: the ``teto bench`` target, the report's ``target``.

    Returns:
        ``(report, t_start)``: the report with ``target`` and ``host`` (the pinning
        included), and the wall-clock start for :func:`finish_report`.
    """
    t_start = time.perf_counter()
    pin = pin_one_core()
    return {"target": target, "host": {**host_info(), **pin}}, t_start


def finish_report(report: dict, t_start: float) -> dict:
    """Close a report begun by :func:`start_one_core`: ``wall_s`` and, in ``host``, the
    load average at the end.

    Args:
        report: the report.
        t_start: its start (``time.perf_counter()``).

    Returns:
        The report.
    """
    report["wall_s"] = round(time.perf_counter() - t_start, 1)
    if hasattr(os, "getloadavg"):
        report["host"]["loadavg_1min_at_end"] = loadavg_1min()
    return report


def progress(args, target: str, msg: str) -> None:
    """A progress line ``[bench TARGET] msg`` on stderr, unless ``args.quiet``."""
    if not getattr(args, "quiet", False):
        print(f"[bench {target}] {msg}", file=sys.stderr, flush=True)


def ms_stats(seconds) -> dict:
    """Median, p95 and min of timings in milliseconds (rounded to 1 us), and their count.

    Args:
        seconds: the timings in seconds.

    Returns:
        ``median_ms``, ``p95_ms``, ``min_ms`` and ``repeats``.
    """
    import numpy as np

    a = np.asarray(seconds) * 1e3
    return {
        "median_ms": round(float(np.median(a)), 3),
        "p95_ms": round(float(np.percentile(a, 95)), 3),
        "min_ms": round(float(a.min()), 3),
        "repeats": int(a.shape[0]),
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
