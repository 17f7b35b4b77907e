"""A synthetic stand-in for the training corpus: batches with exactly known motion.

For trainer tests, the DDP equivalence check and ``teto bench train`` (the cost of a step
does not depend on what the pixels show). Each sample is a smooth random texture moving
with a constant velocity, plus one square with its own velocity; "event stacks" are
signed brightness differences of the moving texture over B exponentially growing time
spans before each frame (what an event camera integrates), RGB frames are the texture.
The sample's ``gt`` holds the exact flow from frame 0 and visibility; the ``synthetic``
teacher (:class:`SyntheticTeacher`) returns them. Same ``Sample`` / batch layout as
``teto_ros.train.data`` (the interface shared with the corpus path).

``stacks="brightness"`` (the default, the first diagnostic runs) is *not* the runtime
representation: its bins are disjoint spans, oldest first, of dense brightness change.
``stacks="events"`` renders the clip finely in time, turns it into events with the project's
simulator (:class:`teto_ros.sim.esim.EventGenerator`, log-intensity threshold crossings) and
builds each frame's stack from the newest ``N`` events before it with
:func:`teto_ros.events.stack.exp_stack` -- the function the corpus loader and the live
pipeline use (nested suffixes, channel 0 the newest, integer polarity sums). ``N`` is drawn
per sample as ``events_per_px`` (a range) times the crop area, as the runtime's ``N``
relative to the sensor area.

Not a substitute for the simulator corpus: no occlusion reasoning beyond the square's
footprint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["SyntheticDataset", "SyntheticSample", "SyntheticTeacher", "collate_synthetic"]


@dataclass
class SyntheticSample:
    """One clip (the fields of ``teto_ros.train.data.Sample``)."""

    rgb: torch.Tensor  # (T, 3, H, W) in [0, 255]
    stacks: torch.Tensor  # (T, B, H, W)
    times_ns: torch.Tensor  # (T,)
    object_mask: torch.Tensor | None  # (H, W) bool: the square at frame 0
    gt: dict | None  # {"flow": (T, 2, H, W), "vis": (T, H, W)}
    meta: dict


def _texture(h: int, w: int, gen: torch.Generator) -> torch.Tensor:
    """(1, 1, h, w) smooth random texture in [0, 1] (sum of upsampled noise octaves)."""
    img = torch.zeros(1, 1, h, w)
    for cell in (32, 16, 8, 4):
        noise = torch.rand(1, 1, max(2, h // cell + 2), max(2, w // cell + 2), generator=gen)
        img += F.interpolate(noise, size=(h, w), mode="bicubic", align_corners=False) / math.log2(
            cell
        )
    img -= img.amin()
    return img / img.amax().clamp_min(1e-6)


def _shift(img: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """Img (1, 1, h, w) sampled at (x - dx, y - dy) for each of the n shifts -> (n, 1, h, w)."""
    n = dx.shape[0]
    _, _, h, w = img.shape
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
    )
    gx = (xs[None] - dx[:, None, None]) / (w - 1) * 2 - 1
    gy = (ys[None] - dy[:, None, None]) / (h - 1) * 2 - 1
    grid = torch.stack([gx, gy], -1)
    return F.grid_sample(
        img.expand(n, -1, -1, -1),
        grid,
        mode="bilinear",
        padding_mode="reflection",
        align_corners=True,
    )


class SyntheticDataset(torch.utils.data.Dataset):
    """Clips of a translating texture and a translating square, exactly known flow.

    Args:
        length: number of distinct samples (sample i is a function of ``seed`` and i).
        T: frames per clip.
        crop_hw: (H, W).
        bins: stack bins B.
        max_speed: largest speed in pixels per frame.
        seed: base seed.
        stacks: ``"brightness"`` (dense signed brightness change, not the runtime
            representation) or ``"events"`` (simulated events -> ``exp_stack``; module doc).
        events_per_px: ``(lo, hi)``: stack size ``N`` = uniform(lo, hi) x crop area
            (``"events"`` only).
        substeps: renders per frame interval for the event simulation.
        history: frame intervals simulated before frame 0 (so its stack is full).
        texture: ``"smooth"`` (summed noise octaves) or ``"sim"`` (the simulator's scene
            textures, :func:`teto_ros.sim.textures.make_texture`: a kind among mixed / noise /
            blobs / checker and a cell of ``texture_cell`` px drawn per sample; hard edges as
            in the bench scenes).
        texture_cell: ``(lo, hi)`` cell size range in px for ``texture="sim"``.
        contrast: ``(lo, hi)``: the background's and the square's luminance are scaled about
            their mean by a factor drawn in this range (low contrast: few, scattered events,
            as the fine background textures of the bench scenes give).
    """

    def __init__(
        self,
        length: int = 64,
        T: int = 8,
        crop_hw=(128, 128),
        bins: int = 10,
        max_speed: float = 3.0,
        seed: int = 0,
        stacks: str = "brightness",
        events_per_px=(0.2, 1.0),
        substeps: int = 8,
        history: float = 2.0,
        texture: str = "smooth",
        texture_cell=(4.0, 16.0),
        contrast=(1.0, 1.0),
    ) -> None:
        self.length = int(length)
        self.T = int(T)
        self.crop_hw = (int(crop_hw[0]), int(crop_hw[1]))
        self.bins = int(bins)
        self.max_speed = float(max_speed)
        self.seed = int(seed)
        if stacks not in ("brightness", "events"):
            raise ValueError(f"SyntheticDataset: stacks must be 'brightness' or 'events', got "
                             f"{stacks!r}")
        self.stacks = stacks
        lo, hi = (float(v) for v in events_per_px)
        if not 0 < lo <= hi or int(substeps) < 1 or float(history) < 0:
            raise ValueError(f"SyntheticDataset: bad event options (events_per_px "
                             f"{events_per_px}, substeps {substeps}, history {history})")
        self.events_per_px = (lo, hi)
        if texture not in ("smooth", "sim"):
            raise ValueError(f"SyntheticDataset: texture must be 'smooth' or 'sim', got "
                             f"{texture!r}")
        c_lo, c_hi = (float(v) for v in texture_cell)
        if not 0 < c_lo <= c_hi:
            raise ValueError(f"SyntheticDataset: bad texture_cell {texture_cell}")
        self.texture, self.texture_cell = texture, (c_lo, c_hi)
        k_lo, k_hi = (float(v) for v in contrast)
        if not 0 < k_lo <= k_hi <= 1:
            raise ValueError(f"SyntheticDataset: contrast must be a range in (0, 1], got "
                             f"{contrast}")
        self.contrast = (k_lo, k_hi)
        self.substeps = int(substeps)
        self.history = float(history)
        if self.length < 1 or self.T < 2 or self.bins < 1 or min(self.crop_hw) < 16:
            raise ValueError(
                f"SyntheticDataset: bad sizes (length {length}, T {T}, crop {crop_hw}, "
                f"bins {bins})"
            )

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> SyntheticSample:
        if not 0 <= i < self.length:
            raise IndexError(f"SyntheticDataset: index {i} out of range [0, {self.length})")
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + int(i))
        h, w = self.crop_hw
        T, B = self.T, self.bins
        v_bg = (torch.rand(2, generator=gen) * 2 - 1) * self.max_speed
        v_ob = (torch.rand(2, generator=gen) * 2 - 1) * self.max_speed
        side = max(8, min(h, w) // 4)
        x0 = int(torch.randint(0, w - side, (1,), generator=gen))
        y0 = int(torch.randint(0, h - side, (1,), generator=gen))
        bg = self._sim_texture(h, w, gen) if self.texture == "sim" else _texture(h, w, gen)
        ob = (self._sim_texture(side, side, gen) if self.texture == "sim"
              else 1.0 - _texture(side, side, gen))
        if self.contrast != (1.0, 1.0):
            k_lo, k_hi = self.contrast
            for img in (bg, ob):
                k = k_lo + (k_hi - k_lo) * float(torch.rand(1, generator=gen))
                img.copy_(img.mean() + k * (img - img.mean()))
        # times of the frames and of the stack bin edges (B spans doubling into the past)
        t = torch.arange(T, dtype=torch.float32)
        spans = 0.5 ** torch.arange(B, 0, -1, dtype=torch.float32)  # fractions of a frame
        times = torch.cat(
            [t[:, None] - spans[None, :].flip(1), t[:, None]], 1
        )  # T, B+1 (oldest first)

        def render(tt: torch.Tensor) -> torch.Tensor:
            tt = tt.reshape(-1)
            img = _shift(bg, v_bg[0] * tt, v_bg[1] * tt)[:, 0]  # n, h, w
            ys, xs = torch.meshgrid(
                torch.arange(h, dtype=torch.float32),
                torch.arange(w, dtype=torch.float32),
                indexing="ij",
            )
            ox = xs[None] - x0 - v_ob[0] * tt[:, None, None]
            oy = ys[None] - y0 - v_ob[1] * tt[:, None, None]
            inside = (ox >= 0) & (ox <= side - 1) & (oy >= 0) & (oy <= side - 1)
            tex = ob[0, 0][
                oy.round().long().clamp(0, side - 1), ox.round().long().clamp(0, side - 1)
            ]
            return torch.where(inside, tex, img), inside

        if self.stacks == "events":
            frames, inside = render(t)
            stacks = self._event_stacks(render, gen)
            mask0 = inside[0]
        else:
            imgs, inside = render(times)
            imgs = imgs.reshape(T, B + 1, h, w)
            stacks = (imgs[:, 1:] - imgs[:, :-1]) * 10.0  # T, B, h, w: signed brightness change
            frames = imgs[:, -1]
            mask0 = inside.reshape(T, B + 1, h, w)[0, -1]
        rgb = (frames[:, None].expand(T, 3, h, w) * 255.0).contiguous()
        flow = v_bg.view(1, 2, 1, 1) * t.view(T, 1, 1, 1) * torch.ones(T, 2, h, w)
        flow = torch.where(mask0[None, None], v_ob.view(1, 2, 1, 1) * t.view(T, 1, 1, 1), flow)
        # a background pixel is hidden where the square covers its tracked position
        ys, xs = torch.meshgrid(
            torch.arange(h, dtype=torch.float32),
            torch.arange(w, dtype=torch.float32),
            indexing="ij",
        )
        px = xs[None] + flow[:, 0]
        py = ys[None] + flow[:, 1]
        ox = px - x0 - v_ob[0] * t[:, None, None]
        oy = py - y0 - v_ob[1] * t[:, None, None]
        covered = (ox >= 0) & (ox <= side - 1) & (oy >= 0) & (oy <= side - 1) & ~mask0[None]
        in_view = (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
        vis = (in_view & ~covered).float()
        meta = {
            "scene": "synthetic",
            "index": int(i),
            "seed": self.seed,
            "v_bg": v_bg.tolist(),
            "v_obj": v_ob.tolist(),
        }
        return SyntheticSample(
            rgb=rgb,
            stacks=stacks.contiguous(),
            times_ns=(t * 1e7).long(),
            object_mask=mask0,
            gt={"flow": flow, "vis": vis},
            meta=meta,
        )

    def _sim_texture(self, h: int, w: int, gen: torch.Generator) -> torch.Tensor:
        """(1, 1, h, w) luminance of a simulator texture (kind and cell drawn from ``gen``)."""
        from teto_ros.sim.textures import make_texture

        kinds = ("mixed", "noise", "blobs", "checker")
        kind = kinds[int(torch.randint(0, len(kinds), (1,), generator=gen))]
        lo, hi = self.texture_cell
        cell = lo + (hi - lo) * float(torch.rand(1, generator=gen))
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))
        _, lum = make_texture({"kind": kind, "seed": seed, "cell": cell}, h, w)
        return torch.from_numpy(lum)[None, None]

    def _event_stacks(self, render, gen: torch.Generator) -> torch.Tensor:
        """(T, B, h, w) ``exp_stack`` stacks of simulated events at the frame times 0..T-1."""
        from teto_ros.events.stack import exp_stack
        from teto_ros.events.types import make_events
        from teto_ros.sim.esim import EventGenerator, SimConfig

        h, w = self.crop_hw
        lo, hi = self.events_per_px
        n = max(self.bins, int(round((lo + (hi - lo) * float(torch.rand(1, generator=gen)))
                                     * h * w)))
        rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, (1,), generator=gen)))
        fps = 30.0  # frame intervals -> seconds for the simulator (refractory period, noise)
        steps = int(math.ceil(self.history * self.substeps)) + (self.T - 1) * self.substeps
        taus = torch.linspace(-steps / self.substeps + self.T - 1, self.T - 1, steps + 1)
        imgs, _ = render(taus)
        logs = torch.log(0.1 + 0.9 * imgs).numpy().astype(np.float64)
        esim = EventGenerator(h, w, SimConfig(refractory_s=0.0, noise_rate_hz=0.0), rng)
        esim.reset(logs[0], float(taus[0]) / fps)
        parts = [esim.step(logs[k], float(taus[k]) / fps) for k in range(1, steps + 1)]
        idx = np.concatenate([p[0] for p in parts])
        pol = np.concatenate([p[1] for p in parts])
        tt = np.concatenate([p[2] for p in parts]) * fps  # frame units again
        t_ns = np.round((tt - float(taus[0])) * 1e7).astype(np.int64)
        ev = make_events(idx % w, idx // w, pol, t_ns)
        out = np.empty((self.T, self.bins, h, w), np.float32)
        for k in range(self.T):
            t_k = int(round((k - float(taus[0])) * 1e7))
            m = int(np.searchsorted(t_ns, t_k, side="right"))
            out[k] = exp_stack(ev[max(0, m - n):m], w, h, n=n, bins=self.bins).transpose(2, 0, 1)
        return torch.from_numpy(out)


def collate_synthetic(samples: list) -> dict:
    """Stack samples into a batch dict.

    Keys: ``rgb``, ``stacks``, ``times_ns``, ``object_mask``, ``gt``, ``meta``.
    """
    masks = [s.object_mask for s in samples]
    return {
        "rgb": torch.stack([s.rgb for s in samples]),
        "stacks": torch.stack([s.stacks for s in samples]),
        "times_ns": torch.stack([s.times_ns for s in samples]),
        "object_mask": torch.stack(masks) if all(m is not None for m in masks) else None,
        "gt": {k: torch.stack([s.gt[k] for s in samples]) for k in samples[0].gt},
        "meta": [s.meta for s in samples],
    }


class SyntheticTeacher:
    """The exact motion of :class:`SyntheticDataset` samples (flow, vis; confidence 1)."""

    name = "synthetic"

    def __call__(self, batch: dict):
        """Teacher output for a batch of synthetic samples.

        Args:
            batch: from :func:`collate_synthetic`.

        Returns:
            An object with ``flow`` (Bt, T, 2, H, W), ``vis`` and ``conf`` (Bt, T, H, W).
        """
        from types import SimpleNamespace

        gt = batch["gt"]
        return SimpleNamespace(flow=gt["flow"], vis=gt["vis"], conf=torch.ones_like(gt["vis"]))
