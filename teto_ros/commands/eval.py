"""``teto eval track|flow|oats|iei|vfi|features|report``: metrics as JSON, Markdown, PNG plots.

Every subcommand writes ``OUT/NAME.json`` + ``OUT/NAME.md`` (+ PNGs) and ``teto eval report
OUT`` gathers a folder into one page (``report.md`` or ``report.html``). Sources:

- ``track``: TAP-Vid metrics (query-first: frames after each query frame; native pixels,
  and rescaled to 256x256 as TAP-Vid does) of a backend on the simulator (``--sim``), or on
  EVIMO2 + ETAP tracks (``--evimo2 SEQ``, repeatable: one bar per scene) by the backend or
  of predictions from files (``--pred NPZ`` per sequence);
- ``flow``: EPE / 1PE / 2PE / 3PE / AE over valid pixels, on the simulator or of predicted
  DSEC PNGs against ground-truth PNGs (``--pred DIR --gt DIR``);
- ``oats``: OATS on the simulator (object masks = its layers, queries = event motion mask ∩
  objects at the first output), or from files (``--labels DIR --pred NPZ``);
- ``iei``: IEI densities of real recordings (``--real BAG``, repeatable) against the
  simulator run once per recording at its size, length and event rate (``--match rate``;
  ``none``: one run at ``--size``/``--duration``), on the appendix's linear bins and a shared
  log range, with the comparison figure;
- ``vfi``: PSNR / SSIM of interpolated PNG frames against ground truth, plus LPIPS and FID
  where their local weight files are given (``teto_ros.eval.vfi``; nothing is downloaded);
- ``features``: feature age and tracking error at 5 px (EDS / EC benchmark protocol) of
  ``id t x y`` predictions, or of a backend run on ``dataset:eds|ec:DIR``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from teto_ros.commands import partial
from teto_ros.eval.results import build_report, write_result

TAP_THRESHOLDS = (1, 2, 4, 8, 16)


class EvalError(ValueError):
    """A user error of ``teto eval`` (one line, no traceback)."""


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise EvalError(f"--size: {text!r} is not WIDTHxHEIGHT (e.g. 320x240)") from None
    if w < 32 or h < 32:
        raise EvalError(f"--size: {text!r} is too small (at least 32x32)")
    return w, h


def _opts(items) -> dict:
    from teto_ros.bench.track import TrackBenchError, _parse_opts

    try:
        return _parse_opts(items)
    except TrackBenchError as exc:
        raise EvalError(str(exc)) from None


def _sim_case(args):
    from teto_ros.bench.track import TrackBenchError, simulate_case

    w, h = _size(args.size)
    try:
        return simulate_case(args.scene, w, h, args.seed, args.duration, args.rate, args.warmup)
    except TrackBenchError as exc:
        raise EvalError(str(exc)) from None


def _sim_note(args, case) -> str:
    return (f"Simulator: scene `{args.scene}` {case['w']}x{case['h']}, seed {args.seed}, "
            f"{len(case['times'])} outputs at {args.rate:g} Hz; backend `{args.backend}` through "
            "the streaming estimator (the sliding path the node runs).")


def _tap_rows(name: str, m: dict | None) -> list:
    if not m:
        return [name] + ["n/a"] * 9
    return [name] + [m[f"delta_{d}"] for d in TAP_THRESHOLDS] + [m["delta_avg"], m["aj"], m["oa"],
                                                                   m["n_visible"]]


def _tap_series(res: dict) -> dict:
    names = {"tap": "all queries", "tap_moving": "on moving objects", "tap_256": "all, 256x256"}
    return {names[k]: [res[k][f"delta_{d}"] for d in TAP_THRESHOLDS] for k in names if res[k]}


TAP_HEADER = ["set"] + [f"δ{d}" for d in TAP_THRESHOLDS] + ["δ_avg", "AJ", "OA", "visible pts"]
FLOW_HEADER = ["region", "EPE", "1PE %", "2PE %", "3PE %", "AE °", "pixels"]


def _flow_row(name: str, m: dict) -> list:
    return [name, m["epe"], m["out_1px_pct"], m.get("out_2px_pct", float("nan")),
            m["out_3px_pct"], m["ae_deg"], m["n"]]


# --------------------------------------------------------------------------- track


def cmd_track(args) -> dict:
    """``teto eval track``."""
    out = Path(args.out)
    if args.evimo2 or args.etap_samples:
        return _track_evimo2(args, out)
    from teto_ros.bench.track import evaluate

    case = _sim_case(args)
    if args.checkpoint:
        return _track_checkpoint(args, case, out)
    r = evaluate(args.backend, _opts(args.opt), case, args.n_events, args.bins, args.queries,
                 args.moving_queries)
    res = {"source": "simulator", "mode": "streaming (sliding)", "backend": args.backend,
           "tap": r["tap"], "tap_moving": r["tap_moving"], "tap_256": r["tap_256"],
           "n_queries": r["n_queries"], "size": r["size"], "scene": r["scene"]}
    notes = [_sim_note(args, case),
             "TAP-Vid metrics, query-first protocol (frames after each query frame), native "
             "resolution unless marked 256x256."]
    return _write_sim_track(args, out, res, f"TAP δ per threshold ({args.backend}, {r['size']})",
                            "Point tracking (TAP-Vid metrics)", notes)


def _write_sim_track(args, out: Path, res: dict, plot_title: str, title: str,
                     notes: list[str]) -> dict:
    """The δ curve, the table (all, moving, 256x256) and the result files of a simulator
    ``teto eval track`` run; returns ``res``."""
    from teto_ros.eval import plots

    img = out / f"{args.name}_delta.png"
    plots.plot_curves(img, TAP_THRESHOLDS, _tap_series(res), "threshold (px)",
                      "δ (fraction within)", plot_title)
    rows = [_tap_rows("all queries", res["tap"]),
            _tap_rows("on moving objects", res["tap_moving"]),
            _tap_rows("all, 256x256 (TAP-Vid scale)", res["tap_256"])]
    write_result(out, args.name, "track", title, res,
                 [{"caption": "", "header": TAP_HEADER, "rows": rows}], [img], notes)
    return res


def _track_checkpoint(args, case, out: Path) -> dict:
    """A TETO checkpoint offline over the whole simulated clip, in the chosen mode."""
    from teto_ros.bench.track import _query_points
    from teto_ros.eval.runner import run_checkpoint_queries
    from teto_ros.eval.tap import tap_metrics

    ev, gt, times = case["events"], case["gt"], case["times"]
    w, h = case["w"], case["h"]
    xy, on_mov = _query_points(gt, int(times[0]), w, h, args.queries, args.moving_queries,
                               np.random.default_rng(args.seed))
    q = np.concatenate([np.zeros((xy.shape[0], 1)), xy], 1)
    tracks, vis = run_checkpoint_queries(args.checkpoint, ev, w, h, times, q, args.mode)
    gxy, gvis = gt.tracks(xy, int(times[0]), times)
    qf = np.zeros(xy.shape[0], np.int64)
    res = {"source": "simulator", "checkpoint": str(args.checkpoint), "mode": args.mode,
           "tap": tap_metrics(qf, gxy, gvis, tracks, vis),
           "tap_moving": tap_metrics(qf[on_mov], gxy[on_mov], gvis[on_mov], tracks[on_mov],
                                     vis[on_mov]) if on_mov.any() else None,
           "tap_256": tap_metrics(qf, gxy, gvis, tracks, vis, image_size=(w, h),
                                  eval_size=(256, 256)),
           "n_queries": int(xy.shape[0]), "size": f"{w}x{h}", "scene": case["scene"]}
    notes = [f"Simulator: scene `{args.scene}` {w}x{h}, {len(times)} frames at {args.rate:g} Hz;"
             f" checkpoint {Path(args.checkpoint).name} run offline over the whole clip in "
             f"**{args.mode}** mode ("
             + ("reference forward_sliding: a frame's output from the first window covering it"
                if args.mode == "sliding" else
                "reference Net.forward: a later window overwrites the overlap frames") + ").",
             "TAP-Vid metrics, query-first protocol, native resolution unless marked 256x256."]
    return _write_sim_track(args, out, res, f"TAP δ ({args.mode} mode)",
                            f"Point tracking, TETO {args.mode} mode", notes)


def _track_evimo2(args, out: Path) -> dict:
    from teto_ros.datasets.evimo2 import Evimo2Tracks
    from teto_ros.eval import plots
    from teto_ros.eval.tap import tap_metrics, tap_metrics_mean

    seqs, windows = _evimo2_sequences(args)
    if args.pred and len(args.pred) != len(seqs):
        raise EvalError("--pred: one NPZ per --evimo2 sequence (tracks (N, T, 2), visible)")
    per, names = [], []
    for k, seq in enumerate(seqs):
        gt = Evimo2Tracks(Path(seq) / "dataset_tracks.h5", windows[k])
        if args.pred:
            p = _load_pred(args.pred[k], gt.tracks.shape)
        else:
            p = _run_evimo2(args, seq, gt)
        per.append(tap_metrics(gt.query_frames, gt.tracks, gt.visible, p["tracks"], p["visible"]))
        names.append(Path(seq).name)
    if not args.pred:
        args.mode_note = f"backend {args.backend}, streaming estimator (sliding path)"
    mean = tap_metrics_mean(per)
    res = {"source": "evimo2", "mode": args.mode_note, "per_scene": dict(zip(names, per)),
           "mean": mean}
    img = out / f"{args.name}_scenes.png"
    plots.plot_bars(img, names, {"δ_avg": [m["delta_avg"] for m in per],
                                 "AJ": [m["aj"] for m in per], "OA": [m["oa"] for m in per]},
                    "score", "EVIMO2 per scene")
    rows = [_tap_rows(n, m) for n, m in zip(names, per)] + [_tap_rows("mean", mean)]
    shown = [f"{n} [{w[0]:g}, {w[1]:g}] s" if w else f"{n} (all frames)"
             for n, w in zip(names, windows)]
    res["windows_s"] = dict(zip(names, windows))
    notes = ["EVIMO2 with ETAP's tracks: query = each track's first visible frame in the "
             "window (TAP-Vid query-first), native resolution; scenes: " + ", ".join(shown)
             + ".", f"Predictions: {args.mode_note}."]
    write_result(out, args.name, "track", "Point tracking on EVIMO2 (TAP-Vid metrics)", res,
                 [{"caption": "", "header": TAP_HEADER, "rows": rows}], [img], notes)
    return res


def _evimo2_sequences(args) -> tuple[list[str], list]:
    """The EVIMO2 sequences and windows of ``--evimo2``/``--window`` or ``--etap-samples``."""
    seqs, windows = list(args.evimo2 or []), []
    for text in args.window or []:
        try:
            a, b = (float(v) for v in text.split(":"))
        except ValueError:
            raise EvalError(f"--window: {text!r} is not T_START:T_END in seconds") from None
        windows.append((a, b))
    if windows and len(windows) != len(seqs):
        raise EvalError("--window: one T_START:T_END per --evimo2 sequence")
    windows = windows or [None] * len(seqs)
    if args.etap_samples:
        from teto_ros.datasets.evimo2 import read_etap_samples

        root = Path(args.evimo2_root or Path(args.etap_samples).parent)
        for name, a, b in read_etap_samples(args.etap_samples):
            seqs.append(str(root / name))
            windows.append((a, b))
    return seqs, windows


def _run_evimo2(args, seq, gt) -> dict:
    """The backend over an EVIMO2 sequence, one run per query frame (queries join there)."""
    from teto_ros.datasets.evimo2 import open_evimo2
    from teto_ros.eval.runner import run_queries

    s = open_evimo2(seq)
    t = gt.times_ns
    ev = s.events_between(int(t[0]) - 1_000_000_000, int(t[-1]) + 1)
    tracks = np.full(gt.tracks.shape, np.nan)
    vis = np.zeros(gt.visible.shape, bool)
    for q in np.unique(gt.query_frames):
        sel = gt.query_frames == q
        tr, vi = run_queries(args.backend, _opts(args.opt), ev, s.width, s.height, t[q:],
                             gt.tracks[sel, q], args.n_events, args.bins)
        tracks[sel, q:], vis[sel, q:] = tr, vi
    return {"tracks": tracks, "visible": vis}


def _load_pred(path, shape) -> dict:
    try:
        with np.load(path) as z:
            tracks, vis = np.asarray(z["tracks"], np.float64), np.asarray(z["visible"], bool)
    except (OSError, KeyError, ValueError) as exc:
        raise EvalError(f"{path}: need an npz with tracks (N, T, 2) and visible (N, T) ({exc})") \
            from None
    if tracks.shape != tuple(shape):
        raise EvalError(f"{path}: tracks {tracks.shape}, the ground truth has {tuple(shape)}")
    return {"tracks": tracks, "visible": vis}


# --------------------------------------------------------------------------- flow


def cmd_flow(args) -> dict:
    """``teto eval flow``."""
    from teto_ros.eval import plots
    from teto_ros.eval.flow import endpoint_error, flow_metrics, mean_reports

    out = Path(args.out)
    if args.pred or args.gt:
        if not (args.pred and args.gt):
            raise EvalError("--pred DIR and --gt DIR go together (DSEC 16-bit flow PNGs)")
        from teto_ros.datasets.dsec import read_flow_png

        gts = sorted(Path(args.gt).glob("*.png"))
        if not gts:
            raise EvalError(f"{args.gt}: no ground-truth flow PNGs")
        per, last = [], None
        for g in gts:
            pp = Path(args.pred) / g.name
            if not pp.is_file():
                raise EvalError(f"{pp}: no prediction for ground truth {g.name}")
            fg, vg = read_flow_png(g)
            fp, _ = read_flow_png(pp)
            per.append(flow_metrics(fp, fg, vg))
            last = (fp, fg, vg, g.name)
        res = {"source": "dsec png", "mode": args.mode_note, "mean": mean_reports(per),
               "n_frames": len(per)}
        err = np.where(last[2], endpoint_error(last[0], last[1]), np.nan)
        notes = [f"{len(per)} DSEC flow PNG pairs ({args.pred} vs {args.gt}); metrics over the "
                 "ground truth's valid pixels, pixel-weighted over frames.",
                 f"Predictions: {args.mode_note}."]
        title_frame = last[3]
        rows = [_flow_row("valid pixels", res["mean"])]
    elif args.checkpoint:
        res, err, notes, title_frame, rows = _flow_checkpoint(args)
    else:
        from teto_ros.bench.track import evaluate

        case = _sim_case(args)
        rec: dict = {}
        r = evaluate(args.backend, _opts(args.opt), case, args.n_events, args.bins, 4, 0,
                     record=rec)
        res = {"source": "simulator", "backend": args.backend, "mode": "streaming (sliding)",
               "all": r["flow"]["all"], "moving": r["flow"]["moving"], "size": r["size"],
               "per_step_epe": [s["epe"] for s in rec.get("flow_steps", [])]}
        fp, fg, m = rec["last_flow"]
        err = endpoint_error(fp, fg)
        notes = [_sim_note(args, case), "Step flow between consecutive outputs; all pixels and "
                 "the moving-object mask; pixel-weighted over steps."]
        title_frame = "last step"
        rows = [_flow_row("all pixels", res["all"]), _flow_row("moving objects", res["moving"])]
    img = out / f"{args.name}_epe.png"
    plots.plot_heatmap(img, err, f"End-point error, {title_frame}", "EPE (px)")
    write_result(out, args.name, "flow", "Optical flow (EPE / 1PE / 2PE / 3PE / AE)", res,
                 [{"caption": "", "header": FLOW_HEADER, "rows": rows}], [img], notes)
    return res


def _flow_checkpoint(args):
    """A TETO checkpoint's dense flow from the first frame to every frame of a simulated
    clip, offline in the chosen mode, against the simulator's flow."""
    from teto_ros.eval.flow import endpoint_error, flow_metrics, mean_reports
    from teto_ros.eval.runner import run_checkpoint_flows

    case = _sim_case(args)
    gt, times = case["gt"], case["times"]
    flows = run_checkpoint_flows(args.checkpoint, case["events"], case["w"], case["h"], times,
                                 args.mode)
    moving = gt.moving_mask(int(times[0]))
    alls, movs, per = [], [], []
    for k in range(1, len(times)):
        g = gt.flow(int(times[0]), int(times[k]))
        alls.append(flow_metrics(flows[k], g))
        movs.append(flow_metrics(flows[k], g, moving))
        per.append(alls[-1]["epe"])
    res = {"source": "simulator", "checkpoint": str(args.checkpoint), "mode": args.mode,
           "all": mean_reports(alls), "moving": mean_reports(movs), "per_frame_epe": per,
           "size": f"{case['w']}x{case['h']}"}
    err = endpoint_error(flows[-1], gt.flow(int(times[0]), int(times[-1])))
    how = ("reference forward_sliding: a frame's output from the first window covering it"
           if args.mode == "sliding" else
           "reference Net.forward: a later window overwrites the overlap frames")
    notes = [f"Simulator: scene `{args.scene}` {case['w']}x{case['h']}, {len(times)} frames at "
             f"{args.rate:g} Hz; checkpoint {Path(args.checkpoint).name} run offline over the "
             f"whole clip in **{args.mode}** mode ({how}).",
             "Flow from the first frame to each later frame (AllTracker's dense output), all "
             "pixels and the pixels on moving objects at the first frame; pixel-weighted over "
             "frames."]
    rows = [_flow_row("all pixels", res["all"]), _flow_row("moving objects", res["moving"])]
    return res, err, notes, f"frame 0 -> {len(times) - 1}", rows


