"""``teto curate CORPUS --out POOL.npz``: motion-aware curation (paper appendix) of a corpus."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def register(sub) -> None:
    """Add ``teto curate``."""
    p = sub.add_parser(
        "curate",
        help="motion-aware curation of a training corpus: pool file + PNG previews",
        description=(
            "For every start frame (every --every-th) of the corpus split: 3 event-density "
            "crops, the teacher's tracks, a two-pass RANSAC affine ego-motion fit, the "
            "object-motion mask of the residual; crops with a mask >= 5 %% enter the pool "
            "(start, crop, mask, ratio; per-scene motion ratio). Constants as the paper's "
            "appendix (teto_ros/train/curation.py). Prints a JSON summary."
        ),
    )
    p.add_argument(
        "corpus", help="corpus folder (manifest.json), e.g. from teto simulate --corpus"
    )
    p.add_argument("--out", required=True, help="pool file to write (.npz)")
    p.add_argument(
        "--teacher",
        default="frames",
        choices=["frames", "oracle", "alltracker"],
        help="teacher whose flow is decomposed (default frames)",
    )
    p.add_argument("--checkpoint", default=None, help="alltracker teacher: local checkpoint")
    p.add_argument("--frames", type=int, default=16, help="frames per sample T (default 16)")
    p.add_argument(
        "--crop",
        type=int,
        nargs=2,
        default=(384, 512),
        metavar=("H", "W"),
        help="crop size in event pixels: the training crop (default 384 512)",
    )
    p.add_argument("--patch", type=int, default=64, help="event-density patch side, px (64)")
    p.add_argument("--every", type=int, default=1, help="curate every K-th start frame (1)")
    p.add_argument("--split", default="train", help="corpus split to curate (default train)")
    p.add_argument("--previews", default=None, help="folder for PNG previews of the masks")
    p.add_argument("--max-previews", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.set_defaults(func=run)


def run(args) -> int:
    """Curate and write the pool."""
    from teto_ros.train.curation import curate
    from teto_ros.train.data import CorpusDataset
    from teto_ros.train.teachers import make_teacher

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise ValueError(f"--out {out} exists already (pass --overwrite to replace it)")
    if args.every < 1 or args.patch < 1:
        raise ValueError("--every and --patch must be >= 1")
    cfg = {"name": args.teacher}
    if args.checkpoint:
        cfg["checkpoint"] = args.checkpoint
    teacher = make_teacher(cfg)
    ds = CorpusDataset(
        args.corpus,
        T=args.frames,
        crop_hw=tuple(args.crop),
        n_events=1,
        bins=1,
        min_events=0,
        split=args.split,
    )
    t0 = time.perf_counter()

    def log(line):
        print(line, file=sys.stderr)

    pool = curate(
        ds,
        teacher,
        every=args.every,
        patch=args.patch,
        seed=args.seed,
        previews=args.previews,
        max_previews=args.max_previews,
        log=log,
    )
    pool.save(out)
    ratios = list(pool.motion_ratio.values())
    print(
        json.dumps(
            {
                "out": str(out),
                "entries": len(pool.entries),
                "scenes": len(ratios),
                "scenes_with_motion": sum(r > 0 for r in ratios),
                "mean_motion_ratio": round(sum(ratios) / len(ratios), 4) if ratios else 0.0,
                "mean_mask_fraction": round(
                    sum(e.ratio for e in pool.entries) / len(pool.entries), 4
                )
                if pool.entries
                else 0.0,
                "teacher": args.teacher,
                "wall_s": round(time.perf_counter() - t0, 2),
            }
        )
    )
    return 0
