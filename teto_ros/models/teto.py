"""TETO: ConcentrationNet -> AllTracker, end to end (event stacks in, dense tracks out).

``TETO(B=10, variant="concentnet")``: each (B, H, W) event stack is replicate-padded to
multiples of 64, turned into a 3-channel image by the ConcentrationNet and fed to the
AllTracker encoder (whose pretrained RGB weights, first conv included, stay usable).
The ConcentrationNet output is used directly as the encoder input (it is trained to
produce what the encoder expects; no ImageNet normalisation is applied to it).

``variant="no_concentnet"`` (the paper's ablation "w/o ConcentNet"): no ConcentrationNet;
the B bins go straight into the encoder whose stem conv is B -> 96 and zero-initialised
(bias and everything else keep the pretrained values when loaded with
:meth:`TETO.init_from_alltracker`).

State-dict keys: ``concentration.*`` and ``tracker.*`` (the AllTracker layout).

Tracker layout fields of the config (defaults = the published ``Net(16)``): ``encoder``
(``"convnext"`` or ``"basic"``), ``no_split``, ``dim``, ``hdim``, ``num_blocks``,
``corr_levels``, ``corr_radius``, ``match_radius`` (0: the published start from zero
motion; R: start from local matching, :meth:`AllTracker.match_flow`);
``encoder="basic", no_split=True`` is the AllTracker-tiny layout (``alltracker_tiny.pth``),
and narrower widths / fewer blocks / fewer iterations give the CPU-trainable students
(``config/train/tiny_cpu.yaml``). A checkpoint header carries all of them,
so the backend builds whatever variant was trained.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn

from teto_ros.models.alltracker import ENCODERS, AllTracker
from teto_ros.models.alltracker_blocks import Padder
from teto_ros.models.concentration import ConcentrationNet

__all__ = ["TETOConfig", "TETO", "VARIANTS", "ModelConfigError"]

VARIANTS = ("concentnet", "no_concentnet")


class ModelConfigError(ValueError):
    """A model configuration value is invalid."""


@dataclass
class TETOConfig:
    """The TETO model configuration, stored in every checkpoint header (module docstring:
    the tracker layout fields). Unknown header keys are kept in ``extra``.
    """
    B: int = 10  # temporal bins of the event stack
    N: int = 300_000  # events per stack (informational: how the stacks were made)
    input_size: tuple[int, int] = (384, 512)  # (H, W) the model was trained / is run at
    variant: str = "concentnet"
    seqlen: int = 16  # window length S (stride S/2)
    iters: int = 4  # refinement iterations K
    base_channels: int = 16
    encoder: str = "convnext"  # AllTracker encoder: "convnext" (default) or "basic" (tiny)
    no_split: bool = False  # tiny layout: encoder features are both flow and context features
    dim: int = 128  # feature / context width
    hdim: int = 128  # update-block hidden width
    num_blocks: int = 3  # (temporal, spatial) refinement block pairs
    corr_levels: int = 5
    corr_radius: int = 4
    stride: int = 8  # feature stride (4: finer correlation, basic encoder only)
    match_radius: int = 0  # > 0: zero-motion starts come from local matching (no weights)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.B = int(self.B)
        self.N = int(self.N)
        self.input_size = (int(self.input_size[0]), int(self.input_size[1]))
        self.seqlen = int(self.seqlen)
        self.iters = int(self.iters)
        self.base_channels = int(self.base_channels)
        for name in ("dim", "hdim", "num_blocks", "corr_levels", "corr_radius", "stride",
                     "match_radius"):
            setattr(self, name, int(getattr(self, name)))
        self.no_split = bool(self.no_split)
        if self.encoder not in ENCODERS:
            raise ModelConfigError(
                f"TETOConfig.encoder must be one of {ENCODERS}, got {self.encoder!r}"
            )
        if self.dim < 8 or self.dim % 8 or self.hdim < 8 or self.hdim % 8:
            raise ModelConfigError(
                "TETOConfig.dim / hdim must be multiples of 8 (>= 8), "
                f"got {self.dim} / {self.hdim}"
            )
        if self.num_blocks < 1 or self.corr_levels < 1 or self.corr_radius < 1:
            raise ModelConfigError(
                "TETOConfig.num_blocks, corr_levels and corr_radius must be >= 1, got "
                f"{self.num_blocks}, {self.corr_levels}, {self.corr_radius}"
            )
        if self.stride not in (8, 4) or (self.stride == 4 and self.encoder != "basic"):
            raise ModelConfigError(
                "TETOConfig.stride must be 8, or 4 with encoder 'basic', got "
                f"{self.stride} with {self.encoder!r}"
            )
        if self.match_radius < 0:
            raise ModelConfigError(
                f"TETOConfig.match_radius must be >= 0, got {self.match_radius}"
            )
        if self.base_channels < 1:
            raise ModelConfigError(
                f"TETOConfig.base_channels must be >= 1, got {self.base_channels}"
            )
        if self.variant not in VARIANTS:
            raise ModelConfigError(f"TETOConfig.variant must be one of {VARIANTS}, got "
                                   f"{self.variant!r}")
        if self.B < 1:
            raise ModelConfigError(f"TETOConfig.B must be >= 1, got {self.B}")
        if self.seqlen < 2 or self.seqlen % 2:
            raise ModelConfigError("TETOConfig.seqlen must be an even number >= 2, got "
                                   f"{self.seqlen}")
        if self.iters < 1:
            raise ModelConfigError(f"TETOConfig.iters must be >= 1, got {self.iters}")

    def tracker_kwargs(self) -> dict:
        """The :class:`AllTracker` layout arguments (without ``in_channels``)."""
        return {
            "seqlen": self.seqlen, "corr_levels": self.corr_levels,
            "corr_radius": self.corr_radius, "num_blocks": self.num_blocks, "dim": self.dim,
            "hdim": self.hdim, "encoder": self.encoder, "no_split": self.no_split,
            "stride": self.stride, "match_radius": self.match_radius,
        }

    def to_dict(self) -> dict:
        d = asdict(self)
        d["input_size"] = list(self.input_size)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TETOConfig":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        unknown = {k: v for k, v in d.items() if k not in cls.__dataclass_fields__}
        cfg = cls(**known)
        cfg.extra = {**cfg.extra, **unknown}
        return cfg


class TETO(nn.Module):
    """ConcentrationNet -> AllTracker (module docstring).

    Args:
        config: the configuration (None: ``TETOConfig(**kw)``).
        **kw: :class:`TETOConfig` fields, when no ``config`` is given.
    """
    def __init__(self, config: TETOConfig | None = None, **kw) -> None:
        super().__init__()
        self.config = config if config is not None else TETOConfig(**kw)
        c = self.config
        if c.variant == "concentnet":
            self.concentration = ConcentrationNet(c.B, base=c.base_channels, out_channels=3)
            self.tracker = AllTracker(in_channels=3, **c.tracker_kwargs())
        else:
            self.concentration = None
            self.tracker = AllTracker(in_channels=c.B, **c.tracker_kwargs())
            nn.init.zeros_(self.tracker.stem.weight)

    @property
    def core(self) -> AllTracker:
        return self.tracker

    @property
    def seqlen(self) -> int:
        return self.tracker.seqlen

    def embed(self, stacks: torch.Tensor, padder: Padder) -> torch.Tensor:
        """Event stacks (N, B, H, W) -> encoder features (N, 256, Hp/8, Wp/8)."""
        if stacks.ndim != 4 or stacks.shape[1] != self.config.B:
            raise ModelConfigError(f"TETO.embed: expected (N, {self.config.B}, H, W) stacks, got "
                                   f"{tuple(stacks.shape)}")
        x = padder.pad(stacks)
        if self.concentration is not None:
            x = self.concentration(x)
        return self.tracker.encode(x)

    def forward(self, stacks: torch.Tensor, iters: int | None = None, keep_all: bool = False,
                mode: str = "sliding"):
        """Stacks (Bt, T, B, H, W) -> (flows (Bt, T, 2, H, W)
        from frame 0, visconfs (Bt, T, 2, H, W)).

        ``mode``: ``"sliding"`` (the reference ``forward_sliding``, what the node streams) or
        ``"clip"`` (the reference ``Net.forward`` over the whole clip, as its evaluation runs).
        """
        if stacks.ndim != 5:
            raise ModelConfigError("TETO.forward: expected (batch, T, B, H, W) stacks, got "
                                   f"{tuple(stacks.shape)}")
        bt, T, b, H, W = stacks.shape
        padder = Padder(H, W)
        fmaps = self.embed(stacks.reshape(bt * T, b, H, W), padder)
        fmaps = fmaps.reshape(bt, T, *fmaps.shape[1:])
        return self.tracker.track_fmaps(fmaps, padder, iters or self.config.iters,
                                        keep_all=keep_all,
                                        mode=mode)

    def init_from_alltracker(self, state_dict: dict) -> list[str]:
        """Load official AllTracker weights into ``tracker`` (strict on every other key).

        For the ``no_concentnet`` variant the stem weight (96, 3, 4, 4) cannot be used and
        stays zero (its bias is loaded). Returns the keys that were not loaded.
        """
        sd = dict(state_dict)
        skipped = []
        key = "fnet.conv1.weight" if self.config.encoder == "basic" else "cnn.features.0.0.weight"
        if self.concentration is None and key in sd:
            sd.pop(key)
            skipped.append(key)
            own = self.tracker.state_dict()[key]
            sd[key] = torch.zeros_like(own)
        from teto_ros.models.checkpoint import check_state_dict

        check_state_dict(self.tracker, sd, where="AllTracker weights for TETO.tracker")
        self.tracker.load_state_dict(sd, strict=True)
        return skipped
