"""Training configuration (`teto train CONFIG.yaml`): sections, defaults, validation.

A YAML file with the sections below; unknown sections or keys are refused with their
name (a typo must not silently fall back to a default). Relative paths are relative to
the working directory (run from the repository root).

```yaml
model:    # TETOConfig fields (teto_ros.models.teto): B, N, input_size, variant, seqlen, iters,
          # base_channels, encoder, no_split, dim, hdim, num_blocks, corr_levels, corr_radius
init:     {alltracker: null, checkpoint: null}   # official AllTracker file / TETO checkpoint
data:     {kind: corpus, ...}   # corpus: teto_ros.train.data.CorpusDataset keyword arguments,
                                # plus sources: [BAG | dataset:LAYOUT:FOLDER, ...] imported
                                # into root first (teto_ros.train.corpus.import_sources);
                                # synthetic: SyntheticDataset(length, T, crop_hw, bins, max_speed)
val:      {kind: corpus, every: 100, samples: 4, ...}   # held-aside scenes with ground truth
teacher:  {name: frames, ...}   # teto_ros.train.teachers.make_teacher(cfg); "synthetic" built in
loss:     {gamma, occ_weight, alpha, lambda_flow, w_vis, w_conf, conf_dist_px,
           queries, object_fraction, object_from_step}
optim:    {lr, weight_decay, betas, eps, warmup_steps, schedule, min_lr_ratio, grad_clip}
train:    {steps, batch_size, seed, out_dir, checkpoint_every, log_every, keep_checkpoints,
           precision, threads, tensorboard, progress, detach_context}
```
"""

from __future__ import annotations

import copy
from pathlib import Path

from teto_ros.io.yamlfile import read_yaml

__all__ = ["ConfigError", "DEFAULTS", "load_train_config", "merge_config"]


class ConfigError(ValueError):
    """A training configuration value is missing, unknown or invalid."""


DEFAULTS: dict = {
    "model": {},
    "init": {"alltracker": None, "checkpoint": None},
    "data": {"kind": "corpus"},
    "val": {"kind": None, "every": 100, "samples": 4, "grid_step": 8},
    "teacher": {"name": "frames"},
    "loss": {
        "gamma": 0.8,
        "occ_weight": 0.2,
        "alpha": 1.0,
        "lambda_flow": 0.01,
        "w_vis": 1.0,
        "w_conf": 1.0,
        "conf_dist_px": 12.0,
        "queries": 256,
        "object_fraction": 0.9,
        "object_from_step": 6000,
    },
    "optim": {
        "lr": 1e-5,
        "weight_decay": 1e-4,
        "betas": [0.9, 0.999],
        "eps": 1e-8,
        "warmup_steps": 0,
        "schedule": "constant",
        "min_lr_ratio": 0.0,
        "grad_clip": 1.0,
    },
    "train": {
        "steps": 20000,
        "batch_size": 1,
        "seed": 0,
        "out_dir": "runs/train",
        "checkpoint_every": 500,
        "log_every": 10,
        "keep_checkpoints": 3,
        "precision": "auto",
        "threads": 0,
        "tensorboard": True,
        "progress": True,
        "detach_context": False,
    },
}
# sections whose keys are passed through to another constructor (checked there)
_OPEN_SECTIONS = ("model", "data", "val", "teacher")
SCHEDULES = ("constant", "cosine", "linear")
PRECISIONS = ("auto", "fp32", "bf16")


def merge_config(base: dict, override: dict, where: str = "config") -> dict:
    """``base`` updated by ``override`` section by section; unknown keys are errors.

    Args:
        base: a full configuration (e.g. :data:`DEFAULTS`).
        override: the user's sections.
        where: name used in error messages (the file).

    Returns:
        A new merged dict.
    """
    out = copy.deepcopy(base)
    if not isinstance(override, dict):
        raise ConfigError(
            f"{where}: expected a mapping of sections, got {type(override).__name__}"
        )
    for sec, vals in override.items():
        if sec not in out:
            raise ConfigError(f"{where}: unknown section {sec!r} (known: {', '.join(out)})")
        if vals is None:
            continue
        if not isinstance(vals, dict):
            raise ConfigError(
                f"{where}: section {sec!r} must be a mapping, got {type(vals).__name__}"
            )
        for k, v in vals.items():
            if sec not in _OPEN_SECTIONS and k not in out[sec]:
                raise ConfigError(f"{where}: unknown key {sec}.{k} (known: {', '.join(out[sec])})")
            out[sec][k] = copy.deepcopy(v)
    return out


