"""``teto simulate``: simulate an event camera on a procedural
scene and write a bag + ground truth."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def register(sub) -> None:
    """Add the ``simulate`` subcommand.

    Args:
        sub: the argparse subparsers action to add it to.
    """
    p = sub.add_parser(
        "simulate",
        help="simulate events (ESIM-style) on a scene with known motion; write a rosbag2 bag + "
             "ground truth",
        description=(
            "Writes BAG/ (rosbag2 MCAP: /event_camera/events EventPacket evt3 ~1 ms packets, "
            "/camera/image_raw rgb8) and BAG/ground_truth.json (scene description for exact flow, "
            "masks and tracks). Prints a JSON summary."
        ),
    )
    p.add_argument("--out", required=True,
                   help="bag directory to write (e.g. bags/sample); --corpus: the corpus folder")
    p.add_argument("--scene", default="ego_objects", help="scene preset: ego_objects, ego_only, "
                                                          "objects_only, static")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--duration", type=float, default=2.0, help="seconds of simulated time")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frame-rate", type=float, default=30.0,
                   help="RGB frames per second (0: no image topic)")
    p.add_argument("--contrast", type=float, default=None,
                   help="contrast threshold C for ON and OFF (default 0.2)")
    p.add_argument("--contrast-on", type=float, default=None)
    p.add_argument("--contrast-off", type=float, default=None)
    p.add_argument("--contrast-sigma", type=float, default=0.03, help="per-pixel std of C")
    p.add_argument("--refractory-us", type=float, default=100.0)
    p.add_argument("--noise-rate", type=float, default=0.1,
                   help="background noise events per pixel per second")
    p.add_argument("--objects", type=int, default=None,
                   help="number of moving objects (presets with objects)")
    p.add_argument("--speed", type=float, default=1.0, help="scale on all scene motions")
    p.add_argument("--packet-us", type=int, default=1000,
                   help="event packet length in microseconds")
    p.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"])
    p.add_argument("--compress", action="store_true", help="zstd-compressed MCAP chunks (smaller "
                                                           "bag)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing bag at --out")
    p.add_argument("--no-progress", action="store_true")
    c = p.add_argument_group(
        "training corpus",
        "--corpus N writes N scenes (seeds, presets, textures, speeds, object counts, contrast "
        "and noise varied per scene; see teto_ros/train/corpus.py) into --out/scene_XXXX (bag + "
        "ground_truth.json + scene cache) and --out/manifest.json; --seed is the corpus seed, "
        "--width/--height the sensor; --scene, --duration, --frame-rate, --objects, --speed and "
        "the contrast options are drawn per scene. Rerunning with the same arguments keeps the "
        "scenes already written.",
    )
    c.add_argument("--corpus", type=int, default=None, metavar="N",
                   help="number of scenes of a training corpus")
    c.add_argument("--corpus-frames", type=int, default=48,
                   help="RGB frames per corpus scene (default 48)")
    c.add_argument("--frame-rate-range", type=float, nargs=2, default=(20.0, 170.0),
                   metavar=("LO", "HI"), help="corpus RGB frame rates, log-uniform (20 170)")
    c.add_argument("--corpus-warmup", type=float, default=0.2,
                   help="seconds of events before each scene's first frame (default 0.2)")
    c.add_argument("--val", type=int, default=0,
                   help="the last VAL corpus scenes form the validation split")
    c.add_argument("--no-bag", action="store_true",
                   help="corpus: write only the scene cache and ground truth")
    p.set_defaults(func=run)


def run_corpus(args) -> int:
    """``teto simulate --corpus N --out DIR``: a training corpus of simulated scenes."""
    from teto_ros.train.corpus import corpus_summary, scene_specs, write_corpus

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"--out {out}: parent directory {out.parent} does not exist")
    if out.exists() and any(out.iterdir()) and not (out / "manifest.json").exists():
        raise ValueError(f"--out {out} is a non-empty folder without a corpus manifest.json")
    specs = scene_specs(args.corpus, seed=args.seed, width=args.width, height=args.height,
                        fps_range=args.frame_rate_range, frames=args.corpus_frames, n_val=args.val,
                        warmup_s=args.corpus_warmup)
    progress = not args.no_progress and sys.stderr.isatty()
    t0 = time.perf_counter()
    manifest = write_corpus(out, specs, write_bag=not args.no_bag, storage=args.storage,
                            progress=progress)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    summary = {"out": str(out), **corpus_summary(manifest), "width": args.width,
               "height": args.height, "wall_s": round(time.perf_counter() - t0, 2), "bytes": size}
    print(json.dumps(summary))
    return 0


def run(args) -> int:
    """Run ``teto simulate``: write the bag and its ground truth (or a corpus), print the summary.

    Args:
        args: the parsed command line (:func:`register`).

    Returns:
        The exit code.

    Raises:
        ValueError: bad options (an existing ``--out`` without ``--overwrite``, a non-positive
            duration, ...).
        FileNotFoundError: the parent folder of ``--out`` does not exist.
    """
    if args.corpus is not None:
        return run_corpus(args)
    from teto_ros.sim import make_scene, simulate
    from teto_ros.sim.record import write_sim_bag

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise ValueError(f"--out {out} exists already (pass --overwrite to replace it)")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"--out {out}: parent directory {out.parent} does not exist")
    if args.duration <= 0:
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    c = 0.2 if args.contrast is None else args.contrast
    c_on = c if args.contrast_on is None else args.contrast_on
    c_off = c if args.contrast_off is None else args.contrast_off
    overrides = {"speed": args.speed}
    if args.objects is not None:
        overrides["n_objects"] = args.objects
    scene = make_scene(args.scene, width=args.width, height=args.height, seed=args.seed,
                       **overrides)
    progress = not args.no_progress and sys.stderr.isatty()
    t0 = time.perf_counter()
    res = simulate(
        scene,
        args.duration,
        contrast_on=c_on,
        contrast_off=c_off,
        contrast_sigma=args.contrast_sigma,
        refractory_s=args.refractory_us * 1e-6,
        noise_rate_hz=args.noise_rate,
        frame_rate=args.frame_rate,
        progress=progress,
    )
    t_sim = time.perf_counter() - t0
    write_sim_bag(
        res,
        out,
        storage=args.storage,
        packet_ns=args.packet_us * 1000,
        images=args.frame_rate > 0,
        overwrite=args.overwrite,
        progress=progress,
        compress=args.compress,
    )
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    summary = {
        "out": str(out),
        "scene": args.scene,
        "width": args.width,
        "height": args.height,
        "duration_s": args.duration,
        "events": res.stats["n_events"],
        "event_rate_hz": round(res.stats["event_rate_hz"]),
        "frames": int(len(res.frame_times_ns)),
        "steps": res.stats["n_steps"],
        "sim_wall_s": round(t_sim, 2),
        "total_wall_s": round(time.perf_counter() - t0, 2),
        "bag_bytes": size,
    }
    print(json.dumps(summary))
    return 0
