r"""Matching probe: can a student's encoder learn features whose local correlation finds the
true displacement on a set of clips? (docs/training.md, ninth session)

The probe isolates the first thing a RAFT-type student has to learn, reading motion from the
correlation, from everything else (the update block, windows, iterations). It trains only the
encoder (ConcentrationNet + feature encoder of a TETO checkpoint; or the feature encoder alone
on RGB frames or on a fixed image of the stack) with a soft cross-entropy on the level-0
correlation window of :meth:`AllTracker.match_logits`, frame 0 against every later frame of a
clip, and reads the flow out weight-free by soft-argmax (:meth:`AllTracker.match_flow`). The
target of each anchor cell is the bilinear split, over the window's integer offsets, of the
exact displacement of its ``stride`` x ``stride`` block (the mean flow of its visible pixels,
in cells). If the readout's error falls well below zero motion's, the input carries matchable
structure that the encoder can learn in that many steps; if it stays at zero motion's, the
student's update block has nothing to read either.

Command line (clips from a training config's ``data`` / ``val`` sections, ``kind: scenes``)::

    python -m teto_ros.train.match_probe config/train/scenes_cpu.yaml CKPT.pt \
        --input stacks --n-events 4096 --steps 400 --out probe.jsonl

It prints (and appends to ``--out``) one JSON line per evaluation: ``match_epe`` and ``zero``,
the mean end-point error (px) of the readout and of zero motion over the visible pixels of
frames 1..T-1 of the evaluation clips.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["block_displacement", "match_targets", "match_cross_entropy", "MatchProbe", "main"]

INPUTS = ("stacks", "stack_image", "rgb")


def block_displacement(flow: torch.Tensor, vis: torch.Tensor, stride: int):
    """Per-cell displacement of ``stride`` x ``stride`` blocks.

    Args:
        flow: (N, 2, H, W) flow in pixels, H and W multiples of ``stride``.
        vis: (N, H, W) visibility in [0, 1].
        stride: the feature stride.

    Returns:
        (disp (N, 2, H/stride, W/stride): the visibility-weighted mean flow of each block in
        cells; share (N, H/stride, W/stride): the block's mean visibility).
    """
    v = vis[:, None].float()
    den = F.avg_pool2d(v, stride)
    num = F.avg_pool2d(flow.float() * v, stride)
    return num / den.clamp_min(1e-6) / float(stride), den[:, 0]


def match_targets(disp: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """Soft targets (N, h*w, K): the bilinear split of each cell's displacement ``disp``
    (N, 2, h, w), in cells, over the K integer offsets (``dx``, ``dy``) of the window. A
    displacement inside the window gives weights summing to 1; one outside it sums to < 1."""
    n = disp.shape[0]
    ddx = disp[:, 0].reshape(n, -1, 1)
    ddy = disp[:, 1].reshape(n, -1, 1)
    wx = (1 - (ddx - dx.to(ddx.dtype)).abs()).clamp_min(0)
    wy = (1 - (ddy - dy.to(ddy.dtype)).abs()).clamp_min(0)
    return wx * wy


def match_cross_entropy(logits: torch.Tensor, target: torch.Tensor, ok: torch.Tensor):
    """Mean soft cross-entropy ``-sum_k target_k log softmax(logits)_k`` over the cells where
    ``ok`` (N, h*w) holds and the target lies inside the window (sums to 1); None where no
    cell qualifies. ``logits`` (N, h*w, K) may hold -inf for offsets outside the map (their
    target weight is 0)."""
    logp = torch.log_softmax(logits, dim=-1)
    logp = logp.masked_fill(~torch.isfinite(logits), 0.0)
    ce = -(target * logp).sum(-1)
    keep = ok & (target.sum(-1) > 0.99)
    if not bool(keep.any()):
        return None
    return ce[keep].mean()


class MatchProbe:
    """The probe on one TETO model (see the module docstring).

    Args:
        model: a :class:`~teto_ros.models.teto.TETO` (its encoder is trained in place).
        input: ``"stacks"`` (the event stacks through the ConcentrationNet), ``"stack_image"``
            (a fixed image of stack channels -1, -2, -3 into the feature encoder) or ``"rgb"``
            (the clip's RGB frames into the feature encoder).
        radius: the matching window radius R in cells.
        stride: the feature stride (8, or 4 with the basic encoder: the same weights).
        lr: AdamW learning rate.
    """

    def __init__(self, model, input: str = "stacks", radius: int = 3, stride: int = 8,
                 lr: float = 3e-4) -> None:
        if input not in INPUTS:
            raise ValueError(f"match probe: input must be one of {', '.join(INPUTS)}, got "
                             f"{input!r}")
        if input == "stacks" and model.concentration is None:
            raise ValueError("match probe: input 'stacks' needs the concentnet variant")
        if stride != model.tracker.stride and model.config.encoder != "basic":
            raise ValueError("match probe: a stride other than the model's needs the basic "
                             "encoder")
        if int(radius) < 1:
            raise ValueError(f"match probe: radius must be >= 1, got {radius}")
        self.model, self.input, self.radius, self.stride = model, input, int(radius), int(stride)
        if self.stride != model.tracker.stride:
            model.tracker.fnet.stride = self.stride
            model.tracker.stride = self.stride
        enc = list(model.tracker.fnet.parameters() if model.config.encoder == "basic"
                   else list(model.tracker.cnn.parameters())
                   + list(model.tracker.dot_conv.parameters()))
        if input == "stacks":
            enc = list(model.concentration.parameters()) + enc
        self.params = enc
        self.opt = torch.optim.AdamW(self.params, lr=float(lr), weight_decay=1e-4)

    def features(self, stacks: torch.Tensor, rgb: torch.Tensor | None, padder):
        """(T, C, h, w) features of one clip's T frames."""
        if self.input == "rgb":
            if rgb is None:
                raise ValueError("match probe: input 'rgb' needs the clip's RGB frames")
            return self.model.tracker.encode_images(rgb.float(), padder)
        if self.input == "stack_image":
            img = (128.0 + 40.0 * stacks[:, [-1, -2, -3]]).clamp(0, 255)
            return self.model.tracker.encode_images(img, padder)
        return self.model.embed(stacks, padder)

    def _clip(self, sample):
        from teto_ros.models.alltracker_blocks import CorrPyramid, Padder

        stacks = sample.stacks.float()
        T, _, H, W = stacks.shape
        padder = Padder(H, W)
        rgb = sample.rgb if self.input == "rgb" else None
        f = self.features(stacks, rgb, padder)
        C, h, w = f.shape[1:]
        corr = CorrPyramid(f[:1].expand(T - 1, C, h, w), f[1:], 1, 1)
        logits, dx, dy = self.model.tracker.match_logits(corr, self.radius)
        return logits, dx, dy, padder, corr

    def loss(self, sample) -> torch.Tensor | None:
        """The cross-entropy of one clip (frame 0 against frames 1..T-1); None where no
        cell of the clip has a target inside the window."""
        logits, dx, dy, padder, _ = self._clip(sample)
        flow, vis = _truth(sample)
        # the padding has no truth: zero visibility there
        disp, share = block_displacement(F.pad(flow, padder.pad_), F.pad(vis, padder.pad_),
                                         self.stride)
        return match_cross_entropy(logits, match_targets(disp, dx, dy),
                                   share.reshape(share.shape[0], -1) > 0.5)

    @torch.no_grad()
    def evaluate(self, samples) -> dict:
        """Readout and zero-motion EPE (px) over the visible pixels of frames 1..T-1."""
        was = self.model.training
        self.model.eval()
        e_m, e_z = [], []
        for s in samples:
            _, _, _, padder, corr = self._clip(s)
            fl = self.model.tracker.match_flow(corr, self.radius) * self.stride
            up = padder.unpad(F.interpolate(fl, scale_factor=self.stride, mode="bilinear",
                                            align_corners=False))
            gt, vis = _truth(s)
            v = vis > 0.5
            e_m.append(float((up - gt).norm(dim=1)[v].mean()))
            e_z.append(float(gt.norm(dim=1)[v].mean()))
        self.model.train(was)
        return {"match_epe": float(np.mean(e_m)), "zero": float(np.mean(e_z))}

    def step(self, samples) -> float:
        """One AdamW step on the mean cross-entropy of ``samples``; returns it."""
        self.opt.zero_grad(set_to_none=True)
        tot, n = 0.0, 0
        for s in samples:
            loss = self.loss(s)
            if loss is None:
                continue
            (loss / len(samples)).backward()
            tot, n = tot + float(loss.detach()), n + 1
        if n:
            torch.nn.utils.clip_grad_norm_(self.params, 1.0)
            self.opt.step()
        return tot / max(n, 1)


def _truth(sample) -> tuple[torch.Tensor, torch.Tensor]:
    """The exact flow (T-1, 2, H, W) and visibility (T-1, H, W) of frames 1..T-1 from frame 0
    (``sample.gt``, which :class:`~teto_ros.train.scenes.SceneClipDataset` always fills)."""
    if sample.gt is None:
        raise ValueError("match probe: the clips need exact tracks (sample.gt)")
    return sample.gt["flow"][1:].float(), sample.gt["vis"][1:].float()


def _dataset(sec: dict, n_events: int | None, rgb: bool, where: str):
    """The config section's clips (the trainer's :func:`build_dataset`), whole: no prefix
    padding, so every frame is a real frame."""
    from teto_ros.train.trainer import build_dataset

    if sec.get("kind") != "scenes":
        raise ValueError(f"match probe: needs kind: scenes clips, got {sec.get('kind')!r}")
    sec = {**sec, "prefix_range": None, "rgb": rgb}
    if n_events:
        sec["n_events"] = int(n_events)
    return build_dataset(sec, where)[0]


def main(argv: list[str] | None = None) -> int:
    """The command line (module docstring); returns the exit status."""
    ap = argparse.ArgumentParser(prog="python -m teto_ros.train.match_probe",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="a training config with kind: scenes data / val sections")
    ap.add_argument("checkpoint", help="TETO checkpoint whose encoder starts the probe")
    ap.add_argument("--input", choices=INPUTS, default="stacks")
    ap.add_argument("--n-events", type=int, default=None, help="N (default: the config's)")
    ap.add_argument("--radius", type=int, default=3)
    ap.add_argument("--stride", type=int, default=8, choices=(4, 8))
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--train-clips", type=int, default=2000,
                    help="draw training clips from indices 0..K-1 of the data section")
    ap.add_argument("--cached-only", action="store_true",
                    help="draw training clips only among those already in the data cache")
    ap.add_argument("--eval-ids", default="0,1,2,3,4,5,91,182,200,272,363,400",
                    help="indices of the val section's clips to evaluate on")
    ap.add_argument("--eval-every", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache-dir", default=None, help="clip cache (default: the config's)")
    ap.add_argument("--out", default=None, help="JSON-lines log to append to")
    ap.add_argument("--save", default=None,
                    help="after each evaluation, write the probed student as a TETO checkpoint "
                         "with model.match_radius = --radius (the init of "
                         "config/train/matchpre_cpu.yaml; a later probe can start from it)")
    a = ap.parse_args(argv)
    if a.save and a.stride != 8:
        ap.error("--save needs the checkpoint's own stride (8)")
    from teto_ros.models.checkpoint import load_teto_checkpoint, save_teto_checkpoint
    from teto_ros.train.config import load_train_config

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    cfg = load_train_config(a.config)
    model = load_teto_checkpoint(a.checkpoint)
    model.train()
    probe = MatchProbe(model, a.input, a.radius, a.stride, a.lr)
    if a.save:  # the saved student starts its zero-motion windows from this matching
        model.config.match_radius = model.tracker.match_radius = a.radius
    rgb = a.input == "rgb"
    if a.cache_dir:
        cfg["data"]["cache_dir"] = cfg["val"]["cache_dir"] = a.cache_dir
    tr = _dataset(cfg["data"], a.n_events, rgb, "data")
    va = _dataset(cfg["val"], a.n_events, rgb, "val")
    evals = [va[int(i)] for i in a.eval_ids.split(",") if i.strip()]
    rng = np.random.default_rng(a.seed)
    pool = np.arange(min(a.train_clips, len(tr)))
    if a.cached_only:
        folder = tr._cache_path(0).parent if tr.cache_dir is not None else None
        # finished clips only: an interrupted write leaves a hidden temporary file
        pool = np.array(sorted(int(p.stem) for p in folder.glob("[0-9]*.npz")) if folder
                        and folder.is_dir() else [], dtype=np.int64)
        if not len(pool):
            raise SystemExit(f"match probe: --cached-only, but no cached clips in {folder}")
    out = Path(a.out) if a.out else None

    def emit(rec):
        line = json.dumps(rec)
        print(line, flush=True)
        if out is not None:
            with out.open("a") as f:
                f.write(line + "\n")
        if a.save and rec["step"] > 0:
            save_teto_checkpoint(a.save, model, extra={"match_probe": {
                "init": str(a.checkpoint), "input": a.input, "n_events": tr.n_events,
                "steps": rec["step"], "seed": a.seed, "lr": a.lr, "match_epe": rec["match_epe"],
                "zero": rec["zero"]}})

    emit({"step": 0, **probe.evaluate(evals), "input": a.input, "n_events": tr.n_events,
          "stride": a.stride, "radius": a.radius})
    t0 = time.perf_counter()
    for step in range(1, a.steps + 1):
        idx = pool[rng.integers(0, len(pool), size=a.batch)]
        ce = probe.step([tr[int(i)] for i in idx])
        if step % a.eval_every == 0 or step == a.steps:
            emit({"step": step, "ce": ce, **probe.evaluate(evals),
                  "s": round(time.perf_counter() - t0, 1)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
