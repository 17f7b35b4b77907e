"""``teto train-vfi``: LoRA fine-tuning of TETO-VFI (appendix "Architecture and implementation").

Each step draws one clip from BS-ERGB-layout sequences or bags (an image and an event
topic): a sequence, a ratio r from ``ratios`` (appendix {1, 3, 6, 14}) and a start frame i,
giving boundaries I_i, I_{i+r+1} and the r frames between them as targets. The event flows
from each boundary to each target time and the event motion masks come from the motion core
(:func:`teto_ros.vfi.flow.event_flows`, :func:`teto_ros.vfi.flow.motion_masks`); the same
flows give the point trajectories of the attention loss (a query p in I_0 is at
``p + flow_0t(p)`` at each target and ``p + flow_01(p)`` in I_1; backward likewise from I_1).
The loss is flow matching on the clip's latents plus ``attn_weight`` (0.01) times the
trajectory-guided attention loss at layer 18, heads 5, 8, 10. Only the LoRA adapters train
(rank 32, AdamW, lr 1e-4); the VAE, text and image encoders and the base DiT are frozen.

Output folder, laid out like the tracker trainer's: ``log.jsonl`` (one JSON object per
logged step), ``config.yaml`` (the resolved configuration), ``checkpoints/step_NNNNNN.pt``
and ``last.pt`` (format ``teto_vfi_lora``, loadable with ``torch.load(weights_only=True)``:
step, LoRA tensors, optimizer state, config), written atomically. A run whose folder holds
``last.pt`` resumes from it.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from teto_ros.io.atomic import atomic_file
from teto_ros.vfi.diffusion import config as C
from teto_ros.io.yamlfile import read_yaml

CKPT_FORMAT = "teto_vfi_lora"
CKPT_VERSION = 1
_PATH_KEYS = ("model_dir", "data", "out")
#: Gradient-norm clip of the LoRA parameters.
GRAD_CLIP = 1.0


@dataclass
class TrainVfiConfig:
    """Configuration of ``teto train-vfi`` (YAML keys of the same names).

    Attributes:
        model_dir: local TETO-VFI model folder (:mod:`.pipeline`).
        data: one path or a list: a BS-ERGB split folder (sequence sub-folders), one
            sequence folder, or a bag with an image and an event topic.
        out: output folder (logs, checkpoints).
        layout: ``bs_ergb`` or ``hs_ergb`` (for data folders).
        images_topic: image topic of the bags (None: the only image topic).
        events_topic: event topic of the bags (None: the only event topic).
        steps: optimisation steps.
        lr: learning rate (appendix 1e-4).
        size: (H, W) training resolution (appendix 480 x 832; multiples of 16).
        ratios: interpolation ratios drawn per clip (appendix 1, 3, 6, 14).
        lora_rank: LoRA rank (appendix 32).
        attn_weight: weight of the attention loss (appendix 0.01; 0 disables it).
        attn_layer: supervised layer (appendix 18).
        attn_heads: supervised heads (appendix 5, 8, 10).
        n_queries: trajectory queries per direction and clip.
        flow_backend: motion backend for the event flows (``classical`` or ``teto``).
        flow_options: options of that backend.
        prompt: the fixed text prompt.
        seed: random seed.
        device: ``auto`` (CUDA when present), ``cpu`` or ``cuda[:N]``.
        dtype: ``auto`` (bfloat16 on CUDA, float32 on CPU), ``float32`` or ``bfloat16``.
        log_every: steps between log lines.
        checkpoint_every: steps between checkpoints (the last step always writes one).
        gradient_checkpointing: recompute the blocks in the backward pass.
        transformer_config: ``WanTransformer3DModel`` arguments (default: the 1.3B InP one).
    """

    model_dir: str
    data: str | list
    out: str
    layout: str = "bs_ergb"
    images_topic: str | None = None
    events_topic: str | None = None
    steps: int = 1000
    lr: float = C.LEARNING_RATE
    size: tuple[int, int] = C.TRAIN_SIZE
    ratios: tuple[int, ...] = C.TRAIN_RATIOS
    lora_rank: int = C.LORA_RANK
    attn_weight: float = C.ATTN_LOSS_WEIGHT
    attn_layer: int = C.ATTN_LAYER
    attn_heads: tuple[int, ...] = C.ATTN_HEADS
    n_queries: int = 128
    flow_backend: str = "classical"
    flow_options: dict = field(default_factory=dict)
    prompt: str = ""
    seed: int = 0
    device: str = "auto"
    dtype: str = "auto"
    log_every: int = 1
    checkpoint_every: int = 500
    gradient_checkpointing: bool = True
    transformer_config: dict | None = None

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides) -> "TrainVfiConfig":
        """Read and validate a YAML configuration.

        Args:
            path: the YAML file.
            **overrides: values that replace the file's (``None`` ignored).

        Returns:
            The configuration; relative paths resolve against the YAML's folder.

        Raises:
            FileNotFoundError: no such file.
            ValueError: bad YAML, unknown or missing keys, bad values (named).
        """
        p = Path(path)
        raw = read_yaml(p, "train-vfi config")
        if not isinstance(raw, dict):
            raise ValueError(f"{p}: expected a mapping of keys, got {type(raw).__name__}")
        for k, v in overrides.items():  # paths given on the command line: from the cwd
            if v is not None:
                raw[k] = str(Path(v).expanduser().resolve()) if k in _PATH_KEYS else v
        if isinstance(raw.get("data"), list) and not raw["data"]:
            raise ValueError(f"{p}: data is an empty list")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(raw) - names)
        if unknown:
            raise ValueError(f"{p}: unknown key(s) {', '.join(unknown)}")
        missing = [k for k in _PATH_KEYS if k not in raw]
        if missing:
            raise ValueError(f"{p}: missing key(s) {', '.join(missing)}")
        def _resolve(v):
            q = Path(str(v)).expanduser()
            return str(q if q.is_absolute() else (p.parent / q))

        for k in _PATH_KEYS:
            raw[k] = [_resolve(v) for v in raw[k]] if isinstance(raw[k], list) \
                else _resolve(raw[k])
        try:
            cfg = cls(**raw)
        except TypeError as exc:
            raise ValueError(f"{p}: {exc}") from None
        cfg.validate(str(p))
        return cfg

    def validate(self, where: str = "train-vfi config") -> None:
        """Check value ranges.

        Args:
            where: the file name for error messages.

        Raises:
            ValueError: naming the key.
        """
        self.size = tuple(int(v) for v in self.size)
        self.ratios = tuple(int(v) for v in self.ratios)
        self.attn_heads = tuple(int(v) for v in self.attn_heads)
        if len(self.size) != 2 or any(v <= 0 or v % 16 for v in self.size):
            raise ValueError(f"{where}: size must be [H, W], multiples of 16, got {self.size}")
        if not self.ratios or min(self.ratios) < 1:
            raise ValueError(f"{where}: ratios must be >= 1, got {self.ratios}")
        for key in ("steps", "lora_rank", "n_queries", "log_every", "checkpoint_every"):
            if int(getattr(self, key)) < 1:
                raise ValueError(f"{where}: {key} must be >= 1, got {getattr(self, key)}")
        if not (self.lr > 0 and self.attn_weight >= 0):
            raise ValueError(f"{where}: lr must be > 0 and attn_weight >= 0")
        if self.dtype not in ("auto", "float32", "bfloat16"):
            raise ValueError(f"{where}: dtype must be auto, float32 or bfloat16")


def is_bag(path: Path) -> bool:
    """Whether ``path`` looks like a bag (a rosbag2 folder or a bag file)."""
    return (path.is_dir() and (path / "metadata.yaml").is_file()) or (
        path.is_file() and path.suffix in (".mcap", ".db3", ".bag"))


def _sequences(cfg: TrainVfiConfig) -> list:
    from teto_ros.datasets.ergb import LAYOUTS, open_ergb

    if cfg.layout not in LAYOUTS:
        raise ValueError(f"train-vfi: unknown layout {cfg.layout!r}; choose {sorted(LAYOUTS)}")
    image_dir = LAYOUTS[cfg.layout].image_dir
    seqs = []
    for item in cfg.data if isinstance(cfg.data, list) else [cfg.data]:
        root = Path(item)
        if not root.exists():
            raise FileNotFoundError(f"train-vfi data not found: {root}")
        if is_bag(root):
            seqs.append(BagSequence(root, cfg.images_topic, cfg.events_topic))
            continue
        dirs = [root] if (root / image_dir).is_dir() else sorted(
            d for d in root.iterdir() if (d / image_dir).is_dir()) if root.is_dir() else []
        if not dirs:
            raise ValueError(f"{root}: neither a bag nor a {cfg.layout} sequence (no "
                             f"{image_dir}/ in it or in its sub-folders)")
        seqs += [open_ergb(d, cfg.layout) for d in dirs]
    need = min(cfg.ratios) + 2
    seqs = [s for s in seqs if len(s) >= need]
    if not seqs:
        raise ValueError(f"train-vfi data: no sequence has the {need} frames the smallest "
                         "ratio needs")
    return seqs


class BagSequence:
    """A bag's image and event topics as a sequence with the ERGB reader's interface.

    The whole recording is decoded into memory (frames and events), so this is meant for
    the short recordings of a fine-tuning set. Frame times are the image stamps mapped to the
    events' clock by the event topic's time sync (as ``teto interpolate`` does).

    Args:
        path: a bag (any form ``teto`` reads) or dataset source.
        images_topic: image topic (None: the only ``sensor_msgs/Image`` topic).
        events_topic: event topic (None: the only event topic).
    """

    def __init__(self, path: str | Path, images_topic: str | None = None,
                 events_topic: str | None = None):
        from teto_ros.commands.interpolate import pick_topics
        from teto_ros.contract.messages import image_to_array
        from teto_ros.contract.stamps import stamp_to_ns
        from teto_ros.datasets import open_source
        from teto_ros.events.codecs import StreamDecoder
        from teto_ros.vfi.video import to_rgb

        self.root = Path(path)
        decoder = StreamDecoder()
        events, frames, stamps = [], [], []
        with open_source(path) as reader:
            img_info, ev_info = pick_topics(reader, images_topic, events_topic)
            for name, _, _, msg in reader.messages([img_info.name, ev_info.name]):
                if name == ev_info.name:
                    events.append(decoder.decode_message(msg).events)
                else:
                    frames.append(to_rgb(image_to_array(msg), msg.encoding))
                    stamps.append(stamp_to_ns(msg.header.stamp))
        if len(frames) < 2 or not events:
            raise ValueError(f"{path}: needs at least two images and some events to train on")
        order = np.argsort(np.asarray(stamps), kind="stable")
        self._frames = [frames[i] for i in order]
        self.times_ns = np.asarray([decoder.timesync.to_sensor(stamps[i]) for i in order],
                                   np.int64)
        ev = np.concatenate(events)
        self._events = ev[np.argsort(ev["t"], kind="stable")]
        self.height, self.width = self._frames[0].shape[:2]
        if (decoder.width, decoder.height) != (self.width, self.height):
            raise ValueError(
                f"{path}: images are {self.width}x{self.height} but the events are "
                f"{decoder.width}x{decoder.height} (training needs them in one geometry)")

    def __len__(self) -> int:
        return len(self._frames)

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as (H, W, 3) uint8 RGB."""
        return self._frames[i]

    def image_time_ns(self, i: int) -> int:
        """Time of frame ``i`` in the events' clock (ns)."""
        return int(self.times_ns[i])

    def events_between(self, i: int) -> np.ndarray:
        """Events with ``t`` in ``[t_i, t_{i+1})``."""
        lo, hi = np.searchsorted(self._events["t"], self.times_ns[i:i + 2], side="left")
        return self._events[lo:hi]


