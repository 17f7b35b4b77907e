"""Frame-interpolation metrics: PSNR, SSIM, LPIPS (local weights), and their averaging.

- **PSNR** on [0, 1]: ``10 log10(1 / MSE)``, the MSE over all pixels and channels of one
  frame (optionally a pixel mask); identical frames give ``inf`` (capped by ``max_db``).
- **SSIM**: Wang et al. (2004) with an 11x11 Gaussian window (sigma 1.5), K1 = 0.01,
  K2 = 0.03, data range 1, population (not sample) covariances, computed per channel on
  RGB and averaged over channels, the map averaged over the interior (the 5 px border where
  the window leaves the image is cropped). This is scikit-image's
  ``structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
  data_range=1, channel_axis=2)``, the variant most VFI papers report. ``channels="y"``
  computes it on the BT.601 luma instead.
- **LPIPS** (Zhang et al. 2018, v0.1, AlexNet): :class:`LPIPS` is written here (the ``lpips``
  package needs torchvision); it loads the backbone from a local torchvision AlexNet state
  dict (``alexnet-owt-7be5be79.pth`` layout, ``features.*``) and the linear heads from the
  ``lpips`` package's ``weights/v0.1/alex.pth`` (``lin0.model.1.weight`` ...), strictly, and
  refuses to run without them.

- **FID** (:class:`FID`): pytorch-fid's Inception-v3 variant (written here), weights from a
  local ``pt_inception-2015-12-05-6726825d.pth``, 2048-d pool features of frames resized to
  299x299 (bilinear), Fréchet distance of their Gaussians.

Averaging (:func:`average`): ``per_sample`` (every frame counts once) or ``per_sequence``
(the mean of each sequence's mean), as published protocols differ.
"""

from __future__ import annotations

import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

__all__ = ["MetricError", "psnr", "ssim", "average", "LPIPS", "FID", "fid_from_stats"]

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1, SSIM_K2 = 0.01, 0.03


class MetricError(ValueError):
    """Bad metric input (shapes, dtypes) or missing / wrong weights."""


def _unit(img, what: str) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    if np.issubdtype(a.dtype, np.floating):
        return a.astype(np.float64)
    raise MetricError(f"{what}: expected uint8 or float images on [0, 1], got {a.dtype}")


def _pair(a, b, what: str) -> tuple[np.ndarray, np.ndarray]:
    x, y = _unit(a, what), _unit(b, what)
    if x.shape != y.shape:
        raise MetricError(f"{what}: image shapes differ: {x.shape} and {y.shape}")
    if x.ndim == 2:
        x, y = x[:, :, None], y[:, :, None]
    if x.ndim != 3:
        raise MetricError(f"{what}: expected (H, W) or (H, W, C) images, got {x.shape}")
    return x, y


def psnr(pred, target, mask=None, max_db: float = 100.0) -> float:
    """PSNR (dB) of two frames on [0, 1] (uint8 frames are divided by 255).

    Args:
        pred: (H, W[, C]) uint8 or float frame.
        target: the reference, same shape.
        mask: optional (H, W) bool: only these pixels count.
        max_db: the value for identical frames.

    Returns:
        The PSNR in dB.
    """
    x, y = _pair(pred, target, "psnr")
    d = (x - y) ** 2
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != x.shape[:2]:
            raise MetricError(
                f"psnr: mask shape {m.shape} does not match the images {x.shape[:2]}"
            )
        if not m.any():
            raise MetricError("psnr: the mask selects no pixel")
        d = d[m]
    mse = float(np.mean(d))
    return max_db if mse <= 10.0 ** (-max_db / 10.0) else float(-10.0 * np.log10(mse))