def _num(cfg: dict, sec: str, key: str, where: str, lo=None, integer=False, hi=None):
    v = cfg[sec][key]
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok:
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"{where}: {sec}.{key} must be {kind}, got {v!r}")
    if lo is not None and v < lo:
        raise ConfigError(f"{where}: {sec}.{key} must be >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise ConfigError(f"{where}: {sec}.{key} must be <= {hi}, got {v!r}")
    return v


def validate_config(cfg: dict, where: str = "config") -> dict:
    """Check types and ranges of the fixed sections; returns ``cfg``."""
    for key in ("steps", "batch_size", "checkpoint_every", "log_every", "keep_checkpoints"):
        _num(cfg, "train", key, where, lo=1, integer=True)
    _num(cfg, "train", "seed", where, lo=0, integer=True)
    _num(cfg, "train", "threads", where, lo=0, integer=True)
    if not isinstance(cfg["train"]["detach_context"], bool):
        raise ConfigError(
            f"{where}: train.detach_context must be true or false, "
            f"got {cfg['train']['detach_context']!r}"
        )
    if cfg["train"]["precision"] not in PRECISIONS:
        raise ConfigError(
            f"{where}: train.precision must be one of {PRECISIONS}, "
            f"got {cfg['train']['precision']!r}"
        )
    _num(cfg, "optim", "lr", where, lo=0.0)
    _num(cfg, "optim", "weight_decay", where, lo=0.0)
    _num(cfg, "optim", "eps", where, lo=0.0)
    _num(cfg, "optim", "warmup_steps", where, lo=0, integer=True)
    _num(cfg, "optim", "min_lr_ratio", where, lo=0.0, hi=1.0)
    _num(cfg, "optim", "grad_clip", where, lo=0.0)
    betas = cfg["optim"]["betas"]
    if not (
        isinstance(betas, (list, tuple))
        and len(betas) == 2
        and all(isinstance(b, (int, float)) for b in betas)
    ):
        raise ConfigError(f"{where}: optim.betas must be a list of two numbers, got {betas!r}")
    if cfg["optim"]["schedule"] not in SCHEDULES:
        raise ConfigError(
            f"{where}: optim.schedule must be one of {SCHEDULES}, got {cfg['optim']['schedule']!r}"
        )
    for key in ("gamma", "object_fraction"):
        _num(cfg, "loss", key, where, lo=0.0, hi=1.0)
    for key in ("occ_weight", "alpha", "lambda_flow", "w_vis", "w_conf", "conf_dist_px"):
        _num(cfg, "loss", key, where, lo=0.0)
    _num(cfg, "loss", "queries", where, lo=1, integer=True)
    _num(cfg, "loss", "object_from_step", where, lo=0, integer=True)
    _num(cfg, "val", "every", where, lo=1, integer=True)
    _num(cfg, "val", "samples", where, lo=1, integer=True)
    _num(cfg, "val", "grid_step", where, lo=1, integer=True)
    if not isinstance(cfg["data"].get("kind"), str):
        raise ConfigError(
            f"{where}: data.kind must be 'corpus', 'synthetic' or 'scenes', got "
            f"{cfg['data'].get('kind')!r}"
        )
    if not isinstance(cfg["teacher"].get("name"), str):
        raise ConfigError(
            f"{where}: teacher.name must be a string, got {cfg['teacher'].get('name')!r}"
        )
    return cfg


def load_train_config(path, overrides: dict | None = None) -> dict:
    """Read, merge with :data:`DEFAULTS`, resolve relative paths and validate a config file.

    Args:
        path: the YAML file.
        overrides: optional sections applied on top (tests, ``--set``).

    Returns:
        The full configuration; ``cfg["_path"]`` is the file.
    """
    path = Path(path)
    user = read_yaml(path, "training config", ConfigError)
    cfg = merge_config(DEFAULTS, user, where=str(path))
    if overrides:
        cfg = merge_config(cfg, overrides, where=f"{path} (overrides)")
    validate_config(cfg, where=str(path))
    cfg["_path"] = str(path)
    return cfg