@dataclass
class Clip:
    """One training clip: frames ``[I0, targets..., I1]`` with flows and masks."""

    frames: np.ndarray          # T,H,W,3 uint8
    tau: np.ndarray             # K normalised target times
    flow_0t: np.ndarray         # K,H,W,2
    flow_1t: np.ndarray
    flow_01: np.ndarray         # H,W,2
    flow_10: np.ndarray
    masks: np.ndarray           # K,H,W bool
    name: str
    ratio: int


def draw_clip(seqs: list, cfg: TrainVfiConfig, rng: np.random.Generator) -> Clip:
    """Draw a random clip and compute its event flows and motion masks.

    Args:
        seqs: opened sequences.
        cfg: the configuration.
        rng: random generator.

    Returns:
        The :class:`Clip`.
    """
    from teto_ros.vfi.base import Interval
    from teto_ros.vfi.flow import event_flows, motion_masks

    seq = seqs[int(rng.integers(len(seqs)))]
    ratios = [r for r in cfg.ratios if r + 2 <= len(seq)]
    r = int(ratios[int(rng.integers(len(ratios)))])
    i = int(rng.integers(len(seq) - r - 1))
    idx = list(range(i, i + r + 2))
    frames = np.stack([seq.image(j) for j in idx])
    times = [seq.image_time_ns(j) for j in idx]
    events = np.concatenate([seq.events_between(j) for j in idx[:-1]])
    before = seq.events_between(i - 1) if i > 0 else None
    after = seq.events_between(idx[-1]) if idx[-1] < len(seq) - 1 else None
    iv = Interval(frames[0], frames[-1], times[0], times[-1], events, seq.width, seq.height,
                  events_before=before, events_after=after)
    targets = times[1:-1]
    f0t, f1t, f01, f10 = event_flows(iv, targets, backend=cfg.flow_backend, return_full=True,
                                     **cfg.flow_options)
    masks = motion_masks(iv, targets)
    return Clip(frames, iv.tau(targets), f0t, f1t, f01, f10, masks, seq.root.name, r)