def ssim(pred, target, channels: str = "rgb") -> float:
    """SSIM of two frames (the variant in the module docstring).

    Args:
        pred: (H, W[, 3]) uint8 or float frame on [0, 1].
        target: the reference, same shape (at least 11x11).
        channels: ``"rgb"`` (per channel, averaged) or ``"y"`` (BT.601 luma).

    Returns:
        The mean SSIM.
    """
    import cv2

    x, y = _pair(pred, target, "ssim")
    if channels == "y":
        if x.shape[2] == 3:
            w = np.array([0.299, 0.587, 0.114])
            x, y = (x @ w)[:, :, None], (y @ w)[:, :, None]
    elif channels != "rgb":
        raise MetricError(f"ssim: channels must be 'rgb' or 'y', got {channels!r}")
    h, w_ = x.shape[:2]
    if min(h, w_) < SSIM_WINDOW:
        raise MetricError(f"ssim: images of {w_}x{h} are smaller than the {SSIM_WINDOW}px window")
    c1, c2 = SSIM_K1**2, SSIM_K2**2
    k = (SSIM_WINDOW, SSIM_WINDOW)

    def blur(a):
        return cv2.GaussianBlur(a, k, SSIM_SIGMA, borderType=cv2.BORDER_REFLECT)

    r = SSIM_WINDOW // 2
    vals = []
    for c in range(x.shape[2]):
        a, b = x[:, :, c], y[:, :, c]
        mx, my = blur(a), blur(b)
        sxx = blur(a * a) - mx * mx
        syy = blur(b * b) - my * my
        sxy = blur(a * b) - mx * my
        m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        vals.append(float(m[r:-r, r:-r].mean()))
    return float(np.mean(vals))


def average(values, sequences=None, mode: str = "per_sample") -> float:
    """Average per-frame metric values.

    Args:
        values: per-frame values.
        sequences: the sequence id of each value (needed for ``per_sequence``).
        mode: ``"per_sample"`` (plain mean) or ``"per_sequence"`` (mean of sequence means).

    Returns:
        The average (NaN for no values).
    """
    v = np.asarray(list(values), np.float64)
    if v.size == 0:
        return float("nan")
    if mode == "per_sample":
        return float(v.mean())
    if mode != "per_sequence":
        raise MetricError(f"average: mode must be 'per_sample' or 'per_sequence', got {mode!r}")
    if sequences is None or len(sequences) != v.size:
        raise MetricError("average: per_sequence needs one sequence id per value")
    groups: dict = defaultdict(list)
    for s, x in zip(sequences, v.tolist()):
        groups[s].append(x)
    return float(np.mean([np.mean(g) for g in groups.values()]))


# ------------------------------------------------------------------------------ LPIPS

_ALEX_CONVS = [  # (features index, in, out, kernel, stride, padding); ReLU after each
    (0, 3, 64, 11, 4, 2),
    (3, 64, 192, 5, 1, 2),
    (6, 192, 384, 3, 1, 1),
    (8, 384, 256, 3, 1, 1),
    (10, 256, 256, 3, 1, 1),
]
_LPIPS_SHIFT = (-0.030, -0.088, -0.188)
_LPIPS_SCALE = (0.458, 0.448, 0.450)


def _load_state(path, what: str, metric: str = "LPIPS", source: str = "a local file") -> dict:
    """A metric network's state dict from a local file (``weights_only=True``), or a
    :class:`MetricError` naming the metric, the file and what is wrong with it."""
    from teto_ros.io.weights import WeightsFileError, load_weights_only

    if path is None or str(path) == "":
        raise MetricError(
            f"{metric}: {what} weights are needed ({source}); none given. Nothing is downloaded."
        )
    p = Path(path)
    try:
        state = load_weights_only(p)
    except FileNotFoundError:
        raise MetricError(f"{metric}: {what} weights {p} not found") from None
    except WeightsFileError as exc:
        raise MetricError(f"{metric}: cannot read {what} weights {exc}") from None
    if not isinstance(state, dict):
        raise MetricError(f"{metric}: {p} holds a {type(state).__name__}, not a state dict")
    return state


