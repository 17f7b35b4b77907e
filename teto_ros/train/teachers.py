"""Teachers for distillation: dense tracks from frame 0 of a batch's window, on the student's
(event) crop grid.

One interface (:class:`Teacher`), chosen in the training config by ``make_teacher(cfg)``:

- ``frames``: weight-free. Dense optical flow between consecutive RGB frames (OpenCV's DIS,
  Kroeger et al. 2016), chained over the window; a step is consistent when the forward and the
  backward flow cancel (Sundaram et al. 2010: ``|f + b|^2 <= a (|f|^2 + |b|^2) + b0``) and the
  appearance at the chained position stays close to frame 0's (photometric check). A point
  stays visible while every step so far passes and it stays inside the crop; its confidence
  decays with the accumulated forward-backward error and the photometric error.
- ``oracle``: the simulator's exact tracks (ground truth incl. occlusion), for upper bounds and
  ablations only.
- ``alltracker``: the frozen AllTracker (the paper's teacher) on the RGB frames from a local
  official checkpoint (``alltracker.pth`` or the tiny layout), 4 iterations, sliding windows
  of 16 frames every 8; visibility = vis * conf as the reference evaluation uses it.

:class:`CachedTeacher` stores any teacher's outputs per sample on disk.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from teto_ros.io.atomic import atomic_file

# forward-backward consistency (Sundaram, Brox, Keutzer, ECCV 2010; as in UnFlow, Meister 2018)
FB_ALPHA = 0.01
FB_BETA = 0.5  # px^2
# confidence = exp(-sum of squared forward-backward errors / (2 sigma^2)) over the chain
CONF_SIGMA_PX = 1.0
# photometric check against frame 0 (grey levels of Gaussian-blurred, sigma 1 px, images): a
# track whose appearance departs by more than PHOTO_TOL is lost (occluded or drifted); the
# confidence also carries exp(-(e / PHOTO_SIGMA)^2 / 2). Chosen on simulated ground truth
# (docs/training_data.md): false-visible 3.6 -> 1.6 %, >1 px errors among confident points
# 15 -> 9 %, for 94 instead of 99.5 % of the visible points kept visible.
PHOTO_TOL = 20.0
PHOTO_SIGMA = 10.0


class TeacherError(ValueError):
    """A teacher that cannot run on the given config or batch (names what is missing)."""


@dataclass
class TeacherOutput:
    """What a teacher returns for a batch (the interface shared with the losses).

    Attributes:
        flow: ``(Bt, T, 2, H, W)`` float32 displacement from frame 0 to frame t (crop pixels).
        vis: ``(Bt, T, H, W)`` float32 in [0, 1].
        conf: ``(Bt, T, H, W)`` float32 in [0, 1].
    """

    flow: torch.Tensor
    vis: torch.Tensor
    conf: torch.Tensor


class Teacher(Protocol):
    """``teacher(batch) -> TeacherOutput`` for a batch of
    :func:`~teto_ros.train.data.collate_samples`."""

    name: str

    def __call__(self, batch: dict) -> TeacherOutput:
        """Dense tracks of the batch's frame-0 pixels."""
        ...


def _grey_u8(rgb: torch.Tensor) -> np.ndarray:
    """(T, 3, H, W) float [0, 255] -> (T, H, W) uint8 luminance (Rec. 601)."""
    w = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float32).view(1, 3, 1, 1)
    g = (rgb.float() * w).sum(1).round().clamp(0, 255)
    return g.to(torch.uint8).numpy()


