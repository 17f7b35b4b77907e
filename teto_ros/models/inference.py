"""Inference helpers shared by AllTracker and TETO: streaming, queries, devices.

A *model* here is anything with ``embed(x (N, C, H, W), padder) -> features`` and
``core`` (the :class:`~teto_ros.models.alltracker.AllTracker` doing the windows):
:class:`~teto_ros.models.teto.TETO` (event stacks) or :class:`RGBFrontEnd` (an AllTracker
on RGB frames in [0, 255]).

- :class:`StreamingTracker`: frames arrive one at a time; features of past frames are
  kept, so each new output costs ONE encoder pass plus one window update (K iterations
  over the current window of S frames). The output for frame t equals the batch
  computation ``core.track_fmaps`` over frames [0, t] (the prefix), last frame.
  Latency: the output for frame t is available right after frame t (no look-ahead).
- :func:`track_queries`: offline tracks for arbitrary queries (t_query, x, y): for each
  distinct query frame a forward pass over frames [t_q, T) and a backward pass over the
  reversed frames [0, t_q] (as the reference demo does), sampled at the query points.
- :func:`resolve_device` / :func:`autocast_context`: ``"auto"`` -> cuda if available,
  CUDA runs under bf16 autocast, CPU in float32.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
import torch.nn.functional as F

from teto_ros.models.alltracker import VIS_THRESHOLD, AllTracker, window_starts
from teto_ros.models.alltracker_blocks import Padder

__all__ = [
    "RGBFrontEnd",
    "StreamingTracker",
    "track_queries",
    "sample_maps",
    "resolve_device",
    "autocast_context",
    "visible_from_visconf",
    "dense_flows",
]


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """The torch device a ``device`` setting names.

    Args:
        device: a :class:`torch.device`, or "auto" / "" / None (CUDA when available, else the
            CPU), or a device string ("cpu", "cuda", "cuda:1", ...).

    Returns:
        The :class:`torch.device`.

    Raises:
        ValueError: a CUDA device is asked for but CUDA is not available.
    """
    if isinstance(device, torch.device):
        return device
    if device in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return dev


def autocast_context(device: torch.device, enabled: bool = True):
    """bf16 autocast on CUDA; nothing (float32) on CPU.

    Args:
        device: the device the model runs on.
        enabled: False: no autocast on any device.

    Returns:
        A context manager.
    """
    if enabled and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def visible_from_visconf(visconf: torch.Tensor | np.ndarray, threshold: float = VIS_THRESHOLD):
    """Visibility from a visibility / confidence pair: ``vis * conf > threshold``.

    Args:
        visconf: (..., 2) tensor or array, channel 0 visibility, 1 confidence (in [0, 1]).
        threshold: the decision threshold.

    Returns:
        (...) bool tensor or array (the type of ``visconf``).
    """
    return visconf[..., 0] * visconf[..., 1] > threshold


class RGBFrontEnd(torch.nn.Module):
    """Adapter: an AllTracker on RGB frames [0, 255] with the model interface above."""

    def __init__(self, tracker: AllTracker) -> None:
        super().__init__()
        self.tracker = tracker

    @property
    def core(self) -> AllTracker:
        """The wrapped tracker (what :class:`StreamingTracker` runs the windows of)."""
        return self.tracker

    def embed(self, x: torch.Tensor, padder: Padder) -> torch.Tensor:
        """Encode RGB frames.

        Args:
            x: (N, 3, H, W) RGB in [0, 255].
            padder: pads the frames to the encoder's stride.

        Returns:
            The tracker's feature maps of the frames.
        """
        return self.tracker.encode_images(x, padder)


class StreamingTracker:
    """Causal sliding-window tracking from an anchor (the first pushed frame).

    Args:
        model: a TETO model (or anything with ``core``, an :class:`AllTracker`, and ``embed``).
        iters: refinement iterations per window update.
        device: torch device ("auto", "cpu", "cuda", ...).
        autocast: use mixed precision where the device supports it.
    """

    def __init__(self, model, iters: int = 4, device: str | torch.device = "cpu",
                 autocast: bool = True) -> None:
        self.model = model
        self.core: AllTracker = model.core
        self.iters = int(iters)
        self.device = resolve_device(device)
        self.autocast = autocast
        self.S = self.core.seqlen
        self.stride = self.S // 2
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next pushed frame is the new anchor."""
        self.n = 0  # frames pushed since the anchor
        self.padder: Padder | None = None
        self.anchor = None
        self.frames: list[torch.Tensor] = []  # features of frames [self.base, self.n)
        self.base = 0
        self.committed = None  # (flows8, visconfs8) (1, S, 2, h, w) of the last complete window
        self.committed_start = -1

    def prime(self, features: list[torch.Tensor]) -> None:
        """Start the stream from already encoded frames as if they had been pushed.

        No window update runs (benchmarks use it to reach the steady state; the next
        :meth:`push` runs a normal step).

        Args:
            features: encoder outputs of at most ``seqlen - 1`` frames; ``features[0]`` is the
                anchor.

        Raises:
            ValueError: no padder yet (push or assign ``padder`` first), no frames, or more
                than one window of them.
        """
        if not features or self.padder is None:
            raise ValueError("StreamingTracker.prime: needs a padder (set by push or assign) and "
                             ">= 1 frame")
        self.anchor = features[0]
        ind = window_starts(len(features) + 1, self.S, self.stride)[-1]
        if ind != 0:
            raise ValueError(f"StreamingTracker.prime: at most {self.S - 1} frames (one window)")
        self.frames = list(features)
        self.base = 0
        self.n = len(features)
        self.committed = None
        self.committed_start = -1

    def restart_from_last(self) -> None:
        """Make the newest frame the anchor (its features are reused: no extra encoder pass)."""
        if self.n == 0:
            return
        last = self.frames[-1]
        self.anchor = last
        self.frames = [last]
        self.base = 0
        self.n = 1
        self.committed = None
        self.committed_start = -1

    @property
    def frames_since_anchor(self) -> int:
        """Frames pushed since the anchor (the anchor included)."""
        return self.n

    @torch.no_grad()
    def push(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Add one frame and track it from the anchor.

        Args:
            x: the frame's input (C, H, W) or (1, C, H, W) (an event stack for TETO).

        Returns:
            ``(flow, visconf)`` for this frame: flow (2, H, W) from the anchor and visibility /
            confidence (2, H, W) after the sigmoid, float32 on the CPU.
        """
        if x.ndim == 3:
            x = x[None]
        x = x.to(self.device, torch.float32)
        H, W = x.shape[-2:]
        if self.padder is None:
            self.padder = Padder(H, W)
        elif (H, W) != (self.padder.ht, self.padder.wd):
            raise ValueError(f"StreamingTracker.push: frame is {W}x{H} but the stream started at "
                             f"{self.padder.wd}x{self.padder.ht}; call reset() first")
        with autocast_context(self.device, self.autocast):
            f = self.model.embed(x, self.padder)
            t = self.n
            self.n += 1
            if t == 0:
                self.anchor = f
                self.frames = [f]
                self.base = 0
                return torch.zeros(2, H, W), torch.ones(2, H, W)
            self.frames.append(f)
            return self._run()

    def _run(self):
        core, S = self.core, self.S
        T = self.n
        f0 = self.frames[-1]
        C, h, w = f0.shape[1:]
        dtype, dev = f0.dtype, f0.device
        if T == 2:
            zeros = torch.zeros((1, 2, h, w), dtype=dtype, device=dev)
            fmaps2 = self.frames[-1][:, None]
            fp, vp, _, _ = core.forward_window(self.anchor, fmaps2, zeros, zeros, self.iters,
                                               match=True)
            return self._out(fp[-1][0], vp[-1][0])
        ind = window_starts(T, S, self.stride)[-1]
        # drop features older than the current window
        if ind > self.base:
            self.frames = self.frames[ind - self.base:]
            self.base = ind
        win = self.frames
        if len(win) < S:
            win = win + [win[-1]] * (S - len(win))
        fmaps2 = torch.stack([t[0] for t in win], dim=0)[None]  # 1, S, C, h, w
        if ind == 0:
            flows8 = torch.zeros((1, S, 2, h, w), dtype=dtype, device=dev)
            visconfs8 = torch.zeros_like(flows8)
        else:
            if self.committed_start != ind - self.stride:
                raise RuntimeError("StreamingTracker: internal error, previous window missing")
            flows8, visconfs8 = core.shift_init(*self.committed, self.stride)
        fp, vp, f8, v8 = core.forward_window(self.anchor, fmaps2, visconfs8, flows8, self.iters,
                                             match=ind == 0)
        if T == ind + S:  # the window is complete: its estimates initialise the next one
            self.committed = (f8.reshape(1, S, 2, h, w), v8.reshape(1, S, 2, h, w))
            self.committed_start = ind
        k = T - 1 - ind
        return self._out(fp[-1][k], vp[-1][k])

    def _out(self, flow_pad, vis_logit_pad):
        flow = self.padder.unpad(flow_pad).float().cpu()
        vis = torch.sigmoid(self.padder.unpad(vis_logit_pad).float()).cpu()
        return flow, vis


def sample_maps(maps: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of maps at pixel points (border values outside).

    Args:
        maps: (T, C, H, W) tensor.
        xy: (N, 2) pixel positions (x, y).

    Returns:
        (T, N, C) tensor of the sampled values.
    """
    T, C, H, W = maps.shape
    g = xy.to(maps.dtype).clone()
    g[:, 0] = g[:, 0] * (2.0 / max(W - 1, 1)) - 1
    g[:, 1] = g[:, 1] * (2.0 / max(H - 1, 1)) - 1
    grid = g.view(1, 1, -1, 2).expand(T, 1, -1, 2)
    out = F.grid_sample(maps, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, 0].permute(0, 2, 1)


@torch.no_grad()
def track_queries(model, frames: torch.Tensor, queries, iters: int = 4, device="cpu",
                  threshold: float = VIS_THRESHOLD, mode: str = "sliding"):
    """Tracks of queries over a clip, forward and backward from each query frame.

    At its query frame a track is its query point, visible.

    Args:
        model: a TETO model or :class:`RGBFrontEnd` (``core`` and ``embed``).
        frames: (T, C, H, W) inputs (event stacks for TETO, RGB [0, 255] for RGBFrontEnd).
        queries: (N, 3) rows (t_query, x, y), t_query a frame index in [0, T - 1].
        iters: refinement iterations per window.
        device: torch device ("auto", "cpu", "cuda", ...).
        threshold: visibility threshold (:func:`visible_from_visconf`).
        mode: ``"sliding"`` or ``"clip"`` (see :meth:`AllTracker.track_fmaps`).

    Returns:
        numpy ``(tracks, visible, visconf)``: (T, N, 2) positions, (T, N) bool and (T, N, 2)
        visibility / confidence.

    Raises:
        ValueError: a query frame outside [0, T - 1].
    """
    dev = resolve_device(device)
    q = torch.as_tensor(np.asarray(queries, dtype=np.float32)).reshape(-1, 3)
    T, C, H, W = frames.shape
    if q.shape[0] and ((q[:, 0] < 0).any() or (q[:, 0] > T - 1).any()):
        raise ValueError(f"track_queries: query frames must be in [0, {T - 1}]")
    tq_all = q[:, 0].round().long()
    tracks = torch.zeros(T, q.shape[0], 2)
    visconf = torch.zeros(T, q.shape[0], 2)
    padder = Padder(H, W)
    core = model.core
    with autocast_context(dev):
        fm = model.embed(frames.to(dev, torch.float32), padder)
    fm = fm[None]  # 1, T, ...

    def run(fmaps):
        if fmaps.shape[1] < 2:
            return None
        with autocast_context(dev):
            fl, vc = core.track_fmaps(fmaps, padder, iters, mode=mode)
        return fl[0].float().cpu(), vc[0].float().cpu()

    for tq in torch.unique(tq_all).tolist():
        sel = torch.nonzero(tq_all == tq)[:, 0]
        xy = q[sel, 1:]
        fwd = run(fm[:, tq:])
        if fwd is not None:
            s = sample_maps(torch.cat([fwd[0], fwd[1]], 1), xy)  # (T - tq, n, 4)
            tracks[tq:, sel] = s[..., :2] + xy[None]
            visconf[tq:, sel] = s[..., 2:]
        if tq > 0:
            bwd = run(fm[:, : tq + 1].flip(1))
            s = sample_maps(torch.cat([bwd[0], bwd[1]], 1), xy).flip(0)  # frames 0..tq
            tracks[:tq, sel] = s[:-1, :, :2] + xy[None]
            visconf[:tq, sel] = s[:-1, :, 2:]
        tracks[tq, sel] = xy
        visconf[tq, sel] = 1.0
    vis = visible_from_visconf(visconf, threshold)
    return tracks.numpy(), vis.numpy(), visconf.numpy()


@torch.no_grad()
def dense_flows(model, frames: torch.Tensor, iters: int = 4, device="cpu",
                mode: str = "sliding") -> np.ndarray:
    """Dense flow from frame 0 to every frame of a clip, as AllTracker's dense evaluation.

    Args:
        model: a TETO (or RGB front-end) model with ``embed`` and ``core``.
        frames: (T, C, H, W), T >= 2.
        iters: refinement iterations.
        device: torch device.
        mode: ``"sliding"`` or ``"clip"`` (see :meth:`AllTracker.track_fmaps`).

    Returns:
        (T, H, W, 2) float32 (dx, dy) from frame 0 (frame 0 itself: zeros).
    """
    dev = resolve_device(device)
    T, _, H, W = frames.shape
    if T < 2:
        raise ValueError(f"dense_flows: need at least 2 frames, got {T}")
    padder = Padder(H, W)
    with autocast_context(dev):
        fm = model.embed(frames.to(dev, torch.float32), padder)[None]
        fl, _ = model.core.track_fmaps(fm, padder, iters, mode=mode)
    return fl[0].float().cpu().permute(0, 2, 3, 1).numpy()