def _check_keys(state: dict, want: dict, path) -> None:
    missing = sorted(set(want) - set(state))
    if missing:
        raise MetricError(
            f"LPIPS: {path} lacks key(s) {', '.join(missing[:6])}"
            + (" ..." if len(missing) > 6 else "")
        )
    for k, shape in want.items():
        if tuple(state[k].shape) != shape:
            raise MetricError(
                f"LPIPS: {path}: {k} has shape {tuple(state[k].shape)}, expected {shape}"
            )


class LPIPS:
    """LPIPS v0.1 with the AlexNet backbone, from local weight files.

    Args:
        backbone: path of a torchvision AlexNet state dict (``features.N.weight/bias``; other
            keys such as ``classifier.*`` are ignored).
        heads: path of the ``lpips`` package's ``alex.pth`` (``linL.model.1.weight``,
            shapes (1, C_L, 1, 1)).
        device: torch device.
    """

    def __init__(self, backbone, heads, device: str = "cpu") -> None:
        import torch

        bb = _load_state(backbone, "AlexNet backbone")
        want = {}
        for idx, cin, cout, k, _, _ in _ALEX_CONVS:
            want[f"features.{idx}.weight"] = (cout, cin, k, k)
            want[f"features.{idx}.bias"] = (cout,)
        _check_keys(bb, want, backbone)
        hd = _load_state(heads, "LPIPS linear-head")
        hwant = {f"lin{i}.model.1.weight": (1, c[2], 1, 1) for i, c in enumerate(_ALEX_CONVS)}
        _check_keys(hd, hwant, heads)
        extra = sorted(set(hd) - set(hwant))
        if extra:
            raise MetricError(f"LPIPS: {heads} has unexpected key(s) {', '.join(extra[:6])}")
        self.device = torch.device(device)
        self.convs = [
            (
                bb[f"features.{i}.weight"].float().to(self.device),
                bb[f"features.{i}.bias"].float().to(self.device),
                s,
                p,
            )
            for i, _, _, _, s, p in _ALEX_CONVS
        ]
        self.heads = [
            hd[f"lin{i}.model.1.weight"].float().to(self.device) for i in range(len(_ALEX_CONVS))
        ]
        self.shift = torch.tensor(_LPIPS_SHIFT, device=self.device).view(1, 3, 1, 1)
        self.scale = torch.tensor(_LPIPS_SCALE, device=self.device).view(1, 3, 1, 1)

    def _features(self, x):
        import torch.nn.functional as F

        feats = []
        x = (x - self.shift) / self.scale
        for j, (w, b, s, p) in enumerate(self.convs):
            if j in (1, 2):  # max-pool 3/2 before conv2 and conv3 (torchvision AlexNet)
                x = F.max_pool2d(x, 3, 2)
            x = F.relu(F.conv2d(x, w, b, stride=s, padding=p))
            feats.append(x)
        return feats

    def __call__(self, pred, target) -> float:
        """LPIPS distance of two (H, W, 3) frames (uint8, or float on [0, 1])."""
        import torch

        x, y = _pair(pred, target, "lpips")
        if x.shape[2] != 3:
            raise MetricError(f"lpips: expects RGB frames, got {x.shape[2]} channel(s)")

        def tens(a):
            return (
                torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None]
                .float()
                .to(self.device)
                * 2.0
                - 1.0
            )

        with torch.no_grad():
            fx, fy = self._features(tens(x)), self._features(tens(y))
            total = 0.0
            for a, b, lin in zip(fx, fy, self.heads):
                na = a / (a.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
                nb = b / (b.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
                d = torch.nn.functional.conv2d((na - nb) ** 2, lin)
                total += float(d.mean())
        return total


# ------------------------------------------------------------------------------ FID


def _inception_modules():
    """The FID Inception-v3 (pytorch-fid's ``FIDInceptionA/C/E`` variant of torchvision's
    Inception v3), as torch modules named like the ``pt_inception-2015-12-05`` weight file."""
    import torch
    import torch.nn.functional as F
    from torch import nn

    class Conv(nn.Module):  # BasicConv2d: conv (no bias) + BN (eps 1e-3) + ReLU
        def __init__(self, cin, cout, **kw):
            super().__init__()
            self.conv = nn.Conv2d(cin, cout, bias=False, **kw)
            self.bn = nn.BatchNorm2d(cout, eps=0.001)

        def forward(self, x):
            return F.relu(self.bn(self.conv(x)))

    def avg(x):
        return F.avg_pool2d(x, 3, 1, 1, count_include_pad=False)

    class A(nn.Module):
        def __init__(self, cin, pool):
            super().__init__()
            self.branch1x1 = Conv(cin, 64, kernel_size=1)
            self.branch5x5_1 = Conv(cin, 48, kernel_size=1)
            self.branch5x5_2 = Conv(48, 64, kernel_size=5, padding=2)
            self.branch3x3dbl_1 = Conv(cin, 64, kernel_size=1)
            self.branch3x3dbl_2 = Conv(64, 96, kernel_size=3, padding=1)
            self.branch3x3dbl_3 = Conv(96, 96, kernel_size=3, padding=1)
            self.branch_pool = Conv(cin, pool, kernel_size=1)

        def forward(self, x):
            b5 = self.branch5x5_2(self.branch5x5_1(x))
            bd = self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x)))
            return torch.cat([self.branch1x1(x), b5, bd, self.branch_pool(avg(x))], 1)

    class B(nn.Module):
        def __init__(self, cin):
            super().__init__()
            self.branch3x3 = Conv(cin, 384, kernel_size=3, stride=2)
            self.branch3x3dbl_1 = Conv(cin, 64, kernel_size=1)
            self.branch3x3dbl_2 = Conv(64, 96, kernel_size=3, padding=1)
            self.branch3x3dbl_3 = Conv(96, 96, kernel_size=3, stride=2)

        def forward(self, x):
            bd = self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x)))
            return torch.cat([self.branch3x3(x), bd, F.max_pool2d(x, 3, 2)], 1)

    class C(nn.Module):
        def __init__(self, cin, c7):
            super().__init__()
            self.branch1x1 = Conv(cin, 192, kernel_size=1)
            self.branch7x7_1 = Conv(cin, c7, kernel_size=1)
            self.branch7x7_2 = Conv(c7, c7, kernel_size=(1, 7), padding=(0, 3))
            self.branch7x7_3 = Conv(c7, 192, kernel_size=(7, 1), padding=(3, 0))
            self.branch7x7dbl_1 = Conv(cin, c7, kernel_size=1)
            self.branch7x7dbl_2 = Conv(c7, c7, kernel_size=(7, 1), padding=(3, 0))
            self.branch7x7dbl_3 = Conv(c7, c7, kernel_size=(1, 7), padding=(0, 3))
            self.branch7x7dbl_4 = Conv(c7, c7, kernel_size=(7, 1), padding=(3, 0))
            self.branch7x7dbl_5 = Conv(c7, 192, kernel_size=(1, 7), padding=(0, 3))
            self.branch_pool = Conv(cin, 192, kernel_size=1)

        def forward(self, x):
            b7 = self.branch7x7_3(self.branch7x7_2(self.branch7x7_1(x)))
            bd = x
            for i in range(1, 6):
                bd = getattr(self, f"branch7x7dbl_{i}")(bd)
            return torch.cat([self.branch1x1(x), b7, bd, self.branch_pool(avg(x))], 1)

    class D(nn.Module):
        def __init__(self, cin):
            super().__init__()
            self.branch3x3_1 = Conv(cin, 192, kernel_size=1)
            self.branch3x3_2 = Conv(192, 320, kernel_size=3, stride=2)
            self.branch7x7x3_1 = Conv(cin, 192, kernel_size=1)
            self.branch7x7x3_2 = Conv(192, 192, kernel_size=(1, 7), padding=(0, 3))
            self.branch7x7x3_3 = Conv(192, 192, kernel_size=(7, 1), padding=(3, 0))
            self.branch7x7x3_4 = Conv(192, 192, kernel_size=3, stride=2)

        def forward(self, x):
            b3 = self.branch3x3_2(self.branch3x3_1(x))
            b7 = x
            for i in range(1, 5):
                b7 = getattr(self, f"branch7x7x3_{i}")(b7)
            return torch.cat([b3, b7, F.max_pool2d(x, 3, 2)], 1)

    class E(nn.Module):
        def __init__(self, cin, max_pool):
            super().__init__()
            self.max_pool = max_pool  # FIDInceptionE_2 (Mixed_7c) pools with max, E_1 with avg
            self.branch1x1 = Conv(cin, 320, kernel_size=1)
            self.branch3x3_1 = Conv(cin, 384, kernel_size=1)
            self.branch3x3_2a = Conv(384, 384, kernel_size=(1, 3), padding=(0, 1))
            self.branch3x3_2b = Conv(384, 384, kernel_size=(3, 1), padding=(1, 0))
            self.branch3x3dbl_1 = Conv(cin, 448, kernel_size=1)
            self.branch3x3dbl_2 = Conv(448, 384, kernel_size=3, padding=1)
            self.branch3x3dbl_3a = Conv(384, 384, kernel_size=(1, 3), padding=(0, 1))
            self.branch3x3dbl_3b = Conv(384, 384, kernel_size=(3, 1), padding=(1, 0))
            self.branch_pool = Conv(cin, 192, kernel_size=1)

        def forward(self, x):
            b3 = self.branch3x3_1(x)
            b3 = torch.cat([self.branch3x3_2a(b3), self.branch3x3_2b(b3)], 1)
            bd = self.branch3x3dbl_2(self.branch3x3dbl_1(x))
            bd = torch.cat([self.branch3x3dbl_3a(bd), self.branch3x3dbl_3b(bd)], 1)
            p = F.max_pool2d(x, 3, 1, 1) if self.max_pool else avg(x)
            return torch.cat([self.branch1x1(x), b3, bd, self.branch_pool(p)], 1)

    class FIDInception(nn.Module):
        def __init__(self):
            super().__init__()
            self.Conv2d_1a_3x3 = Conv(3, 32, kernel_size=3, stride=2)
            self.Conv2d_2a_3x3 = Conv(32, 32, kernel_size=3)
            self.Conv2d_2b_3x3 = Conv(32, 64, kernel_size=3, padding=1)
            self.Conv2d_3b_1x1 = Conv(64, 80, kernel_size=1)
            self.Conv2d_4a_3x3 = Conv(80, 192, kernel_size=3)
            self.Mixed_5b, self.Mixed_5c, self.Mixed_5d = A(192, 32), A(256, 64), A(288, 64)
            self.Mixed_6a = B(288)
            self.Mixed_6b, self.Mixed_6c = C(768, 128), C(768, 160)
            self.Mixed_6d, self.Mixed_6e = C(768, 160), C(768, 192)
            self.Mixed_7a = D(768)
            self.Mixed_7b, self.Mixed_7c = E(1280, False), E(2048, True)

        def forward(self, x):  # x: B,3,H,W on [0, 1] -> B,2048 pool features
            x = F.interpolate(x, size=(299, 299), mode="bilinear", align_corners=False)
            x = 2.0 * x - 1.0
            x = self.Conv2d_2b_3x3(self.Conv2d_2a_3x3(self.Conv2d_1a_3x3(x)))
            x = F.max_pool2d(x, 3, 2)
            x = F.max_pool2d(self.Conv2d_4a_3x3(self.Conv2d_3b_1x1(x)), 3, 2)
            for name in ("5b", "5c", "5d", "6a", "6b", "6c", "6d", "6e", "7a", "7b", "7c"):
                x = getattr(self, f"Mixed_{name}")(x)
            return F.adaptive_avg_pool2d(x, 1).flatten(1)

    return FIDInception