def _sample(field: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Bilinear samples (border replicated) of an (H, W[, C]) float32 image at float
    positions ``px``, ``py`` of any one shape S (an (H, W) grid or (N,) points) -> S[ + (C,)]."""
    import cv2

    shape = np.shape(px)
    mx = np.asarray(px, np.float32).reshape(shape if len(shape) == 2 else (-1, 1))
    my = np.asarray(py, np.float32).reshape(mx.shape)
    out = cv2.remap(
        field, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return out.reshape(shape + np.shape(field)[2:])


class FramesTeacher:
    """Weight-free RGB teacher: chained DIS flow with forward-backward visibility.

    Args:
        preset: DIS preset, ``"ultrafast"``, ``"fast"`` or ``"medium"`` (default).
        fb_alpha: relative forward-backward tolerance.
        fb_beta: absolute forward-backward tolerance (px^2).
        conf_sigma: px scale of the confidence decay.
        photo_tol: photometric tolerance (grey levels; 0 switches the check off).
        photo_sigma: grey-level scale of the photometric confidence.
    """

    name = "frames"
    PRESETS = ("ultrafast", "fast", "medium")

    def __init__(
        self,
        preset: str = "medium",
        fb_alpha: float = FB_ALPHA,
        fb_beta: float = FB_BETA,
        conf_sigma: float = CONF_SIGMA_PX,
        photo_tol: float = PHOTO_TOL,
        photo_sigma: float = PHOTO_SIGMA,
    ):
        import cv2

        if preset not in self.PRESETS:
            raise TeacherError(
                f"frames teacher: preset must be one of {self.PRESETS}, got {preset!r}"
            )
        if photo_tol < 0 or (photo_tol > 0 and photo_sigma <= 0):
            raise TeacherError(
                f"frames teacher: need photo_tol >= 0 and photo_sigma > 0, got {photo_tol}, "
                f"{photo_sigma}"
            )
        self.config = {
            "preset": preset,
            "fb_alpha": float(fb_alpha),
            "fb_beta": float(fb_beta),
            "conf_sigma": float(conf_sigma),
            "photo_tol": float(photo_tol),
            "photo_sigma": float(photo_sigma),
        }
        self._dis = cv2.DISOpticalFlow_create(
            getattr(cv2, f"DISOPTICAL_FLOW_PRESET_{preset.upper()}")
        )

    def flow_pair(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(H, W, 2) float32 flow from grey image ``a`` to ``b``."""
        return self._dis.calc(a, b, None)

    @staticmethod
    def prepare(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(grey uint8, blurred grey float32)`` of one ``(H, W, 3)`` uint8 RGB frame, as
        :meth:`track` makes them (the inputs of :meth:`flow_pair` / :meth:`chain_step`)."""
        grey = _grey_u8(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None])[0]
        return grey, _blur(grey)

    @staticmethod
    def sample(img: np.ndarray, px, py) -> np.ndarray:
        """Bilinear samples (border replicated) of an (H, W[, C]) float32 image at positions
        ``px``, ``py`` of one shape S -> S[ + (C,)]."""
        return _sample(img, px, py)

    def track(self, rgb: torch.Tensor):
        """Chained tracks of every frame-0 pixel of one window.

        Args:
            rgb: ``(T, 3, H, W)`` float in [0, 255].

        Returns:
            ``(flow (T, 2, H, W), vis (T, H, W), conf (T, H, W))`` float32 numpy arrays.
        """
        grey = _grey_u8(rgb)
        blur = np.stack([_blur(g) for g in grey])
        t, h, w = grey.shape
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        px, py = xx.copy(), yy.copy()
        alive = np.ones((h, w), bool)
        err_sum = np.zeros((h, w), np.float32)
        flow = np.zeros((t, 2, h, w), np.float32)
        vis = np.zeros((t, h, w), np.float32)
        conf = np.zeros((t, h, w), np.float32)
        vis[0] = conf[0] = 1.0
        s2 = 2.0 * self.config["conf_sigma"] ** 2
        for k in range(1, t):
            fw = self.flow_pair(grey[k - 1], grey[k])
            bw = self.flow_pair(grey[k], grey[k - 1])
            px, py, err, ok, photo = self.chain_step(fw, bw, px, py, blur[k], blur[0])
            alive &= ok
            err_sum += err
            flow[k, 0], flow[k, 1] = px - xx, py - yy
            vis[k] = alive
            conf[k] = alive * np.exp(-err_sum / s2) * photo
        return flow, vis, conf

    def chain_step(self, fw, bw, px, py, blur_k, ref):
        """One chained step of points at ``(px, py)`` in frame k-1 (arrays of one shape S).

        Args:
            fw: ``(H, W, 2)`` flow from frame k-1 to k.
            bw: ``(H, W, 2)`` flow from frame k to k-1.
            px: x positions in frame k-1.
            py: y positions in frame k-1.
            blur_k: ``(H, W)`` float32 blurred grey frame k (photometric check).
            ref: float32 blurred grey appearance of each point in its query frame (shape S).

        Returns:
            ``(nx, ny, err, ok, photo)``: positions in frame k, squared forward-backward
            error, the step's consistency (forward-backward, inside the image, photometric)
            and the photometric confidence factor (ones when the check is off).
        """
        h, w = fw.shape[:2]
        f = _sample(fw, px, py)  # (S, 2) at the positions in frame k-1
        nx, ny = px + f[..., 0], py + f[..., 1]
        bk = _sample(bw, nx, ny)
        err = ((f + bk) ** 2).sum(-1)
        a, b0 = self.config["fb_alpha"], self.config["fb_beta"]
        ok = err <= a * ((f**2).sum(-1) + (bk**2).sum(-1)) + b0
        ok &= (nx >= -0.5) & (nx <= w - 0.5) & (ny >= -0.5) & (ny <= h - 0.5)
        photo = np.ones(np.shape(px), np.float32)
        photo_tol, photo_sigma = self.config["photo_tol"], self.config["photo_sigma"]
        if photo_tol > 0:  # appearance at the chained position vs the query frame's
            pe = np.abs(_sample(blur_k, nx, ny) - ref)
            ok &= pe <= photo_tol
            photo = np.exp(-0.5 * (pe / photo_sigma) ** 2).astype(np.float32)
        return nx, ny, err, ok, photo

    def __call__(self, batch: dict) -> TeacherOutput:
        """Tracks of every sample of ``batch`` (uses ``batch["rgb"]``)."""
        rgb = batch["rgb"]
        outs = [self.track(rgb[i]) for i in range(rgb.shape[0])]
        return TeacherOutput(*(torch.from_numpy(np.stack([o[j] for o in outs])) for j in range(3)))


class OracleTeacher:
    """The simulator's exact tracks of every frame-0 pixel of the crop (vis: not occluded and
    inside the crop; conf 1). For upper bounds and ablations only."""

    name = "oracle"

    def __init__(self):
        self.config = {}

    def track(self, gt, crop, times_ns):
        """Exact tracks of the crop's frame-0 pixels.

        Args:
            gt: the scene's :class:`~teto_ros.sim.GroundTruth`.
            crop: ``(x0, y0, w, h)`` event crop.
            times_ns: ``(T,)`` frame times (sensor time).

        Returns:
            ``(flow (T, 2, h, w), vis (T, h, w), conf (T, h, w))`` float32 numpy arrays.
        """
        x0, y0, w, h = (int(v) for v in crop)
        times = np.asarray(times_ns, np.int64)
        yy, xx = np.mgrid[0:h, 0:w]
        xy0 = np.stack([xx.ravel() + x0, yy.ravel() + y0], 1).astype(np.float64)
        xy, v = gt.tracks(xy0, int(times[0]), times)  # (Q, T, 2), (Q, T)
        inside = (
            (xy[..., 0] >= x0 - 0.5)
            & (xy[..., 0] < x0 + w - 0.5)
            & (xy[..., 1] >= y0 - 0.5)
            & (xy[..., 1] < y0 + h - 0.5)
        )
        disp = (xy - xy0[:, None, :].astype(np.float32)).reshape(h, w, len(times), 2)
        flow = np.ascontiguousarray(disp.transpose(2, 3, 0, 1), dtype=np.float32)
        vis = np.ascontiguousarray(
            (v & inside).reshape(h, w, -1).transpose(2, 0, 1), dtype=np.float32
        )
        return flow, vis, np.ones_like(vis)

    def __call__(self, batch: dict) -> TeacherOutput:
        """Tracks of every sample of ``batch`` (its ``gt``, ``meta`` crops, ``times_ns``)."""
        outs = []
        for i, (g, meta) in enumerate(zip(batch["gt"], batch["meta"])):
            if not g or g.get("ground_truth") is None:
                raise TeacherError(
                    f"oracle teacher: sample {i} (scene {meta.get('scene')!r}) has no simulator "
                    f"ground truth; use the frames or alltracker teacher for recorded bags"
                )
            outs.append(self.track(g["ground_truth"], meta["crop"], batch["times_ns"][i].numpy()))
        return TeacherOutput(*(torch.from_numpy(np.stack([o[j] for o in outs])) for j in range(3)))


class AllTrackerTeacher:
    """The frozen AllTracker on the batch's RGB frames (paper: the teacher).

    Args:
        checkpoint: local official checkpoint (``{"model": state_dict}``), loaded strictly by
            :func:`teto_ros.models.checkpoint.load_alltracker_checkpoint`.
        iters: refinement iterations K (paper: 4).
        device: ``"cpu"``, ``"cuda"`` or ``"auto"`` (CUDA when available).
        bf16: bfloat16 autocast on CUDA (ignored on CPU).
    """

    name = "alltracker"

    def __init__(self, checkpoint=None, iters: int = 4, device: str = "auto", bf16: bool = True):
        from teto_ros.models.checkpoint import CheckpointError, load_alltracker_checkpoint

        if not checkpoint:
            raise TeacherError(
                "alltracker teacher: give a local AllTracker checkpoint (alltracker.pth or "
                "alltracker_tiny.pth) as teacher.checkpoint (config) or --checkpoint "
                "(teto curate); nothing is downloaded"
            )
        path = Path(checkpoint)
        if not path.is_file():
            raise TeacherError(f"alltracker teacher: checkpoint {path} does not exist")
        if int(iters) < 1:
            raise TeacherError(f"alltracker teacher: iters must be >= 1, got {iters}")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        try:
            model = load_alltracker_checkpoint(path)
        except CheckpointError as exc:
            raise TeacherError(f"alltracker teacher: {exc}") from None
        self.model = model.to(device).eval().requires_grad_(False)
        self.device = torch.device(device)
        self.iters, self.bf16 = int(iters), bool(bf16)
        st = path.stat()
        self.config = {
            "checkpoint": str(path.resolve()),
            "size": st.st_size,
            "mtime_ns": st.st_mtime_ns,
            "iters": self.iters,
        }

    @torch.no_grad()
    def __call__(self, batch: dict) -> TeacherOutput:
        """Tracks of the batch's frame-0 pixels from its ``rgb`` (``(Bt, T, 3, H, W)``)."""
        rgb = batch["rgb"].to(self.device, torch.float32)
        cuda = self.device.type == "cuda"
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda and self.bf16):
            flows, visconfs = self.model.forward_sliding(rgb, iters=self.iters)
        flows, visconfs = flows.float().cpu(), visconfs.float().clamp(0, 1).cpu()
        conf = visconfs[:, :, 1].contiguous()
        return TeacherOutput(flows.contiguous(), (visconfs[:, :, 0] * conf).contiguous(), conf)