# --------------------------------------------------------------------------- oats


OATS_HEADER = ["set"] + [f"OATS{d}" for d in (0, 1, 2, 4, 8, 16)] + ["OATS_avg", "queries"]


def _oats_row(name: str, r: dict) -> list:
    return [name] + [r[f"oats_{d}"] for d in (0, 1, 2, 4, 8, 16)] + [r["oats_avg"],
                                                                      r["n_scored_queries"]]


def cmd_oats(args) -> dict:
    """``teto eval oats``."""
    from teto_ros.eval import plots
    from teto_ros.eval.oats import OATS_THRESHOLDS, load_label_pngs, oats

    out = Path(args.out)
    if args.labels and args.source:
        labels = load_label_pngs(args.labels)
        r = _oats_source(args, labels)
        scenes = {Path(args.labels).name: r}
        notes = [f"Object masks: label PNGs in {args.labels} (PNG i = frame i of "
                 f"{args.source}); queries: event motion mask ∩ object masks at frame 1 "
                 "(the first with events on both sides), scored from there; "
                 f"backend `{args.backend}` through the streaming estimator (sliding path)."]
    elif args.labels or args.pred:
        if not (args.labels and args.pred):
            raise EvalError("--labels DIR goes with --pred NPZ or --source SEQ")
        labels = load_label_pngs(args.labels)
        try:
            with np.load(args.pred) as z:
                tracks, vis, obj = z["tracks"], z["visible"].astype(bool), z["object_ids"]
                qf = z["query_frames"] if "query_frames" in z.files else None
        except (OSError, KeyError, ValueError) as exc:
            raise EvalError(f"{args.pred}: need tracks, visible, object_ids ({exc})") from None
        r = oats(tracks, vis, labels, obj, qf)
        scenes = {Path(args.labels).name: r}
        notes = [f"Object masks: label PNGs in {args.labels}; predictions {args.pred} "
                 f"({args.mode_note})."]
    else:
        scenes = {}
        for scene in args.scenes.split(","):
            args.scene = scene.strip()
            case = _sim_case(args)
            scenes[args.scene] = _oats_sim(args, case)
        notes = [_sim_note(args, case).replace(f"scene `{args.scene}`", "scenes "
                                               + ", ".join(f"`{s}`" for s in scenes)),
                 "Object masks: the simulator's layers; queries: event motion mask ∩ object "
                 "masks at the first output."]
    notes.append("OATS as the appendix: only frames the prediction marks visible; distance "
                 "to the object mask <= δ (exact Euclidean distance transform).")
    names = list(scenes)
    mode = args.mode_note if args.pred else f"backend {args.backend}, streaming (sliding)"
    res = {"mode": mode, "per_scene": {k: {kk: vv for kk, vv in v.items() if kk != "per_query"}
                                       for k, v in scenes.items()}}
    curve = out / f"{args.name}_thresholds.png"
    plots.plot_curves(curve, OATS_THRESHOLDS,
                      {n: [scenes[n][f"oats_{d}"] for d in OATS_THRESHOLDS] for n in names},
                      "δ (px)", "OATS_δ", "OATS per threshold")
    bars = out / f"{args.name}_scenes.png"
    plots.plot_bars(bars, names, {"OATS_avg": [scenes[n]["oats_avg"] for n in names]},
                    "OATS_avg", "OATS per scene")
    write_result(out, args.name, "oats", "Object-Adherent Trajectory Score (OATS)", res,
                 [{"caption": "", "header": OATS_HEADER,
                   "rows": [_oats_row(n, scenes[n]) for n in names]}], [curve, bars], notes)
    return res


