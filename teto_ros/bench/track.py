"""``teto bench track``: accuracy and speed of a motion backend on simulated ground truth.

For each requested size, a scene (``teto_ros.sim.make_scene``: ego-motion plus independent
objects by default) is simulated; events are fed through the rolling
:class:`~teto_ros.events.buffer.EventBuffer` and turned into exponential stacks
(:class:`~teto_ros.events.stack.ExpStacker`, as the pipeline)
at the output rate (default 30 Hz); the backend
steps on each stack. Reported (one JSON object):

- ``flow``: EPE, angular error, 1 px / 3 px outlier percentages of the step flow (between
  consecutive outputs) against ``gt.flow``, over all pixels and over the moving-object mask
  (pixel-weighted over all steps); ``flow_ref`` the same for the accumulated flow;
- ``tap`` / ``tap_moving`` / ``tap_256``: TAP-Vid delta_1..16, delta_avg, OA, AJ for user
  queries placed at two query frames (the first output and the middle one; frames after
  each query frame only), for all queries, for queries starting on moving objects, and
  for all queries with coordinates rescaled to 256x256 as TAP-Vid does;
- ``speed``: estimator outputs/s and per-step latency (median, p95, per stage), the
  stack-building time and the outputs/s of stack + step together.

``--live`` adds the JSON of the node engineer's ``python -m teto_ros.bench.live
--json`` (events through the real node); it is skipped cleanly without rclpy.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time

import numpy as np

from teto_ros.bench import add_sim_case_args, host_info, parse_sizes

TARGET_HZ = {(640, 480): 30.0, (1280, 720): 15.0}


class TrackBenchError(ValueError):
    """Bad option given to ``teto bench track``."""


def _parse_opts(items) -> dict:
    cfg = {}
    for item in items or []:
        if "=" not in item:
            raise TrackBenchError(f"--opt: expected KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            cfg[k] = json.loads(v)
        except json.JSONDecodeError:
            cfg[k] = v
    return cfg


def _query_points(gt, t_ns: int, w: int, h: int, n_grid: int, n_moving: int,
                  rng) -> tuple[np.ndarray, np.ndarray]:
    """Grid queries plus queries sampled on the moving-object mask at ``t_ns``; (xy, on_moving)."""
    nx = max(1, int(round(np.sqrt(n_grid * w / h))))
    ny = max(1, int(round(n_grid / nx)))
    xs = (np.arange(nx) + 0.5) * (w / nx)
    ys = (np.arange(ny) + 0.5) * (h / ny)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    mask = gt.moving_mask(t_ns)
    yy, xx = np.nonzero(mask[4:-4, 4:-4])
    if n_moving > 0 and yy.size:
        pick = rng.choice(yy.size, size=min(n_moving, yy.size), replace=False)
        mov = np.stack([xx[pick] + 4.0, yy[pick] + 4.0], axis=1)
    else:
        mov = np.zeros((0, 2))
    xy = np.concatenate([grid, mov]).astype(np.float32)
    xi = np.clip(np.round(xy).astype(np.int64), 0, [w - 1, h - 1])
    return xy, mask[xi[:, 1], xi[:, 0]]


def feed_packets(buf, ev: np.ndarray, pos: int, t: int, chunk_ns: int) -> int:
    """Append ``ev[pos:]`` up to time ``t`` to ``buf`` in ~``chunk_ns`` packets (as a driver
    publishes them); returns the index of the first event not fed."""
    ev_t = ev["t"]
    end = int(np.searchsorted(ev_t, t, side="right"))
    if end > pos:
        grid = np.arange(int(ev_t[pos]) + chunk_ns, int(t) + 1, chunk_ns)
        cuts = np.searchsorted(ev_t[pos:end], grid) + pos
        for a, b in zip(np.concatenate([[pos], cuts]), np.concatenate([cuts, [end]])):
            if b > a:
                buf.append(ev[a:b])
    return end


def simulate_case(scene_name: str, w: int, h: int, seed: int, duration: float, rate: float,
                  warmup: float, rgb: bool = False, speed: float = 1.0) -> dict:
    """Simulate one scene once; returns events, ground truth and the output times (and with
    ``rgb`` the ``(n, h, w, 3)`` uint8 RGB frames rendered at the output times, for the
    ``frames`` reference). ``speed`` scales every motion of the preset (``make_scene``)."""
    from teto_ros.sim import make_scene, simulate

    t0 = time.perf_counter()
    overrides = {} if float(speed) == 1.0 else {"speed": float(speed)}
    scene = make_scene(scene_name, width=w, height=h, seed=seed, **overrides)
    res = simulate(scene, warmup + duration, render_frames=False)
    sim_s = time.perf_counter() - t0
    gt = res.gt
    base = int(gt.sensor_t0_ns)
    period = int(round(1e9 / rate))
    times = (base + int(warmup * 1e9) + period * np.arange(int(np.floor(duration * rate + 1e-9))
                                                           + 1, dtype=np.int64))
    times = times[times <= base + int((warmup + duration) * 1e9)]
    if times.size < 3:
        raise TrackBenchError(f"--duration {duration} s at {rate} Hz gives fewer than 3 outputs")
    case = {"scene": scene_name, "w": w, "h": h, "seed": seed, "speed": float(speed),
            "events": res.events, "gt": gt, "times": times,
            "sim_s": sim_s, "span_s": warmup + duration}
    if rgb:
        from teto_ros.sim.render import Renderer

        ren = Renderer(scene)
        case["rgb"] = np.stack([ren.render_rgb8(gt.tau(int(t))) for t in times])
    return case


RGB_REFERENCES = ("frames",)


def build_estimator(backend: str, cfg: dict):
    """The estimator ``backend`` names: a registered motion backend, or ``frames`` (the
    weight-free RGB teacher run online on the rendered frames,
    :class:`~teto_ros.bench.frames_ref.FramesTracker`)."""
    if backend == "frames":
        from teto_ros.bench.frames_ref import FramesTracker

        try:
            return FramesTracker(**cfg)
        except TypeError as exc:
            raise TrackBenchError(f"frames: bad options {sorted(cfg)} ({exc})") from None
    from teto_ros.motion.base import get_backend

    return get_backend(backend, **cfg)


def run_size(backend: str, cfg: dict, scene_name: str, w: int, h: int, seed: int, duration: float,
             rate: float,
             warmup: float, n_events: int, bins: int, n_grid: int, n_moving: int,
             chunk_ms: float = 1.0) -> dict:
    """Simulate and evaluate one backend configuration (see :func:`evaluate`)."""
    case = simulate_case(scene_name, w, h, seed, duration, rate, warmup,
                         rgb=backend in RGB_REFERENCES)
    return evaluate(backend, cfg, case, n_events, bins, n_grid, n_moving, chunk_ms)


def evaluate(backend: str, cfg: dict, case: dict, n_events: int, bins: int, n_grid: int,
             n_moving: int,
             chunk_ms: float = 1.0, record: dict | None = None) -> dict:
    """Run ``backend`` with options ``cfg`` over a simulated ``case`` and measure it.

    ``record`` (a dict) also receives ``flow_steps`` (the per-step flow metrics) and
    ``last_flow`` (predicted flow, ground truth and moving mask of the last step), for plots.
    """
    from teto_ros.eval.flow import flow_metrics, mean_reports
    from teto_ros.eval.tap import tap_metrics, tap_metrics_mean
    from teto_ros.events.buffer import EventBuffer
    from teto_ros.events.stack import ExpStacker

    ev, gt, times = case["events"], case["gt"], case["times"]
    w, h, seed = case["w"], case["h"], case["seed"]
    est = build_estimator(backend, cfg)
    on_rgb = bool(getattr(est, "needs_rgb", False))
    if on_rgb and "rgb" not in case:
        raise TrackBenchError(f"{backend}: needs the RGB frames (simulate_case(..., rgb=True))")
    est.reset(w, h)
    stacker = ExpStacker(w, h, n=n_events, bins=bins)  # as the pipeline stacks
    rng = np.random.default_rng(seed)
    qframes = [0, len(times) // 2]
    batches = []  # (frame, ids, xy0, on_moving)

    buf = EventBuffer(capacity=max(2 * n_events, 1_000_000))
    chunk = max(1, int(chunk_ms * 1e6))
    pos = 0
    flows_all, flows_mov, ref_all, ref_mov = [], [], [], []
    step_s, step_cpu, stack_s, stages = [], [], [], {}
    track_xy = {}
    track_vis = {}
    prev_t = None
    for k, t in enumerate(times):
        pos = feed_packets(buf, ev, pos, int(t), chunk)
        if k in qframes:
            xy0, on_mov = _query_points(gt, int(t), w, h, n_grid, n_moving, rng)
            ids = est.add_queries(xy0, t_ns=int(t))
            batches.append((k, ids, xy0, on_mov))
        ts = time.perf_counter()
        window = buf.window_before(int(t), n_events)
        stack = stacker(window)
        stack_s.append(time.perf_counter() - ts)
        ts, tc = time.perf_counter(), time.process_time()
        out = est.step_rgb(case["rgb"][k], int(t)) if on_rgb else est.step(stack, int(t),
                                                                             events=window)
        step_s.append(time.perf_counter() - ts)
        step_cpu.append(time.process_time() - tc)
        for name, v in out.timing.items():
            stages.setdefault(name, []).append(v)
        tr = out.tracks
        for _, ids, _, _ in batches:
            idx = tr.index_of(ids)
            if len(tr):
                xy = np.where(idx[:, None] >= 0, tr.xy[np.maximum(idx, 0)], np.nan)
                vis = np.where(idx >= 0, tr.visible[np.maximum(idx, 0)], False)
            else:
                xy = np.full((len(ids), 2), np.nan, np.float32)
                vis = np.zeros(len(ids), bool)
            track_xy.setdefault(int(ids[0]), []).append(xy)
            track_vis.setdefault(int(ids[0]), []).append(vis)
        if prev_t is not None:
            g = gt.flow(int(prev_t), int(t))
            m = gt.moving_mask(int(prev_t))
            flows_all.append(flow_metrics(out.flow, g))
            flows_mov.append(flow_metrics(out.flow, g, m))
            if record is not None:
                record.setdefault("flow_steps", []).append(flows_all[-1])
                record["last_flow"] = (np.array(out.flow), g, m)
            if out.flow_ref is not None and out.t_ref_ns < int(t):
                gr = gt.flow(int(out.t_ref_ns), int(t))
                mr = gt.moving_mask(int(out.t_ref_ns))
                ref_all.append(flow_metrics(out.flow_ref, gr))
                ref_mov.append(flow_metrics(out.flow_ref, gr, mr))
        prev_t = t

    # TAP metrics per query batch (one "video" each), then averaged like TAP-Vid
    per_all, per_mov, per_256 = [], [], []
    for k, ids, xy0, on_mov in batches:
        ft = times[k:]
        gxy, gvis = gt.tracks(xy0, int(times[k]), ft)
        pxy = np.stack(track_xy[int(ids[0])], axis=1)
        pvis = np.stack(track_vis[int(ids[0])], axis=1)
        qf = np.zeros(len(ids), np.int64)
        per_all.append(tap_metrics(qf, gxy, gvis, pxy, pvis))
        per_256.append(tap_metrics(qf, gxy, gvis, pxy, pvis, image_size=(w, h),
                                   eval_size=(256, 256)))
        if on_mov.any():
            per_mov.append(tap_metrics(qf[on_mov], gxy[on_mov], gvis[on_mov], pxy[on_mov],
                                       pvis[on_mov]))

    steps = np.array(step_s[1:])  # the first step has no flow to compute
    stacks = np.array(stack_s[1:])
    both = steps + stacks
    target = TARGET_HZ.get((w, h))
    ops = float(1.0 / steps.mean())
    return {
        "size": f"{w}x{h}",
        "scene": case["scene"],
        "seed": seed,
        "backend": backend,
        "input": "rgb" if on_rgb else "events",
        "backend_options": dict(cfg),
        "events": int(ev.shape[0]),
        "event_rate_mev_s": round(float(ev.shape[0]) / case["span_s"] / 1e6, 3),
        "sim_s": round(case["sim_s"], 2),
        "n_outputs": int(times.size),
        "flow": {"all": mean_reports(flows_all), "moving": mean_reports(flows_mov)},
        "flow_ref": {"all": mean_reports(ref_all), "moving": mean_reports(ref_mov)} if ref_all
        else None,
        "tap": tap_metrics_mean(per_all),
        "tap_moving": tap_metrics_mean(per_mov) if per_mov else None,
        "tap_256": tap_metrics_mean(per_256),
        "n_queries": int(sum(len(b[1]) for b in batches)),
        "n_queries_moving": int(sum(int(b[3].sum()) for b in batches)),
        "speed": {
            "outputs_per_s": round(ops, 2),
            "step_ms_median": round(1000 * float(np.median(steps)), 2),
            "step_ms_p95": round(1000 * float(np.percentile(steps, 95)), 2),
            "step_cpu_ms_median": round(1000 * float(np.median(step_cpu[1:])), 2),
            "load_average_1min": round(_loadavg(), 2),
            "stack_ms_median": round(1000 * float(np.median(stacks)), 2),
            "stack_plus_step_outputs_per_s": round(float(1.0 / both.mean()), 2),
            "stages_ms_median": {k: round(1000 * float(np.median(v[1:])), 2) for k,
                                 v in stages.items()},
            "target_hz": target,
            "target_met": None if target is None else bool(ops >= target),
        },
    }


def _finite(obj):
    """NaN/inf -> None so the output is strict JSON (undefined metrics print as null)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _loadavg() -> float:
    try:
        import os

        return float(os.getloadavg()[0])
    except (OSError, AttributeError):
        return float("nan")


