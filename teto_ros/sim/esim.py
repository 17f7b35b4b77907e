"""ESIM-style event simulation: per-pixel log-intensity threshold crossings.

Model (per pixel, vectorised over all pixels with numpy; no per-event Python):

- log intensity ``L = log(lum + log_eps)`` of the rendered scene, sampled finely in time;
  between two samples L is taken linear in time.
- each pixel keeps a reference level ``ref`` (initially L at the start). When
  ``L - ref >= C_on`` it fires ON events at the crossing levels ``ref + k C_on`` (k = 1..n),
  OFF likewise with ``C_off``; the event times are interpolated linearly between the two
  samples; ``ref`` moves by ``n C``. Several crossings per step are all emitted.
- contrast thresholds are per pixel: ``C ~ N(C_nominal, contrast_sigma)``, clipped at
  ``min_contrast``, drawn once from the seed.
- refractory period: a crossing less than ``refractory_s`` after the pixel's last *emitted*
  event is dropped (its level is still consumed, so no burst follows the dead time).
- background noise: Poisson events at ``noise_rate_hz`` per pixel, uniform in space and time,
  random polarity (they do not touch the pixel's reference or refractory state).
- time stepping: adaptive (default) so that no pixel's L changes by more than about
  ``C/2`` between samples (a step is redone, shorter, if any pixel changes by more than
  ``0.75 C``), or fixed (``fixed_step_s``).
- times: seconds of scene time -> integer ns of sensor time
  ``sensor_t0_ns + floor(tau * 1e9 / time_quantum_ns) * time_quantum_ns``
  (default quantum 1 us: exactly what an evt3 stream carries). Events are sorted by time.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

from teto_ros.events.types import EVENT_DTYPE
from teto_ros.sim.groundtruth import GroundTruth
from teto_ros.sim.render import Renderer
from teto_ros.sim.scene import Scene


class SimConfigError(ValueError):
    """Invalid simulator parameter (names the parameter)."""


@dataclass
class SimConfig:
    """Simulator parameters (module docstring: the model); :meth:`validate` checks them."""
    contrast_on: float = 0.2
    contrast_off: float = 0.2
    contrast_sigma: float = 0.03
    min_contrast: float = 0.01
    refractory_s: float = 100e-6
    noise_rate_hz: float = 0.1
    log_eps: float = 1e-3
    fixed_step_s: float | None = None
    max_step_s: float = 2e-3
    min_step_s: float = 1e-6
    frame_rate: float = 30.0
    sensor_t0_ns: int = 100_000_000
    time_quantum_ns: int = 1000
    seed: int | None = None

    def validate(self) -> "SimConfig":
        def pos(name, allow_zero=False):
            v = getattr(self, name)
            ok = v >= 0 if allow_zero else v > 0
            if not (isinstance(v, (int, float)) and math.isfinite(v) and ok):
                raise SimConfigError(f"simulator: {name} must be "
                                     f"{'>= 0' if allow_zero else '> 0'}, got {v!r}")

        for n in ("contrast_on", "contrast_off", "min_contrast", "log_eps", "max_step_s",
                  "min_step_s"):
            pos(n)
        for n in ("contrast_sigma", "refractory_s", "noise_rate_hz", "frame_rate"):
            pos(n, allow_zero=True)
        if self.fixed_step_s is not None:
            pos("fixed_step_s")
        if self.min_step_s > self.max_step_s:
            raise SimConfigError(f"simulator: min_step_s {self.min_step_s} > max_step_s "
                                 f"{self.max_step_s}")
        if int(self.time_quantum_ns) < 1:
            raise SimConfigError("simulator: time_quantum_ns must be >= 1, got "
                                 f"{self.time_quantum_ns}")
        if int(self.sensor_t0_ns) < 0:
            raise SimConfigError(f"simulator: sensor_t0_ns must be >= 0, got {self.sensor_t0_ns}")
        return self

    def to_dict(self) -> dict:
        return asdict(self)


_CFG_FIELDS = {f.name for f in fields(SimConfig)}


class EventGenerator:
    """Stateful per-pixel threshold-crossing generator (times in float seconds).

    ``reset(L, t)`` sets the references; ``step(L, t)`` consumes the next sample and returns
    ``(flat_index int64, polarity uint8, t float64)`` sorted by time.
    """

    def __init__(self, height: int, width: int, cfg: SimConfig, rng: np.random.Generator):
        self.h, self.w = int(height), int(width)
        npx = self.h * self.w
        self.cfg = cfg
        self.rng = rng
        c_on = (rng.normal(cfg.contrast_on, cfg.contrast_sigma, npx) if cfg.contrast_sigma > 0
                else np.full(npx, cfg.contrast_on))
        c_off = (rng.normal(cfg.contrast_off, cfg.contrast_sigma, npx) if cfg.contrast_sigma > 0
                 else np.full(npx, cfg.contrast_off))
        self.c_on = np.maximum(c_on, cfg.min_contrast).astype(np.float64)
        self.c_off = np.maximum(c_off, cfg.min_contrast).astype(np.float64)
        self.ref = None
        self.L = None
        self.t = 0.0
        self.last = np.full(npx, -np.inf)

    def reset(self, L: np.ndarray, t: float) -> None:
        self.L = np.asarray(L, np.float64).reshape(-1).copy()
        self.ref = self.L.copy()
        self.t = float(t)
        self.last[:] = -np.inf

    def step(self, L1: np.ndarray, t1: float):
        L1 = np.asarray(L1, np.float64).reshape(-1)
        t0, t1 = self.t, float(t1)
        dt = t1 - t0
        d = L1 - self.ref
        on = d >= self.c_on
        off = -d >= self.c_off
        idx = np.flatnonzero(on | off)
        out_idx = np.empty(0, np.int64)
        out_pol = np.empty(0, np.uint8)
        out_t = np.empty(0, np.float64)
        if idx.size:
            pol = on[idx]
            c = np.where(pol, self.c_on[idx], self.c_off[idx])
            s = np.where(pol, 1.0, -1.0)
            n = np.floor(np.abs(d[idx]) / c).astype(np.int64)
            l0 = self.L[idx]
            slope = L1[idx] - l0
            ok = np.abs(slope) > 1e-12
            safe = np.where(ok, slope, 1.0)
            frac1 = np.where(ok, (self.ref[idx] + s * c - l0) / safe, 1.0)
            frac1 = np.clip(frac1, 0.0, 1.0)
            dfrac = np.where(ok, s * c / safe, 0.0)
            ta = t0 + frac1 * dt
            dte = np.abs(dfrac) * dt
            r = self.cfg.refractory_s
            if r > 0:
                gate = self.last[idx] + r + 1e-9  # 1 ns margin survives the ns/us flooring
                has = dte > 0
                sdte = np.where(has, dte, 1.0)
                k0 = np.where(has, np.ceil((gate - ta) / sdte),
                              np.where(ta >= gate, 0.0, n.astype(np.float64)))
                k0 = np.maximum(k0, 0.0)
                k0 = np.where(has & (ta + k0 * dte < gate), k0 + 1, k0)
                m = np.where(has, np.maximum(np.ceil((r + 1e-9) / sdte), 1.0), n + 1.0)
                m = np.where(has & (m * dte < r + 1e-9), m + 1, m)
                k0 = np.minimum(k0, n.astype(np.float64)).astype(np.int64)
                m = m.astype(np.int64)
            else:
                k0 = np.zeros_like(n)
                m = np.ones_like(n)
            cnt = np.where(k0 <= n - 1, (n - 1 - k0) // m + 1, 0)
            total = int(cnt.sum())
            if total:
                rep = np.repeat(np.arange(idx.size), cnt)
                starts = np.cumsum(cnt) - cnt
                j = np.arange(total) - starts[rep]
                k = k0[rep] + j * m[rep]
                tt = np.clip(ta[rep] + k * dte[rep], t0, t1)
                out_idx = idx[rep]
                out_pol = pol[rep].astype(np.uint8)
                out_t = tt
                fired = cnt > 0
                self.last[idx[fired]] = np.clip(ta + (k0 + (cnt - 1) * m) * dte, t0, t1)[fired]
            self.ref[idx] += s * n * c
        rate = self.cfg.noise_rate_hz
        if rate > 0 and dt > 0:
            nn = int(self.rng.poisson(rate * self.h * self.w * dt))
            if nn:
                out_idx = np.concatenate([out_idx, self.rng.integers(0, self.h * self.w, nn)])
                out_pol = np.concatenate([out_pol, self.rng.integers(0, 2, nn).astype(np.uint8)])
                out_t = np.concatenate([out_t, t0 + (1.0 - self.rng.random(nn)) * dt])
        if out_t.size > 1:
            order = np.argsort(out_t, kind="stable")
            out_idx, out_pol, out_t = out_idx[order], out_pol[order], out_t[order]
        self.L = L1.copy()
        self.t = t1
        return out_idx, out_pol, out_t


@dataclass
class SimResult:
    """What :func:`simulate` returns: the events, the rendered frames and their times, the
    ground truth, the configuration used and summary statistics.
    """
    events: np.ndarray  # EVENT_DTYPE, sorted by t (ns, sensor time)
    frames: np.ndarray  # (T, H, W, 3) uint8 RGB
    frame_times_ns: np.ndarray  # (T,) int64, sensor time
    gt: GroundTruth
    config: SimConfig
    stats: dict = field(default_factory=dict)


def _to_ns(tau: np.ndarray, cfg: SimConfig) -> np.ndarray:
    q = int(cfg.time_quantum_ns)
    ticks = np.floor(np.asarray(tau, np.float64) * (1e9 / q)).astype(np.int64)
    return int(cfg.sensor_t0_ns) + ticks * q


def simulate(
    scene: Scene,
    t_end_s: float,
    *,
    t_start_s: float = 0.0,
    config: SimConfig | None = None,
    progress: bool = False,
    render_frames: bool = True,
    **params,
) -> SimResult:
    """Simulate events (and RGB frames at ``frame_rate``) of ``scene`` over scene time
    ``[t_start_s, t_end_s]``. Keyword ``params`` are :class:`SimConfig` fields."""
    bad = set(params) - _CFG_FIELDS
    if bad:
        raise SimConfigError(f"simulate: unknown parameter(s) {sorted(bad)} (known: "
                             f"{sorted(_CFG_FIELDS)})")
    cfg = SimConfig(**{**(config.to_dict() if config else {}), **params}).validate()
    t0, t1 = float(t_start_s), float(t_end_s)
    if not (math.isfinite(t0) and math.isfinite(t1)) or t1 <= t0 or t0 < 0:
        raise SimConfigError(f"simulate: need 0 <= t_start_s < t_end_s, got {t0}, {t1}")
    # torch's intra-op threads spin badly on a busy machine for these small kernels: render
    # single-threaded and restore the caller's setting afterwards.
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _simulate(scene, cfg, t0, t1, progress, render_frames)
    finally:
        torch.set_num_threads(n_threads)


def _simulate(scene, cfg, t0, t1, progress, render_frames) -> SimResult:
    seed = scene.seed if cfg.seed is None else int(cfg.seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 424242]))
    wall0 = time.perf_counter()
    ren = Renderer(scene)
    gen = EventGenerator(scene.height, scene.width, cfg, rng)

    def logimg(tau):
        return np.log(ren.render_lum(tau) + np.float32(cfg.log_eps))

    L0 = logimg(t0)
    gen.reset(L0, t0)
    c_min = min(cfg.contrast_on, cfg.contrast_off)
    target, reject = 0.5 * c_min, 0.75 * c_min
    fixed = cfg.fixed_step_s
    dt = fixed if fixed else min(cfg.max_step_s, 2.5e-4)
    tau = t0
    chunks_i, chunks_p, chunks_t = [], [], []
    n_steps = n_rejected = 0
    max_dl = 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=round((t1 - t0) * 1000), unit="ms", desc="simulate", leave=False)
    try:
        while tau < t1 - 1e-12:
            tn = min(tau + dt, t1)
            if t1 - tn < 1e-9:
                tn = t1
            L1 = logimg(tn)
            dl = float(np.abs(L1 - L0).max())
            if not fixed and dl > reject and (tn - tau) > cfg.min_step_s * 1.0001:
                n_rejected += 1
                dt = max(cfg.min_step_s, (tn - tau) * max(0.2, 0.9 * target / dl))
                continue
            ii, pp, tt = gen.step(L1, tn)
            if ii.size:
                chunks_i.append(ii)
                chunks_p.append(pp)
                chunks_t.append(tt)
            n_steps += 1
            max_dl = max(max_dl, dl)
            if not fixed:
                grow = 0.9 * target / dl if dl > 0 else 2.0
                dt = min(cfg.max_step_s, max(cfg.min_step_s,
                                             (tn - tau) * min(max(grow, 0.5), 1.5)))
            if bar is not None:
                bar.n = round((tn - t0) * 1000)
                bar.refresh()
            tau, L0 = tn, L1
    finally:
        if bar is not None:
            bar.close()

    if chunks_t:
        idx = np.concatenate(chunks_i)
        pol = np.concatenate(chunks_p)
        tt = np.concatenate(chunks_t)
    else:
        idx, pol, tt = np.empty(0, np.int64), np.empty(0, np.uint8), np.empty(0)
    ev = np.empty(idx.size, EVENT_DTYPE)
    ev["x"] = idx % scene.width
    ev["y"] = idx // scene.width
    ev["polarity"] = pol
    ev["t"] = _to_ns(tt, cfg)
    if ev.size > 1:
        # within equal timestamps: row-major, ON/OFF grouped (what a sensor readout does)
        ev = ev[np.lexsort((ev["x"], ev["polarity"], ev["y"], ev["t"]))]

    if render_frames and cfg.frame_rate > 0:
        n_frames = int(math.floor((t1 - t0) * cfg.frame_rate + 1e-9)) + 1
        ftau = t0 + np.arange(n_frames) / cfg.frame_rate
        frames = np.stack([ren.render_rgb8(float(ft)) for ft in ftau])
        ftimes = int(cfg.sensor_t0_ns) + np.round(ftau * 1e9).astype(np.int64)
    else:
        frames = np.zeros((0, scene.height, scene.width, 3), np.uint8)
        ftimes = np.zeros(0, np.int64)
    t_start_ns = int(cfg.sensor_t0_ns) + int(round(t0 * 1e9))
    t_end_ns = int(cfg.sensor_t0_ns) + int(round(t1 * 1e9))
    gt = GroundTruth(scene, cfg.sensor_t0_ns, t_start_ns, t_end_ns, frame_times_ns=ftimes,
                     sim_config=cfg.to_dict())
    wall = time.perf_counter() - wall0
    stats = {
        "n_events": int(ev.size),
        "event_rate_hz": float(ev.size / (t1 - t0)),
        "n_steps": n_steps,
        "n_rejected": n_rejected,
        "max_dlog_per_step": max_dl,
        "wall_s": wall,
    }
    return SimResult(events=ev, frames=frames, frame_times_ns=ftimes, gt=gt, config=cfg,
                     stats=stats)
