"""The accuracy sweep of ``teto bench track --sweep quick|full`` (issue 12).

Cells span event rate (texture density, contrast threshold, speed), speed, rotation, zoom and
independently moving, occluding objects (:func:`teto_ros.sim.make_sweep_scene`). Every cell is
simulated from its seed (events cached under ``--cache-dir``, never committed) and run through

- our backend (the pipeline's path: events in ~1 ms packets into the rolling buffer, the
  estimator's ``events_only`` step at the output rate), and
- the peer a user would pick instead: dv-processing's ``EventFeatureLKTracker`` on
  ``EdgeMapAccumulator`` frames at the same rate (pip ``dv-processing``,
  ``requirements-bench.txt``; the cell reports ``"peer": {"skipped": ...}`` without it).

Both are scored by the same metrics on the same queries: the peer's own corners at the query
frames (``tap_peer_queries``); ours also on a grid plus points on moving objects
(``tap``). Per cell: flow EPE / AE / 1 px and 3 px outliers and the flow *gain* (least-squares
slope of predicted against true flow, ``sum(p.g) / sum(g.g)`` over all pixels and steps; also
``gain_moving`` / ``gain_static`` over the moving objects and the rest), the
zero-flow EPE, TAP delta_avg / OA / AJ, and the always-visible (OA) and zero-motion (delta, AJ)
baselines of each query set.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

# name, scene parameters (px/s, rad/s, 1/s), simulator contrast threshold
_CELLS = (
    ("slow20", dict(speed=20.0), 0.2),
    ("ego80_sparse", dict(speed=80.0, texture_cell=48.0), 0.35),
    ("ego150", dict(speed=150.0, texture_cell=40.0), 0.3),
    ("ego300", dict(speed=300.0), 0.2),
    ("ego300_rot_zoom", dict(speed=300.0, rotation=0.4, zoom=0.3), 0.2),
    (
        "ego150_occluders600",
        dict(speed=150.0, texture_cell=40.0, n_objects=3, object_speed=600.0),
        0.3,
    ),
    ("ego600_dense", dict(speed=600.0), 0.2),
    ("ego1500", dict(speed=1500.0, texture_cell=56.0), 0.45),
    ("objects1500", dict(speed=0.0, n_objects=2, object_speed=1500.0), 0.2),
)
QUICK_CELLS = ("ego150", "ego150_occluders600", "ego600_dense")
PROFILES = {
    "quick": dict(width=320, height=240, duration=1.2, cells=QUICK_CELLS),
    "full": dict(width=640, height=480, duration=2.0, cells=tuple(c[0] for c in _CELLS)),
}
CELLS = {name: (params, contrast) for name, params, contrast in _CELLS}


class SweepError(ValueError):
    """Bad sweep option (profile, cell name, cache directory)."""


def default_cache_dir() -> Path:
    """``$TETO_CACHE_DIR/sweep`` or ``~/.cache/teto_ros/sweep``: simulated cells, re-made from
    their seed when absent."""
    root = os.environ.get("TETO_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "teto_ros"
    )
    return Path(root) / "sweep"


def simulate_cell(
    name: str,
    width: int,
    height: int,
    seed: int,
    duration: float,
    warmup: float,
    rate: float,
    cache_dir: Path | None = None,
) -> dict:
    """Simulate (or load from the cache) one sweep cell; returns the case dict of
    :func:`teto_ros.bench.track.evaluate` plus ``cell``, ``params``, ``contrast``, ``cached``.

    Args:
        name: a key of :data:`CELLS`.
        width: sensor width (px).
        height: sensor height (px).
        seed: scene and simulator seed.
        duration: seconds of outputs.
        warmup: seconds simulated before the first output.
        rate: output rate (Hz).
        cache_dir: where simulated events are kept (None: not cached).

    Returns:
        The case dict (events, ground truth, output times, ...).
    """
    from teto_ros.io.atomic import atomic_file
    from teto_ros.sim import GroundTruth, SimConfig, make_sweep_scene, simulate

    if name not in CELLS:
        raise SweepError(f"sweep: unknown cell {name!r} (cells: {', '.join(CELLS)})")
    params, contrast = CELLS[name]
    scene = make_sweep_scene(width, height, seed=seed, **params)
    cfg = SimConfig(contrast_on=contrast, contrast_off=contrast).validate()
    span = warmup + duration
    key = hashlib.sha1(
        json.dumps([scene.to_dict(), cfg.to_dict(), span], sort_keys=True).encode()
    ).hexdigest()[:16]
    path = (
        None
        if cache_dir is None
        else Path(cache_dir) / f"{name}_{width}x{height}_s{seed}_{key}.npy"
    )
    t0 = time.perf_counter()
    cached = path is not None and path.exists()
    if cached:
        events = np.load(path)
        gt = GroundTruth(
            scene,
            cfg.sensor_t0_ns,
            cfg.sensor_t0_ns,
            cfg.sensor_t0_ns + int(round(span * 1e9)),
            sim_config=cfg.to_dict(),
        )
    else:
        res = simulate(scene, span, config=cfg, render_frames=False)
        events, gt = res.events, res.gt
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_file(path, "wb") as fh:
                np.save(fh, events)
    base = int(gt.sensor_t0_ns)
    period = int(round(1e9 / rate))
    times = (
        base
        + int(warmup * 1e9)
        + period * np.arange(int(np.floor(duration * rate + 1e-9)) + 1, dtype=np.int64)
    )
    times = times[times <= base + int(span * 1e9)]
    return {
        "scene": "sweep",
        "cell": name,
        "params": dict(params),
        "contrast": contrast,
        "w": width,
        "h": height,
        "seed": seed,
        "events": events,
        "gt": gt,
        "times": times,
        "sim_s": time.perf_counter() - t0,
        "span_s": span,
        "cached": cached,
    }


def run_peer(case: dict, qframes) -> dict:
    """dv-processing's EventFeatureLKTracker over ``case``: its corners at each of ``qframes``
    (the query sets) and their tracks at every output.

    The events up to each output time are given to the tracker, which makes frames at the
    output rate by itself; its newest result is taken as the output (its ``timestamp`` is
    the time the tracks are scored at). A track is visible while its id is tracked; a lost
    track keeps its last position.
    """
    try:
        import dv_processing as dv
    except ImportError:
        return {
            "skipped": "dv-processing is not installed (pip install -r requirements-bench.txt)"
        }
    ev, times = case["events"], case["times"]
    w, h = case["w"], case["h"]
    rate = 1e9 / float(times[1] - times[0])
    tracker = dv.features.EventFeatureLKTracker.RegularTracker((w, h))
    tracker.setFramerate(int(round(rate)))
    tracker.setAccumulator(dv.EdgeMapAccumulator((w, h)))
    cols = ev[["x", "y", "polarity", "t"]]
    ev_t = ev["t"]
    pos = 0
    outs, labels, step_s = [], [], []
    for t in times:
        end = int(np.searchsorted(ev_t, t, side="right"))
        store = dv.EventStore()
        # per-event Python only to fill dv's EventStore, one output's events at a time (the
        # whole list of a 40 M event cell would take several GB)
        for x, y, p, tt in cols[pos:end].tolist():
            store.push_back(tt // 1000, x, y, bool(p))
        pos = end
        ts = time.perf_counter()
        tracker.accept(store)
        last = None
        while True:
            r = tracker.runTracking()
            if r is None:
                break
            last = r
        step_s.append(time.perf_counter() - ts)
        if last is None:
            outs.append({})
            labels.append(int(t))
        else:
            outs.append({int(k.class_id): k.pt for k in last.keypoints})
            labels.append(int(last.timestamp) * 1000)
    batches = []
    for k in qframes:
        # corners on the image (the tracker reports sub-pixel positions up to the border)
        ids = sorted(i for i, (x, y) in outs[k].items() if 0 <= x <= w - 1 and 0 <= y <= h - 1)
        if not ids:
            continue
        xy = np.full((len(ids), len(times) - k, 2), np.nan, np.float64)
        vis = np.zeros((len(ids), len(times) - k), bool)
        last = np.array([outs[k][i] for i in ids], np.float64)
        for j in range(k, len(times)):
            cur = outs[j]
            for n, i in enumerate(ids):  # ids: at most the tracker's max tracks (200)
                p = cur.get(i)
                if p is not None:
                    last[n] = p
                    vis[n, j - k] = True
            xy[:, j - k] = last
        batches.append(
            {
                "frame": k,
                "xy0": xy[:, 0].copy(),
                "xy": xy,
                "vis": vis,
                "label_times": np.array(labels[k:], np.int64),
            }
        )
    lag = np.array(times, np.int64) - np.array(labels, np.int64)
    return {
        "batches": batches,
        "step_ms_median": round(1000 * float(np.median(step_s[1:])), 2),
        "step_ms_p95": round(1000 * float(np.percentile(step_s[1:], 95)), 2),
        "label_lag_ms_median": round(float(np.median(lag)) / 1e6, 2),
    }


def gain_sums(f: np.ndarray, g: np.ndarray, mov: np.ndarray | None) -> tuple[float, ...]:
    """The gain's sums of one output: ``(sum p.g, sum g.g)`` over all pixels, then over the
    ``mov`` pixels (zeros without moving objects), for predicted ``f`` and true ``g`` (H, W, 2).
    """
    f = np.asarray(f, np.float64)
    g = np.asarray(g, np.float64)
    num, den = float(np.sum(f * g)), float(np.sum(g * g))
    if mov is None or not np.any(mov):
        return num, den, 0.0, 0.0
    fm, gm = f[mov], g[mov]
    return num, den, float(np.sum(fm * gm)), float(np.sum(gm * gm))


def run_ours(
    case: dict,
    backend: str,
    cfg: dict,
    query_sets: list,
    n_events: int,
    bins: int,
    chunk_ms: float = 1.0,
) -> dict:
    """Our backend over ``case`` as the pipeline runs it; ``query_sets``: (frame, xy0 (Q, 2))
    pairs. Returns flow sums and the tracks of each query set."""
    from teto_ros.bench.track import feed_packets
    from teto_ros.eval.flow import flow_metrics, mean_reports
    from teto_ros.events.buffer import EventBuffer
    from teto_ros.motion.base import get_backend

    ev, gt, times = case["events"], case["gt"], case["times"]
    w, h = case["w"], case["h"]
    est = get_backend(backend, **cfg)
    est.reset(w, h)
    events_only = bool(getattr(est, "events_only", False))
    need = int(est.events_needed(n_events, bins)) if events_only else n_events
    buf = EventBuffer(capacity=max(2 * n_events, 1_000_000))
    pos, prev_t = 0, None
    flows, flows_mov = [], []
    num = den = zero_epe = 0.0
    num_m = den_m = 0.0  # over the moving-object pixels only
    n_px = 0
    step_s = []
    stack = None
    if not events_only:
        from teto_ros.events.stack import ExpStacker

        stack = ExpStacker(w, h, n=n_events, bins=bins)
    tracks = {i: ([], []) for i in range(len(query_sets))}
    ids_of = {}
    for k, t in enumerate(times):
        pos = feed_packets(buf, ev, pos, int(t), max(1, int(chunk_ms * 1e6)))
        for i, (frame, xy0) in enumerate(query_sets):
            if frame == k:
                ids_of[i] = est.add_queries(np.asarray(xy0, np.float32), t_ns=int(t))
        window = buf.window_before(int(t), need)
        ts = time.perf_counter()
        if events_only:
            out = est.step(None, int(t), events=window, stack_spec=(n_events, bins, "sum"))
        else:
            out = est.step(stack(window), int(t), events=window)
        step_s.append(time.perf_counter() - ts)
        tr = out.tracks
        for i, ids in ids_of.items():
            idx = tr.index_of(ids)
            ok = idx >= 0
            xy = np.where(ok[:, None], tr.xy[np.maximum(idx, 0)] if len(tr) else np.nan, np.nan)
            vis = np.where(ok, tr.visible[np.maximum(idx, 0)] if len(tr) else False, False)
            tracks[i][0].append(xy)
            tracks[i][1].append(vis)
        if prev_t is not None:
            g = gt.flow(int(prev_t), int(t))
            f = np.asarray(out.flow, np.float64)
            flows.append(flow_metrics(f, g))
            mov = gt.moving_mask(int(prev_t))
            flows_mov.append(flow_metrics(f, g, mov))
            sums = gain_sums(f, g, mov)
            num, den, num_m, den_m = num + sums[0], den + sums[1], num_m + sums[2], den_m + sums[3]
            zero_epe += float(np.sqrt((np.asarray(g, np.float64) ** 2).sum(-1)).sum())
            n_px += g.shape[0] * g.shape[1]
        prev_t = t
    steps = np.array(step_s[1:])
    res = {
        "flow": {"all": mean_reports(flows), "moving": mean_reports(flows_mov)},
        "gain": num / den if den else float("nan"),
        # the same slope over the moving objects and over the rest: sum(g.g) weights the
        # all-pixel gain towards the fast objects (at 600 px/s their 22 % of the pixels hold
        # most of it), so a cell with objects reports both
        "gain_moving": num_m / den_m if den_m else None,
        "gain_static": (num - num_m) / (den - den_m) if den_m and den > den_m else None,
        "zero_flow_epe": zero_epe / n_px if n_px else float("nan"),
        "step_ms_median": round(1000 * float(np.median(steps)), 2),
        "step_ms_p95": round(1000 * float(np.percentile(steps, 95)), 2),
        "tracks": {},
    }
    for i, (frame, _) in enumerate(query_sets):
        if i in ids_of:
            res["tracks"][i] = (np.stack(tracks[i][0], axis=1), np.stack(tracks[i][1], axis=1))
    return res


def score(gt, xy0: np.ndarray, t_query: int, times: np.ndarray, pred_xy, pred_vis) -> dict:
    """TAP metrics of predicted tracks (N, T, 2)/(N, T) from query (t_query, xy0) against
    ``gt`` at ``times`` (times[0] = the query frame), with the always-visible and zero-motion
    baselines: ``{"tap", "always_visible_oa", "zero_motion"}``."""
    from teto_ros.eval.tap import tap_metrics

    gxy, gvis = gt.tracks(np.asarray(xy0, np.float32), int(t_query), np.asarray(times, np.int64))
    qf = np.zeros(len(xy0), np.int64)
    tap = tap_metrics(qf, gxy, gvis, pred_xy, pred_vis)
    still = np.repeat(np.asarray(xy0, np.float64)[:, None], gxy.shape[1], axis=1)
    allvis = np.ones_like(gvis)
    zero = tap_metrics(qf, gxy, gvis, still, allvis)
    return {
        "tap": tap,
        "always_visible_oa": zero["oa"],
        "zero_motion": {"delta_avg": zero["delta_avg"], "aj": zero["aj"]},
    }


#: the grid queries' classes of ``tap_classes`` (:func:`query_classes`)
QUERY_CLASSES = ("background", "background_covered", "object")


def query_classes(gt, xy0: np.ndarray, t_query: int, times: np.ndarray, on_moving: np.ndarray,
                  width: int, height: int) -> dict:
    """Which part of a cell each query stands for (where its TAP score is lost, issue 12):
    ``object`` (on an independently moving object at the query time), ``background_covered``
    (on the background and covered by an object at some later output while inside the frame)
    and ``background`` (on the background, never covered; it may leave the frame).

    Args:
        gt: the cell's ground truth (``tracks(xy0, t0, times)``).
        xy0: the queries (Q, 2).
        t_query: their time (ns).
        times: the output times scored (ns), ``times[0]`` = the query time.
        on_moving: (Q,) bool, the query lies on a moving object at ``t_query``.
        width: the frame's width (px).
        height: the frame's height (px).

    Returns:
        ``{class: (Q,) bool}`` for each of :data:`QUERY_CLASSES` (disjoint, covering all).
    """
    gxy, gvis = gt.tracks(np.asarray(xy0, np.float32), int(t_query), np.asarray(times, np.int64))
    x, y = gxy[..., 0], gxy[..., 1]
    inside = (x >= -0.5) & (x < width - 0.5) & (y >= -0.5) & (y < height - 0.5)
    covered = (inside & ~gvis).any(axis=1)
    obj = np.asarray(on_moving, bool).reshape(-1)
    return {"background": ~obj & ~covered, "background_covered": ~obj & covered, "object": obj}


def _mean_scores(scores: list[dict]) -> dict | None:
    from teto_ros.eval.tap import tap_metrics_mean

    if not scores:
        return None
    return {
        "tap": {
            k: v
            for k, v in tap_metrics_mean([s["tap"] for s in scores]).items()
            if k in ("delta_avg", "oa", "aj", "delta_1", "delta_4", "n_visible")
        },
        "always_visible_oa": float(np.mean([s["always_visible_oa"] for s in scores])),
        "zero_motion": {
            k: float(np.mean([s["zero_motion"][k] for s in scores])) for k in ("delta_avg", "aj")
        },
    }


def evaluate_cell(
    case: dict,
    backend: str,
    variants: list[dict],
    n_events: int,
    bins: int,
    n_grid: int,
    n_moving: int,
    peer: bool = True,
) -> dict:
    """One cell: the peer, then each variant of our backend, scored on the same queries."""
    from teto_ros.bench.track import _query_points

    times, gt = case["times"], case["gt"]
    w, h = case["w"], case["h"]
    qframes = [0, len(times) // 8]
    rng = np.random.default_rng(case["seed"])
    grid_sets = []
    for k in qframes:
        xy0, on_mov = _query_points(gt, int(times[k]), w, h, n_grid, n_moving, rng)
        grid_sets.append((k, xy0, on_mov))
    ev = case["events"]
    out = {
        "cell": case["cell"],
        "size": f"{w}x{h}",
        "seed": case["seed"],
        "params": case["params"],
        "contrast": case["contrast"],
        "events": int(ev.shape[0]),
        "event_rate_mev_s": round(float(ev.shape[0]) / case["span_s"] / 1e6, 3),
        "duration_s": round(float(times[-1] - times[0]) / 1e9, 3),
        "n_outputs": int(times.size),
        "sim_s": round(case["sim_s"], 1),
        "cached": case["cached"],
    }
    peer_sets = []
    if peer:
        p = run_peer(case, qframes)
        if "skipped" in p:
            out["peer"] = p
        else:
            scores = []
            for b in p["batches"]:
                k = b["frame"]
                s = score(
                    gt, b["xy0"], int(b["label_times"][0]), b["label_times"], b["xy"], b["vis"]
                )
                scores.append(s)
                peer_sets.append((k, b["xy0"]))
            out["peer"] = {
                "name": "dv-processing EventFeatureLKTracker (EdgeMapAccumulator, defaults)",
                "n_queries": int(sum(len(b["xy0"]) for b in p["batches"])),
                **(_mean_scores(scores) or {}),
                **{k: p[k] for k in ("step_ms_median", "step_ms_p95", "label_lag_ms_median")},
            }
    out["ours"] = []
    # the grid queries' classes depend on the cell only: computed once for every variant
    grid_classes = [query_classes(gt, xy0, int(times[k]), times[k:], on_mov, w, h)
                    for k, xy0, on_mov in grid_sets]
    for cfg in variants:
        sets = [(k, xy0) for k, xy0, _ in grid_sets] + peer_sets
        r = run_ours(case, backend, cfg, sets, n_events, bins)
        grid_scores, mov_scores, peer_scores = [], [], []
        class_scores = {c: [] for c in QUERY_CLASSES}
        for i, (k, xy0) in enumerate(sets):
            if i not in r["tracks"]:
                continue
            pxy, pvis = r["tracks"][i]
            s = score(gt, xy0, int(times[k]), times[k:], pxy, pvis)
            if i < len(grid_sets):
                grid_scores.append(s)
                on_mov = grid_sets[i][2]
                if on_mov.any():
                    mov_scores.append(
                        score(gt, xy0[on_mov], int(times[k]), times[k:], pxy[on_mov], pvis[on_mov])
                    )
                for c, sel in grid_classes[i].items():
                    if sel.any():
                        class_scores[c].append(
                            (int(sel.sum()),
                             score(gt, xy0[sel], int(times[k]), times[k:], pxy[sel], pvis[sel])))
            else:
                peer_scores.append(s)
        out["ours"].append(
            {
                "backend": backend,
                "backend_options": dict(cfg),
                "flow": r["flow"],
                "gain": round(r["gain"], 4),
                "gain_moving": None if r["gain_moving"] is None else round(r["gain_moving"], 4),
                "gain_static": None if r["gain_static"] is None else round(r["gain_static"], 4),
                "zero_flow_epe": round(r["zero_flow_epe"], 3),
                "tap": _mean_scores(grid_scores),
                "tap_moving": _mean_scores(mov_scores),
                "tap_peer_queries": _mean_scores(peer_scores),
                # the grid queries by class (query_classes): where the cell's delta_avg is lost
                "tap_classes": {
                    c: None if not v else {"n_queries": sum(n for n, _ in v),
                                           **_mean_scores([sc for _, sc in v])}
                    for c, v in class_scores.items()
                },
                "step_ms_median": r["step_ms_median"],
                "step_ms_p95": r["step_ms_p95"],
            }
        )
    return out


def run_sweep(
    profile: str,
    backend: str,
    variants: list[dict],
    seed: int = 0,
    cells=None,
    rate: float = 30.0,
    warmup: float = 0.1,
    n_events: int = 300_000,
    bins: int = 10,
    n_grid: int = 96,
    n_moving: int = 32,
    peer: bool = True,
    cache_dir: Path | None = None,
    width: int | None = None,
    height: int | None = None,
    duration: float | None = None,
    progress=None,
) -> dict:
    """The whole sweep; one JSON-able dict (``cells`` list, one entry per cell).

    Args:
        profile: ``"quick"`` (320x240, 1.2 s, 3 cells: minutes) or ``"full"`` (640x480, 2 s,
            every cell).
        backend: our backend.
        variants: the backend option dicts to compare side by side.
        seed: scene / simulator seed.
        cells: cell names (None: the profile's).
        rate: output rate (Hz).
        warmup: warm-up seconds.
        n_events: stack N (events per stack).
        bins: stack B (temporal bins).
        n_grid: grid queries per query frame.
        n_moving: queries on moving objects per query frame.
        peer: also run dv-processing's tracker.
        cache_dir: simulated events cache (None: :func:`default_cache_dir`).
        width: overrides the profile's width (None: the profile's).
        height: overrides the profile's height (None: the profile's).
        duration: overrides the profile's duration (None: the profile's).
        progress: callable(str) told about each cell (None: quiet).

    Returns:
        The report.
    """
    if profile not in PROFILES:
        raise SweepError(f"--sweep: profile must be one of {sorted(PROFILES)}, got {profile!r}")
    prof = PROFILES[profile]
    names = list(cells) if cells else list(prof["cells"])
    bad = [c for c in names if c not in CELLS]
    if bad:
        raise SweepError(f"--cells: unknown cell(s) {bad} (cells: {', '.join(CELLS)})")
    w, h = int(width or prof["width"]), int(height or prof["height"])
    dur = float(duration or prof["duration"])
    cache = default_cache_dir() if cache_dir is None else Path(cache_dir)
    results = []
    for name in names:
        t0 = time.perf_counter()
        case = simulate_cell(name, w, h, seed, dur, warmup, rate, cache)
        results.append(
            evaluate_cell(case, backend, variants, n_events, bins, n_grid, n_moving, peer)
        )
        if progress is not None:
            progress(f"sweep: {name} done in {time.perf_counter() - t0:.0f} s")
        del case
    return {
        "profile": profile,
        "size": f"{w}x{h}",
        "duration_s": dur,
        "seed": seed,
        "rate_hz": rate,
        "n_events": n_events,
        "bins": bins,
        "cells": results,
    }