def _live(timeout_s: float) -> dict:
    if importlib.util.find_spec("rclpy") is None:
        return {"skipped": "rclpy is not importable in this environment"}
    if importlib.util.find_spec("teto_ros.bench.live") is None:
        return {"skipped": "teto_ros.bench.live is not available"}
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "teto_ros.bench.live", "--json"],
            capture_output=True, text=True, timeout=timeout_s,
        )
    except subprocess.TimeoutExpired:
        return {"error": f"live_bench timed out after {timeout_s:.0f} s"}
    if proc.returncode != 0:
        return {"error": f"live_bench exited {proc.returncode}",
                "stderr_tail": proc.stderr[-2000:]}
    lines = [ln for ln in proc.stdout.strip().splitlines() if ln.strip()]
    try:
        return json.loads(lines[-1]) if lines else {"error": "live_bench printed nothing"}
    except json.JSONDecodeError:
        try:
            return json.loads(proc.stdout)
        except json.JSONDecodeError:
            return {"error": "live_bench output is not JSON", "stdout_tail": proc.stdout[-2000:]}


def _parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise TrackBenchError(f"--seeds: {text!r} is not a comma-separated list of integers"
                              ) from None
    if not seeds:
        raise TrackBenchError("--seeds: no seed given")
    return seeds