def _oats_source(args, labels) -> dict:
    """OATS of the backend on a BS-/HS-ERGB sequence whose frames the label PNGs annotate."""
    from teto_ros.datasets.ergb import open_ergb
    from teto_ros.eval.oats import oats, oats_queries
    from teto_ros.eval.runner import run_queries
    from teto_ros.events.mask import motion_mask_at

    parts = str(args.source).split(":", 2)
    if len(parts) != 3 or parts[0] != "dataset" or parts[1] not in ("bs_ergb", "hs_ergb"):
        raise EvalError(f"--source {args.source!r}: expected dataset:bs_ergb:DIR or "
                        "dataset:hs_ergb:DIR (frames with event intervals)")
    seq = open_ergb(parts[2], parts[1])
    n = len(labels)
    if n > len(seq):
        raise EvalError(f"{args.labels}: {n} label PNGs but {seq.root} has {len(seq)} frames")
    if labels[0].shape != (seq.height, seq.width):
        raise EvalError(f"{args.labels}: masks are {labels[0].shape[1]}x{labels[0].shape[0]}, "
                        f"the frames {seq.width}x{seq.height}")
    # the events of the labelled frames (and the interval after the last one); the query
    # frame is frame 1, the first with events on both sides for the motion mask (the
    # sequence's events start at frame 0)
    q = 1 if n > 2 else 0
    chunks = [seq.events_between(i) for i in range(min(n, len(seq) - 1))]
    events = np.concatenate(chunks)
    times = seq.times_ns[q:n]
    emask = motion_mask_at(events, int(times[0]), seq.width, seq.height)
    xy, obj = oats_queries(emask, labels[q], n=args.queries, seed=args.seed)
    if xy.shape[0] == 0:
        raise EvalError(f"{args.labels}: no pixel of the event motion mask lies on an object "
                        f"at frame {q}")
    tracks, vis = run_queries(args.backend, _opts(args.opt), events, seq.width, seq.height,
                              times, xy, args.n_events, args.bins)
    labels = labels[q:]
    return oats(tracks, vis, labels, obj)