class CachedTeacher:
    """Any teacher, with its outputs stored per sample in ``cache_dir`` (``.npz`` keyed by the
    teacher's name and config and the sample's scene, frames and crop); computed once.

    Args:
        teacher: the teacher to cache.
        cache_dir: folder of the cache files (created).
    """

    def __init__(self, teacher, cache_dir):
        self.teacher = teacher
        self.name = teacher.name
        self.config = dict(getattr(teacher, "config", {}))
        self.dir = Path(cache_dir)

    def key(self, meta: dict) -> str:
        """The cache key of one sample."""
        d = {
            "teacher": self.name,
            "config": self.config,
            "scene": meta["scene"],
            "frames": list(meta["frame_indices"]),
            "crop": list(meta["crop"]),
        }
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:20]

    def __call__(self, batch: dict) -> TeacherOutput:
        """Cached outputs, computing (and storing) the missing samples in one teacher call."""
        n = len(batch["meta"])
        paths = [self.dir / f"{self.key(m)}.npz" for m in batch["meta"]]
        got: list = [None] * n
        for i, p in enumerate(paths):
            if p.exists():
                with np.load(p) as z:
                    got[i] = (z["flow"], z["vis"], z["conf"])
        todo = [i for i in range(n) if got[i] is None]
        if todo:
            sub = {k: _take(v, todo) for k, v in batch.items()}
            out = self.teacher(sub)
            for j, i in enumerate(todo):
                got[i] = (out.flow[j].numpy(), out.vis[j].numpy(), out.conf[j].numpy())
                with atomic_file(paths[i]) as f:
                    np.savez(f, flow=got[i][0], vis=got[i][1], conf=got[i][2])
        return TeacherOutput(*(torch.from_numpy(np.stack([g[j] for g in got])) for j in range(3)))


