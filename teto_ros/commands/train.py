"""``teto train CONFIG.yaml``: distillation training.

Also the entry point of ``torchrun --nproc_per_node N -m teto_ros train CONFIG.yaml`` (DDP).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def parse_sets(items) -> dict:
    """``["data.root=x", "optim.lr=1e-4"]`` -> ``{"data": {"root": "x"}, "optim": {"lr": 1e-4}}``.

    Values are parsed as YAML.
    """
    import yaml

    out: dict = {}
    for item in items or []:
        key, sep, val = item.partition("=")
        sec, dot, name = key.partition(".")
        if not sep or not dot or not sec or not name:
            raise ValueError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        out.setdefault(sec, {})[name] = yaml.safe_load(val)
    return out


def _run(args) -> int:
    from teto_ros.train.config import load_train_config

    cfg = load_train_config(args.config, overrides=parse_sets(args.set))
    out = Path(cfg["train"]["out_dir"])
    if args.max_steps != 0:
        from teto_ros.train.trainer import Trainer

        trainer = Trainer(cfg, resume=args.resume, device=args.device, max_steps=args.max_steps)
        last = trainer.run(stop=getattr(args, "stop_request", None))
        i = trainer.interrupted
        if trainer.dist.main and i is not None:
            kept = (f"checkpoint, last.pt and resume.pt of step {i['step']} written to {out} "
                    "(continue with --resume)" if i["saved"] else
                    "no step since the last checkpoint, nothing written")
            print(f"teto train: interrupted by {i['signal']} at step {i['step']}/"
                  f"{trainer.steps}; {kept}", file=sys.stderr)
        elif trainer.dist.main and last:
            print(
                f"teto train: step {trainer.step}/{trainer.steps}, loss {last['loss']:.4f}, "
                f"{last['sec_per_step']:.2f} s/step; checkpoints in {out}",
                file=sys.stderr,
            )
        if trainer.dist.world > 1:
            import torch.distributed as dist

            dist.barrier()  # every rank done (rank 0 writes the last checkpoint) before teardown
            dist.destroy_process_group()
            main_rank = trainer.dist.main
            del trainer
            if main_rank and args.plot:
                _plot(out)
            _end_ddp_worker(0)
    if args.plot:
        _plot(out)
    return 0


def _plot(out: Path) -> None:
    from teto_ros.train.plot import plot_log

    png = plot_log(out / "log.jsonl", out / "loss_curves.png")
    print(f"teto train: wrote {png}", file=sys.stderr)


def _end_ddp_worker(rc: int) -> None:
    """End a torchrun worker with ``rc`` at once (stdio flushed; every log and checkpoint is
    closed by then), skipping the interpreter's teardown.

    A gloo process group that DistributedDataParallel has used outlives
    ``destroy_process_group()`` (torch 2.13 on CPU: its ``gloo_tcp_loop`` and two
    ``pt_gloo_runloop`` threads still run afterwards; without DDP they stop), so a normal exit
    destroys C++ statics under running threads. A fresh-clone CI run saw rank 1 abort there
    (SIGABRT, "terminate called without an active exception") after a successful run.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def register(sub) -> None:
    """Add ``teto train``."""
    p = sub.add_parser(
        "train", help="train the TETO student by distillation (config/train/*.yaml)"
    )
    p.add_argument(
        "config", help="training YAML (config/train/tiny_cpu.yaml, config/train/teto.yaml)"
    )
    p.add_argument(
        "--resume", action="store_true", help="continue from OUT/resume.pt + OUT/last.pt"
    )
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="steps to run in this invocation (default: until train.steps; 0 = only --plot)",
    )
    p.add_argument(
        "--device", choices=("cpu", "cuda"), default=None, help="default: CUDA when available"
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="override one config value (YAML syntax), e.g. --set data.root=corpora/x",
    )
    p.add_argument(
        "--plot", action="store_true", help="write OUT/loss_curves.png from OUT/log.jsonl"
    )
    from teto_ros.cli import StopRequest

    # SIGINT / SIGTERM: while setting up, unwind at once; once training, stop after the step
    p.set_defaults(func=_run, stop_request=StopRequest(polled=False))