def _oats_sim(args, case) -> dict:
    from teto_ros.eval.oats import oats, oats_queries, sim_label_maps
    from teto_ros.eval.runner import run_queries
    from teto_ros.events.mask import motion_mask_at

    ev, gt, times = case["events"], case["gt"], case["times"]
    w, h = case["w"], case["h"]
    labels = sim_label_maps(gt, times)
    emask = motion_mask_at(ev, int(times[0]), w, h)
    xy, obj = oats_queries(emask, labels[0], n=args.queries, seed=args.seed)
    if xy.shape[0] == 0:
        raise EvalError(f"scene {args.scene}: no pixel of the event mask lies on an object at "
                        "the first output")
    tracks, vis = run_queries(args.backend, _opts(args.opt), ev, w, h, times, xy,
                              args.n_events, args.bins)
    return oats(tracks, vis, labels, obj)


# --------------------------------------------------------------------------- iei


def _bag_intervals(path) -> tuple[np.ndarray, int, float, tuple[int, int], dict, dict]:
    """Per-pixel intervals (ns), event count, length (s), sensor size, pixel activity
    (:meth:`IeiAccumulator.activity`) of one recording's event topic, and what could not be
    read (:meth:`BagReader.read_report`: a cut-off file, messages that do not deserialise)."""
    from teto_ros.datasets import open_source
    from teto_ros.eval.iei import IeiAccumulator
    from teto_ros.events.codecs import StreamDecoder

    acc, t0, t1 = None, None, None
    with open_source(path) as reader:
        evs = reader.event_topics
        if not evs:
            raise EvalError(f"{path}: no event topic")
        dec = StreamDecoder()
        n_read = 0
        for _, _, _, msg in reader.messages([evs[0].name], on_error="skip"):
            n_read += 1
            d = dec.decode_message(msg)
            if acc is None:
                acc = IeiAccumulator(int(msg.width), int(msg.height))
            acc.add(d.events)
            if d.events.shape[0]:
                t0 = int(d.events["t"][0]) if t0 is None else t0
                t1 = int(d.events["t"][-1])
        read = reader.read_report({evs[0].name: n_read})
    if acc is None:
        return np.zeros(0, np.int64), 0, 0.0, (0, 0), {}, read
    length = (t1 - t0) * 1e-9 if t0 is not None else 0.0
    return acc.intervals(), acc.n_events, length, (acc.width, acc.height), acc.activity(), read


