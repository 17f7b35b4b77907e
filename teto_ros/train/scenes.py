"""Training clips made the way ``teto bench track`` makes its test cases (``kind: scenes``).

Each sample is a short clip of a simulator scene (:func:`teto_ros.sim.make_scene`, a preset
drawn per sample, seeds far from the bench's test and selection seeds), simulated with
:func:`teto_ros.sim.simulate` at the default sensor settings and sampled at a fixed output
rate (the bench's 30 Hz). Each frame's stack is the newest ``n_events`` events at or before
the output time (``EventBuffer.window_before``) turned into an ``exp_stack`` -- what the bench
and the live pipeline feed the backend. The targets are the exact tracks of every pixel of
frame 0 (:meth:`teto_ros.sim.groundtruth.GroundTruth.tracks`): flow from frame 0 and
visibility, for the ``synthetic`` teacher. So the training inputs match the runtime's inputs
on the bench scenes in N per stack, resolution, output interval, scene content and motion
model (ego-motion + independently moving objects), and ``speed`` spans a range around the
bench's cells.

``prefix_range: [lo, hi]`` trains the windows the runtime actually runs: the live tracker
(:class:`teto_ros.models.inference.StreamingTracker`) answers output t from the frames up to t,
the current window padded by repeating its newest frame (no look-ahead). A sample then keeps
frames ``0 .. L-1`` (``L`` uniform in ``[lo, hi]``, drawn from the sample's seed) and repeats
frame ``L-1`` (stack and targets: the same stack has the same motion) up to ``T``. With
``T = 12`` and the runtime's window of 8 / stride 4, frame ``L-1`` of the batch forward is then
exactly what the runtime outputs at frame ``L-1`` of a stream, for every window the bench's
0.5 s at 30 Hz meets (the first, padded, and the second, initialised from the first).

A sample is a function of ``(seed, index)`` only. Simulating one costs 0.5-3 s, so samples can
be kept in ``cache_dir`` (one compressed ``.npz`` per index, written atomically); a cached
sample is the same as a fresh one, so runs resume exactly whether or not the cache is filled.
``teto_ros.train.scenes.prefill`` fills the cache ahead of a run in another process.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import torch

from teto_ros.io.atomic import atomic_file
from teto_ros.train.synthetic import SyntheticSample

__all__ = ["SceneClipDataset", "clip_params"]

PRESETS = ("ego_objects", "ego_only", "objects_only")
BACKGROUNDS = ("mixed", "noise", "blobs", "checker")
# the clip parameters the cache folder's readable name leaves out, at the values the caches
# with that readable name were made with (the constructor's defaults in 2026-12; a cache made
# with other values goes to a folder named with their hash). Kept literal, not read from the
# constructor: if its defaults change, their caches must not reuse the old folders.
_DEFAULT_EXTRA = {"preset_weights": [0.8, 0.1, 0.1], "objects_range": [1, 4],
                  "cell_range": [16.0, 40.0], "warmup_range": [0.08, 0.3]}
SEED_BASE = 50_000_000  # scene seeds SEED_BASE + ..., far from the bench's 101-104 / 201-203


def clip_params(seed: int, index: int, speed_range, preset_weights, objects_range,
                cell_range, warmup_range, prefix_range=None) -> dict:
    """The scene parameters of sample ``index`` (a JSON-able dict; deterministic)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 23]))
    p = np.asarray(preset_weights, np.float64)
    preset = PRESETS[int(rng.choice(len(PRESETS), p=p / p.sum()))]
    lo, hi = (float(v) for v in speed_range)
    speed = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    over = {
        "speed": round(speed, 4),
        "background_texture": BACKGROUNDS[int(rng.integers(len(BACKGROUNDS)))],
        "texture_cell": round(float(rng.uniform(*cell_range)), 2),
    }
    if preset != "ego_only":
        over["n_objects"] = int(rng.integers(objects_range[0], objects_range[1] + 1))
    out = {
        "preset": preset,
        "scene_seed": SEED_BASE + int(rng.integers(0, 10_000_000)),
        "overrides": over,
        "warmup_s": round(float(rng.uniform(*warmup_range)), 4),
    }
    if prefix_range is not None:
        out["prefix"] = int(rng.integers(int(prefix_range[0]), int(prefix_range[1]) + 1))
    return out


