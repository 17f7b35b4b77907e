"""The distillation trainer behind ``teto train CONFIG.yaml`` (single process or torchrun DDP).

One optimisation step (global batch ``train.batch_size``):

1. every sample of the step is drawn with its own seed ``f(train.seed, step, index)``
   (dataset index, crops, stride, query points), so a step is a pure function of the
   weights, the optimizer state and the step number: a resumed run continues exactly,
   and 2 DDP ranks with one sample each see exactly the samples of 1 process with two;
2. the teacher labels the sample (no gradient); query points of frame 0 are drawn
   (:func:`teto_ros.train.curation.allocate_queries`: uniform before
   ``loss.object_from_step``, 90 % from the object mask after);
3. the student runs on the event stacks (``TETO.forward(..., keep_all=True)``: every
   window, every iteration) under bf16 autocast on CUDA / float32 on CPU, the loss
   (:func:`teto_ros.train.losses.distillation_loss`, averaged over windows) is divided by
   the number of samples of the rank and back-propagated; samples are processed one at a
   time (micro-batches of 1: the ConcentrationNet's BatchNorm then sees the same frames
   whatever the process count, and the memory stays that of one sample);
4. DDP averages the gradients over ranks (gloo on CPU, NCCL on GPUs), the global norm is
   clipped (``optim.grad_clip``), AdamW steps, the LR schedule (warm-up, then constant /
   cosine / linear) advances.

Rank 0 writes ``OUT/log.jsonl`` (one JSON object per logged step and validation),
TensorBoard events (``OUT/tb``, tensorboardX), a tqdm progress bar with ETA, TETO
checkpoints ``OUT/checkpoints/step_NNNNNN.pt`` + ``OUT/last.pt`` + ``OUT/best.pt`` (lowest
validation flow EPE) in the weights-only TETO format, and the resume state
``OUT/resume.pt`` (optimizer, scheduler, RNG states, step; with ``last.pt`` it resumes).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from teto_ros.io.atomic import atomic_file
from teto_ros.train.config import ConfigError
from teto_ros.train.losses import LossConfig, distillation_loss

__all__ = [
    "Trainer",
    "TrainStateError",
    "sample_seed",
    "build_model",
    "build_dataset",
    "build_teacher",
    "make_lr_lambda",
    "student_windows",
    "validate",
    "RESUME_FORMAT",
]

RESUME_FORMAT = "teto_ros_train_state"
RESUME_VERSION = 1


class TrainStateError(ValueError):
    """A resume state or initial checkpoint does not fit the configuration."""


def sample_seed(seed: int, step: int, index: int) -> int:
    """The seed of sample ``index`` of the global batch of ``step`` (deterministic, < 2**63).

    Args:
        seed: ``train.seed``.
        step: 0-based optimisation step.
        index: position of the sample in the global batch.

    Returns:
        A non-negative int.
    """
    return ((int(seed) * 1_000_003 + int(step)) * 4_099 + int(index)) % (2**63 - 1)


def _seed_all(s: int) -> torch.Generator:
    random.seed(s)
    np.random.seed(s % (2**32))
    torch.manual_seed(s)
    return torch.Generator().manual_seed(s)


def _rng_state() -> dict:
    np_state = np.random.get_state()
    st = {
        "torch": torch.get_rng_state(),
        "python": torch.tensor(random.getstate()[1], dtype=torch.int64),
        "numpy_key": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_pos": int(np_state[2]),
    }
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict) -> None:
    torch.set_rng_state(st["torch"])
    random.setstate((3, tuple(int(x) for x in st["python"].tolist()), None))
    np.random.set_state(
        ("MT19937", st["numpy_key"].numpy().astype(np.uint32), st["numpy_pos"], 0, 0.0)
    )
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


# ---------------------------------------------------------------------------------- builders
def build_model(cfg: dict):
    """The TETO student of ``cfg["model"]``, initialised from ``cfg["init"]`` when given.

    Args:
        cfg: a configuration from :func:`teto_ros.train.config.load_train_config`.

    Returns:
        (model, info) where info says how it was initialised.
    """
    from teto_ros.models.checkpoint import (
        CheckpointError,
        load_alltracker_state_dict,
        load_teto_checkpoint,
    )
    from teto_ros.models.teto import TETO, ModelConfigError, TETOConfig

    try:
        mcfg = TETOConfig.from_dict(cfg["model"])
    except (ModelConfigError, TypeError) as exc:
        raise ConfigError(f"{cfg.get('_path', 'config')}: model: {exc}") from exc
    if mcfg.extra:
        raise ConfigError(
            f"{cfg.get('_path', 'config')}: unknown model key(s) {', '.join(sorted(mcfg.extra))}"
        )
    init = cfg["init"]
    if init.get("alltracker") and init.get("checkpoint"):
        raise ConfigError(
            f"{cfg.get('_path', 'config')}: give init.alltracker or init.checkpoint, not both"
        )
    if init.get("checkpoint"):
        # match_radius has no weights: a checkpoint of any radius initialises the model, which
        # then takes the config's radius
        expect = {k: v for k, v in _layout_of(mcfg).items() if k != "match_radius"}
        try:
            model = load_teto_checkpoint(init["checkpoint"], expect=expect)
        except CheckpointError as exc:
            raise TrainStateError(
                f"init.checkpoint does not fit the model section: {exc}"
            ) from exc
        model.config.match_radius = model.tracker.match_radius = mcfg.match_radius
        return model, {"init": "teto_checkpoint", "path": str(init["checkpoint"])}
    model = TETO(mcfg)
    if init.get("alltracker"):
        sd = load_alltracker_state_dict(init["alltracker"])
        try:
            skipped = model.init_from_alltracker(sd)
        except CheckpointError as exc:
            raise TrainStateError(
                f"init.alltracker does not fit the model's tracker layout: {exc}"
            ) from exc
        return model, {"init": "alltracker", "path": str(init["alltracker"]), "skipped": skipped}
    return model, {"init": "scratch"}


def _layout_of(mcfg) -> dict:
    d = mcfg.to_dict()
    d.pop("extra", None)
    d.pop("N", None)
    d.pop("input_size", None)
    return d


def build_dataset(sec: dict, where: str = "data"):
    """The dataset of a ``data`` / ``val`` section (``kind``: corpus, synthetic or scenes).

    Args:
        sec: the section; every key but ``kind`` (and the val-only keys) goes to the
            dataset constructor.
        where: section name for errors.

    Returns:
        (dataset, collate function).
    """
    kw = {k: v for k, v in sec.items() if k not in ("kind", "every", "samples", "grid_step")}
    kind = sec.get("kind")
    if kind == "synthetic":
        from teto_ros.train.synthetic import SyntheticDataset, collate_synthetic

        try:
            return SyntheticDataset(**kw), collate_synthetic
        except TypeError as exc:
            raise ConfigError(f"{where}: bad synthetic dataset option ({exc})") from exc
    if kind == "scenes":
        from teto_ros.train.scenes import SceneClipDataset
        from teto_ros.train.synthetic import collate_synthetic

        try:
            return SceneClipDataset(**kw), collate_synthetic
        except TypeError as exc:
            raise ConfigError(f"{where}: bad scenes dataset option ({exc})") from exc
    if kind == "corpus":
        from teto_ros.train.data import CorpusDataset, collate_samples

        sources = kw.pop("sources", None)
        if sources:
            from teto_ros.train.corpus import import_sources

            if not kw.get("root"):
                raise ConfigError(f"{where}.sources needs {where}.root (the corpus folder the "
                                  "sources are imported into)")
            import_sources(sources, kw["root"], split=kw.get("split") or "train")
        try:
            return CorpusDataset(**kw), collate_samples
        except TypeError as exc:
            raise ConfigError(f"{where}: bad corpus dataset option ({exc})") from exc
    raise ConfigError(f"{where}.kind must be 'corpus', 'synthetic' or 'scenes', got {kind!r}")


def build_teacher(sec: dict):
    """The teacher of a ``teacher`` section (``synthetic`` or a ``make_teacher`` name)."""
    if sec.get("name") == "synthetic":
        from teto_ros.train.synthetic import SyntheticTeacher

        return SyntheticTeacher()
    from teto_ros.train.teachers import make_teacher

    return make_teacher(dict(sec))


def make_lr_lambda(optim: dict, steps: int):
    """LR multiplier of step s: linear warm-up over ``warmup_steps``, then the schedule.

    Args:
        optim: the ``optim`` section.
        steps: total steps.

    Returns:
        A function of the 0-based step.
    """
    warm = int(optim["warmup_steps"])
    kind = optim["schedule"]
    floor = float(optim["min_lr_ratio"])

    def lam(s: int) -> float:
        if warm and s < warm:
            return (s + 1) / warm
        if kind == "constant":
            return 1.0
        frac = min(1.0, (s - warm) / max(1, steps - warm))
        if kind == "cosine":
            return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * frac))
        return floor + (1 - floor) * (1 - frac)

    return lam


def student_windows(all_preds, padder, T: int, S: int, bt: int):
    """Per-window student predictions cut to the clip: list of (start, end, flows_k, visconfs_k).

    ``flows_k`` / ``visconfs_k``: K tensors (Bt, end - start, 2, H, W) (visconf LOGITS),
    frames start..end-1 of the clip (the tail window's padding frames dropped).
    """
    from teto_ros.models.alltracker import window_starts

    if T == 2:
        starts, S = [1], 1
    else:
        starts = window_starts(T, S, S // 2)
    out = []
    for ind, (fps, vps) in zip(starts, all_preds):
        end = min(T, ind + S)
        n = end - ind

        def cut(x):
            x = padder.unpad(x)
            return x.reshape(bt, S, *x.shape[1:])[:, :n]

        out.append((ind, end, [cut(f) for f in fps], [cut(v) for v in vps]))
    return out


# ---------------------------------------------------------------------------------- validation
def _val_truth(teacher, batch) -> tuple[np.ndarray, np.ndarray]:
    out = teacher(batch)
    return out.flow[0].float().cpu().numpy(), out.vis[0].float().cpu().numpy()


def validate(
    model,
    dataset,
    collate,
    truth_teacher,
    samples: int,
    grid_step: int = 8,
    device="cpu",
    iters: int | None = None,
) -> dict:
    """Flow EPE and TAP metrics of the student on held-aside clips (and of zero motion).

    Ground truth comes from ``truth_teacher`` (the simulator's ``oracle`` for a corpus, the
    exact motion for synthetic clips). Flow EPE: every frame t >= 1 against the true flow
    from frame 0, over pixels visible at t. TAP (``teto_ros.eval.tap``, query frame 0, a
    grid every ``grid_step`` px): tracks p + F_t(p), visible = vis * conf > 0.6.

    Args:
        model: the TETO student (any mode; evaluated in eval mode, restored after).
        dataset: validation dataset.
        collate: its collate function.
        truth_teacher: ground-truth labeller.
        samples: number of clips (indices spread evenly over the dataset, fixed seeds).
        grid_step: query grid spacing in pixels.
        device: torch device.
        iters: refinement iterations (model default if None).

    Returns:
        ``{"flow_epe", "delta_avg", "oa", "aj", "n_clips", "zero": {same for zero motion}}``.
    """
    from teto_ros.eval.flow import flow_metrics, mean_reports
    from teto_ros.eval.tap import tap_metrics, tap_metrics_mean
    from teto_ros.models.alltracker import VIS_THRESHOLD

    was_training = model.training
    model.eval()
    flows_s, flows_z, taps_s, taps_z = [], [], [], []
    n = min(int(samples), len(dataset))
    try:
        for i in np.linspace(0, len(dataset) - 1, n).round().astype(int).tolist():
            _seed_all(sample_seed(12345, 0, i))
            batch = collate([dataset[i]])
            gt_flow, gt_vis = _val_truth(truth_teacher, batch)  # T,2,H,W / T,H,W
            with torch.no_grad():
                fl, vc = model(batch["stacks"].to(device).float(), iters=iters)
            fl = fl[0].float().cpu().numpy()
            vc = vc[0].float().cpu().numpy()
            T, _, H, W = gt_flow.shape
            for t in range(1, T):
                valid = gt_vis[t] > 0.5
                gt_t = gt_flow[t].transpose(1, 2, 0)
                flows_s.append(flow_metrics(fl[t].transpose(1, 2, 0), gt_t, valid))
                flows_z.append(flow_metrics(np.zeros_like(gt_t), gt_t, valid))
            ys, xs = np.mgrid[grid_step // 2 : H : grid_step, grid_step // 2 : W : grid_step]
            xs, ys = xs.reshape(-1), ys.reshape(-1)
            p = np.stack([xs, ys], 1).astype(np.float64)  # N,2
            gt_tracks = p[:, None] + gt_flow[:, :, ys, xs].transpose(2, 0, 1)  # N,T,2
            gt_visible = gt_vis[:, ys, xs].T > 0.5
            pred_tracks = p[:, None] + fl[:, :, ys, xs].transpose(2, 0, 1)
            pred_visible = (vc[:, 0, ys, xs] * vc[:, 1, ys, xs]).T > VIS_THRESHOLD
            q = np.zeros(len(p), np.int64)
            taps_s.append(tap_metrics(q, gt_tracks, gt_visible, pred_tracks, pred_visible))
            taps_z.append(
                tap_metrics(
                    q, gt_tracks, gt_visible, np.repeat(p[:, None], T, 1), np.ones_like(gt_visible)
                )
            )
    finally:
        model.train(was_training)

    def pack(flows, taps):
        f = mean_reports(flows)
        t = tap_metrics_mean(taps)
        return {
            "flow_epe": f["epe"],
            "delta_avg": t.get("delta_avg"),
            "oa": t.get("oa"),
            "aj": t.get("aj"),
        }

    return {**pack(flows_s, taps_s), "n_clips": n, "zero": pack(flows_z, taps_z)}


# ---------------------------------------------------------------------------------- trainer
@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup_distributed(device_pref: str | None) -> tuple[_Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() and device_pref != "cpu"
    device = torch.device(f"cuda:{local}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if use_cuda else "gloo")
    return _Dist(rank, world, local), device


class Trainer:
    """Runs a training configuration (see the module docstring).

    Args:
        cfg: from :func:`teto_ros.train.config.load_train_config`.
        resume: continue from ``OUT/resume.pt`` + ``OUT/last.pt``.
        device: ``"cpu"`` forces the CPU; None picks CUDA when available.
        max_steps: stop after this many steps of this invocation (the schedule still
            spans ``train.steps``; for tests and time-boxed runs).
    """

    def __init__(
        self,
        cfg: dict,
        resume: bool = False,
        device: str | None = None,
        max_steps: int | None = None,
    ) -> None:
        self.cfg = cfg
        self.where = cfg.get("_path", "config")
        tcfg = cfg["train"]
        if tcfg["threads"]:
            torch.set_num_threads(int(tcfg["threads"]))
        self.dist, self.device = _setup_distributed(device)
        if tcfg["batch_size"] % self.dist.world:
            raise ConfigError(
                f"{self.where}: train.batch_size {tcfg['batch_size']} is not a multiple of "
                f"the {self.dist.world} processes"
            )
        self.out = Path(tcfg["out_dir"])
        self.steps = int(tcfg["steps"])
        self.max_steps = max_steps
        prec = tcfg["precision"]
        self.bf16 = (prec == "bf16") or (prec == "auto" and self.device.type == "cuda")
        if self.bf16 and self.device.type != "cuda":
            raise ConfigError(
                f"{self.where}: train.precision bf16 needs CUDA (this run is on {self.device})"
            )
        self.loss_cfg = LossConfig(**{k: cfg["loss"][k] for k in LossConfig.__dataclass_fields__})
        # 1. model (initialised from train.seed), data, teacher
        _seed_all(sample_seed(tcfg["seed"], -1, 0))
        self.model, self.init_info = build_model(cfg)
        self.model.to(self.device).train()
        # from scratch: the encoder learns from the correlation only (docs/training.md)
        self.model.tracker.detach_context = bool(tcfg["detach_context"])
        self.dataset, self.collate = build_dataset(cfg["data"], "data")
        if len(self.dataset) == 0:
            raise ConfigError(f"{self.where}: the training dataset is empty")
        self.teacher = build_teacher(cfg["teacher"])
        self.val = None
        if cfg["val"].get("kind"):
            vds, vcol = build_dataset(cfg["val"], "val")
            truth = build_teacher(
                {"name": "synthetic" if cfg["val"]["kind"] in ("synthetic", "scenes")
                 else "oracle"}
            )
            self.val = (vds, vcol, truth)
        # 2. optimisation
        o = cfg["optim"]
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(),
            lr=float(o["lr"]),
            betas=tuple(o["betas"]),
            eps=float(o["eps"]),
            weight_decay=float(o["weight_decay"]),
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, make_lr_lambda(o, self.steps)
        )
        self.step = 0
        self.best = float("inf")
        if resume:
            self._load_resume()
        self.ddp = self.model
        if self.dist.world > 1:
            self.ddp = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None
            )
        self._tb = None
        self._log_f = None
        self._motion = None
        self.interrupted: dict | None = None

    # ------------------------------------------------------------------ one step
    def _sample(self, step: int, index: int) -> tuple[dict, torch.Generator]:
        """The collated sample ``index`` of the global batch of ``step`` and its RNG.

        With a curation pool, a scene is drawn by softmax(motion ratio / 2) and then one of
        its pool entries (the probabilities of :class:`teto_ros.train.curation.MotionSampler`),
        else an item uniformly; a corpus dataset draws its crop and stride for epoch = step.
        """
        gen = _seed_all(sample_seed(self.cfg["train"]["seed"], step, index))
        if getattr(self.dataset, "pool", None) is not None:
            if self._motion is None:
                from teto_ros.train.curation import MotionSampler

                self._motion = MotionSampler(self.dataset, 1)
            probs = torch.as_tensor(self._motion.probs, dtype=torch.float64)
            items = self._motion.items[int(torch.multinomial(probs, 1, generator=gen))]
            i = int(items[int(torch.randint(0, len(items), (1,), generator=gen))])
        else:
            i = int(torch.randint(0, len(self.dataset), (1,), generator=gen))
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(step)
        return self.collate([self.dataset[i]]), gen

    def _autocast(self):
        if self.bf16:
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def sample_loss(
        self, batch: dict, gen: torch.Generator, step: int
    ) -> tuple[torch.Tensor, dict]:
        """Loss of one (collated) sample: teacher labels, queries, student, Eq. 2-3 terms.

        Args:
            batch: a collated batch of one sample.
            gen: the sample's RNG (queries are drawn from it).
            step: the optimisation step (switches motion-aware query sampling on).

        Returns:
            (loss, terms).
        """
        from teto_ros.models.alltracker_blocks import Padder

        with torch.no_grad():
            tout = self.teacher(batch)
        stacks = batch["stacks"].to(self.device).float()
        bt, T, _, H, W = stacks.shape
        tflow = tout.flow.to(self.device).float()
        tvis = tout.vis.to(self.device).float()
        tconf = tout.conf.to(self.device).float()
        if tflow.shape != (bt, T, 2, H, W):
            raise ValueError(
                f"teacher {getattr(self.teacher, 'name', '?')}: flow {tuple(tflow.shape)} "
                "does not match "
                f"the stacks {(bt, T, 2, H, W)}"
            )
        from teto_ros.train.curation import allocate_queries

        masks = batch.get("object_mask")
        has = batch.get("has_mask")
        lc = self.cfg["loss"]
        qs = []
        for b in range(bt):
            m = None if masks is None or (has is not None and not bool(has[b])) else masks[b]
            n_q, switch, frac = (
                int(lc["queries"]),
                int(lc["object_from_step"]),
                lc["object_fraction"],
            )
            qs.append(allocate_queries(n_q, (H, W), m, step, switch, float(frac), gen))
        queries = torch.stack(qs).long().to(self.device)
        with self._autocast():
            _, _, all_preds = self.ddp(stacks, keep_all=True)
        wins = student_windows(all_preds, Padder(H, W), T, self.model.seqlen, bt)
        total, terms = None, {}
        for ind, end, fks, vks in wins:
            fks = [f.float() for f in fks]
            vks = [v.float() for v in vks]
            loss, tm = distillation_loss(
                fks,
                vks,
                tflow[:, ind:end],
                tvis[:, ind:end],
                tconf[:, ind:end],
                queries,
                self.loss_cfg,
            )
            total = loss if total is None else total + loss
            for k, v in tm.items():
                terms[k] = terms.get(k, 0.0) + v / len(wins)
        return total / len(wins), terms

    def train_step(self) -> dict:
        """Run optimisation step ``self.step`` over the global batch; returns its log record."""
        t0 = time.perf_counter()
        per_rank = self.cfg["train"]["batch_size"] // self.dist.world
        self.optimizer.zero_grad(set_to_none=True)
        terms_sum: dict = {}
        for j in range(per_rank):
            index = self.dist.rank * per_rank + j
            batch, gen = self._sample(self.step, index)
            sync = self.dist.world == 1 or j == per_rank - 1
            ctx = contextlib.nullcontext() if sync else self.ddp.no_sync()
            with ctx:
                loss, terms = self.sample_loss(batch, gen, self.step)
                if not torch.isfinite(loss):
                    raise FloatingPointError(
                        f"step {self.step}: non-finite loss {float(loss)} ({terms})"
                    )
                (loss / per_rank).backward()
            for k, v in terms.items():
                terms_sum[k] = terms_sum.get(k, 0.0) + v / per_rank
        clip = float(self.cfg["optim"]["grad_clip"])
        params = [p for p in self.model.parameters() if p.grad is not None]
        if clip > 0:
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, clip))
        else:
            gnorm = float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params])))
        lr = self.optimizer.param_groups[0]["lr"]
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        dt = time.perf_counter() - t0
        if self.dist.world > 1:  # report the mean loss over ranks
            vec = torch.tensor([terms_sum[k] for k in sorted(terms_sum)], dtype=torch.float64)
            torch.distributed.all_reduce(vec)
            terms_sum = {k: float(v) / self.dist.world for k, v in zip(sorted(terms_sum), vec)}
        return {
            "kind": "train",
            "step": self.step,
            "lr": lr,
            "loss": terms_sum.get("total"),
            **{f"loss_{k}": v for k, v in terms_sum.items() if k != "total"},
            "grad_norm": gnorm,
            "sec_per_step": dt,
            "samples_per_s": self.cfg["train"]["batch_size"] / dt,
        }

    # ------------------------------------------------------------------ state
    def _resume_path(self) -> Path:
        return self.out / "resume.pt"

    def save(self) -> Path:
        """Write ``checkpoints/step_N.pt``, ``last.pt`` and ``resume.pt`` (rank 0)."""
        from teto_ros.models.checkpoint import save_teto_checkpoint

        extra = {
            "train": {
                "step": self.step,
                "teacher": self.cfg["teacher"].get("name"),
                "data": {
                    k: v
                    for k, v in self.cfg["data"].items()
                    if isinstance(v, (str, int, float, list))
                },
                "config": self.where,
                "init": self.init_info.get("init"),
            }
        }
        ck = self.out / "checkpoints" / f"step_{self.step:06d}.pt"
        save_teto_checkpoint(ck, self.model, extra=extra)
        with atomic_file(self.out / "last.pt") as f, open(ck, "rb") as src:
            shutil.copyfileobj(src, f)
        state = {
            "format": RESUME_FORMAT,
            "version": RESUME_VERSION,
            "step": self.step,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": _rng_state(),
            "best": self.best,
            "world_size": self.dist.world,
            "model_config": _layout_of(self.model.config),
            "checkpoint": "last.pt",
        }
        with atomic_file(self._resume_path()) as f:
            torch.save(state, f)
        olds = sorted((self.out / "checkpoints").glob("step_*.pt"))
        for old in olds[: max(0, len(olds) - int(self.cfg["train"]["keep_checkpoints"]))]:
            old.unlink()
        return ck

    def _load_resume(self) -> None:
        from teto_ros.io.weights import WeightsFileError, load_weights_only
        from teto_ros.models.checkpoint import CheckpointError, load_teto_checkpoint

        rp = self._resume_path()
        if not rp.is_file():
            raise FileNotFoundError(
                f"cannot resume: no resume state {rp} (run without --resume first)"
            )
        try:
            st = load_weights_only(rp)
        except WeightsFileError as exc:
            raise TrainStateError(f"cannot resume: {exc}") from None
        if not isinstance(st, dict) or st.get("format") != RESUME_FORMAT:
            raise TrainStateError(f"{rp}: not a teto_ros training state")
        if st.get("version") != RESUME_VERSION:
            raise TrainStateError(
                f"{rp}: unsupported training-state version {st.get('version')!r}"
            )
        want = _layout_of(self.model.config)
        saved = st.get("model_config")
        if isinstance(saved, dict):  # layout fields added since the state was saved: defaults
            from teto_ros.models.teto import TETOConfig

            saved = {**_layout_of(TETOConfig()), **saved}
        if saved != want:
            diff = sorted(
                k
                for k in set(want) | set(saved or {})
                if (saved or {}).get(k) != want.get(k)
            )
            raise TrainStateError(
                f"{rp}: the saved run's model differs from the config's model section "
                f"(keys: {', '.join(diff)})"
            )
        try:
            model = load_teto_checkpoint(self.out / st["checkpoint"], expect=want)
        except CheckpointError as exc:
            raise TrainStateError(f"cannot resume: {exc}") from exc
        self.model.load_state_dict(model.state_dict(), strict=True)
        self.optimizer.load_state_dict(st["optimizer"])
        self.scheduler.load_state_dict(st["scheduler"])
        _set_rng_state(st["rng"])
        self.step = int(st["step"])
        self.best = float(st.get("best", float("inf")))

    # ------------------------------------------------------------------ logging
    def _log(self, rec: dict) -> None:
        if not self.dist.main:
            return
        rec = {**rec, "time": time.time()}
        if self._log_f is None:
            self.out.mkdir(parents=True, exist_ok=True)
            self._log_f = open(self.out / "log.jsonl", "a")
        self._log_f.write(json.dumps(rec) + "\n")
        self._log_f.flush()
        if self._tb is None and self.cfg["train"]["tensorboard"]:
            try:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(str(self.out / "tb"))
            except ImportError:
                self.cfg["train"]["tensorboard"] = False
                print(
                    "teto train: tensorboardX not installed: no TensorBoard events",
                    file=sys.stderr,
                )
        if self._tb is not None:
            prefix = rec["kind"]
            for k, v in rec.items():
                if isinstance(v, (int, float)) and k not in ("step", "time"):
                    self._tb.add_scalar(f"{prefix}/{k}", v, rec["step"])
                elif isinstance(v, dict):
                    for k2, v2 in v.items():
                        if isinstance(v2, (int, float)):
                            self._tb.add_scalar(f"{prefix}/{k}/{k2}", v2, rec["step"])
            self._tb.flush()

    def run_validation(self) -> dict | None:
        """Validate (rank 0) and log; keeps ``best.pt`` by the lowest flow EPE."""
        if self.val is None or not self.dist.main:
            return None
        vds, vcol, truth = self.val
        t0 = time.perf_counter()
        res = validate(
            self.model,
            vds,
            vcol,
            truth,
            self.cfg["val"]["samples"],
            self.cfg["val"]["grid_step"],
            self.device,
        )
        rec = {"kind": "val", "step": self.step, **res, "sec": time.perf_counter() - t0}
        self._log(rec)
        epe = res["flow_epe"]
        if self.step > 0 and np.isfinite(epe) and epe < self.best:
            self.best = float(epe)
            last = self.out / "last.pt"
            if last.is_file():
                with atomic_file(self.out / "best.pt") as f, open(last, "rb") as src:
                    shutil.copyfileobj(src, f)
                self._log({"kind": "best", "step": self.step, "flow_epe": epe})
        return rec

    # ------------------------------------------------------------------ loop
    def _stop_agreed(self, stop) -> bool:
        """Whether to stop before the next step: a stop signal reached this process (or, with
        several processes, any of them: they all stop at the same step)."""
        if stop is None:
            return False
        flag = bool(stop.requested)
        if self.dist.world > 1:
            t = torch.tensor([int(flag)], device=self.device)
            torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
            flag = bool(t.item())
        return flag

    def run(self, stop=None) -> dict:
        """Train until ``train.steps`` (or ``max_steps`` more); returns the last records.

        Args:
            stop: a :class:`teto_ros.cli.StopRequest` (anything with ``requested``, ``name``
                and ``polled()``): once requested (SIGINT / SIGTERM) the run stops after the
                step at hand, writes its checkpoint and resume state at that step (rank 0;
                ``--resume`` continues from it) and returns; :attr:`interrupted` says so.

        Returns:
            The last step's record (empty when no step ran).
        """
        with stop.polled() if stop is not None else contextlib.nullcontext():
            return self._run(stop)

    def _run(self, stop) -> dict:
        tcfg = self.cfg["train"]
        self.interrupted = None
        saved_at = self.step  # the state on disk (a resumed run) or nothing to save (step 0)
        end = (
            self.steps
            if self.max_steps is None
            else min(self.steps, self.step + int(self.max_steps))
        )
        if self.dist.main:
            self._log(
                {
                    "kind": "start",
                    "step": self.step,
                    "end": end,
                    "world_size": self.dist.world,
                    "device": str(self.device),
                    "threads": torch.get_num_threads(),
                    "params": sum(p.numel() for p in self.model.parameters()),
                    "init": self.init_info,
                    "config": {k: v for k, v in self.cfg.items() if not k.startswith("_")},
                }
            )
        if self.step == 0 and self.val is not None:
            self.run_validation()
        bar = None
        if self.dist.main and tcfg["progress"]:
            from tqdm import tqdm

            bar = tqdm(
                total=self.steps,
                initial=self.step,
                desc="teto train",
                unit="step",
                mininterval=5.0,
                dynamic_ncols=True,
                file=sys.stderr,
            )
        last = {}
        try:
            while self.step < end:
                if self._stop_agreed(stop):
                    self.interrupted = {"signal": stop.name or "SIGINT", "step": self.step,
                                        "saved": self.step > saved_at}
                    break
                last = self.train_step()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{last['loss']:.3f}", lr=f"{last['lr']:.2e}")
                if self.step % tcfg["log_every"] == 0 or self.step == end:
                    self._log(last)
                save_now = self.step % tcfg["checkpoint_every"] == 0 or self.step == end
                val_now = self.val is not None and (
                    self.step % self.cfg["val"]["every"] == 0 or self.step == end
                )
                if save_now and self.dist.main:
                    self.save()
                if val_now:
                    if self.dist.main and not save_now:
                        self.save()  # best.pt copies the weights of this step
                    self.run_validation()
                if save_now or val_now:
                    saved_at = self.step
            if self.interrupted is not None:
                if self.interrupted["saved"] and self.dist.main:
                    self.save()  # the steps since the last checkpoint are kept
                self._log({"kind": "interrupted", **self.interrupted})
        finally:
            if bar is not None:
                bar.close()
            if self._tb is not None:
                self._tb.close()
            if self._log_f is not None:
                self._log_f.close()
                self._log_f = None
        return last
