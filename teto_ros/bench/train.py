"""``teto bench train``: cost of one optimisation step of training configurations.

For each configuration file: the real trainer step (:meth:`Trainer.train_step`: sample,
teacher, student forward over every window and iteration, the distillation loss,
backward, clipping, AdamW) on synthetic clips of the configuration's frame count and crop
(the cost does not depend on what the pixels show), with the configuration's student
from random weights (its ``init`` is ignored: no AllTracker weights are needed). The
teacher is the exact synthetic motion, so the student's share is measured alone; with
``--teacher frames`` the weight-free RGB teacher runs too. Reported per configuration:
wall and CPU seconds per step (median of ``--steps`` after one warm-up step), steps/s,
peak RSS (CPU; reset before the measured steps) or ``torch.cuda.max_memory_allocated``,
parameters, threads and the load average (other jobs inflate wall times on a shared host).
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time

__all__ = ["register", "run"]


def _measure(path: str, args) -> dict:
    import torch

    from teto_ros.bench.model import _peak_mib, _reset_peak, _sync
    from teto_ros.train.config import load_train_config
    from teto_ros.train.trainer import Trainer

    base = load_train_config(path)
    T = int(base["data"].get("T", 16))
    crop = base["data"].get("crop_hw", [384, 512])
    if args.crop:
        crop = [int(v) for v in args.crop.lower().split("x")]
    bins = int(base["model"].get("B", 10))
    with tempfile.TemporaryDirectory(prefix="teto_bench_train_") as tmp:
        over = {
            "init": {"alltracker": None, "checkpoint": None},
            "data": {"kind": "synthetic", "length": 16, "T": T, "crop_hw": crop, "bins": bins},
            "val": {"kind": None},
            "teacher": {"name": args.teacher},
            "train": {
                "out_dir": tmp,
                "progress": False,
                "tensorboard": False,
                "threads": int(args.threads or 0),
                "batch_size": 1,
            },
        }
        cfg = load_train_config(path, overrides=over)
        cfg["data"] = over["data"]  # replace the corpus keys instead of merging
        cfg["teacher"] = over["teacher"]
        tr = Trainer(cfg, device=args.device)
        tr.train_step()  # warm-up
        _sync(tr.device)
        _reset_peak(tr.device)
        walls, cpus = [], []
        for _ in range(int(args.steps)):
            c0, t0 = time.process_time(), time.perf_counter()
            tr.train_step()
            _sync(tr.device)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        wall = statistics.median(walls)
        import os

        return {
            "config": path,
            "device": str(tr.device),
            "dtype": "bf16-autocast" if tr.bf16 else "float32",
            "threads": torch.get_num_threads(),
            "frames": T,
            "crop": f"{crop[0]}x{crop[1]}",
            "model": {k: v for k, v in tr.model.config.to_dict().items() if k != "extra"},
            "params": sum(p.numel() for p in tr.model.parameters()),
            "teacher": args.teacher,
            "steps_measured": len(walls),
            "sec_per_step": round(wall, 3),
            "cpu_sec_per_step": round(statistics.median(cpus), 3),
            "steps_per_s": round(1.0 / wall, 4),
            "peak_mem_mib": round(_peak_mib(tr.device) or -1, 1),
            "load_avg_1min": round(os.getloadavg()[0], 2),
        }


def run(args) -> int:
    """Measure every configuration and print one JSON object."""
    import torch

    from teto_ros.bench import host_info

    result = {
        "target": "train",
        "host": host_info(),
        "torch": torch.__version__,
        "cuda": torch.cuda.is_available(),
        "configs": [],
    }
    for path in args.configs:
        entry = _measure(path, args)
        result["configs"].append(entry)
        print(f"# bench train {path}: {json.dumps(entry)}", file=sys.stderr, flush=True)
    if not torch.cuda.is_available():
        result["gpu"] = "no GPU on this host (none was lent): CPU figures only"
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


def register(subparsers) -> None:
    """Add ``teto bench train``."""
    p = subparsers.add_parser("train", help="seconds per optimisation step of training configs")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.add_argument(
        "--configs",
        nargs="+",
        default=["config/train/tiny_cpu.yaml", "config/train/teto.yaml"],
        help="training YAML files",
    )
    p.add_argument(
        "--steps", type=int, default=3, help="measured steps per config (after 1 warm-up)"
    )
    p.add_argument("--crop", default="", help="override every config's crop, HEIGHTxWIDTH")
    p.add_argument(
        "--teacher",
        default="synthetic",
        choices=("synthetic", "frames"),
        help="synthetic: exact motion (student cost alone); frames: + the RGB teacher",
    )
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="device")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's)")
    p.set_defaults(func=run)
