"""Object-Adherent Trajectory Score (OATS), exactly as the TETO paper's appendix defines it.

For queries ``j`` with predicted positions ``T_j^t`` and predicted visibility, object masks
``O_j^t`` (the mask, at frame t, of the object the query started on) and thresholds
``δ ∈ {0, 1, 2, 4, 8, 16}`` px::

    OATS_δ = 1/|Q| Σ_j 1/|V_j| Σ_{t ∈ V_j} 1[ d(T_j^t, O_j^t) <= δ ]

``V_j`` = the frames the *prediction* marks visible (from the query frame on, the query frame
included; visibility itself is not scored), ``d`` = Euclidean distance to the nearest mask
pixel. The appendix implements ``d <= δ`` as "the point falls inside the mask dilated by a
disk of radius δ"; here the point is rounded to its pixel and the exact Euclidean distance
transform of the mask is compared with δ, which is the same test (a pixel is in the disk
dilation iff its distance to the mask is <= δ). A point outside the image or on a frame where
the object has no mask pixel counts as off the object (distance ∞), as the formula says;
``empty_mask="skip"`` drops such frames from ``V_j`` instead. Queries with an empty ``V_j``
are left out of the mean (their count is reported). ``OATS_avg`` is the mean over the six
thresholds.

Queries come from the event motion mask ∩ object mask at the query frame
(:func:`oats_queries`). Object masks are label images (0 = no object, k > 0 = object k): one
PNG per frame (:func:`load_label_pngs`, e.g. from a segmentation model) or the simulator's
layers (:func:`sim_label_maps`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy import ndimage

__all__ = ["OATS_THRESHOLDS", "OatsError", "oats", "oats_queries", "load_label_pngs",
           "sim_label_maps", "mask_distance"]

#: the appendix's thresholds Δ (pixels)
OATS_THRESHOLDS = (0, 1, 2, 4, 8, 16)


class OatsError(ValueError):
    """Arrays of wrong or mismatched shapes, or unreadable mask files."""


def mask_distance(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance (px) from every pixel to the nearest True pixel of ``mask``.

    Args:
        mask: (H, W) bool.

    Returns:
        (H, W) float64; 0 on the mask, ``inf`` everywhere when the mask is empty.
    """
    mask = np.asarray(mask, bool)
    if not mask.any():
        return np.full(mask.shape, np.inf)
    return ndimage.distance_transform_edt(~mask)


def oats_queries(event_mask, labels, n: int | None = None, seed: int = 0):
    """Query points from the event motion mask ∩ object masks at the query frame.

    Args:
        event_mask: (H, W) bool, the event motion mask at the query frame.
        labels: (H, W) int object labels at the query frame (0 = no object).
        n: how many to draw uniformly without replacement (None: every pixel).
        seed: random seed for the draw.

    Returns:
        ``(xy (Q, 2) float64 pixel centres, object_ids (Q,) int64)``.
    """
    event_mask = np.asarray(event_mask, bool)
    labels = np.asarray(labels)
    if event_mask.shape != labels.shape:
        raise OatsError(f"oats_queries: event mask {event_mask.shape} != labels {labels.shape}")
    ys, xs = np.nonzero(event_mask & (labels > 0))
    if n is not None and n < xs.shape[0]:
        pick = np.sort(np.random.default_rng(seed).choice(xs.shape[0], int(n), replace=False))
        ys, xs = ys[pick], xs[pick]
    xy = np.stack([xs, ys], axis=1).astype(np.float64)
    return xy, labels[ys, xs].astype(np.int64)