def clip_queries(clip_flows: dict[str, torch.Tensor], n: int, grid: tuple[int, int, int],
                 stride: int, gen: torch.Generator):
    """Forward and backward trajectory queries from the clip's flows (model resolution).

    Args:
        clip_flows: ``f0t`` (K, H, W, 2), ``f1t``, ``f01`` (H, W, 2), ``f10`` at model size.
        n: queries per direction.
        grid: token grid (T, h, w).
        stride: pixels per token.
        gen: generator for the query positions.

    Returns:
        :class:`~teto_ros.vfi.diffusion.attention.TrajectoryQueries`.
    """
    from teto_ros.vfi.diffusion.attention import queries_from_tracks

    f0t, f1t, f01, f10 = (clip_flows[k] for k in ("f0t", "f1t", "f01", "f10"))
    h, w = f01.shape[:2]
    zero = torch.zeros_like(f01)
    fwd = torch.cat([zero[None], f0t, f01[None]])   # T,H,W,2: frame 0's pixels at each frame
    bwd = torch.cat([f10[None], f1t, zero[None]])   # T,H,W,2: frame T-1's pixels
    tracks, dirs = [], []
    for d, fl in enumerate((fwd, bwd)):
        xs = torch.randint(0, w, (n,), generator=gen)
        ys = torch.randint(0, h, (n,), generator=gen)
        p = torch.stack([xs, ys], -1).float()
        tracks.append(p[:, None] + fl[:, ys, xs].transpose(0, 1).cpu().float())  # n,T,2
        dirs.append(torch.full((n,), d))
    tr = torch.cat(tracks)
    vis = (tr[..., 0] >= 0) & (tr[..., 0] <= w - 1) & (tr[..., 1] >= 0) & (tr[..., 1] <= h - 1)
    direction = torch.cat(dirs)
    qframe = torch.where(direction == 0, 0, grid[0] - 1)
    return queries_from_tracks(tr, vis, qframe, grid, stride, direction)


