"""``teto bench soak --minutes M --rate EV/S --json``: a long live-like run, memory over time.

The node's core in one process, as tracker_node drives it: an intake thread pushes
``libcaer_cmp`` EventPackets paced at ``--rate`` events per second of wall time (a fixed
pool of synthetic packets, replayed with a growing ``time_base`` so the stream never
restarts), a worker thread takes the newest due output (``process_latest``, older ones
dropped and counted, like the node), the estimator runs in its child process
(``estimator_process``). Every ``--sample-s`` seconds it records the resident memory of this
process and of the estimator process (``/proc/PID/status`` VmRSS) with the counters.

The JSON: the samples, ``rss_growth_pct`` (the mean total RSS of the last quarter of the run
against the first quarter after ``--warmup-s``), ``flat_within_5pct``, outputs, dropped
outputs, faults, events in, the rate reached (``sustained`` when the intake kept within 2 %
of the asked rate) and the host (CPU, load).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from types import SimpleNamespace
from typing import Any

import numpy as np

from teto_ros.bench import host_info

#: the memory budget the soak checks: last-quarter RSS within this of the first quarter's
FLAT_PCT = 5.0


def rss_mb(pid: int) -> float | None:
    """Resident memory of process ``pid`` in MiB (None when it is gone).

    Args:
        pid: a process id.

    Returns:
        VmRSS / 2^20, or None.
    """
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def make_pool(width: int, height: int, rate: float, packet_ms: float, seconds: float,
              seed: int = 0) -> tuple[list[SimpleNamespace], int]:
    """Pre-encoded packets for ``seconds`` of a moving-stripes stream.

    Args:
        width: sensor width.
        height: sensor height.
        rate: events per second.
        packet_ms: event time per packet.
        seconds: event time the pool covers (replayed with a time shift).
        seed: random seed.

    Returns:
        ``(messages, span_ns)``: EventPacket-like objects with ``time_base`` relative to the
        pool start, and the event time the pool covers.
    """
    from teto_ros.events.codecs import encode_libcaer_cmp
    from teto_ros.sim.synthetic import SyntheticStream

    stream = SyntheticStream(width, height, rate_eps=rate, packet_ms=packet_ms, seed=seed,
                             t0_sensor_ns=0)
    n = max(1, int(round(seconds * 1000.0 / packet_ms)))
    pool = []
    for _ in range(n):
        t0 = stream.t
        ev = stream.events(max(1, int(stream.rng.poisson(rate * stream.packet_ns / 1e9))),
                           t0, t0 + stream.packet_ns)
        ev["t"] -= ev["t"] % 1000  # libcaer_cmp carries whole µs
        payload = np.frombuffer(encode_libcaer_cmp(ev, t0), np.uint8)
        pool.append(SimpleNamespace(
            header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id="cam"),
            width=width, height=height, seq=0, time_base=t0, encoding="libcaer_cmp",
            is_bigendian=False, events=payload, n=len(ev)))
        stream.t += stream.packet_ns
    return pool, n * stream.packet_ns


def _sample(pipe, counts: dict, t_s: float) -> dict:
    """One memory / counter sample of the running soak."""
    proc = getattr(pipe.estimator, "_proc", None)
    child = rss_mb(proc.pid) if proc is not None else None
    own = rss_mb(os.getpid())
    return {"t_s": round(t_s, 1), "rss_mb": own, "child_rss_mb": child,
            "total_rss_mb": round((own or 0.0) + (child or 0.0), 1),
            "events_in": pipe.events_in, "outputs": counts["outputs"],
            "dropped_outputs": pipe.dropped_outputs, "faults": int(sum(pipe.faults().values()))}


def run_soak(minutes: float, rate: float, width: int = 640, height: int = 480,
             packet_ms: float = 1.0, sample_s: float = 10.0, warmup_s: float = 30.0,
             backend: str = "classical", rate_hz: float = 30.0, pool_s: float = 2.0,
             progress=None) -> dict[str, Any]:
    """Run the soak and return the JSON dictionary (see the module docstring).

    Args:
        minutes: wall time to run.
        rate: events per second of wall time to feed.
        width: sensor width.
        height: sensor height.
        packet_ms: event time per packet (1 ms like the drivers).
        sample_s: seconds between memory samples.
        warmup_s: start-up time left out of the flatness check.
        backend: motion backend.
        rate_hz: output rate.
        pool_s: event time of the replayed packet pool.
        progress: optional callable receiving each sample dict.

    Returns:
        The result dictionary.
    """
    from teto_ros.motion.pipeline import PipelineConfig, TrackingPipeline

    host = host_info()
    pool, span_ns = make_pool(width, height, rate, packet_ms, pool_s)
    config = PipelineConfig.from_mapping({"backend": backend, "rate_hz": float(rate_hz)})
    pipe = TrackingPipeline(config, estimator_process=True)
    pipe.want_flow_ref = False
    stop = threading.Event()
    due = threading.Event()
    counts = {"outputs": 0, "worker_errors": 0}

    def work() -> None:
        while not stop.is_set():
            if not due.wait(0.05):
                continue
            due.clear()
            while not stop.is_set():
                try:
                    out = pipe.process_latest()
                except Exception:  # counted, like the node's worker
                    counts["worker_errors"] += 1
                    break
                if out is None:
                    break
                counts["outputs"] += 1

    worker = threading.Thread(target=work, name="soak_worker", daemon=True)
    worker.start()
    samples: list[dict] = []
    t0 = time.monotonic()
    t_end = t0 + minutes * 60.0
    next_sample = t0
    sent_events = 0
    seq = 0
    lag_max = 0.0
    base_tb = [int(m.time_base) for m in pool]
    try:
        cycle = 0
        while time.monotonic() < t_end:
            for m, tb in zip(pool, base_tb):
                now = time.monotonic()
                if now >= next_sample:
                    samples.append(_sample(pipe, counts, now - t0))
                    if progress is not None:
                        progress(samples[-1])
                    next_sample += sample_s
                if now >= t_end:
                    break
                # pace: the events sent so far are due at sent / rate seconds
                target = t0 + sent_events / rate
                if target > now:
                    time.sleep(target - now)
                else:
                    lag_max = max(lag_max, now - target)
                m.seq = seq
                m.time_base = tb + cycle * span_ns  # each pass continues the time line
                stamp = 1_700_000_000_000_000_000 + m.time_base
                m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
                pipe.push_message(m)
                due.set()
                sent_events += m.n
                seq += 1
            cycle += 1
    finally:
        stop.set()
        worker.join(timeout=10.0)
        wall = time.monotonic() - t0
        stats = pipe.stats()
        pipe.close()
    after = [s for s in samples if s["t_s"] >= warmup_s]
    growth = None
    if len(after) >= 4:
        q = max(1, len(after) // 4)
        first = float(np.mean([s["total_rss_mb"] for s in after[:q]]))
        last = float(np.mean([s["total_rss_mb"] for s in after[-q:]]))
        growth = 100.0 * (last - first) / first
    achieved = sent_events / wall if wall > 0 else 0.0
    return {
        "bench": "soak",
        "minutes": round(wall / 60.0, 2),
        "rate_ev_s": rate,
        "achieved_ev_s": round(achieved),
        "sustained": bool(achieved >= 0.98 * rate),
        "intake_lag_max_s": round(lag_max, 3),
        "geometry": [width, height],
        "packet_ms": packet_ms,
        "backend": backend,
        "rate_hz": rate_hz,
        "events_sent": sent_events,
        "events_in": stats["events_in"],
        "messages": stats["messages"],
        "outputs": counts["outputs"],
        "outputs_per_s": round(counts["outputs"] / wall, 2) if wall > 0 else None,
        "dropped_outputs": stats["dropped_outputs"],
        "lost_messages": stats["lost_messages"],
        "time_resets": stats["time_resets"],
        "faults": stats["faults"],
        "worker_errors": counts["worker_errors"],
        "rss_growth_pct": None if growth is None else round(growth, 2),
        "flat_within_5pct": None if growth is None else bool(abs(growth) <= FLAT_PCT),
        "samples": samples,
        "host": host,
        "loadavg_1min_at_end": round(os.getloadavg()[0], 2),
    }


def run(args) -> int:
    """``teto bench soak``: run and print the JSON.

    Args:
        args: the parsed arguments.

    Returns:
        0.
    """
    def show(s):
        if not args.json or args.progress:
            print(f"soak t={s['t_s']:7.1f}s rss {s['rss_mb']:.0f}+{s['child_rss_mb'] or 0:.0f} "
                  f"MiB outputs {s['outputs']} dropped {s['dropped_outputs']} "
                  f"faults {s['faults']}",
                  file=sys.stderr)

    w, h = (int(v) for v in args.size.lower().split("x"))
    d = run_soak(args.minutes, args.rate, width=w, height=h, packet_ms=args.packet_ms,
                 sample_s=args.sample_s,
                 warmup_s=args.warmup_s, backend=args.backend, rate_hz=args.rate_hz,
                 progress=show)
    if args.out:
        from teto_ros.io.atomic import atomic_file

        with atomic_file(args.out, "w") as fh:
            json.dump(d, fh, indent=1)
    print(json.dumps(d) if args.json else json.dumps({k: v for k, v in d.items()
                                                      if k != "samples"}, indent=1))
    return 0


def register(subparsers) -> None:
    """Add ``teto bench soak``.

    Args:
        subparsers: the ``teto bench`` subparsers.
    """
    p = subparsers.add_parser("soak", help="long live-like run: memory over time, outputs, drops")
    p.add_argument("--minutes", type=float, default=1.0, help="wall time to run (default 1)")
    p.add_argument("--rate", type=float, default=1e6, help="events per second (default 1e6)")
    p.add_argument("--size", default="640x480", help="sensor WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--packet-ms", type=float, default=1.0,
                   help="event time per packet (default 1, like the drivers); the intake costs "
                        "per message, so longer packets reach higher event rates")
    p.add_argument("--backend", default="classical", help="motion backend (default classical)")
    p.add_argument("--rate-hz", type=float, default=30.0, help="output rate (default 30)")
    p.add_argument("--sample-s", type=float, default=10.0, help="seconds between samples")
    p.add_argument("--warmup-s", type=float, default=30.0,
                   help="start-up seconds left out of the flatness check")
    p.add_argument("--out", help="also write the JSON to this file")
    p.add_argument("--progress", action="store_true", help="print each sample on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.set_defaults(func=run)
