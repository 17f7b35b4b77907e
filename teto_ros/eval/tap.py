"""TAP-Vid point-tracking metrics (Doersch et al., 2022), as TAP-Vid defines them.

For one video with N query points and T frames:

- ``query_frames`` (N,) int: the frame index at which each query is given;
- ``gt_tracks`` / ``pred_tracks`` (N, T, 2) pixel (x, y); ``gt_visible`` /
  ``pred_visible`` (N, T) bool.

Evaluated entries are the frames strictly after each query's frame ("query_first"
evaluation: the query frame itself is excluded; ``mode="strided"`` evaluates every frame
but the query frame). Per threshold d in (1, 2, 4, 8, 16) px:

- ``δ^d`` = #(visible GT & |pred - gt| < d) / #(visible GT)             (over evaluated entries)
- ``Jaccard_d`` = TP / (TP + FN + FP) = TP / (#visible GT + FP), where
  TP = GT visible & predicted visible & |pred - gt| < d and
  FP = predicted visible & (GT occluded | |pred - gt| >= d);
- ``δ_avg`` and ``AJ`` are the means over the five thresholds;
- ``OA`` = fraction of evaluated entries where predicted visibility equals GT visibility.

TAP-Vid computes these after rescaling coordinates to 256x256; pass ``image_size=(W, H)``
and ``eval_size=(256, 256)`` for that, otherwise distances are in native pixels.
Counts are summed over all points and frames of the video; :func:`tap_metrics_mean`
averages per-video results (the TAP-Vid convention for a data set).
"""

from __future__ import annotations

import numpy as np

from .shapes import xy_pair

__all__ = ["TapMetricError", "THRESHOLDS", "tap_metrics", "tap_metrics_mean"]

THRESHOLDS = (1, 2, 4, 8, 16)


class TapMetricError(ValueError):
    """Track arrays of wrong or mismatched shape."""


def _evaluation_points(query_frames: np.ndarray, t: int, mode: str) -> np.ndarray:
    frames = np.arange(t)[None, :]
    q = query_frames[:, None]
    if mode == "first":
        return frames > q
    if mode == "strided":
        return frames != q
    raise TapMetricError(f"tap_metrics: mode must be 'first' or 'strided', got {mode!r}")


def tap_metrics(
    query_frames,
    gt_tracks,
    gt_visible,
    pred_tracks,
    pred_visible,
    mode: str = "first",
    image_size: tuple[int, int] | None = None,
    eval_size: tuple[int, int] | None = None,
) -> dict:
    """TAP-Vid metrics for one video. Returns a dict of floats (NaN when undefined)::

        {"delta_1", "delta_2", "delta_4", "delta_8", "delta_16", "delta_avg",
         "jaccard_1", ..., "jaccard_16", "aj", "oa", "n_eval", "n_visible"}
    """
    gt_tracks, pred_tracks = xy_pair(gt_tracks, pred_tracks, "gt_tracks", "pred_tracks",
                                     ("N", "T"), "tap_metrics", TapMetricError)
    n, t = gt_tracks.shape[:2]
    gt_visible = np.asarray(gt_visible, dtype=bool)
    pred_visible = np.asarray(pred_visible, dtype=bool)
    for name, arr in (("gt_visible", gt_visible), ("pred_visible", pred_visible)):
        if arr.shape != (n, t):
            raise TapMetricError(f"tap_metrics: {name} shape {arr.shape} != (N, T) = {(n, t)}")
    query_frames = np.asarray(query_frames, dtype=np.int64).reshape(-1)
    if query_frames.shape[0] != n:
        raise TapMetricError(f"tap_metrics: {query_frames.shape[0]} query frames for {n} tracks")
    if n and (query_frames.min() < 0 or query_frames.max() >= t):
        raise TapMetricError(f"tap_metrics: query frames must lie in [0, {t - 1}]")

    if image_size is not None and eval_size is not None:
        scale = np.array(eval_size, np.float64) / np.array(image_size, np.float64)
        gt_tracks = gt_tracks * scale
        pred_tracks = pred_tracks * scale
    evalp = _evaluation_points(query_frames, t, mode)
    # NaN predictions never count as within a threshold
    d2 = np.sum((pred_tracks - gt_tracks) ** 2, axis=-1)
    d2 = np.where(np.isfinite(d2), d2, np.inf)

    out: dict = {}
    n_eval = int(evalp.sum())
    n_vis = int((gt_visible & evalp).sum())
    out["oa"] = (float(((pred_visible == gt_visible) & evalp).sum() / n_eval) if n_eval
                 else float("nan"))
    deltas, jacs = [], []
    for thr in THRESHOLDS:
        within = d2 < thr * thr
        correct = within & gt_visible
        delta = correct[evalp].sum() / n_vis if n_vis else float("nan")
        tp = (correct & pred_visible & evalp).sum()
        fp = (pred_visible & (~gt_visible | ~within) & evalp).sum()
        den = n_vis + fp
        jac = tp / den if den else float("nan")
        out[f"delta_{thr}"] = float(delta)
        out[f"jaccard_{thr}"] = float(jac)
        deltas.append(float(delta))
        jacs.append(float(jac))
    out["delta_avg"] = float(np.mean(deltas))
    out["aj"] = float(np.mean(jacs))
    out["n_eval"] = n_eval
    out["n_visible"] = n_vis
    return out


def tap_metrics_mean(results: list[dict]) -> dict:
    """Mean over videos of :func:`tap_metrics` results (NaNs ignored); counts are summed."""
    if not results:
        return {}
    out: dict = {}
    for k in results[0]:
        vals = np.array([r[k] for r in results], dtype=np.float64)
        if k.startswith("n_"):
            out[k] = int(vals.sum())
        else:
            fin = vals[np.isfinite(vals)]
            out[k] = float(fin.mean()) if fin.size else float("nan")
    return out