def _device_dtype(cfg: TrainVfiConfig) -> tuple[torch.device, torch.dtype]:
    dev = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available()
                       else ("cpu" if cfg.device == "auto" else cfg.device))
    if cfg.dtype == "auto":
        return dev, torch.bfloat16 if dev.type == "cuda" else torch.float32
    return dev, getattr(torch, cfg.dtype)


def save_checkpoint(path: Path, step: int, model, optimizer, cfg: TrainVfiConfig) -> None:
    """Write a LoRA checkpoint atomically (``torch.load(weights_only=True)``-loadable).

    Args:
        path: the file.
        step: steps done.
        model: the transformer with adapters.
        optimizer: its optimizer.
        cfg: the configuration (stored as plain types).
    """
    from teto_ros.vfi.diffusion.lora import lora_state_dict

    payload = {"format": CKPT_FORMAT, "version": CKPT_VERSION, "step": int(step),
               "lora": lora_state_dict(model), "optimizer": optimizer.state_dict(),
               "config": json.loads(json.dumps(asdict(cfg)))}
    with atomic_file(path, "wb") as f:
        torch.save(payload, f)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a LoRA checkpoint (weights only) and check its format.

    Args:
        path: the file.

    Returns:
        The payload dict.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a TETO-VFI LoRA checkpoint, or another version.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"TETO-VFI LoRA checkpoint not found: {p}")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise ValueError(f"{p}: not a readable checkpoint ({exc})") from None
    if not isinstance(ck, dict) or ck.get("format") != CKPT_FORMAT:
        raise ValueError(f"{p}: not a {CKPT_FORMAT} checkpoint")
    if ck.get("version") != CKPT_VERSION:
        raise ValueError(f"{p}: {CKPT_FORMAT} version {ck.get('version')}, this code reads "
                         f"{CKPT_VERSION}")
    return ck


