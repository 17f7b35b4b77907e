"""``teto bench stack --json``: the 10-bin exponential stack per output, full vs incremental.

Issue 12 item 5: ``exp_stack`` with N = 300 000, B = 10 at 1280x720 must take <= 5 ms per
output on one core. For each event rate (default 0.3, 1, 3, 5 and 10 M events/s; the
synthetic row-burst stream of ``teto bench io``) the outputs come at 30 Hz, and at every
output three ways of stacking the newest N events run side by side, in rotating order:

- ``full``: :func:`~teto_ros.events.stack.exp_stack` into a reused output (zeroed first);
- ``rebuild``: :class:`~teto_ros.events.stack.ExpStacker` without positions (clears only
  what it wrote, then rebuilds);
- ``incremental``: :class:`~teto_ros.events.stack.ExpStacker` with ``end=`` stream positions
  (applies only the events that entered or left each stack, or rebuilds when most of the
  window is new: ``incremental_fresh_rebuilds`` counts those outputs).

Every output of ``incremental`` is compared with ``full`` (outside the timing; exact
equality, see ExpStacker). Times are thread CPU time (one pinned core) with wall time
alongside; min / median / p95 over all outputs, the load average before and after, and the
ratio of the medians. Prints one JSON object.
"""

from __future__ import annotations

import json
import time

import numpy as np

from teto_ros.bench import finish_report, loadavg_1min, ms_stats, parse_sizes, progress
from teto_ros.bench import start_one_core
from teto_ros.bench.io import synthetic_stream

LIMIT_MS = 5.0  # foundation issue: the 10-bin stack within 5 ms per output


def huge_page_kb(a: np.ndarray) -> int | None:
    """KiB of ``a``'s memory mappings backed by transparent huge pages (Linux
    ``/proc/self/smaps`` ``AnonHugePages``; None where unreadable).

    The stack's scattered updates are TLB-bound without huge pages (docs/benchmarks.md),
    so every rate reports it for each output array.
    """
    lo_a = a.__array_interface__["data"][0]
    hi_a = lo_a + a.nbytes
    try:
        with open("/proc/self/smaps") as f:
            lines = f.read().splitlines()
    except OSError:
        return None
    total, inside = 0, False
    for line in lines:
        head = line.split(None, 1)[0]
        if "-" in head and not head.endswith(":"):
            lo, hi = (int(v, 16) for v in head.split("-"))
            inside = lo < hi_a and hi > lo_a
        elif inside and head == "AnonHugePages:":
            total += int(line.split()[1])
    return total


