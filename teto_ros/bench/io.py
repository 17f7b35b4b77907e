"""``teto bench io --json``: event I/O and representation speed on ONE core.

Side by side in one run, on a synthetic 1280x720 stream (default 10 M events, ~1 ms
packets): evt3 and libcaer_cmp decode throughput with the speed-up over the per-word
pure-Python reference decoders (run on a subset, per-event time extrapolated), the
exponential stack (N = 300 000, B = 10), the motion mask, rolling-buffer appends and the
memory of a 10 M-event buffer. Every item carries its goal/limit and a pass flag
(``pass`` = within the limit, ``goal_met`` = within the goal). Prints one JSON object.
"""

from __future__ import annotations

import json
import time
import tracemalloc

import numpy as np

from teto_ros.bench import finish_report, mib, ms_stats, progress, start_one_core
from teto_ros.events.types import EVENT_DTYPE

# per 10 M events: 1.1x / 2x of 13 B/event
GOALS = {
    "decode_mev_s": (100.0, 30.0),  # (goal, limit): higher is better
    "exp_stack_ms": (2.0, 5.0),  # lower is better
    "motion_mask_ms": (5.0, 5.0),
    "append_mev_s": (200.0, 50.0),  # keep up with a 50 Mev/s sensor using a fraction of a core
    "buffer_mib": (mib(1.1 * 13 * 10_000_000), mib(2.0 * 13 * 10_000_000)),
}