def train_vfi(cfg: TrainVfiConfig, progress=print) -> dict[str, Any]:
    """Run the LoRA fine-tuning.

    Args:
        cfg: the configuration.
        progress: called with one line per logged step.

    Returns:
        Summary: steps done, last losses, output paths.
    """
    from teto_ros.vfi.diffusion import require

    require()
    from teto_ros.vfi.diffusion.attention import install_trajectory_processor
    from teto_ros.vfi.diffusion.lora import attach_lora, load_lora_state_dict
    from teto_ros.vfi.diffusion.pipeline import (
        frames_to_tensor,
        load_vfi_model,
        predict_velocity,
        prepare_clip,
        resize_flows,
        resize_masks,
    )

    out = Path(cfg.out)
    seqs = _sequences(cfg)
    dev, dtype = _device_dtype(cfg)
    vm = load_vfi_model(cfg.model_dir, dev, dtype, cfg.prompt, cfg.transformer_config)
    model = vm.transformer
    attach_lora(model, cfg.lora_rank)
    for p in model.parameters():  # adapters train in float32 even when the base is bf16
        if p.requires_grad:
            p.data = p.data.float()
    if cfg.gradient_checkpointing:
        model.enable_gradient_checkpointing()
    model.train()
    proc = install_trajectory_processor(model, cfg.attn_layer, cfg.attn_heads)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr)
    out.mkdir(parents=True, exist_ok=True)
    step = 0
    last = out / "last.pt"
    if last.is_file():
        ck = load_checkpoint(last)
        load_lora_state_dict(model, ck["lora"], str(last))
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
        progress(f"resumed from {last} at step {step}")
    with atomic_file(out / "config.yaml", "w") as f:
        yaml.safe_dump(json.loads(json.dumps(asdict(cfg))), f, sort_keys=False)
    rng = np.random.default_rng([cfg.seed, step])
    gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
    size = cfg.size
    rec: dict[str, Any] = {}
    while step < cfg.steps:
        t_start = time.perf_counter()
        clip = draw_clip(seqs, cfg, rng)
        x = frames_to_tensor(clip.frames, size, dev)  # T,3,H,W
        fl = {"f0t": resize_flows(clip.flow_0t, size, dev),
              "f1t": resize_flows(clip.flow_1t, size, dev),
              "f01": resize_flows(clip.flow_01[None], size, dev)[0],
              "f10": resize_flows(clip.flow_10[None], size, dev)[0]}
        tau = torch.as_tensor(clip.tau, dtype=torch.float32, device=dev)
        inputs = prepare_clip(vm, x[0], x[-1], tau, fl["f0t"], fl["f1t"],
                              resize_masks(clip.masks, size, dev))
        z = vm.codec.encode(x[None])  # 1,C,T,h,w clean latents
        n_t, h, w = z.shape[2], z.shape[3], z.shape[4]
        patch = int(model.config.patch_size[1])
        grid = (n_t, h // patch, w // patch)
        if cfg.attn_weight > 0:
            proc.set_queries(clip_queries(fl, cfg.n_queries, grid, vm.stride, gen))
        sigma = torch.rand(1, generator=gen).to(dev)
        noise = torch.randn(z.shape, generator=gen).to(dev)
        xs = (1 - sigma) * z + sigma * noise
        v = predict_velocity(vm, xs, inputs.cond, sigma, inputs.image_embeds)
        loss_fm = torch.mean((v - (noise - z)) ** 2)
        loss_attn = proc.loss if (cfg.attn_weight > 0 and proc.loss is not None) else None
        loss = loss_fm + (cfg.attn_weight * loss_attn if loss_attn is not None else 0.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP)
        opt.step()
        proc.set_queries(None)
        step += 1
        rec = {"step": step, "loss": loss.item(), "loss_fm": loss_fm.item(),
               "loss_attn": None if loss_attn is None else loss_attn.item(),
               "grad_norm": float(gnorm), "sigma": float(sigma), "ratio": clip.ratio,
               "sequence": clip.name, "lr": cfg.lr,
               "time_s": round(time.perf_counter() - t_start, 4)}
        if not all(math.isfinite(rec[k]) for k in ("loss", "loss_fm")):
            raise ValueError(f"train-vfi: non-finite loss at step {step} ({rec})")
        if step % cfg.log_every == 0 or step == cfg.steps:
            with open(out / "log.jsonl", "a") as f:
                f.write(json.dumps(rec) + "\n")
            progress(json.dumps(rec))
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            (out / "checkpoints").mkdir(exist_ok=True)
            save_checkpoint(out / "checkpoints" / f"step_{step:06d}.pt", step, model, opt, cfg)
            save_checkpoint(last, step, model, opt, cfg)
    return {"steps": step, "last": rec, "out": str(out), "checkpoint": str(last)}