def _expand_recordings(paths) -> list[Path]:
    """``--real`` paths: a bag or dataset sequence as given; a folder that is neither (no
    metadata.yaml, no dataset layout) stands for every recording under it."""
    from teto_ros.datasets import detect_layout

    out: list[Path] = []
    for text in paths:
        p = Path(text)
        if str(text).startswith("dataset:") or not p.is_dir() or (p / "metadata.yaml").exists() \
                or detect_layout(p):
            out.append(p if not str(text).startswith("dataset:") else text)
            continue
        found = sorted({m.parent for m in p.rglob("metadata.yaml")}
                       | {f for ext in ("*.mcap", "*.bag") for f in p.rglob(ext)
                          if not (f.parent / "metadata.yaml").exists()})
        if not found:
            raise EvalError(f"--real {p}: no recording (bag folder, .mcap or .bag) in it")
        out.extend(found)
    return out


def _sim_intervals(res, w: int, h: int) -> tuple[np.ndarray, dict]:
    from teto_ros.eval.iei import IeiAccumulator

    acc = IeiAccumulator(w, h)
    acc.add(res.events)
    return acc.intervals(), acc.activity()


def cmd_iei(args) -> dict:
    """``teto eval iei``."""
    from teto_ros.eval import plots
    from teto_ros.eval.iei import iei_compare, simulate_matched
    from teto_ros.sim import make_scene, simulate

    out = Path(args.out)
    if not args.real:
        raise EvalError("--real BAG|FOLDER is needed (repeatable): the recordings to compare "
                        "with (a folder: every recording under it)")
    # 1. the real recordings (too short or too few events: listed, not pooled)
    recs = _expand_recordings(args.real)
    real, skipped, reads = {}, {}, {}
    for b in recs:
        iv, n, length, size, act, read = _bag_intervals(b)
        name = Path(str(b)).name
        reads[str(b)] = read
        if n < args.min_events or length < args.min_length_s:
            skipped[name] = (f"{n} events over {length * 1e3:.3f} ms (below --min-events "
                             f"{args.min_events} or --min-length-s {args.min_length_s:g})")
            continue
        real[name] = {"intervals": iv, "events": n, "length_s": length, "size": size,
                      "rate": n / max(length, 1e-9), **act}
    if not real:
        raise EvalError(f"no recording long enough to compare: {skipped}")
    # 2. the simulator: matched to each recording (size, length, event rate) or one run
    sims = {}
    if args.match == "rate":
        for name, r in real.items():
            w, h = r["size"]
            res, info = simulate_matched(args.scene, w, h, r["length_s"], r["events"],
                                         seed=args.seed)
            iv, act = _sim_intervals(res, w, h)
            sims[f"sim for {name}"] = {"intervals": iv, "events": int(res.events.shape[0]),
                                       "length_s": r["length_s"], "size": (w, h),
                                       "rate": info["rate"], "match": info, **act}
    else:
        w, h = _size(args.size)
        res = simulate(make_scene(args.scene, w, h, seed=args.seed), args.duration,
                       render_frames=False)
        iv, act = _sim_intervals(res, w, h)
        sims["simulated"] = {"intervals": iv, "events": int(res.events.shape[0]),
                             "length_s": args.duration, "size": (w, h),
                             "rate": res.events.shape[0] / args.duration, **act}
    # 3. densities over one shared range (linear: the appendix; log: the shape of the short end)
    sim_name = "simulated (pooled)" if args.match == "rate" else "simulated"
    sets = {"real (pooled)": np.concatenate([r["intervals"] for r in real.values()]),
            sim_name: np.concatenate([r["intervals"] for r in sims.values()])}
    per = {f"real: {k}": v for k, v in real.items()}
    if args.match == "rate":
        per.update(sims)
    if len(real) > 1:
        sets.update({k: v["intervals"] for k, v in per.items()})

    def pooled(group):
        return {"size": None, "length_s": sum(v["length_s"] for v in group.values()),
                "events": sum(v["events"] for v in group.values()),
                "rate": sum(v["events"] for v in group.values())
                / max(sum(v["length_s"] for v in group.values()), 1e-9)}

    cmp = iei_compare(sets, args.bins, args.iei_max_us)
    info = {k: {kk: vv for kk, vv in v.items() if kk != "intervals"}
            for k, v in {**per, **sims}.items()}
    meta = {"real (pooled)": pooled(real), sim_name: pooled(sims), **info}
    res_doc = {"real_recordings": [str(b) for b in recs], "skipped": skipped, "read": reads,
               "real_events": int(sum(r["events"] for r in real.values())),
               "real_events_per_recording": {k: r["events"] for k, r in real.items()},
               "match": args.match, "scene": args.scene, "recordings": info, **cmp}
    img = out / f"{args.name}_densities.png"
    plots.plot_iei(img, cmp, "IEI: real recordings vs the simulator")
    # 4. tables and notes
    header = ["set", "size", "length s", "events", "kev/s", "active px", "IEI values",
              "mean µs", "median µs", "p90 µs", "< 1 ms", "< 1 % of mean", "top 1 % px share",
              "< 1 ms, other px", "mean / real mean"]

    def row(k, st, m):
        size = f"{m['size'][0]}x{m['size'][1]}" if m["size"] else "pooled"
        return [k, size, m["length_s"], m["events"], m["rate"] / 1e3,
                m.get("active_fraction", ""), st["n"], st["mean"], st["median"], st["p90"],
                st["below_1ms"], st["below_1pct_mean"], m.get("top_share", ""),
                m.get("short_fraction_rest", ""), cmp["mean_ratio"][k]]

    rows = [row(k, st, meta[k]) for k, st in cmp["sets"].items()]
    real_mean = cmp["sets"]["real (pooled)"]["mean"]
    sim_mean = cmp["sets"][sim_name]["mean"]
    notes = [f"Real: {len(real)} recording(s) ("
             + ", ".join(f"{k} {v['size'][0]}x{v['size'][1]}, {v['length_s']:.2f} s, "
                         f"{v['events']} events" for k, v in real.items()) + ")"
             + (f"; skipped: {', '.join(f'{k} ({v})' for k, v in skipped.items())}"
                if skipped else "") + ".",
             ("Simulated: one run per recording at its size and length, the scene "
              f"`{args.scene}`'s speed chosen so that the event rate matches (full-length "
              "runs, the closest kept; noise capped at a quarter of the rate): "
              + ", ".join(f"{k}: speed {v['match']['speed']:.3g}, {v['rate'] / 1e3:.0f} kev/s "
                          f"for {v['match']['target_rate'] / 1e3:.0f}"
                          for k, v in sims.items()) + "."
              if args.match == "rate" else
              f"Simulated: scene `{args.scene}` {args.size}, {args.duration:g} s (not matched "
              "to the recordings: --match none)."),
             f"Appendix protocol (left panel): per-pixel intervals, B = {args.bins} bins over "
             f"the shared range [0, {cmp['iei_max_us']:.0f}] µs, density n(b) / (N Δb). Right "
             "panel (not in the appendix): the same values over the shared log range "
             f"[1, {cmp['iei_max_us']:.0f}] µs, density per decade.",
             f"Mean IEI simulated / real: {sim_mean / real_mean:.3g} (the paper reports about "
             "25 for its frame-based simulators on BS-ERGB, EHPT-XC and EVRB). 'top 1 % px "
             "share': the share of a set's intervals given by its 1 % most active pixels "
             "(hot or flickering pixels make it large); '< 1 ms, other px': the fraction of "
             "intervals under 1 ms among the remaining 99 % of the firing pixels."]
    write_result(out, args.name, "iei", "Inter-event intervals: real vs simulated", res_doc,
                 [{"caption": "", "header": header, "rows": rows}], [img], notes)
    return res_doc