def run(args) -> int:
    """Run ``teto bench track``: print the JSON report.

    Args:
        args: the parsed command line (:func:`register`).

    Returns:
        The exit code.

    Raises:
        TrackBenchError: bad options (sizes, variants, durations).
    """
    try:
        sizes = parse_sizes(args.sizes, min_side=32)
    except ValueError as exc:
        raise TrackBenchError(str(exc)) from None
    cfg = _parse_opts(args.opt)
    if args.duration <= 0 or args.rate <= 0 or not args.speed > 0:
        raise TrackBenchError("--duration, --rate and --speed must be positive")
    variants = [cfg]
    for text in args.variant or []:
        try:
            v = json.loads(text)
        except json.JSONDecodeError as exc:
            raise TrackBenchError(f"--variant: {text!r} is not a JSON object ({exc})") from None
        if not isinstance(v, dict):
            raise TrackBenchError(f"--variant: {text!r} is not a JSON object")
        variants.append({**cfg, **v})
    if args.sweep:
        return _run_sweep(args, variants)
    if args.step_cpu:
        report = {"target": "track", "step_cpu": step_cpu(args.backend, variants, sizes),
                  "host": host_info(), "load_average_1min_at_end": round(_loadavg(), 2)}
        print(json.dumps(_finite(report), indent=None if args.json else 2, allow_nan=False))
        return 0
    compare = [b for b in (args.compare or "").split(",") if b]
    runs = [(args.backend, v) for v in variants] + [(b, {}) for b in compare]
    seeds = _parse_seeds(args.seeds) if args.seeds else [args.seed]
    results = []
    for w, h in sizes:
        for seed in seeds:
            case = simulate_case(args.scene, w, h, seed, args.duration, args.rate, args.warmup,
                                 rgb=any(b in RGB_REFERENCES for b, _ in runs),
                                 speed=args.speed)
            for b, v in runs:
                results.append(evaluate(b, v, case, args.n_events, args.bins, args.queries,
                                        args.moving_queries))
            del case
    report = {
        "target": "track",
        "host": host_info(),
        "backend": args.backend,
        "compare": compare,
        "seeds": seeds,
        "scene_speed": args.speed,
        "backend_options": cfg,
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "n_events": args.n_events,
        "bins": args.bins,
        "results": results,
    }
    if args.live:
        report["live"] = _live(args.live_timeout)
    print(json.dumps(_finite(report), indent=None if args.json else 2, allow_nan=False))
    return 0