def fid_from_stats(mu1, sigma1, mu2, sigma2) -> float:
    """Fréchet distance of two Gaussians: ``|mu1 - mu2|^2 + Tr(S1 + S2 - 2 (S1 S2)^1/2)``.

    Args:
        mu1: (D,) mean of the first set's features.
        sigma1: (D, D) covariance.
        mu2: second mean.
        sigma2: second covariance.

    Returns:
        The distance.
    """
    from scipy import linalg

    mu1, mu2 = np.atleast_1d(mu1).astype(np.float64), np.atleast_1d(mu2).astype(np.float64)
    s1, s2 = np.atleast_2d(sigma1).astype(np.float64), np.atleast_2d(sigma2).astype(np.float64)
    # a singular product (few samples against many features) is expected and handled below;
    # the result equals pytorch-fid's, so only its LinAlgWarning on stderr is silenced
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", linalg.LinAlgWarning)
        covmean = linalg.sqrtm(s1 @ s2)
    if not np.isfinite(covmean).all():  # singular product: offset the diagonals (pytorch-fid)
        off = np.eye(s1.shape[0]) * 1e-6
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", linalg.LinAlgWarning)
            covmean = linalg.sqrtm((s1 + off) @ (s2 + off))
    covmean = np.real(covmean)
    d = mu1 - mu2
    return float(d @ d + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(covmean))