# --------------------------------------------------------------------------- features


FEATURE_HEADER = ["sequence", "FA (5 px)", "TE px (5 px)", "inliers", "expected FA", "tracks"]


def _feature_pred_by_backend(args, seq_text, gt) -> np.ndarray:
    """Rows ``(id, t, x, y)`` of the backend tracking the ground truth's first features
    (those that start at its first time stamp) through the sequence, at its time stamps."""
    from teto_ros.datasets.eds import FeatureTrackSequence
    from teto_ros.eval.runner import run_queries
    from teto_ros.events.types import EVENT_DTYPE

    parts = str(seq_text).split(":", 2)
    if len(parts) != 3 or parts[0] != "dataset" or parts[1] not in ("eds", "ec"):
        raise EvalError(f"--sequence {seq_text!r}: expected dataset:eds:DIR or dataset:ec:DIR")
    w, h = (640, 480) if parts[1] == "eds" else (240, 180)
    seq = FeatureTrackSequence(parts[2], w, h)
    times = np.unique(gt[:, 1])
    first = gt[gt[:, 1] == times[0]]
    t_ns = np.rint(times * 1e9).astype(np.int64)
    lo, hi = int(t_ns[0]) - 1_000_000_000, int(t_ns[-1])
    chunks = []
    for ev in seq.iter_chunks():
        if ev.shape[0] and ev["t"][0] > hi:
            break
        chunks.append(ev[(ev["t"] >= lo) & (ev["t"] <= hi)])
    events = np.concatenate(chunks) if chunks else np.zeros(0, EVENT_DTYPE)
    tracks, _ = run_queries(args.backend, _opts(args.opt), events, w, h, t_ns,
                            first[:, 2:4], args.n_events, args.bins)
    rows = []
    for k, tid in enumerate(first[:, 0]):
        ok = np.isfinite(tracks[k, :, 0])
        rows.append(np.column_stack([np.full(ok.sum(), tid), times[ok], tracks[k, ok]]))
    return np.concatenate(rows) if rows else np.zeros((0, 4))


def cmd_features(args) -> dict:
    """``teto eval features``: feature age / tracking error (EDS / EC benchmark protocol)."""
    from teto_ros.datasets.eds import read_tracks_txt, write_tracks_txt
    from teto_ros.eval import plots
    from teto_ros.eval.feature_tracks import EXPECTED_AGE_THRESHOLDS, feature_track_metrics

    out = Path(args.out)
    gts = list(args.gt or [])
    if not gts:
        raise EvalError("--gt FILE is needed (repeatable): ground-truth 'id t x y' tracks")
    if args.pred and len(args.pred) != len(gts):
        raise EvalError("--pred: one 'id t x y' file per --gt")
    if not args.pred and (not args.sequence or len(args.sequence) != len(gts)):
        raise EvalError("give --pred FILE per --gt, or --sequence dataset:eds|ec:DIR per --gt "
                        "to run --backend")
    per, how = {}, []
    for k, g in enumerate(gts):
        gt = read_tracks_txt(g)
        name = Path(g).name.split(".")[0]
        if args.pred:
            pred = read_tracks_txt(args.pred[k])
            how.append(f"{name}: {args.pred[k]}")
        else:
            pred = _feature_pred_by_backend(args, args.sequence[k], gt)
            write_tracks_txt(out / f"{args.name}_{name}.txt", pred)
            how.append(f"{name}: backend `{args.backend}` on {args.sequence[k]} (tracks written "
                       f"to {args.name}_{name}.txt)")
        per[name] = feature_track_metrics(gt, pred, args.threshold)
    names = list(per)
    keys = ("feature_age", "tracking_error_px", "inlier_ratio", "expected_feature_age")
    mean = {k: float(np.nanmean([per[n][k] for n in names])) for k in keys}
    mode = args.mode_note if args.pred else f"backend {args.backend}, streaming (sliding)"
    res = {"mode": mode, "threshold_px": args.threshold, "per_sequence": per, "mean": mean}
    img = out / f"{args.name}_thresholds.png"
    plots.plot_curves(img, EXPECTED_AGE_THRESHOLDS,
                      {n: per[n]["expected_age_per_threshold"] for n in names},
                      "error threshold (px)", "inlier ratio × feature age",
                      "Feature age per threshold")
    rows = [[n, per[n]["feature_age"], per[n]["tracking_error_px"], per[n]["inlier_ratio"],
             per[n]["expected_feature_age"], per[n]["n_scored"]] for n in names]
    rows.append(["mean", mean["feature_age"], mean["tracking_error_px"], mean["inlier_ratio"],
                 mean["expected_feature_age"], sum(per[n]["n_scored"] for n in names)])
    notes = ["Predictions: " + "; ".join(how) + ".",
             f"EDS / EC benchmark protocol (teto_ros.eval.feature_tracks): FA = relative feature "
             f"age of the tracks still within {args.threshold:g} px, TE = their tracking error, "
             "inliers = fraction of tracks with FA > 0, expected FA = mean over 1..31 px of "
             "inliers × FA."]
    write_result(out, args.name, "features", "Feature tracking (feature age, tracking error)",
                 res, [{"caption": "", "header": FEATURE_HEADER, "rows": rows}], [img], notes)
    return res


