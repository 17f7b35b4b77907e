"""``teto`` backend: the learned TETO estimator (ConcentrationNet -> AllTracker), live.

Per step (one event stack (H, W, B) at ``t_ns``):

1. Optional degradation (configured; automatic on a CPU): the stack is area-resized so
   its longer side is at most ``max_side`` (``cpu_max_side`` on a CPU), and model runs
   are limited to ``max_rate_hz`` (``cpu_max_rate_hz`` on a CPU) in event time and, with
   ``adaptive_rate`` (default on a CPU), to one per wall-clock duration of the previous
   run (so a slow device lags by at most one run instead of without bound); a step that
   comes too early is answered without running the model (zero step flow, tracks held,
   ``timing["skipped"] = 1``). A warning says so once.
2. :class:`~teto_ros.models.inference.StreamingTracker`: one encoder pass for the new
   stack plus one window update (K iterations over the current window of 16 frames,
   windows every 8 frames, as the reference sliding inference); the output for the
   newest frame equals the batch computation over the frames since the anchor.
   Latency: the output for stack t is ready right after stack t (no look-ahead);
   per-frame cost = 1 encoder pass + 1 window update (``teto bench model``).
3. The anchor (query frame) is the first stack after ``reset`` and moves to the current
   stack every ``reanchor_every`` frames. ``flow_ref`` = dense flow from the anchor
   (``t_ref_ns``); ``flow`` = flow since the previous output, obtained from the anchor
   flows F_t, F_{t-1}: flow(y) = (F_t - F_{t-1})(y - F_{t-1}(y)) (first-order inverse of
   the anchor map; exact right after a re-anchor).
4. Queries: each query gets an anchor-frame coordinate p (inverse of the anchor map by
   fixed-point iteration when it was added after the anchor); its position is
   p + F_t(p), visibility vis*conf > 0.6 (the reference evaluation threshold),
   confidence = conf. The QueryManager re-seeds.

Weights: ``checkpoint`` (a teto_ros checkpoint, see teto_ros.models.checkpoint); without
one the checkpoint bundled with the package (``teto_ros.models.bundled``, a small CPU
student distilled on simulated scenes, see docs/training.md) is used and named in the log
(``use_bundled=False`` turns that off). Without trained weights the backend is useless: it
refuses to start unless ``allow_random_weights=True`` (tests only) and then logs a loud
warning.
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np
import torch

from teto_ros.motion.base import (
    BackendError,
    BackendOptionError,
    Estimator,
    MotionInputError,
    MotionOutput,
    StackSpec,
    Timer,
    check_stack,
    register_backend,
)

__all__ = ["TetoEstimator"]

log = logging.getLogger("teto_ros.motion.teto")

_QUERY_KEYS = ("max_queries", "seeding", "min_distance", "min_confidence", "patience", "border",
               "reseed_every")


_CHW_ROWS = 4  # rows per band of channels_first (docs/benchmarks.md, "Design measurements")


def channels_first(stack: np.ndarray) -> np.ndarray:
    """The ``(H, W, C)`` ``stack`` as a C-contiguous ``(C, H, W)`` array (a copy), equal to
    ``np.ascontiguousarray(stack.transpose(2, 0, 1))``.

    Copied in bands of a few rows: each band's source and destination stay in cache, where one
    strided transpose of a 1280x720x10 float32 stack (37 MB) misses it on almost every write.
    """
    if stack.ndim != 3:
        raise ValueError(f"channels_first: need an (H, W, C) array, got shape {stack.shape}")
    h, w, c = stack.shape
    out = np.empty((c, h, w), stack.dtype)
    for y in range(0, h, _CHW_ROWS):
        out[:, y:y + _CHW_ROWS] = stack[y:y + _CHW_ROWS].transpose(2, 0, 1)
    return out


def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    return cv2.remap(np.ascontiguousarray(img, np.float32), mx, my, interpolation=cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def _bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample img (h, w, C) at points xy (N, 2) (border clamped) -> (N, C)."""
    if xy.shape[0] == 0:
        return np.zeros((0, img.shape[2]), np.float32)
    h, w = img.shape[:2]
    x = np.clip(xy[:, 0], 0, w - 1)
    y = np.clip(xy[:, 1], 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2) if w > 1 else np.zeros_like(x, np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2) if h > 1 else np.zeros_like(y, np.int64)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    return ((img[y0, x0] * (1 - fx) + img[y0, x1] * fx) * (1 - fy)
            + (img[y1, x0] * (1 - fx) + img[y1, x1] * fx) * fy).astype(np.float32)