def _one_rate(args, rate: float, w: int, h: int) -> dict:
    from teto_ros.events.stack import ExpStacker, exp_stack

    n, bins = args.n, args.bins
    period = 1.0 / args.output_hz
    per_out = rate * 1e6 * period
    total = int(n + per_out * (args.outputs + 2)) + 1000
    ev = synthetic_stream(total, w, h, rate_mev_s=rate, seed=args.seed)
    t = ev["t"]
    t0 = int(t[min(n, ev.shape[0] - 1)])
    times = t0 + (np.arange(args.outputs + 1) * period * 1e9).astype(np.int64)
    ends = np.searchsorted(t, times, side="right")
    ends = ends[ends <= ev.shape[0]]
    out = np.empty((h, w, bins), np.float32)
    rebuild = ExpStacker(w, h, n=n, bins=bins)
    incr = ExpStacker(w, h, n=n, bins=bins)

    def run_full(win, end):
        return exp_stack(win, w, h, n=n, bins=bins, out=out)

    runs = {
        "full": run_full,
        "rebuild": lambda win, end: rebuild(win),
        "incremental": lambda win, end: incr(win, end=end),
    }
    names = list(runs)
    cpu = {k: [] for k in names}
    wall = {k: [] for k in names}
    equal = True
    load0 = loadavg_1min()
    for i, end in enumerate(ends):
        end = int(end)
        win = ev[max(0, end - n) : end]
        order = names[i % 3 :] + names[: i % 3]  # rotate who runs first (cache state)
        for name in order:
            c0, w0 = time.thread_time(), time.perf_counter()
            runs[name](win, end)
            if i:  # the first output only warms up (kernels, pages)
                cpu[name].append(time.thread_time() - c0)
                wall[name].append(time.perf_counter() - w0)
        equal &= bool(np.array_equal(incr._out, out))
    load1 = loadavg_1min()
    k = np.diff(ends)
    res = {
        "rate_mev_s": rate,
        "events_per_output": {
            "mean": round(float(k.mean()), 1),
            "min": int(k.min()),
            "max": int(k.max()),
        },
        "outputs": int(len(ends) - 1),
        "incremental_equals_full": bool(equal),
        "incremental_rebuilds": int(incr.rebuilds),
        # outputs the incremental stacker served by rebuilding (most of the window was new)
        "incremental_fresh_rebuilds": int(incr.fresh_rebuilds),
        "loadavg_1min": {"before": load0, "after": load1},
        "output_kb": out.nbytes // 1024,
        "huge_page_kb": {"full": huge_page_kb(out), "rebuild": huge_page_kb(rebuild._out),
                         "incremental": huge_page_kb(incr._out)},
    }
    for name in names:
        res[name] = ms_stats(cpu[name])
        res[name]["wall"] = ms_stats(wall[name])
    med = {name: res[name]["median_ms"] for name in names}
    res["ratio_full_over_incremental"] = round(med["full"] / max(med["incremental"], 1e-9), 2)
    res["ratio_rebuild_over_incremental"] = round(
        med["rebuild"] / max(med["incremental"], 1e-9), 2
    )
    res["limit_ms"] = LIMIT_MS
    res["pass"] = bool(equal and med["incremental"] <= LIMIT_MS)
    progress(
        args, "stack",
        f"stack {rate} Mev/s: full {med['full']} / rebuild {med['rebuild']} / incremental "
        f"{med['incremental']} ms (median), min {res['incremental']['min_ms']} ms, equal {equal}",
    )
    return res


def run(args) -> dict:
    """Run ``teto bench stack``.

    Args:
        args: the parsed command line (:func:`register`).

    Returns:
        The JSON-able report.
    """
    from teto_ros.events import stack_kernels

    report, t_start = start_one_core("stack")
    w, h = parse_sizes(args.size, what="--size")[0]
    rates = [float(r) for r in args.rates.split(",") if r.strip()]
    report.update({
        "numba_kernels": stack_kernels.load() is not None,
        "width": w,
        "height": h,
        "n": args.n,
        "bins": args.bins,
        "output_hz": args.output_hz,
        "clock": "thread CPU time (time.thread_time), one pinned core; wall stats alongside",
        "stream": "teto_ros.bench.io.synthetic_stream: row bursts along 12 moving edges, 5% noise",
        "rates": [_one_rate(args, r, w, h) for r in rates],
    })
    report["all_pass"] = bool(all(r["pass"] for r in report["rates"]))
    return finish_report(report, t_start)


def _main(args) -> int:
    if args.n < 1 or args.outputs < 2:
        raise ValueError("bench stack: --n must be >= 1 and --outputs >= 2")
    print(json.dumps(run(args), indent=None if args.json else 2))
    return 0


def register(sub) -> None:
    """Add the ``bench stack`` subcommand.

    Args:
        sub: the argparse subparsers action to add it to.
    """
    p = sub.add_parser(
        "stack", help="10-bin event stack per output: full rebuild vs incremental (JSON)"
    )
    p.add_argument("--json", action="store_true", help="one-line JSON (default: indented JSON)")
    p.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT (default 1280x720)")
    p.add_argument(
        "--rates", default="0.3,1,3,5,10", help="event rates in M events/s, comma-separated"
    )
    p.add_argument("--n", type=int, default=300_000, help="events per stack (default 300000)")
    p.add_argument("--bins", type=int, default=10, help="stack bins (default 10)")
    p.add_argument("--output-hz", type=float, default=30.0, help="output rate (default 30)")
    p.add_argument("--outputs", type=int, default=60, help="timed outputs per rate (default 60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_main)
