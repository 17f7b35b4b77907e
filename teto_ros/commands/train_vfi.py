"""``teto train-vfi CONFIG``: LoRA fine-tuning of the TETO-VFI diffusion backend.

See :mod:`teto_ros.vfi.diffusion.train` for the data, losses and output folder, and
``config/train_vfi.yaml`` for a commented configuration.
"""

from __future__ import annotations

import json


def register(sub) -> None:
    """Add the ``train-vfi`` subcommand.

    Args:
        sub: the ``teto`` subparsers.
    """
    p = sub.add_parser(
        "train-vfi",
        help="fine-tune TETO-VFI (Wan2.1-Fun InP + LoRA) on a BS-ERGB-layout data set",
        description=(
            "LoRA (rank 32) on the attention projections; flow-matching loss + 0.01 x "
            "trajectory-guided attention loss (layer 18, heads 5, 8, 10); frozen VAE and "
            "encoders. Needs a local model folder (nothing is downloaded) and "
            "requirements-vfi.txt. Logs log.jsonl and checkpoints into the config's "
            "out folder; resumes from its last.pt."
        ),
    )
    p.add_argument("config", help="YAML configuration (see config/train_vfi.yaml)")
    p.add_argument("--steps", type=int, default=None, help="override the config's steps")
    p.add_argument("--out", default=None, help="override the config's output folder")
    p.add_argument("--device", default=None, help="override the config's device")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``teto train-vfi``.

    Args:
        args: parsed arguments.

    Returns:
        Exit status 0.
    """
    from teto_ros.vfi.diffusion import require
    from teto_ros.vfi.diffusion.train import TrainVfiConfig, train_vfi

    cfg = TrainVfiConfig.from_yaml(args.config, steps=args.steps, out=args.out,
                                   device=args.device)
    try:
        require()
    except ImportError as exc:
        raise ValueError(str(exc)) from None
    summary = train_vfi(cfg)
    print(json.dumps(summary))
    return 0
