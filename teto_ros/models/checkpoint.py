"""Checkpoints: the TETO format and the official AllTracker format.

TETO checkpoint (a weights-only torch file; safetensors is not available here)::

    {"format": "teto_ros", "version": 1,
     "config": {"B": 10, "N": 300000, "input_size": [384, 512], "variant": "concentnet",
                "seqlen": 16, "iters": 4, "base_channels": 16, "extra": {...}},
     "model": state_dict}

Loading always uses ``torch.load(..., weights_only=True)``, validates the header, builds
the model from the config and compares every key and shape before a strict
``load_state_dict``; any mismatch raises :class:`CheckpointError` naming the file and the
offending keys. Files are written atomically (temp file + ``os.replace``).

Official AllTracker checkpoint: ``{"model": state_dict}`` (``alltracker.pth``), loaded
strictly into :class:`teto_ros.models.alltracker.AllTracker` without conversion.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from teto_ros.io.atomic import atomic_file
from teto_ros.io.weights import WeightsFileError, load_weights_only
from teto_ros.models.alltracker import AllTracker
from teto_ros.models.teto import TETO, ModelConfigError, TETOConfig

__all__ = [
    "CheckpointError",
    "FORMAT",
    "VERSION",
    "check_state_dict",
    "save_teto_checkpoint",
    "load_teto_checkpoint",
    "read_checkpoint_config",
    "save_alltracker_checkpoint",
    "load_alltracker_checkpoint",
    "load_alltracker_state_dict",
    "alltracker_layout",
]

FORMAT = "teto_ros"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing, malformed, or does not match the model."""


def _fmt_list(items, n=5) -> str:
    items = list(items)
    s = ", ".join(items[:n])
    return s + (f", ... ({len(items)} in all)" if len(items) > n else "")


def check_state_dict(model: torch.nn.Module, sd: dict, where: str = "state dict") -> None:
    """Check that ``sd`` has exactly the model's keys, with the same shapes.

    Args:
        model: the model the state dict is for.
        sd: the state dict.
        where: what to name in the error (usually the file).

    Raises:
        CheckpointError: not a mapping, or missing / unexpected keys or shape mismatches
            (the first few of each are named).
    """
    if not isinstance(sd, dict):
        raise CheckpointError(f"{where}: expected a state dict (mapping), got {type(sd).__name__}")
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [
        f"{k} {tuple(sd[k].shape)} != model {tuple(own[k].shape)}"
        for k in own
        if k in sd and (not torch.is_tensor(sd[k]) or tuple(sd[k].shape) != tuple(own[k].shape))
    ]
    problems = []
    if missing:
        problems.append(f"missing keys: {_fmt_list(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_fmt_list(unexpected)}")
    if shapes:
        problems.append(f"shape mismatch: {_fmt_list(shapes, 3)}")
    if problems:
        raise CheckpointError(f"{where} does not match the model: " + "; ".join(problems))


def _atomic_save(obj, path: str | os.PathLike) -> Path:
    path = Path(path)
    with atomic_file(path) as f:
        torch.save(obj, f)
    return path


def _load(path: str | os.PathLike, map_location="cpu", mmap: bool = False):
    try:
        return load_weights_only(path, map_location, mmap=mmap)
    except FileNotFoundError:
        raise FileNotFoundError(f"checkpoint not found: {path}") from None
    except WeightsFileError as exc:
        raise CheckpointError(str(exc)) from None


def _strip_prefix(sd: dict, prefix: str = "module.") -> dict:
    if sd and all(isinstance(k, str) and k.startswith(prefix) for k in sd):
        return {k[len(prefix):]: v for k, v in sd.items()}
    return sd


def save_teto_checkpoint(path, model: TETO, extra: dict | None = None) -> Path:
    """Write ``model`` (with its config) as a TETO checkpoint (atomically).

    Args:
        path: the file to write.
        model: the TETO model.
        extra: values merged into the header's ``config.extra``.

    Returns:
        The path written.
    """
    cfg = model.config.to_dict()
    if extra:
        cfg["extra"] = {**cfg.get("extra", {}), **extra}
    sd = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    return _atomic_save({"format": FORMAT, "version": VERSION, "config": cfg, "model": sd}, path)


def _header(obj, path) -> dict:
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        hint = (" (an official AllTracker file? use load_alltracker_checkpoint)"
                if isinstance(obj, dict) and "model" in obj else "")
        raise CheckpointError(f"{path}: not a teto_ros checkpoint (format {got!r}){hint}")
    ver = obj.get("version")
    if not isinstance(ver, int) or ver > VERSION or ver < 1:
        raise CheckpointError(f"{path}: unsupported checkpoint version {ver!r} (this code reads "
                              f"1..{VERSION})")
    cfg = obj.get("config")
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{path}: checkpoint has no config header")
    if "model" not in obj:
        raise CheckpointError(f"{path}: checkpoint has no 'model' state dict")
    return cfg


def read_checkpoint_config(path) -> TETOConfig:
    """The config header of a TETO checkpoint (weights-only load, tensors mapped, not read).

    Args:
        path: a TETO checkpoint file.

    Returns:
        Its :class:`TETOConfig`.

    Raises:
        CheckpointError: not a TETO checkpoint, or a bad header.
    """
    obj = _load(path, mmap=True)
    try:
        return TETOConfig.from_dict(_header(obj, path))
    except ModelConfigError as exc:
        raise CheckpointError(f"{path}: bad config header: {exc}") from exc