def step_cpu(backend: str, variants: list[dict], sizes, rate_mev_s: float = 5.0,
             outputs: int = 32) -> dict:
    """Estimator thread CPU time per output on the live bench's synthetic stream (what the
    node's estimator process spends; far less sensitive to machine load than wall time).

    Args:
        backend: motion backend.
        variants: option dicts, measured one after the other on the same events.
        sizes: (w, h) pairs.
        rate_mev_s: event rate of the synthetic stream.
        outputs: outputs per measurement at 30 Hz (the first two are not counted).

    Returns:
        ``{"WxH": [{"backend_options", "cpu_ms_median", "cpu_ms_max", "cpu_ms_min",
        "process_cpu_ms_median", "process_cpu_ms_min", "wall_ms_median"}]}`` (``cpu``: the
        stepping thread; ``process_cpu``: with OpenCV's worker threads).
    """
    from teto_ros.bench.io import synthetic_stream
    from teto_ros.motion.base import get_backend

    period = 33_333_333
    res = {}
    for w, h in sizes:
        n_ev = int(rate_mev_s * 1e6 * (0.1 + outputs / 30.0)) + 1
        ev = synthetic_stream(n_ev, w, h, rate_mev_s=rate_mev_s)  # t in ns
        rows = []
        for cfg in variants:
            est = get_backend(backend, **cfg)
            est.want_flow_ref = False  # as the node
            est.reset(w, h)
            if not getattr(est, "events_only", False):
                raise TrackBenchError(
                    f"--step-cpu: backend {backend!r} needs stacks (events only)")
            need = est.events_needed(300_000, 10)
            t0 = int(ev["t"][0]) + 100_000_000
            cpu, wall, proc = [], [], []
            for k in range(outputs):
                t = t0 + k * period
                end = int(np.searchsorted(ev["t"], t, side="right"))
                win = ev[max(0, end - need):end]
                a, b, c = time.thread_time(), time.perf_counter(), time.process_time()
                est.step(None, t, events=win, stack_spec=(300_000, 10, "sum"))
                cpu.append(time.thread_time() - a)
                wall.append(time.perf_counter() - b)
                proc.append(time.process_time() - c)  # OpenCV's worker threads included
            rows.append({"backend_options": dict(cfg),
                         "cpu_ms_median": round(1000 * float(np.median(cpu[2:])), 2),
                         "cpu_ms_max": round(1000 * float(np.max(cpu[2:])), 2),
                         "cpu_ms_min": round(1000 * float(np.min(cpu[2:])), 2),
                         "process_cpu_ms_median": round(1000 * float(np.median(proc[2:])), 2),
                         "process_cpu_ms_min": round(1000 * float(np.min(proc[2:])), 2),
                         "wall_ms_median": round(1000 * float(np.median(wall[2:])), 2)})
        res[f"{w}x{h}"] = rows
    return res


