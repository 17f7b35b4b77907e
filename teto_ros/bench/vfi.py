"""``teto bench vfi --json``: frame interpolation quality and speed on simulated scenes.

Quality: each scene is simulated (events + frames at ``--frame-rate``), and between each pair
of consecutive frames the ``K - 1`` frames at ``t0 + i (t1 - t0) / K`` are interpolated by
every method and compared with the simulator's rendering at those times (the true
intermediate frames). Scenes: ``objects_fast`` (static textured background, 3 fast objects
passing each other: occlusions) and ``ego_objects_fast`` (ego-motion + objects), both at
2.5x the simulator's default speed. Methods: ``splat`` (events), ``frame_flow`` (frame-only
flow, linear motion), ``blend``, ``nearest``. PSNR on [0, 1] and SSIM (11x11 Gaussian,
RGB; :mod:`teto_ros.eval.vfi`), per-frame averages over all targets, overall and on the
moving objects (the ground truth's independently-moving mask at each target time), and on
the occlusion regions (``psnr_occlusion``: background at the target time that a moving object
covers in either input frame, disoccluded or about to be covered). ``splat_nomask`` is splat
without the event motion mask (``use_mask=False``), ``splat_noego`` without the ego-motion
compensation of a moving camera (``ego=False``, :mod:`teto_ros.vfi.ego`).

Speed: new frames per second of ``splat`` (and the baselines) at ``--speed-size``
(default 970x625) and x8 on this CPU, the best of ``--repeats``, both per wall second and
per CPU second of this process (``new_frames_per_cpu_s``: on a shared machine the wall
figure measures the neighbours too), with the load average before and after each method's
runs and the goal (``GOAL_FRAMES_PER_S``) checked against both.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

METHODS = ("splat", "splat_nomask", "splat_noego", "frame_flow", "blend", "nearest")
GOAL_FRAMES_PER_S = 10.0  # splat at GOAL_SIZE on the CPU (issue 13)
GOAL_SIZE = (970, 625)
# name -> (backend, options)
_BACKENDS = {
    "splat_nomask": ("splat", {"use_mask": False}),
    "splat_noego": ("splat", {"ego": False}),
}


def _make(method: str):
    from teto_ros.vfi.base import make_interpolator

    backend, opts = _BACKENDS.get(method, (method, {}))
    return make_interpolator(backend, **opts)
SCENES = {
    "objects_fast": dict(name="objects_only", seed=4, speed=2.5, n_objects=3),
    "ego_objects_fast": dict(name="ego_objects", seed=1, speed=2.5),
}


def sim_intervals(res, context: int = 20_000) -> list:
    """The intervals between consecutive frames of a simulation, with ``context`` events on
    each side (:class:`~teto_ros.vfi.base.Interval`)."""
    from teto_ros.vfi.base import Interval

    ev, ft = res.events, res.frame_times_ns
    t = ev["t"]
    out = []
    for i in range(len(ft) - 1):
        t0, t1 = int(ft[i]), int(ft[i + 1])
        a, b = np.searchsorted(t, t0, side="left"), np.searchsorted(t, t1, side="right")
        out.append(
            Interval(
                res.frames[i],
                res.frames[i + 1],
                t0,
                t1,
                ev[a:b],
                res.gt.width,
                res.gt.height,
                events_before=ev[max(0, a - context) : a],
                events_after=ev[b : b + context],
            )
        )
    return out


def _simulate(spec: dict, width: int, height: int, duration: float, frame_rate: float):
    from teto_ros.sim import make_scene, simulate

    kw = dict(spec)
    scene = make_scene(kw.pop("name"), width, height, seed=kw.pop("seed"), **kw)
    return simulate(scene, duration, frame_rate=frame_rate)


def quality(width: int, height: int, duration: float, frame_rate: float, factors) -> dict:
    """PSNR / SSIM of every method on every scene and factor (module docstring)."""
    from teto_ros.eval.vfi import psnr, ssim
    from teto_ros.sim.render import Renderer
    from teto_ros.vfi.base import target_times

    out = {}
    for sname, spec in SCENES.items():
        res = _simulate(spec, width, height, duration, frame_rate)
        ren = Renderer(res.gt.scene)
        ivs = sim_intervals(res)
        sc = {
            "events": int(res.events.size),
            "frames": len(res.frame_times_ns),
            "intervals": len(ivs),
        }
        for k in factors:
            keys = ("psnr", "ssim", "psnr_moving", "ssim_moving", "psnr_occlusion")
            per = {m: {key: [] for key in keys} for m in METHODS}
            for iv in ivs:
                tg = target_times(iv.t0_ns, iv.t1_ns, k)
                truth = [ren.render_rgb8(res.gt.tau(t)) for t in tg]
                moving = [res.gt.moving_mask(t) for t in tg]
                ends = res.gt.moving_mask(iv.t0_ns) | res.gt.moving_mask(iv.t1_ns)
                for m in METHODS:
                    frames = _make(m).interpolate(iv, tg)
                    for f, g, mv in zip(frames, truth, moving):
                        occ = ends & ~mv  # background at t that an object covers at t0 or t1
                        if occ.any():
                            per[m]["psnr_occlusion"].append(psnr(f, g, mask=occ))
                        per[m]["psnr"].append(psnr(f, g))
                        per[m]["ssim"].append(ssim(f, g))
                        if mv.any():
                            per[m]["psnr_moving"].append(psnr(f, g, mask=mv))
                            ys, xs = np.nonzero(mv)  # SSIM over the objects' bounding box
                            box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
                            if min(box[0].stop - box[0].start, box[1].stop - box[1].start) >= 11:
                                per[m]["ssim_moving"].append(ssim(f[box], g[box]))
            sc[f"x{k}"] = {
                m: {key: (round(float(np.mean(v)), 3) if v else None) for key, v in d.items()}
                for m, d in per.items()
            }
            sc[f"x{k}"]["n_frames"] = len(ivs) * (k - 1)
        out[sname] = sc
    return out


def speed(width: int, height: int, factor: int, repeats: int) -> dict:
    """New frames per second of each method at ``width`` x ``height`` and ``factor``."""
    from teto_ros.vfi.base import make_interpolator, target_times

    res = _simulate(SCENES["ego_objects_fast"], width, height, 0.1, 20.0)
    ivs = sim_intervals(res)
    out = {
        "size": f"{width}x{height}",
        "factor": factor,
        "events_per_interval": [int(iv.events.size) for iv in ivs],
    }
    for m in ("splat", "frame_flow", "blend"):
        load_before = [round(v, 2) for v in os.getloadavg()]
        interp = make_interpolator(m)
        interp.interpolate(ivs[0], target_times(ivs[0].t0_ns, ivs[0].t1_ns, factor))  # warm up
        best = best_cpu = None
        stages = None
        for _ in range(max(1, repeats)):
            c, p = time.perf_counter(), time.process_time()
            for iv in ivs:
                interp.interpolate(iv, target_times(iv.t0_ns, iv.t1_ns, factor))
            dt, dp = time.perf_counter() - c, time.process_time() - p
            best_cpu = dp if best_cpu is None else min(best_cpu, dp)
            if best is None or dt < best:
                best = dt
                stages = dict(getattr(interp, "last_timing", {}) or {})
        n = len(ivs) * (factor - 1)
        out[m] = {
            "new_frames_per_s": round(n / best, 2),
            "ms_per_interval": round(1e3 * best / len(ivs), 1),
            # CPU seconds of this process (all threads): on a shared, overloaded machine the
            # wall time measures the neighbours as much as the code
            "new_frames_per_cpu_s": round(n / best_cpu, 2),
            "loadavg_before": load_before,
            "loadavg_after": [round(v, 2) for v in os.getloadavg()],
        }
        if stages:
            out[m]["last_interval_stages_ms"] = {k: round(1e3 * v, 1) for k, v in stages.items()}
        if hasattr(interp, "threads"):
            out[m]["threads"] = interp.threads
        interp.close()
    s, at_goal_size = out["splat"], (width, height) == GOAL_SIZE
    out["goal"] = f"splat >= {GOAL_FRAMES_PER_S:g} new frames/s at {GOAL_SIZE[0]}x{GOAL_SIZE[1]}"
    out["goal_met_wall"] = s["new_frames_per_s"] >= GOAL_FRAMES_PER_S if at_goal_size else None
    out["goal_met_per_cpu_s"] = (
        s["new_frames_per_cpu_s"] >= GOAL_FRAMES_PER_S if at_goal_size else None
    )
    out["cpus"] = os.cpu_count()
    return out


def run(args) -> int:
    """Run the benchmark and print its JSON."""
    from teto_ros.bench import host_info

    w, h = (int(v) for v in args.size.lower().split("x"))
    sw, sh = (int(v) for v in args.speed_size.lower().split("x"))
    factors = [int(f) for f in args.factors.split(",")]
    wall = time.perf_counter()
    result = {
        "bench": "vfi",
        "host": host_info(),
        "loadavg_at_start": [round(v, 2) for v in os.getloadavg()],
    }
    if not args.no_quality:
        result["quality"] = {
            "size": f"{w}x{h}",
            "duration_s": args.duration,
            "frame_rate_hz": args.frame_rate,
            "moving": "ground-truth independently-moving objects at each target (SSIM: their "
            "bounding box)",
            "occlusion": "background at each target covered by a moving object at t0 or t1",
            "ssim": "11x11 Gaussian sigma 1.5, RGB channels averaged (skimage gaussian_weights)",
            "scenes": quality(w, h, args.duration, args.frame_rate, factors),
        }
    if not args.no_speed:
        result["speed"] = speed(sw, sh, max(factors), args.repeats)
    result["loadavg_1min_at_end"] = round(os.getloadavg()[0], 2)
    result["wall_s"] = round(time.perf_counter() - wall, 1)
    print(json.dumps(result, indent=None if args.json else 1))
    return 0


def register(subparsers) -> None:
    """Add ``teto bench vfi``."""
    p = subparsers.add_parser(
        "vfi", help="frame interpolation: PSNR/SSIM on simulated scenes, splat frames/s"
    )
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.add_argument("--size", default="320x240", help="WIDTHxHEIGHT of the quality scenes")
    p.add_argument("--duration", type=float, default=0.3, help="simulated seconds per scene")
    p.add_argument("--frame-rate", type=float, default=10.0, help="input frame rate (Hz)")
    p.add_argument("--factors", default="4,8", help="comma-separated interpolation factors")
    p.add_argument("--speed-size", default="970x625", help="WIDTHxHEIGHT of the speed run")
    p.add_argument("--repeats", type=int, default=2, help="timed repeats (best kept)")
    p.add_argument("--no-speed", action="store_true", help="skip the speed run")
    p.add_argument("--no-quality", action="store_true", help="skip the quality runs")
    p.set_defaults(func=run)