# --------------------------------------------------------------------------- vfi


def cmd_vfi(args) -> dict:
    """``teto eval vfi``: PSNR / SSIM, and LPIPS / FID where their local weights are given
    (``teto_ros.eval.vfi``), of PNG frames against ground truth."""
    import cv2

    from teto_ros.eval import plots
    from teto_ros.eval.vfi import FID, LPIPS, average, psnr, ssim

    if bool(args.lpips_backbone) != bool(args.lpips_heads):
        raise EvalError("LPIPS needs both --lpips-backbone and --lpips-heads (local files)")
    root = Path(args.gt)
    # frames directly in --gt (one sequence) or in its subfolders (one sequence each)
    gts = sorted(root.glob("*.png")) + sorted(root.glob("*/*.png"))
    if not gts:
        raise EvalError(f"{args.gt}: no ground-truth PNG frames")
    lpips = LPIPS(args.lpips_backbone, args.lpips_heads) if args.lpips_backbone else None
    fid = FID(args.fid_weights) if args.fid_weights else None
    names, seqs, ps, ss, ls, preds, targets = [], [], [], [], [], [], []
    for g in gts:
        rel = g.relative_to(root)
        pp = Path(args.pred) / rel
        a, b = cv2.imread(str(pp), cv2.IMREAD_COLOR), cv2.imread(str(g), cv2.IMREAD_COLOR)
        if a is None or b is None:
            raise EvalError(f"{pp if a is None else g}: missing or not a readable image")
        if a.shape != b.shape:
            raise EvalError(f"{pp}: size {a.shape[1]}x{a.shape[0]} differs from {g}'s "
                            f"{b.shape[1]}x{b.shape[0]}")
        a, b = a[..., ::-1], b[..., ::-1]
        names.append(rel.with_suffix("").as_posix())
        seqs.append(rel.parent.as_posix())
        ps.append(psnr(a, b))
        ss.append(ssim(a, b))
        if lpips is not None:
            ls.append(lpips(a, b))
        if fid is not None:
            preds.append(a)
            targets.append(b)
    out = Path(args.out)

    def avg(v):
        return average(v, seqs, args.average)

    res = {"psnr_db": avg(ps), "ssim": avg(ss), "n_frames": len(ps),
           "average": args.average, "n_sequences": len(set(seqs)),
           "lpips": avg(ls) if ls else None,
           "fid": float(fid(preds, targets)) if fid is not None else None,
           "per_frame": {n: {"psnr_db": p, "ssim": s, **({"lpips": lp} if ls else {})}
                         for n, p, s, lp in zip(names, ps, ss, ls or [None] * len(ps))}}
    img = out / f"{args.name}_psnr.png"
    plots.plot_bars(img, names, {"PSNR (dB)": ps}, "PSNR (dB)", "PSNR per frame")
    label = "mean (per frame)" if args.average == "per_sample" else "mean of sequence means"
    rows = [[label, res["psnr_db"], res["ssim"],
             "—" if res["lpips"] is None else res["lpips"],
             "—" if res["fid"] is None else res["fid"], len(ps)]]
    notes = [f"{args.pred} against {args.gt}: PSNR on [0, 1], SSIM 11x11 Gaussian on RGB, "
             "LPIPS v0.1 AlexNet (per frame, averaged), FID over the two frame sets "
             "(pytorch-fid's Inception) — teto_ros.eval.vfi."]
    if lpips is None or fid is None:
        notes.append("— : not computed (LPIPS needs --lpips-backbone and --lpips-heads, FID "
                     "--fid-weights: local weight files; nothing is downloaded).")
    write_result(out, args.name, "vfi", "Frame interpolation (PSNR / SSIM / LPIPS / FID)", res,
                 [{"caption": "", "header": ["set", "PSNR dB", "SSIM", "LPIPS", "FID",
                                             "frames"], "rows": rows}], [img], notes)
    return res


# --------------------------------------------------------------------------- CLI


def _run(args) -> int:
    if args.what == "report":
        path = build_report(args.dir, args.format)
        print(f"teto eval report: {path}")
        return 0
    Path(args.out).mkdir(parents=True, exist_ok=True)
    args.name = args.name or args.what
    res = {"track": cmd_track, "flow": cmd_flow, "oats": cmd_oats, "iei": cmd_iei,
           "vfi": cmd_vfi, "features": cmd_features}[args.what](args)
    if args.json:
        print(json.dumps(res, indent=1, default=str))
    else:
        print(f"teto eval {args.what}: {Path(args.out) / (args.name + '.json')}, "
              f"{args.name}.md and plots in {args.out}")
    rc = 0
    for read in res.get("read", {}).values() if args.what == "iei" else ():
        # each damaged recording: its warnings, and exit 3 unless --allow-partial
        rc = max(rc, partial.finish(read, args.allow_partial, f"eval {args.what}"))
    return rc