class SceneClipDataset(torch.utils.data.Dataset):
    """Clips of simulator scenes, stacked as the bench stacks them, with exact tracks.

    Args:
        length: number of distinct samples.
        T: frames (outputs) per clip.
        crop_hw: (H, W) = the sensor size of the simulated scenes (no crop).
        bins: stack bins B.
        n_events: events per stack N (the bench's ``--n-events``).
        rate_hz: output rate (frames per second of event time).
        speed_range: (lo, hi): ``make_scene``'s ``speed``, log-uniform.
        preset_weights: probabilities of ego_objects / ego_only / objects_only.
        objects_range: (lo, hi) objects in presets that have them.
        cell_range: background texture cell (px at 640 wide; ``make_scene``'s
            ``texture_cell``, the bench's default is 28).
        warmup_range: (lo, hi) seconds simulated before frame 0 (the bench: 0.1).
        prefix_range: None, or (lo, hi) with 2 <= lo <= hi <= T: keep the first L frames
            (L uniform in the range) and repeat frame L-1 up to T (module doc).
        seed: base seed.
        cache_dir: optional folder of cached samples.
        rgb: also render each frame's RGB image at its output time (``sample.rgb``, for the
            RGB teachers such as ``frames``). Rendering is a function of the clip parameters,
            so it is done on load and never cached; the cached stacks and targets are the same
            with or without it.
    """

    def __init__(self, length: int = 100_000, T: int = 8, crop_hw=(128, 160), bins: int = 10,
                 n_events: int = 4096, rate_hz: float = 30.0, speed_range=(0.7, 4.5),
                 preset_weights=(0.8, 0.1, 0.1), objects_range=(1, 4), cell_range=(16.0, 40.0),
                 warmup_range=(0.08, 0.3), prefix_range=None, seed: int = 0,
                 cache_dir: str | None = None, rgb: bool = False) -> None:
        self.length, self.T, self.bins = int(length), int(T), int(bins)
        self.crop_hw = (int(crop_hw[0]), int(crop_hw[1]))
        self.n_events, self.rate_hz, self.seed = int(n_events), float(rate_hz), int(seed)
        lo, hi = (float(v) for v in speed_range)
        if not 0 < lo <= hi:
            raise ValueError(f"SceneClipDataset: speed_range must be 0 < lo <= hi, got "
                             f"{speed_range}")
        if len(preset_weights) != len(PRESETS) or min(preset_weights) < 0 or \
                sum(preset_weights) <= 0:
            raise ValueError(f"SceneClipDataset: preset_weights needs {len(PRESETS)} weights >= 0 "
                             f"({', '.join(PRESETS)}), got {preset_weights}")
        o_lo, o_hi = (int(v) for v in objects_range)
        w_lo, w_hi = (float(v) for v in warmup_range)
        c_lo, c_hi = (float(v) for v in cell_range)
        if not (0 <= o_lo <= o_hi <= 15 and 0 < w_lo <= w_hi and 0 < c_lo <= c_hi):
            raise ValueError(f"SceneClipDataset: bad objects_range {objects_range}, warmup_range "
                             f"{warmup_range} or cell_range {cell_range}")
        if (self.length < 1 or self.T < 2 or self.bins < 1 or self.n_events < self.bins
                or min(self.crop_hw) < 16 or not self.rate_hz > 0):
            raise ValueError(f"SceneClipDataset: bad sizes (length {length}, T {T}, crop "
                             f"{crop_hw}, bins {bins}, n_events {n_events}, rate {rate_hz})")
        self.speed_range, self.preset_weights = (lo, hi), tuple(float(v) for v in preset_weights)
        self.objects_range, self.warmup_range = (o_lo, o_hi), (w_lo, w_hi)
        self.cell_range = (c_lo, c_hi)
        if prefix_range is not None:
            p_lo, p_hi = (int(v) for v in prefix_range)
            if not 2 <= p_lo <= p_hi <= self.T:
                raise ValueError(f"SceneClipDataset: prefix_range must be 2 <= lo <= hi <= T "
                                 f"({self.T}), got {prefix_range}")
            prefix_range = (p_lo, p_hi)
        self.prefix_range = prefix_range
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.rgb = bool(rgb)

    def __len__(self) -> int:
        return self.length

    def params(self, i: int) -> dict:
        """The scene parameters of sample ``i``."""
        return clip_params(self.seed, i, self.speed_range, self.preset_weights,
                           self.objects_range, self.cell_range, self.warmup_range,
                           self.prefix_range)

    def _cache_path(self, i: int) -> Path | None:
        if self.cache_dir is None:
            return None
        h, w = self.crop_hw
        tag = (f"s{self.seed}_T{self.T}_{w}x{h}_B{self.bins}_N{self.n_events}_r{self.rate_hz:g}"
               f"_v{self.speed_range[0]:g}-{self.speed_range[1]:g}")
        extra = {"preset_weights": list(self.preset_weights),
                 "objects_range": list(self.objects_range),
                 "cell_range": list(self.cell_range), "warmup_range": list(self.warmup_range)}
        if extra != _DEFAULT_EXTRA:  # every other clip parameter changes the folder too
            key = json.dumps(extra, sort_keys=True).encode()
            tag += "_" + hashlib.sha256(key).hexdigest()[:10]
        return self.cache_dir / tag / f"{int(i):07d}.npz"

    def _scene(self, prm: dict):
        from teto_ros.sim import make_scene

        h, w = self.crop_hw
        return make_scene(prm["preset"], width=w, height=h, seed=prm["scene_seed"],
                          **prm["overrides"])

    def _taus(self, prm: dict) -> np.ndarray:
        """Scene times (s) of the T outputs: :meth:`generate`'s ``times`` minus the sensor's
        ``sensor_t0_ns``, i.e. ``GroundTruth.tau`` of each output time."""
        period = int(round(1e9 / self.rate_hz))
        return (int(round(prm["warmup_s"] * 1e9)) + period * np.arange(self.T)) * 1e-9

    def render(self, i: int) -> np.ndarray:
        """The ``(T, H, W, 3)`` uint8 RGB frames of sample ``i`` at its output times (what the
        bench renders for its RGB references: ``Renderer.render_rgb8(gt.tau(t))``)."""
        from teto_ros.sim.render import Renderer

        prm = self.params(i)
        ren = Renderer(self._scene(prm))
        return np.stack([ren.render_rgb8(float(tau)) for tau in self._taus(prm)])

    def generate(self, i: int) -> dict:
        """Simulate sample ``i``: ``stacks`` (T, B, H, W) float32, ``flow`` (T, 2, H, W),
        ``vis`` (T, H, W), ``mask0`` (H, W) bool, ``times_ns`` (T,) and ``params``."""
        from teto_ros.events.stack import exp_stack
        from teto_ros.sim import simulate

        prm = self.params(i)
        h, w = self.crop_hw
        scene = self._scene(prm)
        period = int(round(1e9 / self.rate_hz))
        span = prm["warmup_s"] + (self.T - 1) * period / 1e9
        res = simulate(scene, span + 1e-3, render_frames=False)
        gt, ev = res.gt, res.events
        times = (int(gt.sensor_t0_ns) + int(round(prm["warmup_s"] * 1e9))
                 + period * np.arange(self.T, dtype=np.int64))
        stacks = np.zeros((self.T, self.bins, h, w), np.float32)
        ends = np.searchsorted(ev["t"], times, side="right")  # window_before: t <= t_k
        for k, m in enumerate(ends.tolist()):
            win = ev[max(0, m - self.n_events):m]
            if len(win):
                stacks[k] = exp_stack(win, w, h, n=self.n_events,
                                      bins=self.bins).transpose(2, 0, 1)
        yy, xx = np.mgrid[0:h, 0:w]
        xy0 = np.stack([xx.ravel(), yy.ravel()], 1).astype(np.float64)
        xy, vis = gt.tracks(xy0, int(times[0]), times)  # (HW, T, 2), (HW, T)
        flow = (xy - xy0[:, None].astype(np.float32)).transpose(1, 2, 0).reshape(self.T, 2, h, w)
        return {
            "stacks": stacks,
            "flow": np.ascontiguousarray(flow, np.float32),
            "vis": vis.T.reshape(self.T, h, w).astype(np.float32),
            "mask0": gt.moving_mask(int(times[0])),
            "times_ns": times - times[0],
            "params": prm,
        }

    def _load(self, i: int) -> dict:
        path = self._cache_path(i)
        if path is not None and path.exists():
            with np.load(path) as z:
                d = {k: z[k] for k in ("stacks", "flow", "vis", "mask0", "times_ns")}
            d["stacks"] = d["stacks"].astype(np.float32)
            d["params"] = self.params(i)
            return d
        d = self.generate(i)
        if path is not None:
            with atomic_file(path) as f:
                np.savez_compressed(f, stacks=d["stacks"].astype(np.int16), flow=d["flow"],
                                    vis=d["vis"].astype(np.uint8), mask0=d["mask0"],
                                    times_ns=d["times_ns"])
        return d

    def __getitem__(self, i: int) -> SyntheticSample:
        if not 0 <= i < self.length:
            raise IndexError(f"SceneClipDataset: index {i} out of range [0, {self.length})")
        d = self._load(int(i))
        h, w = self.crop_hw
        keys = ("stacks", "flow", "vis")
        if self.rgb:
            d["rgb"] = self.render(int(i))
            keys += ("rgb",)
        L = d["params"].get("prefix", self.T)
        if L < self.T:  # the runtime's padded window: frame L-1 repeated
            for key in keys:
                d[key] = np.concatenate([d[key][:L], np.repeat(d[key][L - 1:L], self.T - L, 0)])
        rgb = (torch.from_numpy(d["rgb"]).permute(0, 3, 1, 2).float() if self.rgb
               else torch.zeros(self.T, 3, h, w))  # the exact-flow teacher needs no frames
        return SyntheticSample(
            rgb=rgb,
            stacks=torch.from_numpy(d["stacks"]),
            times_ns=torch.from_numpy(np.asarray(d["times_ns"], np.int64)),
            object_mask=torch.from_numpy(np.asarray(d["mask0"], bool)),
            gt={"flow": torch.from_numpy(np.asarray(d["flow"], np.float32)),
                "vis": torch.from_numpy(np.asarray(d["vis"], np.float32))},
            meta={"scene": "scenes", "index": int(i), "seed": self.seed, **d["params"]},
        )


def prefill(cfg_path: str, start_step: int = 0, steps: int = 100_000, overrides=()) -> None:
    """Fill the ``data.cache_dir`` of a ``kind: scenes`` config in the order a run draws its
    samples from step ``start_step`` on (``python -m teto_ros.train.scenes CONFIG [START]``)."""
    from teto_ros.train.config import load_train_config
    from teto_ros.train.trainer import _seed_all, sample_seed

    cfg = load_train_config(cfg_path, dict(overrides))
    kw = {k: v for k, v in cfg["data"].items() if k != "kind"}
    ds = SceneClipDataset(**kw)
    torch.set_num_threads(1)
    for step in range(int(start_step), int(start_step) + int(steps)):
        for index in range(int(cfg["train"]["batch_size"])):
            gen = _seed_all(sample_seed(cfg["train"]["seed"], step, index))
            i = int(torch.randint(0, len(ds), (1,), generator=gen))
            path = ds._cache_path(i)
            if path is not None and not path.exists():
                ds._load(i)


if __name__ == "__main__":
    import sys

    prefill(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 0)