def _run_sweep(args, variants) -> int:
    """``--sweep quick|full``: the sweep of :mod:`teto_ros.bench.sweep`, one JSON object."""
    from teto_ros.bench.sweep import run_sweep

    cells = [c.strip() for c in args.cells.split(",") if c.strip()] if args.cells else None
    t0 = time.perf_counter()
    report = run_sweep(args.sweep, args.backend, variants, seed=args.seed, cells=cells,
                       rate=args.rate, warmup=args.warmup, n_events=args.n_events, bins=args.bins,
                       n_grid=args.queries, n_moving=args.moving_queries, peer=not args.no_peer,
                       cache_dir=args.cache_dir,
                       progress=lambda m: print(m, file=sys.stderr, flush=True))
    report = {"target": "track", "sweep": args.sweep, "host": host_info(), "backend": args.backend,
              "wall_s": round(time.perf_counter() - t0, 1),
              "load_average_1min_at_end": round(_loadavg(), 2),
              **report}
    print(json.dumps(_finite(report), indent=None if args.json else 2, allow_nan=False))
    return 0


def register(subparsers) -> None:
    """Add the ``bench track`` subcommand.

    Args:
        subparsers: the argparse subparsers action to add it to.
    """
    p = subparsers.add_parser("track", help="motion-backend accuracy (flow EPE/AE, TAP) and speed "
                                            "on simulated GT")
    p.add_argument("--json", action="store_true", help="print one JSON line (default: indented "
                                                       "JSON)")
    add_sim_case_args(p, duration=0.6)  # --duration: per size
    p.add_argument("--variant", action="append", metavar="JSON",
                   help="extra backend options to compare on the same simulation, e.g. "
                        "'{\"max_proc_width\": 320}'")
    p.add_argument("--sizes", default="640x480,1280x720", help="comma-separated WIDTHxHEIGHT list")
    p.add_argument("--compare", metavar="B1,B2",
                   help="more backends run with their default options on the same simulation "
                        "(each result names its backend); 'frames' is the weight-free RGB "
                        "teacher on frames rendered at the output times, a reference")
    p.add_argument("--seeds", metavar="S1,S2",
                   help="comma-separated scene seeds (one simulation each; overrides --seed)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="scale on every motion of the scene preset (make_scene's speed; "
                        "default 1)")
    p.add_argument("--moving-queries", type=int, default=32,
                   help="queries on moving objects per query frame")
    p.add_argument("--sweep", choices=("quick", "full"),
                   help="accuracy sweep over event rate, speed, rotation/zoom and occluders, "
                        "beside dv-processing's tracker (docs/benchmarks.md); --sizes, --scene "
                        "and --duration are ignored")
    p.add_argument("--cells", help="--sweep: comma-separated cell names (default: the profile's)")
    p.add_argument("--step-cpu", action="store_true",
                   help="estimator thread CPU time per output on a synthetic 5 M ev/s stream "
                        "(each --variant, each --sizes; no simulation)")
    p.add_argument("--no-peer", action="store_true",
                   help="--sweep: do not run dv-processing's tracker")
    p.add_argument("--cache-dir",
                   help="--sweep: simulated-events cache (default ~/.cache/teto_ros/sweep)")
    p.add_argument("--live", action="store_true", help="also run python -m teto_ros.bench.live "
                                                       "--json")
    p.add_argument("--live-timeout", type=float, default=300.0)
    p.set_defaults(func=run)
