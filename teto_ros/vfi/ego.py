"""Ego-motion compensation of splat's event flow (``docs/vfi.md``, step 5, moving camera).

With a moving camera most of the image moves with the camera. The event flow there is
noisy: DIS on event images has nothing to match in flat or sparsely textured regions, and
its patches smear the motion of independently moving objects onto the background around
them. The background's motion is nearly a global map, though, so it is fitted and used:

1. **Dominant motion**: an affine map fitted robustly (RANSAC, :func:`fit_affine`) to the
   event flow sampled on a regular grid, for the whole interval (0 -> 1, 1 -> 0) and for
   each target time (0 -> t, 1 -> t).
2. **Ego-compensated motion mask** (:func:`ego_mask`): the pixels of a frame whose event
   flow departs from the fitted map (by more than ``max(1 px, 10 %)`` of the map's motion)
   *and* whose own flow explains the other frame better than the map does (the 7x7 mean
   absolute grey difference after warping the other frame by the map is more than
   ``PHOTO_MARGIN`` levels above the one after warping it by the event flow): the
   independently moving objects. The second test keeps the background where only the event
   flow is wrong (flat regions, where both warps agree, and the smear around the objects,
   where the map explains the frames).
3. **Background flow**: every pixel further than ``KEEP_FIELD_PX`` DIS field pixels from the
   mask moves by the fitted map instead of along its event flow
   (:func:`~teto_ros.vfi.splat_kernels.splat_frame`'s ``models`` / ``follow``); the objects
   and their surroundings keep the event flow, which follows them (within the DIS patch
   footprint, where the flow mixes both motions, neither is trusted more).

The mask is computed at a width of at most ``MASK_WIDTH`` px (the tests are local and the
mask is then dilated by more than the downscaling).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from teto_ros.vfi.splat_kernels import affine_flow

__all__ = ["EgoMotion", "fit_affine", "ego_mask", "ego_motion"]

FIT_POINTS = 2500  # flow samples per fit (a regular grid over the image)
RANSAC_PX = 1.0  # inlier distance of the fit, px at 320 px wide (scaled with the width)
MIN_INLIERS = 0.15  # below this inlier fraction there is no dominant motion: no compensation
RESIDUAL = (1.0, 0.1)  # departs from the map: by more than max(1 px, 10 % of the map's motion)
PHOTO_BOX = 7  # window (px at MASK_WIDTH) of the photometric test
PHOTO_MARGIN = 3.0  # grey levels (0..255) by which the event flow must explain the frame better
KEEP_FIELD_PX = 5  # event flow kept within this many DIS field pixels of the mask
MASK_WIDTH = 320  # the mask is computed at a width of at most this


@dataclass
class EgoMotion:
    """The fitted background motion of an interval and where it is used.

    Attributes:
        models0: (K, 2, 3) float64, affine maps of frame 0's pixels to each target.
        models1: (K, 2, 3), frame 1's pixels to each target.
        mask0: (H, W) bool, the ego-compensated motion mask of frame 0 (moving objects).
        mask1: the same for frame 1.
        follow0: (H, W) bool, frame 0's pixels that move by the map (far from ``mask0``).
        follow1: the same for frame 1.
    """

    models0: np.ndarray
    models1: np.ndarray
    mask0: np.ndarray
    mask1: np.ndarray
    follow0: np.ndarray
    follow1: np.ndarray


def fit_affine(flow: np.ndarray, points: int = FIT_POINTS, thresh_px: float | None = None):
    """The dominant affine motion of a flow field (RANSAC on a regular grid of samples).

    Args:
        flow: (H, W, 2) flow (dx, dy) in px.
        points: about this many samples.
        thresh_px: RANSAC inlier distance (None: ``RANSAC_PX`` scaled to the width).

    Returns:
        The 2x3 float64 map ``p -> A @ (x, y, 1)`` of the inliers, or None when no map
        holds for ``MIN_INLIERS`` of the samples (or the flow is not finite there).
    """
    h, w = flow.shape[:2]
    step = max(1, int(np.sqrt(h * w / max(1, points))))
    ys, xs = np.mgrid[step // 2 : h : step, step // 2 : w : step]
    f = flow[ys, xs].reshape(-1, 2).astype(np.float32)
    src = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
    ok = np.isfinite(f).all(axis=1)
    if ok.sum() < 3:
        return None
    src, dst = src[ok], src[ok] + f[ok]
    thr = RANSAC_PX * max(1.0, w / 320.0) if thresh_px is None else float(thresh_px)
    model, inl = cv2.estimateAffine2D(
        src, dst, method=cv2.RANSAC, ransacReprojThreshold=thr, maxIters=2000,
        confidence=0.995, refineIters=10,
    )
    if model is None or inl is None or float(inl.mean()) < MIN_INLIERS:
        return None
    return model.astype(np.float64)


def _grey(img: np.ndarray) -> np.ndarray:
    g = np.asarray(img, np.float32)
    return g.mean(axis=2) if g.ndim == 3 else g


def ego_mask(i0: np.ndarray, i1: np.ndarray, f01: np.ndarray, model: np.ndarray) -> np.ndarray:
    """The ego-compensated motion mask of frame 0 (module docstring, step 2), at the
    resolution of the inputs.

    Args:
        i0: frame 0, (H, W, C) or (H, W), on [0, 255].
        i1: frame 1.
        f01: (H, W, 2) event flow frame 0 -> frame 1.
        model: 2x3 affine map frame 0 -> frame 1 (the dominant motion).

    Returns:
        (H, W) bool: the pixels that move independently of the dominant motion.
    """
    h, w = f01.shape[:2]
    mf = affine_flow(model, h, w)
    res = np.linalg.norm(f01 - mf, axis=2)
    depart = res > np.maximum(RESIDUAL[0], RESIDUAL[1] * np.linalg.norm(mf, axis=2))
    g0, g1 = _grey(i0), _grey(i1)
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    box = (PHOTO_BOX, PHOTO_BOX)

    def err(flow):
        warped = cv2.remap(g1, gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        return cv2.blur(np.abs(g0 - warped), box)

    own = err(np.asarray(f01, np.float32))
    mask = depart & (err(mf) > own + PHOTO_MARGIN)
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0


def _down(img: np.ndarray, f: int) -> np.ndarray:
    if f == 1:
        return np.asarray(img, np.float32)
    h, w = img.shape[:2]
    return cv2.resize(np.asarray(img, np.float32), (w // f, h // f), interpolation=cv2.INTER_AREA)


def _scaled(model: np.ndarray, f: int) -> np.ndarray:
    """The map of ``model`` in coordinates downscaled by ``f`` (pixel centres kept)."""
    s = np.array([[f, 0.0, (f - 1) / 2.0], [0.0, f, (f - 1) / 2.0], [0.0, 0.0, 1.0]])
    si = np.linalg.inv(s)
    return (si @ np.vstack([model, [0.0, 0.0, 1.0]]) @ s)[:2]


def ego_motion(
    i0: np.ndarray,
    i1: np.ndarray,
    f0t: np.ndarray,
    f1t: np.ndarray,
    f01: np.ndarray,
    f10: np.ndarray,
    keep_px: float,
) -> EgoMotion | None:
    """The ego-motion compensation of an interval (module docstring).

    Args:
        i0: frame 0, (H, W, C) float32 on [0, 255].
        i1: frame 1.
        f0t: (K, H, W, 2) event flow frame 0 -> each target.
        f1t: (K, H, W, 2) frame 1 -> each target.
        f01: (H, W, 2) frame 0 -> frame 1.
        f10: (H, W, 2) frame 1 -> frame 0.
        keep_px: the pixels within this distance (px) of a mask keep their event flow.

    Returns:
        :class:`EgoMotion`, or None when some flow has no dominant affine motion.
    """
    h, w = f01.shape[:2]
    fits = [fit_affine(f01), fit_affine(f10)]
    fits += [fit_affine(f) for f in f0t] + [fit_affine(f) for f in f1t]
    if any(m is None for m in fits):
        return None
    k = len(f0t)
    a01, a10 = fits[0], fits[1]
    f = max(1, -(-w // MASK_WIDTH))  # ceil(w / MASK_WIDTH)
    d0, d1, e01, e10 = _down(i0, f), _down(i1, f), _down(f01, f) / f, _down(f10, f) / f
    masks, follow = [], []
    ker_r = max(1, int(round(keep_px / f)))
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ker_r + 1, 2 * ker_r + 1))
    for a, b, flow, model in ((d0, d1, e01, a01), (d1, d0, e10, a10)):
        m = ego_mask(a, b, flow, _scaled(model, f))
        near = cv2.dilate(m.astype(np.uint8), ker)
        if f > 1:
            m = cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
            near = cv2.resize(near, (w, h), interpolation=cv2.INTER_NEAREST)
        masks.append(m > 0)
        follow.append(near == 0)
    return EgoMotion(
        np.stack(fits[2 : 2 + k]), np.stack(fits[2 + k :]), masks[0], masks[1], follow[0],
        follow[1],
    )