def oats(tracks, pred_visible, labels, object_ids, query_frames=None,
         thresholds=OATS_THRESHOLDS, empty_mask: str = "fail") -> dict:
    """OATS of one clip.

    Args:
        tracks: (Q, T, 2) predicted (x, y) in pixels.
        pred_visible: (Q, T) bool predicted visibility.
        labels: (T, H, W) int object label maps (0 = no object), or a sequence of T maps.
        object_ids: (Q,) the object each query started on (> 0).
        query_frames: (Q,) frame of each query (default 0): frames before it are not scored.
        thresholds: the δ values in pixels.
        empty_mask: ``"fail"`` (the formula: no mask pixel = off the object) or ``"skip"``.

    Returns:
        ``{"oats_0", ..., "oats_16", "oats_avg", "per_query": {δ: list}, "n_queries",
        "n_scored_queries", "n_points", "n_empty_mask"}`` (NaN when nothing is scored).
    """
    tr = np.asarray(tracks, np.float64)
    if tr.ndim != 3 or tr.shape[-1] != 2:
        raise OatsError(f"oats: tracks must be (Q, T, 2), got {tr.shape}")
    q, t = tr.shape[:2]
    vis = np.asarray(pred_visible, bool)
    if vis.shape != (q, t):
        raise OatsError(f"oats: pred_visible shape {vis.shape} != (Q, T) = {(q, t)}")
    if len(labels) != t:
        raise OatsError(f"oats: {len(labels)} label maps for {t} frames")
    obj = np.asarray(object_ids, np.int64).reshape(-1)
    if obj.shape[0] != q:
        raise OatsError(f"oats: {obj.shape[0]} object ids for {q} queries")
    qf = np.zeros(q, np.int64) if query_frames is None else \
        np.asarray(query_frames, np.int64).reshape(-1)
    if qf.shape[0] != q or (q and (qf.min() < 0 or qf.max() >= t)):
        raise OatsError(f"oats: query_frames must be {q} frame numbers in [0, {t - 1}]")
    if empty_mask not in ("fail", "skip"):
        raise OatsError(f"oats: empty_mask must be 'fail' or 'skip', got {empty_mask!r}")
    scored = vis & (np.arange(t)[None, :] >= qf[:, None])
    dist = np.full((q, t), np.inf)
    empty = np.zeros((q, t), bool)
    for f in range(t):
        lab = np.asarray(labels[f])
        if lab.ndim != 2:
            raise OatsError(f"oats: label map {f} has shape {lab.shape}, expected (H, W)")
        h, w = lab.shape
        rows = np.flatnonzero(scored[:, f])
        if rows.size == 0:
            continue
        px = np.rint(tr[rows, f, 0])
        py = np.rint(tr[rows, f, 1])
        inside = np.isfinite(px) & np.isfinite(py) & (px >= 0) & (px < w) & (py >= 0) & (py < h)
        for k in np.unique(obj[rows]):
            sel = obj[rows] == k
            m = lab == k
            if not m.any():
                empty[rows[sel], f] = True
                continue
            d = mask_distance(m)
            s_in = sel & inside
            dist[rows[s_in], f] = d[py[s_in].astype(np.int64), px[s_in].astype(np.int64)]
    if empty_mask == "skip":
        scored &= ~empty
    n_vis = scored.sum(axis=1)
    keep = n_vis > 0
    out: dict = {}
    per_query: dict = {}
    vals = []
    for d in thresholds:
        hit = (dist <= d) & scored
        frac = hit.sum(axis=1)[keep] / n_vis[keep]
        v = float(frac.mean()) if frac.size else float("nan")
        out[f"oats_{d:g}"] = v
        per_query[f"{d:g}"] = frac.tolist()
        vals.append(v)
    out["oats_avg"] = float(np.mean(vals))
    out["per_query"] = per_query
    out["n_queries"] = int(q)
    out["n_scored_queries"] = int(keep.sum())
    out["n_points"] = int(scored.sum())
    out["n_empty_mask"] = int((empty & vis).sum())
    return out


def load_label_pngs(folder: str | os.PathLike, pattern: str = "*.png") -> list[np.ndarray]:
    """Object label maps from one PNG per frame (sorted by name; 8- or 16-bit grey, or a
    palette PNG whose indices are the ids, as DAVIS-style / SAM video masks are saved).

    Args:
        folder: the folder of PNGs (pixel value = object id, 0 = no object).
        pattern: file name pattern.

    Returns:
        A list of (H, W) int64 maps (all of one size).
    """
    import cv2

    files = sorted(Path(folder).glob(pattern))
    if not files:
        raise OatsError(f"{folder}: no object mask files matching {pattern}")
    out = []
    for f in files:
        img = _palette_indices(f)
        if img is None:
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise OatsError(f"{f}: not a readable image")
        if img.ndim != 2:
            raise OatsError(f"{f}: object masks must be single-channel label images, got "
                            f"{img.shape[2]} channels")
        if out and img.shape != out[0].shape:
            raise OatsError(f"{f}: size {img.shape} differs from {files[0].name} {out[0].shape}")
        out.append(img.astype(np.int64))
    return out


def _palette_indices(path: Path) -> np.ndarray | None:
    """The index image of a palette PNG (the DAVIS / SAM video-mask format: pixel = object
    id, shown through a colour palette), else None (read as a grey label image)."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - matplotlib needs Pillow
        return None
    try:
        with Image.open(path) as im:
            if im.mode != "P":
                return None
            return np.asarray(im, np.int64)
    except (OSError, ValueError):
        return None


def sim_label_maps(gt, times_ns) -> list[np.ndarray]:
    """Object label maps from the simulator's layers (layer index; the background is 0).

    Args:
        gt: a :class:`teto_ros.sim.GroundTruth`.
        times_ns: frame times in sensor ns.

    Returns:
        A list of (H, W) int64 maps.
    """
    return [gt.layer_map(int(t)).astype(np.int64) for t in np.asarray(times_ns).reshape(-1)]