def _sim_args(p, queries: int = 96) -> None:
    from teto_ros.bench import add_sim_case_args

    g = p.add_argument_group("simulator")
    g.add_argument("--sim", action="store_true", help="evaluate on the simulator (the default)")
    g.add_argument("--size", default="320x240", help="WIDTHxHEIGHT (default 320x240)")
    add_sim_case_args(g, duration=0.5, queries=queries)


def _common(p) -> None:
    p.add_argument("--out", required=True, help="results folder")
    p.add_argument("--name", help="file stem (default: the subcommand)")
    p.add_argument("--json", action="store_true", help="print the result JSON")
    p.add_argument("--mode-note", default="predictions from file",
                   help="how file predictions were made (e.g. 'TETO, Net.forward clip mode')")


def register(sub) -> None:
    """Add the ``eval`` subcommand.

    Args:
        sub: the argparse subparsers action to add it to.
    """
    p = sub.add_parser("eval", help="evaluation: metrics as JSON + Markdown + PNG plots, reports",
                       description=__doc__.split("\n\n")[0])
    s = p.add_subparsers(dest="what", required=True)
    t = s.add_parser("track", help="TAP-Vid metrics (simulator, or EVIMO2 + ETAP tracks)")
    _common(t)
    _sim_args(t)
    t.add_argument("--moving-queries", type=int, default=32, help="queries on moving objects")
    t.add_argument("--evimo2", action="append", help="EVIMO2 sequence folder (repeatable)")
    t.add_argument("--window", action="append", metavar="T0:T1",
                   help="evaluation window in seconds per --evimo2 (ETAP evaluates windows)")
    t.add_argument("--etap-samples", metavar="CSV",
                   help="ETAP's val_samples.csv (name,t_start,t_end): its sequences + windows")
    t.add_argument("--evimo2-root", help="data root the --etap-samples names are under "
                   "(default: the csv's folder)")
    t.add_argument("--pred", action="append", help="predictions npz per --evimo2")
    t.add_argument("--checkpoint", help="a TETO checkpoint, run offline over the whole clip")
    t.add_argument("--mode", choices=("sliding", "clip"), default="sliding",
                   help="with --checkpoint: reference forward_sliding or Net.forward (clip)")
    f = s.add_parser("flow", help="EPE/1PE/2PE/3PE/AE (simulator, or DSEC PNG folders)")
    _common(f)
    _sim_args(f)
    f.add_argument("--pred", help="folder of predicted DSEC flow PNGs")
    f.add_argument("--gt", help="folder of ground-truth DSEC flow PNGs")
    f.add_argument("--checkpoint", help="a TETO checkpoint, run offline over the whole clip")
    f.add_argument("--mode", choices=("sliding", "clip"), default="sliding",
                   help="with --checkpoint: reference forward_sliding or Net.forward (clip)")
    o = s.add_parser("oats", help="OATS (simulator layers, or label PNGs + predictions)")
    _common(o)
    _sim_args(o, queries=64)
    o.add_argument("--scenes", default="ego_objects", help="comma-separated scene presets")
    o.add_argument("--labels", help="folder of object label PNGs (one per frame)")
    o.add_argument("--pred", help="npz with tracks, visible, object_ids[, query_frames]")
    o.add_argument("--source", help="with --labels: dataset:bs_ergb|hs_ergb:DIR whose frames "
                   "the PNGs annotate; the backend tracks queries from the event mask there")
    i = s.add_parser("iei", help="inter-event intervals: real recordings vs the simulator")
    _common(i)
    i.add_argument("--real", action="append",
                   help="bag, dataset sequence or folder of recordings (repeatable)")
    i.add_argument("--scene", default="ego_objects")
    i.add_argument("--match", choices=("rate", "none"), default="rate",
                   help="rate: one simulator run per recording at its size, length and event "
                   "rate (default); none: one run at --size / --duration")
    i.add_argument("--size", default="640x480", help="with --match none")
    i.add_argument("--seed", type=int, default=0)
    i.add_argument("--duration", type=float, default=2.0,
                   help="with --match none: simulated seconds (default 2)")
    i.add_argument("--min-events", type=int, default=10_000,
                   help="recordings with fewer events are listed, not compared (10000)")
    i.add_argument("--min-length-s", type=float, default=0.1,
                   help="recordings shorter than this are listed, not compared (0.1 s)")
    i.add_argument("--bins", type=int, default=200, help="density bins (appendix: 200)")
    i.add_argument("--iei-max-us", type=float, help="shared range end (default: largest value)")
    partial.add_allow_partial(i)
    e = s.add_parser("features", help="feature age / tracking error (EDS, EC benchmark)")
    _common(e)
    e.add_argument("--backend", default="classical", help="motion backend (with --sequence)")
    e.add_argument("--opt", action="append", metavar="KEY=VALUE", help="backend option")
    e.add_argument("--n-events", type=int, default=300_000, help="events per stack")
    e.add_argument("--bins", type=int, default=10, help="stack bins")
    e.add_argument("--gt", action="append", help="ground-truth 'id t x y' file (repeatable)")
    e.add_argument("--pred", action="append", help="predicted 'id t x y' file per --gt")
    e.add_argument("--sequence", action="append",
                   help="dataset:eds|ec:DIR per --gt: run --backend on it instead of --pred")
    e.add_argument("--threshold", type=float, default=5.0, help="error threshold px (5)")
    v = s.add_parser("vfi", help="PSNR / SSIM / LPIPS / FID of interpolated PNG frames")
    _common(v)
    v.add_argument("--pred", required=True, help="folder of interpolated frames (PNG)")
    v.add_argument("--gt", required=True, help="folder of ground-truth frames (same names)")
    v.add_argument("--lpips-backbone", help="local torchvision AlexNet state dict (LPIPS)")
    v.add_argument("--lpips-heads", help="local lpips package alex.pth linear heads (LPIPS)")
    v.add_argument("--fid-weights", help="local pytorch-fid Inception weights (FID)")
    v.add_argument("--average", choices=("per_sample", "per_sequence"), default="per_sample",
                   help="PSNR / SSIM / LPIPS: mean over all frames, or mean of the sequences' "
                   "means (a sequence: the frames of one subfolder of --gt; FID is over all)")
    r = s.add_parser("report", help="gather a results folder into report.md / report.html")
    r.add_argument("dir", help="results folder")
    r.add_argument("--format", choices=("md", "html"), default="md")
    p.set_defaults(func=_run)
