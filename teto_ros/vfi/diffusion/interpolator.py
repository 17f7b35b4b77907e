"""The ``diffusion`` interpolation backend (TETO-VFI) behind the Interpolator interface.

``make_interpolator("diffusion", model_dir=..., lora=...)``: every target time of an interval
is generated in one pass of the DiT over the clip ``[I0, targets..., I1]``, starting from the
boundary latents warped by the event flows (:func:`.latents.warped_prior`) noised to
``strength``, with the event motion masks in the InP condition channels.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from teto_ros.vfi.base import Interpolator, Interval, VfiError, check_targets


class DiffusionInterpolator(Interpolator):
    """TETO-VFI on local weights.

    Args:
        model_dir: local model folder (layout: :mod:`teto_ros.vfi.diffusion.pipeline`);
            required: there are no built-in weights and nothing is downloaded.
        lora: optional ``teto train-vfi`` checkpoint (``last.pt``) with the LoRA adapters.
        steps: denoising steps.
        strength: starting noise level in (0, 1] over the warped prior.
        size: (H, W) generation size, multiples of 16 (default: the training 480 x 832).
        device: ``auto``, ``cpu`` or ``cuda[:N]``.
        dtype: ``auto`` (bfloat16 on CUDA), ``float32`` or ``bfloat16``.
        flow_backend: motion backend of the event flows.
        flow_options: its options.
        prompt: the text prompt.
        seed: noise seed (the same interval gives the same frames).
        transformer_config: ``WanTransformer3DModel`` arguments (default: 1.3B InP).
    """

    name = "diffusion"

    def __init__(self, model_dir: str | None = None, lora: str | None = None, steps: int = 25,
                 strength: float = 0.8, size: Sequence[int] | None = None,
                 device: str = "auto", dtype: str = "auto", flow_backend: str = "classical",
                 flow_options: dict | None = None, prompt: str = "", seed: int = 0,
                 transformer_config: dict | None = None):
        from teto_ros.vfi.diffusion import require

        if not model_dir:
            raise VfiError(
                "the diffusion backend needs model_dir: a local TETO-VFI model folder "
                "(Wan2.1-Fun-V1.1-1.3B-InP; see docs/vfi_diffusion.md); it has no built-in "
                "weights and downloads nothing"
            )
        try:
            require()
        except ImportError as exc:
            raise VfiError(str(exc)) from None
        if not (0 < float(strength) <= 1) or int(steps) < 1:
            raise VfiError(f"diffusion: need steps >= 1 and 0 < strength <= 1, got {steps}, "
                           f"{strength}")
        self.size = tuple(int(v) for v in (size or (480, 832)))
        if len(self.size) != 2 or any(v <= 0 or v % 16 for v in self.size):
            raise VfiError(f"diffusion: size must be [H, W], multiples of 16, got {size}")
        from teto_ros.vfi.diffusion.convert import cast_keeping_fp32
        from teto_ros.vfi.diffusion.lora import attach_lora, load_lora_state_dict
        from teto_ros.vfi.diffusion.pipeline import load_vfi_model
        from teto_ros.vfi.diffusion.train import load_checkpoint

        dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available()
                           else ("cpu" if device == "auto" else device))
        dt = (torch.bfloat16 if dev.type == "cuda" else torch.float32) if dtype == "auto" \
            else getattr(torch, dtype)
        try:
            self.vm = load_vfi_model(model_dir, dev, dt, prompt, transformer_config)
            if lora:
                ck = load_checkpoint(lora)
                attach_lora(self.vm.transformer, int(ck["config"].get("lora_rank", 32)))
                load_lora_state_dict(self.vm.transformer, ck["lora"], str(lora))
                cast_keeping_fp32(self.vm.transformer, dt)
                self.vm.transformer.requires_grad_(False)
        except (FileNotFoundError, ValueError) as exc:
            raise VfiError(str(exc)) from None
        self.steps, self.strength, self.seed = int(steps), float(strength), int(seed)
        self.flow_backend, self.flow_options = flow_backend, dict(flow_options or {})

    def interpolate(self, interval: Interval, targets_ns: Sequence[int]) -> list[np.ndarray]:
        """Generate the frames at ``targets_ns`` (see :class:`Interpolator`)."""
        from teto_ros.vfi.diffusion.pipeline import (
            frames_to_tensor,
            prepare_clip,
            resize_flows,
            resize_masks,
            sample,
        )
        from teto_ros.vfi.flow import event_flows, motion_masks

        t = check_targets(interval, targets_ns)
        out: list[np.ndarray | None] = [None] * t.size
        inner = [i for i, tk in enumerate(t.tolist())
                 if tk not in (interval.t0_ns, interval.t1_ns)]
        for i, tk in enumerate(t.tolist()):
            if tk == interval.t0_ns:
                out[i] = interval.frame0.copy()
            elif tk == interval.t1_ns:
                out[i] = interval.frame1.copy()
        if inner:
            ti = t[inner]
            f0t, f1t = event_flows(interval, ti, backend=self.flow_backend,
                                   **self.flow_options)
            masks = motion_masks(interval, ti)
            vm, size = self.vm, self.size
            x = frames_to_tensor(np.stack([interval.frame0, interval.frame1]), size, vm.device)
            tau = torch.as_tensor(interval.tau(ti), dtype=torch.float32, device=vm.device)
            clip = prepare_clip(vm, x[0], x[1], tau, resize_flows(f0t, size, vm.device),
                                resize_flows(f1t, size, vm.device),
                                resize_masks(masks, size, vm.device))
            gen = torch.Generator().manual_seed(self.seed)
            lat = sample(vm, clip, self.steps, self.strength, gen)
            img = vm.codec.decode(lat[:, :, 1:-1])[0]  # K,3,H',W'
            img = F.interpolate(img, size=(interval.height, interval.width), mode="bilinear",
                                align_corners=False)
            u8 = ((img.clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).cpu()
            for j, i in enumerate(inner):
                a = u8[j].numpy()
                out[i] = np.ascontiguousarray(a.mean(-1).round().astype(np.uint8)
                                              if interval.mono else a)
        return out  # type: ignore[return-value]

    def close(self) -> None:
        """Drop the model."""
        self.vm = None