# --------------------------------------------------------------------- synthetic data
def synthetic_stream(
    n_events: int,
    width: int = 1280,
    height: int = 720,
    rate_mev_s: float = 5.0,
    seed: int = 0,
    n_objects: int = 12,
    noise_fraction: float = 0.05,
) -> np.ndarray:
    """A realistic-looking event stream (EVENT_DTYPE, time-sorted, µs timestamps).

    Events come in row bursts (a run of neighbouring x on one row with one timestamp,
    some pixels missing, like sensor vector readout) along the edges of ``n_objects``
    moving bands; bursts are an exponential ~``mean_burst / rate`` µs apart (a few µs);
    ``noise_fraction`` of the bursts are single-pixel noise anywhere on the sensor.
    """
    rng = np.random.default_rng(seed)
    mean_len = 6.0
    n_bursts = int(n_events / (mean_len * 0.8) * 1.1) + 16
    lens = np.minimum(1 + rng.geometric(1.0 / mean_len, n_bursts), 32)
    noise = rng.random(n_bursts) < noise_fraction
    lens[noise] = 1
    gaps_us = rng.exponential(mean_len / rate_mev_s, n_bursts)
    t_us = np.floor(np.cumsum(gaps_us)).astype(np.int64)
    obj = rng.integers(0, n_objects, n_bursts)
    oy0 = rng.integers(0, height - height // 4, n_objects)
    oh = rng.integers(height // 10, height // 4, n_objects)
    ox0 = rng.uniform(0, width, n_objects)
    ov = rng.uniform(-2000.0, 2000.0, n_objects) * 1e-6  # px per µs (+-2000 px/s)
    y = oy0[obj] + (rng.random(n_bursts) * oh[obj]).astype(np.int64)
    xc = (ox0[obj] + ov[obj] * t_us) % width + rng.normal(0.0, 3.0, n_bursts)
    pol = (rng.random(n_bursts) < np.where(ov[obj] > 0, 0.7, 0.3)).astype(np.uint8)
    y[noise] = rng.integers(0, height, int(noise.sum()))
    xc[noise] = rng.integers(0, width, int(noise.sum()))
    # expand bursts into events
    total = int(lens.sum())
    starts = np.repeat(np.cumsum(lens) - lens, lens)
    off = np.arange(total) - starts
    x = np.repeat(np.floor(xc).astype(np.int64), lens) + off
    keep = (rng.random(total) < 0.8) | (off == 0)
    keep &= (x >= 0) & (x < width)
    ev = np.empty(int(keep.sum()), dtype=EVENT_DTYPE)
    ev["x"] = x[keep]
    ev["y"] = np.repeat(y, lens)[keep]
    ev["polarity"] = np.repeat(pol, lens)[keep]
    ev["t"] = np.repeat(t_us, lens)[keep] * 1000
    if ev.shape[0] < n_events:  # very unlikely: extend by repeating later in time
        reps = -(-n_events // ev.shape[0])
        span = int(ev["t"][-1]) + 1000
        ev = np.concatenate([ev] * reps)
        ev["t"] += np.repeat(np.arange(reps, dtype=np.int64) * span, ev.shape[0] // reps)
    return ev[:n_events]


def packet_bounds(t_ns: np.ndarray, packet_ns: int = 1_000_000) -> np.ndarray:
    """Start indices of ~``packet_ns`` packets (plus the end index)."""
    t = np.ascontiguousarray(t_ns)
    edges = np.arange(int(t[0]), int(t[-1]) + packet_ns + 1, packet_ns)
    b = np.searchsorted(t, edges, side="left")
    b = np.unique(np.concatenate([[0], b, [t.shape[0]]]))
    return b


# --------------------------------------------------------------------- helpers
_CLOCK = {"name": "cpu"}  # which clock the judged numbers use (set from --clock in run())


def _now() -> tuple[float, float]:
    return time.perf_counter(), time.thread_time()


def _since(t0: tuple[float, float]) -> float:
    """Seconds since ``t0`` on the judged clock (thread CPU time or wall)."""
    wall, cpu = _now()
    return cpu - t0[1] if _CLOCK["name"] == "cpu" else wall - t0[0]


def _both_since(t0: tuple[float, float]) -> tuple[float, float]:
    wall, cpu = _now()
    return wall - t0[0], cpu - t0[1]


def _ms_stats(samples: list[tuple[float, float]]) -> dict:
    """Stats on the judged clock, with the other clock's stats alongside."""
    wall = [s[0] for s in samples]
    cpu = [s[1] for s in samples]
    judged, other, other_name = ((cpu, wall, "wall") if _CLOCK["name"] == "cpu"
                                 else (wall, cpu, "cpu"))
    out = ms_stats(judged)
    out[other_name] = ms_stats(other)
    return out


def _timed(fn, repeats: int) -> list[tuple[float, float]]:
    fn()  # warm-up (page faults, caches)
    out = []
    for _ in range(repeats):
        t0 = _now()
        fn()
        out.append(_both_since(t0))
    return out


def _judge_high(value: float, key: str) -> dict:
    goal, limit = GOALS[key]
    return {"goal": goal, "limit": limit, "goal_met": bool(value >= goal),
            "pass": bool(value >= limit)}


def _judge_low(value: float, key: str) -> dict:
    goal, limit = GOALS[key]
    return {"goal": goal, "limit": limit, "goal_met": bool(value <= goal),
            "pass": bool(value <= limit)}


def _rss_mib() -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return mib(int(line.split()[1]) * 1024)  # the kernel reports kB (KiB)
    except OSError:
        pass
    return float("nan")


def _log(args, msg: str) -> None:
    progress(args, "io", msg)


# --------------------------------------------------------------------- decode benches
def _bench_decoder(args, name: str, ev: np.ndarray, bounds: np.ndarray, w: int, h: int) -> dict:
    res: dict = {"encoding": name}
    try:
        from teto_ros.events import codecs, reference
    except Exception as exc:
        res.update({"available": False, "error": "teto_ros.events.codecs/reference not "
                                                 f"importable: {exc}", "pass": False})
        return res
    npk = bounds.shape[0] - 1
    # ---- encode (not timed against a goal: the encoders are test/bench tools)
    t0 = time.perf_counter()
    payloads, time_bases = [], []
    if name == "evt3":
        enc_cls = getattr(codecs, "Evt3Encoder", None)
        if enc_cls is not None:
            enc = enc_cls()
            for i in range(npk):
                payloads.append(enc.encode(ev[bounds[i]:bounds[i + 1]]))
        else:
            payloads.append(codecs.encode_evt3(ev))
        time_bases = [0] * len(payloads)
    else:
        for i in range(npk):
            pk = ev[bounds[i]:bounds[i + 1]]
            tb = int(pk["t"][0])
            payloads.append(codecs.encode_libcaer_cmp(pk, tb))
            time_bases.append(tb)
    res["encode_s"] = round(time.perf_counter() - t0, 3)
    nbytes = sum(len(p) for p in payloads)
    res["packets"] = len(payloads)
    res["bytes_per_event"] = round(nbytes / ev.shape[0], 3)
    _log(args,
         f"{name}: encoded {ev.shape[0]} events into {len(payloads)} packets in {res['encode_s']} "
         "s")

    # ---- fast decoder over the whole stream, packet by packet, fresh decoder per run
    # Timed runs consume each packet's output before decoding the next one (as the node and
    # the bag path do: decode, append to the rolling buffer, drop); the "kept" figure also
    # keeps every output alive, which mostly measures first-touch page faults of fresh memory.
    def run_all(keep: bool = True, backend=None):
        dec = (codecs.make_decoder(name, w, h, backend=backend) if backend
               else codecs.make_decoder(name, w, h))
        n = 0
        outs = []
        for p, tb in zip(payloads, time_bases):
            d = dec.decode(p, tb)
            n += d.events.shape[0]
            if keep:
                outs.append(d.events)
        return n, outs

    n_dec, outs = run_all()  # warm-up + correctness
    decoded = np.concatenate(outs) if outs else np.zeros(0, EVENT_DTYPE)
    res["round_trip_ok"] = bool(decoded.shape == ev.shape and np.array_equal(decoded, ev))
    del decoded, outs
    runs, walls, kept = [], [], []
    for _ in range(args.decode_runs):
        t0 = _now()
        run_all(keep=False)
        wall, cpu = _both_since(t0)
        runs.append(cpu if _CLOCK["name"] == "cpu" else wall)
        walls.append(wall)
        t0 = _now()
        run_all(keep=True)
        wall_k, cpu_k = _both_since(t0)
        kept.append(cpu_k if _CLOCK["name"] == "cpu" else wall_k)
    res["backend"] = getattr(codecs.make_decoder(name, w, h), "backend", "numpy")
    best = min(runs)
    med = float(np.median(runs))
    res["events"] = int(n_dec)
    res["mev_s"] = round(n_dec / med / 1e6, 2)
    res["best_mev_s"] = round(n_dec / best / 1e6, 2)
    res["wall_mev_s"] = round(n_dec / float(np.median(walls)) / 1e6, 2)
    res["runs_s"] = [round(r, 4) for r in runs]
    res["mev_s_outputs_kept"] = round(n_dec / float(np.median(kept)) / 1e6, 2)
    if res["backend"] != "numpy":  # the pure-numpy fallback, same data, one run, side by side
        t0 = _now()
        run_all(keep=False, backend="numpy")
        wall, cpu = _both_since(t0)
        res["numpy_backend_mev_s"] = round(n_dec / (cpu if _CLOCK["name"] == "cpu"
                                                    else wall) / 1e6, 2)

    # ---- reference decoder on a subset (first packets up to ref_events), extrapolated
    k = int(np.searchsorted(bounds, min(args.ref_events, ev.shape[0]), side="left"))
    k = max(1, min(k, npk))
    sub_n = int(bounds[k])
    if name == "evt3":
        sub_payload = b"".join(payloads[:k])  # the stream is stateful: one concatenated payload
        t0 = _now()
        ref = reference.decode_evt3_reference(sub_payload)
        t_ref = _since(t0)
        ref_events = ref.events
        dec = codecs.make_decoder(name, w, h)
        fast_sub = dec.decode(sub_payload, 0).events
    else:
        t0 = _now()
        refs = [reference.decode_libcaer_cmp_reference(payloads[i], time_bases[i])
                for i in range(k)]
        t_ref = _since(t0)
        ref_events = np.concatenate([r.events for r in refs])
        dec = codecs.make_decoder(name, w, h)
        fast_sub = np.concatenate([dec.decode(payloads[i], time_bases[i]).events
                                   for i in range(k)])
    ref_us = t_ref / max(sub_n, 1) * 1e6
    ref_mev_s = sub_n / t_ref / 1e6
    res["reference"] = {
        "events_decoded": int(sub_n),
        "packets": k,
        "us_per_event": round(ref_us, 4),
        "mev_s": round(ref_mev_s, 4),
        "extrapolated_full_stream_s": round(ref_us * n_dec / 1e6, 1),
        "note": "per-word pure-Python reference run on the first packets only; per-event time "
                "extrapolated to the full stream",
    }
    res["matches_reference"] = bool(np.array_equal(ref_events, fast_sub))
    res["speedup_vs_reference"] = round(res["mev_s"] / ref_mev_s, 1)
    res.update(_judge_high(res["mev_s"], "decode_mev_s"))
    res["unit"] = (f"M events/s (median of runs, {_CLOCK['name']} clock; "
                   "wall_mev_s on the wall clock)")
    res["pass"] = bool(res["pass"] and res["round_trip_ok"] and res["matches_reference"])
    _log(args, f"{name}: {res['mev_s']} M ev/s, x{res['speedup_vs_reference']} vs reference")
    return res


# --------------------------------------------------------------------- representation benches
def _bench_exp_stack(args, buf, w: int, h: int) -> dict:
    from teto_ros.events.stack import ExpStacker, exp_stack

    n, bins = 300_000, 10
    ev = buf.latest(n)
    out = np.empty((h, w, bins), np.float32)
    reused = _timed(lambda: exp_stack(ev, w, h, n=n, bins=bins, out=out), args.repeats)
    fresh = _timed(lambda: exp_stack(ev, w, h, n=n, bins=bins), max(5, args.repeats // 3))
    latest = _timed(lambda: exp_stack(ev, w, h, n=n, bins=bins, mode="latest", out=out),
                    max(5, args.repeats // 3))
    stacker = ExpStacker(w, h, n=n, bins=bins)
    held = buf.view()
    step = max(1, (held.shape[0] - n) // 16)
    # sliding windows
    wins = [held[i:i + n] for i in range(0, max(1, held.shape[0] - n), step)][:16]
    it = iter(range(10**9))
    stk = _timed(lambda: stacker(wins[next(it) % len(wins)]), max(5, args.repeats // 3))
    # floor: zeroing the (H, W, B) float32 output alone
    from teto_ros.events.stack import _zero

    zero = _timed(lambda: _zero(out), max(5, args.repeats // 3))
    res = {"n": int(ev.shape[0]), "bins": bins, "width": w, "height": h, "mode": "sum",
           "out": "preallocated (reused)"}
    res.update(_ms_stats(reused))
    res["fresh_output"] = _ms_stats(fresh)
    res["latest_mode"] = _ms_stats(latest)
    res["zero_output_floor"] = _ms_stats(zero)
    res["exp_stacker_sliding"] = _ms_stats(stk)
    res["exp_stacker_sliding"]["note"] = ("ExpStacker (clears only its previous entries) "
                                          "over sliding windows")

    res.update(_judge_low(res["median_ms"], "exp_stack_ms"))
    res["p95_within_limit"] = bool(res["p95_ms"] <= GOALS["exp_stack_ms"][1])
    _log(args, f"exp_stack: median {res['median_ms']} ms, p95 {res['p95_ms']} ms")
    return res


def _bench_mask(args, buf, w: int, h: int) -> dict:
    from teto_ros.events.mask import motion_mask_at, motion_mask_causal

    held = buf.view()
    ts = [int(held["t"][int(f * (held.shape[0] - 1))]) for f in np.linspace(0.2, 0.8, 7)]
    it = iter(range(10**9))
    at = _timed(lambda: motion_mask_at(buf, ts[next(it) % len(ts)], w, h, 10_000, 1_000),
                args.repeats)
    causal = _timed(lambda: motion_mask_causal(buf, w, h, 10_000, 1_000),
                    max(5, args.repeats // 3))
    res = {"width": w, "height": h, "n_wide": 10_000, "n_narrow": 1_000,
           "source": "EventBuffer windows"}
    res.update(_ms_stats(at))
    res["causal"] = _ms_stats(causal)
    res.update(_judge_low(res["median_ms"], "motion_mask_ms"))
    _log(args, f"motion_mask: median {res['median_ms']} ms")
    return res


def _bench_buffer(args, ev: np.ndarray, bounds: np.ndarray) -> tuple[dict, dict, object]:
    from teto_ros.events.buffer import EventBuffer

    cap = args.buffer_capacity
    pk = [ev[bounds[i]:bounds[i + 1]] for i in range(bounds.shape[0] - 1)]
    passes = 2  # steady state: twice more through the stream while full (wrapping)

    def one_pass(b):
        t0 = _now()
        for p in pk:
            b.append(p)
        return _since(t0)

    def fill():
        b = EventBuffer(cap)
        cold = one_pass(b)  # from empty: includes first-touch page faults of the storage
        steady = sum(one_pass(b) for _ in range(passes))
        return b, cold, steady

    b, cold, steady = fill()
    res = {
        "capacity": cap,
        "layout": "ring, copy on wrapped reads",
        "packets_per_pass": len(pk),
        "mean_packet_events": round(ev.shape[0] / max(len(pk), 1), 1),
        "events_appended_steady": int(passes * ev.shape[0]),
        "mev_s": round(passes * ev.shape[0] / steady / 1e6, 1),
        "cold_first_fill_mev_s": round(ev.shape[0] / cold / 1e6, 1),
        "unit": f"M events/s ({_CLOCK['name']} clock), steady state (buffer full, wrapping), "
                "after one cold fill",
    }
    del b
    res.update(_judge_high(res["mev_s"], "append_mev_s"))
    # memory: tracemalloc sees numpy's data allocations; RSS shows resident pages
    rss0 = _rss_mib()
    tracemalloc.start()
    b, _, _ = fill()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss1 = _rss_mib()
    mem = {
        "capacity": cap,
        "held": len(b),
        "tracemalloc_peak_mib": round(mib(peak), 1),
        "rss_delta_mib": round(rss1 - rss0, 1),
        "units": "MiB = 2**20 bytes",
        "storage_mib": round(mib(b.nbytes), 1),
        "bytes_per_held_event": round(b.nbytes / cap, 2),
    }
    scale = cap / 10_000_000
    mem.update(_judge_low(mem["tracemalloc_peak_mib"] / scale, "buffer_mib"))
    mem["note"] = "goal/limit are for 10 M events (scaled by capacity / 10 M for the judgement)"
    _log(args, f"buffer: append {res['mev_s']} M ev/s, peak {mem['tracemalloc_peak_mib']} MiB")
    return res, mem, b


# --------------------------------------------------------------------- command
def run(args) -> dict:
    """Run ``teto bench io``.

    Args:
        args: the parsed command line (:func:`register`).

    Returns:
        The JSON-able report.
    """
    _CLOCK["name"] = args.clock
    report, t_start = start_one_core("io")
    w, h = 1280, 720
    _log(args, f"generating {args.events} synthetic events")
    ev = synthetic_stream(args.events, w, h, seed=args.seed)
    bounds = packet_bounds(ev["t"], 1_000_000)
    t = ev["t"]
    dur_s = (int(t[-1]) - int(t[0])) / 1e9
    report.update({
        "stream": {
            "events": int(ev.shape[0]),
            "width": w,
            "height": h,
            "packets_1ms": int(bounds.shape[0] - 1),
            "duration_s": round(dur_s, 3),
            "rate_mev_s": round(ev.shape[0] / max(dur_s, 1e-9) / 1e6, 2),
            "generator": "teto_ros.bench.io.synthetic_stream: row bursts along moving edges, µs "
                         "timestamps, 5% noise",
            "seed": args.seed,
        },
        "clock": (
            "thread CPU time (time.thread_time): excludes time descheduled on a shared machine; "
            "wall-clock stats are given alongside" if args.clock == "cpu"
            else "wall clock (time.perf_counter)"
        ),
        "pass_rule": "pass = within limit (decoders also need round_trip_ok and "
                     "matches_reference); goal_met = within goal",
    })
    report["evt3_decode"] = _bench_decoder(args, "evt3", ev, bounds, w, h)
    report["libcaer_cmp_decode"] = _bench_decoder(args, "libcaer_cmp", ev, bounds, w, h)
    app, mem, buf = _bench_buffer(args, ev, bounds)
    report["buffer_append"] = app
    report["buffer_memory"] = mem
    report["exp_stack"] = _bench_exp_stack(args, buf, w, h)
    report["motion_mask"] = _bench_mask(args, buf, w, h)
    items = ("evt3_decode", "libcaer_cmp_decode", "buffer_append", "buffer_memory", "exp_stack",
             "motion_mask")
    report["all_pass"] = bool(all(report[k].get("pass", False) for k in items))
    report["all_goals_met"] = bool(all(report[k].get("goal_met", False) for k in items))
    return finish_report(report, t_start)


def _main(args) -> int:
    if args.events < 400_000:
        raise ValueError("bench io: --events must be >= 400000 (the stack needs 300000), got "
                         f"{args.events}")
    report = run(args)
    print(json.dumps(report, indent=None if args.json else 2))
    return 0


def register(sub) -> None:
    """Add the ``bench io`` subcommand.

    Args:
        sub: the argparse subparsers action to add it to.
    """
    p = sub.add_parser("io", help="decode / buffer / stack / mask speed on one core (JSON)")
    p.add_argument("--json", action="store_true", help="one-line JSON (default: indented JSON)")
    p.add_argument("--events", type=int, default=10_000_000,
                   help="synthetic stream length (default 10 M)")
    p.add_argument("--ref-events", type=int, default=100_000,
                   help="events for the reference decoders (subset)")
    p.add_argument("--repeats", type=int, default=30, help="repeats for the stack/mask timings")
    p.add_argument("--decode-runs", type=int, default=3,
                   help="full-stream decode runs (median reported)")
    p.add_argument("--buffer-capacity", type=int, default=10_000_000,
                   help="rolling buffer capacity")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                   help="clock the judged numbers use: thread CPU time (default) or wall")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_main)