def _blur(grey: np.ndarray) -> np.ndarray:
    """Float32 Gaussian blur (sigma 1 px) of a grey image: the photometric check's input."""
    import cv2

    return cv2.GaussianBlur(grey.astype(np.float32), (0, 0), 1.0)


def _take(v, idx):
    if v is None:
        return None
    if isinstance(v, torch.Tensor):
        return v[idx]
    return [v[i] for i in idx]


TEACHERS = ("alltracker", "frames", "oracle")


def make_teacher(cfg: dict):
    """The teacher a config names.

    Args:
        cfg: ``{"name": "frames" | "oracle" | "alltracker", ...options}``; ``cache_dir``
            (any teacher) wraps it in a :class:`CachedTeacher`. ``frames`` options:
            ``preset``, ``fb_alpha``, ``fb_beta``, ``conf_sigma``; ``alltracker`` options:
            ``checkpoint`` (required), ``iters``, ``device``, ``bf16``.

    Returns:
        A :class:`Teacher`.
    """
    if not isinstance(cfg, dict) or "name" not in cfg:
        raise TeacherError(
            f"teacher config must be a mapping with a 'name' ({', '.join(TEACHERS)}), got {cfg!r}"
        )
    opts = {k: v for k, v in cfg.items() if k not in ("name", "cache_dir")}
    name = cfg["name"]
    try:
        if name == "frames":
            teacher = FramesTeacher(**opts)
        elif name == "oracle":
            teacher = OracleTeacher(**opts)
        elif name == "alltracker":
            teacher = AllTrackerTeacher(**opts)
        else:
            raise TeacherError(f"teacher.name must be one of {', '.join(TEACHERS)}, got {name!r}")
    except TypeError as exc:
        raise TeacherError(f"teacher {name!r}: bad options {sorted(opts)} ({exc})") from None
    if cfg.get("cache_dir"):
        teacher = CachedTeacher(teacher, cfg["cache_dir"])
    return teacher