def _device(device):
    from teto_ros.models.inference import resolve_device

    try:
        return resolve_device(device)
    except ValueError as exc:
        raise BackendOptionError(f"teto backend: {exc}") from exc


def _from_checkpoint(read, path):
    """``read(path)`` (the model or the header of a checkpoint), its refusal a BackendError."""
    from teto_ros.models.checkpoint import CheckpointError

    try:
        return read(path)
    except (CheckpointError, FileNotFoundError) as exc:
        raise BackendError(f"teto backend: cannot load checkpoint: {exc}") from exc


def _check_bins(model_bins: int, bins) -> None:
    if bins is not None and int(bins) != model_bins:
        raise BackendOptionError(
            f"teto backend: the model expects B={model_bins} bins but bins={bins} was configured")


@register_backend("teto")
class TetoEstimator(Estimator):
    """The ``teto`` backend: the learned model, streamed (module docstring: the method,
    the CPU degradation and the weights it loads; docs/motion.md: the options).

    The keyword arguments are the backend options (``backend_options``); an unknown or
    out-of-range one raises :class:`BackendOptionError`, missing or refused weights
    :class:`BackendError`.
    """
    name = "teto"
    extra_options = _QUERY_KEYS

    @classmethod
    def check_options(cls, options: dict) -> None:
        """The base check (names, types), the device, and a given checkpoint: it exists and
        its header (a weights-only load, tensors mapped, not read) is a TETO checkpoint whose
        bins match ``bins``; the model is not built.

        Args:
            options: the keyword options of a build.

        Raises:
            BackendOptionError: refused options.
            BackendError: a checkpoint that is missing or not a TETO checkpoint.
        """
        super().check_options(options)
        _device(options.get("device", "auto"))
        if options.get("checkpoint"):
            from teto_ros.models.checkpoint import read_checkpoint_config

            _check_bins(_from_checkpoint(read_checkpoint_config, options["checkpoint"]).B,
                        options.get("bins"))

    def __init__(
        self,
        checkpoint: str | None = None,
        device: str = "auto",
        iters: int | None = None,
        allow_random_weights: bool = False,
        bins: int | None = None,
        reanchor_every: int = 64,
        max_side: int | None = None,
        max_rate_hz: float | None = None,
        cpu_max_side: int = 320,
        cpu_max_rate_hz: float = 5.0,
        adaptive_rate: bool | None = None,
        use_bundled: bool = True,
        model=None,
        queries=None,
        **query_cfg,
    ) -> None:
        unknown = [k for k in query_cfg if k not in _QUERY_KEYS]
        if unknown:
            raise BackendOptionError("teto backend: unknown option(s) "
                                     f"{', '.join(sorted(unknown))}")
        super().__init__(queries=queries, **query_cfg)
        self.device = _device(device)
        self.random_weights = False
        self.checkpoint = checkpoint or None
        if model is None and not checkpoint and not allow_random_weights and use_bundled:
            from teto_ros.models.bundled import bundled_checkpoint

            self.checkpoint = bundled_checkpoint()
            if self.checkpoint is not None:
                log.warning("teto backend: no checkpoint given: using the bundled %s (a small CPU "
                            "student trained on simulated scenes; see docs/training.md)",
                            self.checkpoint)
        checkpoint = self.checkpoint
        if model is not None:
            self.model = model
        elif checkpoint:
            from teto_ros.models.checkpoint import load_teto_checkpoint

            self.model = _from_checkpoint(load_teto_checkpoint, checkpoint)
            log.info("teto backend: loaded %s (variant %s, B=%d)", checkpoint,
                     self.model.config.variant, self.model.config.B)
        elif allow_random_weights:
            from teto_ros.models.teto import TETO, TETOConfig

            self.model = TETO(TETOConfig(B=int(bins or 10)))
            self.random_weights = True
            log.warning("teto backend: RANDOM WEIGHTS (allow_random_weights=True): outputs are "
                        "meaningless; for tests only - give a trained checkpoint for real use")
        else:
            raise BackendError(
                "teto backend needs trained weights: set checkpoint=<teto_ros checkpoint file> "
                "(this installation bundles none) "
                "(allow_random_weights=True exists for tests only)"
            )
        self.model = self.model.to(self.device).eval()
        self.bins = int(self.model.config.B)
        _check_bins(self.bins, bins)
        self.iters = int(iters or self.model.config.iters)
        self.reanchor_every = max(2, int(reanchor_every))
        on_cpu = self.device.type == "cpu"
        self.max_side = (int(max_side) if max_side
                         else (int(cpu_max_side) if on_cpu and cpu_max_side else None))
        rate = max_rate_hz if max_rate_hz else (cpu_max_rate_hz if on_cpu else None)
        self.min_interval_ns = int(1e9 / float(rate)) if rate else 0
        # adaptive: never start a model run before event time has advanced by the wall time
        # the previous run took (so a slow device lags by at most one run, not without bound)
        self.adaptive_rate = on_cpu if adaptive_rate is None else bool(adaptive_rate)
        self._last_cost_ns = 0
        self._warned = False
        log.info("teto backend: device %s, K=%d, window %d/stride %d%s", self.device, self.iters,
                 self.model.seqlen, self.model.seqlen // 2,
                 " (random weights)" if self.random_weights else "")
        from teto_ros.models.inference import StreamingTracker

        self.stream = StreamingTracker(self.model, iters=self.iters, device=self.device)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, width: int, height: int) -> None:
        super().reset(width, height)
        self.stream.reset()
        s = 1.0
        if self.max_side and max(width, height) > self.max_side:
            s = self.max_side / float(max(width, height))
        self.proc_w = max(8, int(round(width * s)))
        self.proc_h = max(8, int(round(height * s)))
        self.sx = width / self.proc_w
        self.sy = height / self.proc_h
        degraded = []
        if (self.proc_w, self.proc_h) != (width, height):
            degraded.append(f"resolution {width}x{height} -> {self.proc_w}x{self.proc_h}")
        if self.min_interval_ns:
            degraded.append(f"model rate <= {1e9 / self.min_interval_ns:.1f} Hz")
        if self.adaptive_rate:
            degraded.append("steps skipped while the model is slower than the event stream")
        if degraded and not self._warned:
            log.warning("teto backend on %s: degraded to keep up (%s); configure max_side / "
                        "max_rate_hz",
                        self.device, ", ".join(degraded))
            self._warned = True
        self.degraded = degraded
        gy, gx = np.mgrid[0:self.proc_h, 0:self.proc_w].astype(np.float32)
        self._gx, self._gy = gx, gy
        # anchor flow at the last output
        self._F = np.zeros((self.proc_h, self.proc_w, 2), np.float32)
        self._vc = np.ones((self.proc_h, self.proc_w, 2), np.float32)
        self._flow_ref_full = np.zeros((height, width, 2), np.float32)
        self._anchor_ids = np.zeros(0, np.uint32)
        self._anchor_p = np.zeros((0, 2), np.float32)  # processing-resolution anchor coordinates
        self.t_ref_ns: int | None = None
        self._last_run_ns: int | None = None
        self.steps = 0

    # ------------------------------------------------------------------ helpers
    def _to_proc(self, xy: np.ndarray) -> np.ndarray:
        return np.stack([(xy[:, 0] + 0.5) / self.sx - 0.5, (xy[:, 1] + 0.5) / self.sy - 0.5],
                        1).astype(np.float32)

    def _to_full(self, xy: np.ndarray) -> np.ndarray:
        return np.stack([(xy[:, 0] + 0.5) * self.sx - 0.5, (xy[:, 1] + 0.5) * self.sy - 0.5],
                        1).astype(np.float32)

    def _upflow(self, f: np.ndarray) -> np.ndarray:
        if (self.proc_w, self.proc_h) == (self.width, self.height):
            return f.astype(np.float32, copy=True)
        up = cv2.resize(f, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
        up[..., 0] *= self.sx
        up[..., 1] *= self.sy
        return up.astype(np.float32, copy=False)

    def _invert(self, q: np.ndarray, F: np.ndarray, iters: int = 5) -> np.ndarray:
        """Anchor coordinates p with p + F(p) = q (fixed point iteration)."""
        p = q.copy()
        for _ in range(iters):
            p = q - _bilinear(F, p)
        return p

    def _sync_anchor_points(self) -> None:
        """Give every current query an anchor coordinate (new ones: inverse of the last map)."""
        ids = self.queries.ids
        keep = np.isin(self._anchor_ids, ids)
        a_ids, a_p = self._anchor_ids[keep], self._anchor_p[keep]
        new = ~np.isin(ids, a_ids)
        if new.any():
            q = self._to_proc(self.queries.xy[new])
            p = self._invert(q, self._F)
            a_ids = np.concatenate([a_ids, ids[new]])
            a_p = np.concatenate([a_p, p])
        order = np.argsort(a_ids, kind="stable")
        a_ids, a_p = a_ids[order], a_p[order]
        idx = np.searchsorted(a_ids, ids)
        self._anchor_ids, self._anchor_p = ids.copy(), a_p[idx]

    def _prepare(self, stack: np.ndarray) -> torch.Tensor:
        if (self.proc_w, self.proc_h) != (self.width, self.height):
            stack = cv2.resize(stack, (self.proc_w, self.proc_h), interpolation=cv2.INTER_AREA)
            if stack.ndim == 2:
                stack = stack[:, :, None]
        return torch.from_numpy(channels_first(stack))

    # ------------------------------------------------------------------ step
    def step(self, stack: np.ndarray, t_ns: int, events: np.ndarray | None = None,
             stack_spec: StackSpec | None = None) -> MotionOutput:
        self._require_reset()
        timer = Timer()
        stack = check_stack(stack, self.width, self.height, where="teto.step")
        if stack.shape[2] != self.bins:
            raise MotionInputError(f"teto.step: stack has {stack.shape[2]} bins but the model "
                                   f"expects B={self.bins}")
        t_ns = int(t_ns)
        zeros = np.zeros((self.height, self.width, 2), np.float32)
        gap = max(self.min_interval_ns, self._last_cost_ns if self.adaptive_rate else 0)
        if self._last_run_ns is not None and gap and t_ns - self._last_run_ns < gap:
            timing = timer.finish()
            timing["skipped"] = 1.0
            return MotionOutput(t_ns, zeros, self._flow_ref_full.copy(), int(self.t_ref_ns),
                                self.queries.trackset(), timing)
        self._last_run_ns = t_ns
        with timer("prepare"):
            x = self._prepare(stack)
            self._sync_anchor_points()
        first = self.t_ref_ns is None
        t_model = time.perf_counter()
        with timer("model"):
            flow_t, vc_t = self.stream.push(x)
        self._last_cost_ns = int((time.perf_counter() - t_model) * 1e9)
        with timer("post"):
            F_new = flow_t.permute(1, 2, 0).numpy()
            vc = vc_t.permute(1, 2, 0).numpy()
            if first:
                self.t_ref_ns = t_ns
                step_flow = np.zeros_like(F_new)
            else:
                D = F_new - self._F
                step_flow = _remap(D, self._gx - self._F[..., 0], self._gy - self._F[..., 1])
            self._F, self._vc = F_new, vc
            # queries
            n = len(self.queries)
            if n:
                p = self._anchor_p
                xy = p + _bilinear(F_new, p)
                s = _bilinear(vc, p)
                from teto_ros.models.alltracker import VIS_THRESHOLD

                visible = s[:, 0] * s[:, 1] > VIS_THRESHOLD
                dead = self.queries.update(self._to_full(xy), visible=visible, confidence=s[:, 1])
                del dead
            self.queries.reseed(image=stack, t_ns=t_ns)
            flow_full = self._upflow(step_flow)
            self._flow_ref_full = self._upflow(F_new)
            out = MotionOutput(t_ns, flow_full, self._flow_ref_full.copy(), int(self.t_ref_ns),
                               self.queries.trackset(), {})
            self.steps += 1
            # move the anchor to this frame every reanchor_every frames
            if self.stream.frames_since_anchor >= self.reanchor_every:
                self._sync_anchor_points()
                self._anchor_p = (self._to_proc(self.queries.xy) if len(self.queries)
                                  else self._anchor_p)
                self.stream.restart_from_last()
                self._F = np.zeros_like(self._F)
                self._flow_ref_full = np.zeros_like(self._flow_ref_full)
                self.t_ref_ns = t_ns
        out.timing = timer.finish()
        return out