def load_teto_checkpoint(path, map_location="cpu", expect: dict | None = None) -> TETO:
    """Build a TETO model from a checkpoint and load its weights strictly.

    Args:
        path: a TETO checkpoint file (loaded with ``weights_only=True``).
        map_location: torch device for the tensors.
        expect: config values the caller needs (e.g. ``{"B": 10, "variant": "concentnet"}``);
            a checkpoint whose header disagrees is refused.

    Returns:
        The :class:`TETO` model with the file's weights.

    Raises:
        CheckpointError: not a TETO checkpoint, a bad header, an unmet ``expect`` or a state
            dict that does not match the model (names the keys).
    """
    obj = _load(path, map_location)
    cfg_d = _header(obj, path)
    try:
        cfg = TETOConfig.from_dict(cfg_d)
    except (ModelConfigError, TypeError) as exc:
        raise CheckpointError(f"{path}: bad config header: {exc}") from exc
    for k, v in (expect or {}).items():
        have = getattr(cfg, k, cfg.extra.get(k))
        if k == "input_size":
            have, v = tuple(have), tuple(v)
        if have != v:
            raise CheckpointError(f"{path}: checkpoint config {k}={have!r} but {v!r} is required")
    with torch.device("meta"):  # no wasted random init: every tensor comes from the file
        model = TETO(cfg)
    sd = _strip_prefix(obj["model"])
    check_state_dict(model, sd, where=f"{path}")
    model.load_state_dict(sd, strict=True, assign=True)
    return model


def save_alltracker_checkpoint(path, model: AllTracker) -> Path:
    """Write ``{"model": state_dict}`` (the official AllTracker layout), atomically.

    Args:
        path: the file to write.
        model: the AllTracker model.

    Returns:
        The path written.
    """
    sd = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    return _atomic_save({"model": sd}, path)


def load_alltracker_state_dict(path, map_location="cpu") -> dict:
    """The state dict of an official AllTracker checkpoint.

    Args:
        path: ``{"model": state_dict}`` or a bare state dict.
        map_location: torch device for the tensors.

    Returns:
        The state dict (``module.`` prefixes stripped).

    Raises:
        CheckpointError: the file holds no AllTracker state dict.
    """
    obj = _load(path, map_location)
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        sd = obj["model"]
    elif isinstance(obj, dict) and obj and all(torch.is_tensor(v) for v in obj.values()):
        sd = obj
    else:
        raise CheckpointError(f"{path}: no AllTracker state dict (expected {{'model': "
                              "state_dict})")
    return _strip_prefix(sd)


def alltracker_layout(sd: dict) -> dict:
    """The :class:`AllTracker` layout of an official state dict.

    The default ``Net(16)`` (``cnn.*`` + ``dot_conv``) or the tiny
    ``Net(16, use_basicencoder=True, no_split=True)`` (``fnet.*``), with the window length and
    widths read from the tensors.

    Args:
        sd: an AllTracker state dict (``module.`` prefixes stripped).

    Returns:
        :class:`AllTracker` keyword arguments found in it (``seqlen``, ``dim``, ``encoder``,
        ``no_split``, ``in_channels``, ``hdim``, ``num_blocks``; absent ones are left out).
    """
    lay: dict = {}
    if "time_emb" in sd and torch.is_tensor(sd["time_emb"]) and sd["time_emb"].ndim == 3:
        lay["seqlen"] = int(sd["time_emb"].shape[1])
        lay["dim"] = int(sd["time_emb"].shape[2])
    if "fnet.conv1.weight" in sd:
        lay["encoder"] = "basic"
        conv3 = sd.get("fnet.conv3.weight")
        lay["no_split"] = bool(torch.is_tensor(conv3) and conv3.shape[0] == lay.get("dim"))
        lay["in_channels"] = int(sd["fnet.conv1.weight"].shape[1])
    elif "cnn.features.0.0.weight" in sd:
        lay["in_channels"] = int(sd["cnn.features.0.0.weight"].shape[1])
        dot = sd.get("dot_conv.weight")
        lay["no_split"] = bool(torch.is_tensor(dot) and dot.shape[0] == lay.get("dim"))
    comp = sd.get("update_block.compressor.weight")
    if torch.is_tensor(comp):
        lay["hdim"] = int(comp.shape[0])
    blocks = {k.split(".")[2] for k in sd if k.startswith("update_block.refine.")}
    if blocks:
        lay["num_blocks"] = len(blocks) // 2
    return lay


def load_alltracker_checkpoint(path, map_location="cpu", seqlen: int = 16) -> AllTracker:
    """An :class:`AllTracker` with the official weights from ``path`` (strict).

    Both published layouts load: ``alltracker.pth`` (default) and ``alltracker_tiny.pth``
    (``encoder="basic", no_split=True``); the layout is read from the key names.

    Args:
        path: the checkpoint file (``{"model": state_dict}`` or a bare state dict).
        map_location: torch map location.
        seqlen: window length when the file has no ``time_emb``.

    Returns:
        The model, weights loaded strictly (every key and shape checked).

    Raises:
        CheckpointError: no state dict, or one that does not match the model.
    """
    sd = load_alltracker_state_dict(path, map_location)
    lay = {"seqlen": seqlen, **alltracker_layout(sd)}
    with torch.device("meta"):
        model = AllTracker(**lay)
    check_state_dict(model, sd, where=f"{path}")
    model.load_state_dict(sd, strict=True, assign=True)
    return model