class FID:
    """FID with the pytorch-fid Inception-v3 weights from a local file.

    Args:
        weights: path of ``pt_inception-2015-12-05-6726825d.pth`` (the pytorch-fid file;
            its ``fc.*`` classifier keys are ignored); loaded strictly with
            ``weights_only=True``. Nothing is downloaded.
        device: torch device.
    """

    def __init__(self, weights, device: str = "cpu") -> None:
        import torch

        state = _load_state(
            weights, "Inception", "FID",
            "a local file, pytorch-fid's pt_inception-2015-12-05-6726825d.pth",
        )
        p = Path(weights)
        state = {
            k: v
            for k, v in state.items()
            if not k.startswith(("fc.", "AuxLogits.")) and not k.endswith("num_batches_tracked")
        }
        self.model = _inception_modules()()
        want = {k for k in self.model.state_dict() if not k.endswith("num_batches_tracked")}
        missing, extra = sorted(want - set(state)), sorted(set(state) - want)
        if missing or extra:
            raise MetricError(
                f"FID: {p} does not hold the FID Inception: missing "
                f"{missing[:4]}, unexpected {extra[:4]}"
            )
        for k in want:
            if tuple(state[k].shape) != tuple(self.model.state_dict()[k].shape):
                raise MetricError(
                    f"FID: {p}: {k} has shape {tuple(state[k].shape)}, expected "
                    f"{tuple(self.model.state_dict()[k].shape)}"
                )
        self.model.load_state_dict(state, strict=False)
        self.device = torch.device(device)
        self.model.eval().to(self.device)

    def features(self, frames, batch: int = 8) -> np.ndarray:
        """(N, 2048) pool features of (H, W, 3) frames (uint8 or float on [0, 1])."""
        import torch

        out = []
        frames = list(frames)
        with torch.no_grad():
            for i in range(0, len(frames), batch):
                x = np.stack([_unit(f, "fid") for f in frames[i : i + batch]])
                if x.ndim != 4 or x.shape[3] != 3:
                    raise MetricError(f"fid: expects (H, W, 3) frames, got {x.shape[1:]}")
                t = torch.from_numpy(x.transpose(0, 3, 1, 2)).float().to(self.device)
                out.append(self.model(t).cpu().numpy())
        return np.concatenate(out).astype(np.float64)

    def __call__(self, frames_a, frames_b) -> float:
        """FID between two sets of frames (at least two each)."""
        fa, fb = self.features(frames_a), self.features(frames_b)
        if fa.shape[0] < 2 or fb.shape[0] < 2:
            raise MetricError("fid: needs at least two frames per set")
        return fid_from_stats(
            fa.mean(0), np.cov(fa, rowvar=False), fb.mean(0), np.cov(fb, rowvar=False)
        )
