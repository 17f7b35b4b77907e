"""``teto bench data``: cost of the training data path per sample.

Times ``CorpusDataset.__getitem__`` (event stacks at T RGB timestamps from the memory-mapped
scene cache, RGB crop) and each teacher on one sample, for a sample configuration (default:
the tiny CPU configuration, 8 frames of 64x128, N = 4096, B = 10). Without ``--corpus`` a small
corpus (3 scenes of 160x128, 24 frames) is simulated into a temporary folder first.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers) -> None:
    """Add ``teto bench data``."""
    p = subparsers.add_parser("data", help="training samples and teachers: seconds per sample")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.add_argument("--corpus", default=None, help="corpus folder (default: simulate a small one)")
    p.add_argument("--frames", type=int, default=8, help="frames per sample T (8)")
    p.add_argument("--crop", type=int, nargs=2, default=(64, 128), metavar=("H", "W"))
    p.add_argument("--n-events", type=int, default=4096)
    p.add_argument("--bins", type=int, default=10)
    p.add_argument("--stride-max", type=int, default=2)
    p.add_argument("--samples", type=int, default=20, help="samples timed (20)")
    p.add_argument("--teachers", default="frames,oracle", help="comma-separated teacher names")
    p.add_argument("--checkpoint", default=None, help="alltracker teacher checkpoint")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (1, as config/train/tiny_cpu.yaml; 0: torch's default)",
    )
    p.set_defaults(func=run)


def _times(fn, n):
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t0)
    return {
        "median_ms": round(1e3 * statistics.median(out), 2),
        "mean_ms": round(1e3 * statistics.fmean(out), 2),
        "n": n,
    }


def run(args) -> int:
    """Run the benchmark; print the JSON report."""
    import numpy as np
    import torch

    from teto_ros.bench import host_info
    from teto_ros.train.corpus import scene_specs, write_corpus
    from teto_ros.train.data import CorpusDataset, collate_samples
    from teto_ros.train.teachers import make_teacher

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="teto_bench_data_") as tmp:
        root = args.corpus
        sim_s = None
        if root is None:
            root = Path(tmp) / "corpus"
            t0 = time.perf_counter()
            write_corpus(
                root, scene_specs(3, seed=0, width=160, height=128, frames=24), write_bag=False
            )
            sim_s = round(time.perf_counter() - t0, 2)
        t0 = time.perf_counter()
        ds = CorpusDataset(
            root,
            T=args.frames,
            stride_max=args.stride_max,
            crop_hw=tuple(args.crop),
            n_events=args.n_events,
            bins=args.bins,
        )
        init_s = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        pair = [ds[0], ds[1 % len(ds)]]
        order = rng.integers(0, len(ds), args.samples + 1)
        t0 = time.perf_counter()
        ds[int(order[-1])]  # first call: stack kernels compiled or loaded from the cache
        first_s = time.perf_counter() - t0
        report = {
            "target": "data",
            "host": host_info(),
            "config": {
                "T": args.frames,
                "crop_hw": list(args.crop),
                "n_events": args.n_events,
                "bins": args.bins,
                "stride_max": args.stride_max,
                "torch_threads": torch.get_num_threads(),
                "corpus": str(args.corpus or "simulated 3 x 160x128"),
            },
            "items": len(ds),
            "corpus_sim_s": sim_s,
            "dataset_init_s": round(init_s, 3),
            "first_sample_s": round(first_s, 3),
            "sample": _times(lambda i: ds[int(order[i])], args.samples),
            "collate_bt2": _times(lambda i: collate_samples(pair), 3),
            "teachers": {},
        }
        batches = [collate_samples([ds[int(k)]]) for k in order[: min(5, args.samples)]]
        for name in [t for t in args.teachers.split(",") if t]:
            cfg = {"name": name}
            if name == "alltracker":
                cfg["checkpoint"] = args.checkpoint
            teacher = make_teacher(cfg)
            teacher(batches[0])
            report["teachers"][name] = _times(
                lambda i: teacher(batches[i % len(batches)]), len(batches)
            )
    text = json.dumps(report)
    print(text if args.json else json.dumps(report, indent=1), file=sys.stdout)
    return 0
