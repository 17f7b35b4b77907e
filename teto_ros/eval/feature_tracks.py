"""Feature age and tracking error of feature tracks, as the EDS / EC benchmark computes them.

The protocol is the one of the data-driven feature tracker's benchmark (Messikommer et al.,
CVPR 2023, ``compute_tracking_errors(..., asynchronous=False)`` of its evaluation code, which
ETAP's ``benchmark_feature_tracking.py`` reuses). Tracks are rows ``(id, t_s, x, y)``; for each
*predicted* id that the ground truth also has:

1. the ground-truth track is cropped to the predicted time span when it lasts longer
   (a synchronous tracker is scored on the part it predicts); fewer than 2 samples left: the
   track is not scored;
2. the prediction is linearly interpolated (and extrapolated) at the ground-truth times;
3. ``e_k = |pred(t_k) - gt(t_k)|`` for the samples ``k = 1 .. K-1`` (the first sample is the
   query and has no error);
4. the track is lost at the first ``e_k > threshold``; as in the reference the feature age
   then runs to ground-truth sample ``j - 1`` where ``j`` (0-based, in ``e``) is the first
   failing index (0 when ``j <= 1``), otherwise to the last sample;
5. relative feature age ``fa = (t_end - t_0) / (t_last - t_0)``; tracking error
   ``te = mean(e[1 : j])`` (``mean(e[1:])`` if never lost; tracks with ``fa = 0`` have no
   ``te``), the reference's indexing, which also skips the first error sample.

Per sequence: ``inlier_ratio`` = fraction of scored tracks with ``fa > 0``, ``feature_age`` =
mean ``fa`` of those, ``tracking_error_px`` = mean ``te``, all at the 5 px threshold of the
benchmark tables (``age_5_mu``, ``te_5_mu``, ``inliers_mu``); ``expected_feature_age`` = the mean
over thresholds 1, 2, ..., 31 px of ``inlier_ratio × feature_age`` (``expected_age``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["EXPECTED_AGE_THRESHOLDS", "FEATURE_ERROR_THRESHOLD_PX", "FeatureTrackError",
           "feature_track_metrics", "track_errors"]

#: error threshold of the EDS/EC feature-tracking benchmark tables
FEATURE_ERROR_THRESHOLD_PX = 5.0
#: thresholds the expected feature age is averaged over (``np.arange(1, 32)``)
EXPECTED_AGE_THRESHOLDS = tuple(range(1, 32))


class FeatureTrackError(ValueError):
    """Track rows of the wrong shape."""


def _split(rows: np.ndarray, name: str) -> dict[int, np.ndarray]:
    rows = np.asarray(rows, np.float64)
    if rows.size == 0:
        return {}
    if rows.ndim != 2 or rows.shape[1] != 4:
        raise FeatureTrackError(f"feature_track_metrics: {name} must be (N, 4) id t x y, "
                                f"got {rows.shape}")
    rows = rows[np.lexsort((rows[:, 1], rows[:, 0]))]
    ids = rows[:, 0].astype(np.int64)
    cuts = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    return {int(g[0, 0]): g[:, 1:] for g in np.split(rows, cuts) if g.shape[0]}


def _interp(tq: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Linear interpolation with linear extrapolation past both ends (interp1d's
    ``fill_value="extrapolate"``); one sample: constant."""
    if t.shape[0] == 1:
        return np.full(tq.shape, v[0])
    out = np.interp(tq, t, v)
    lo, hi = tq < t[0], tq > t[-1]
    if lo.any():
        out[lo] = v[0] + (tq[lo] - t[0]) * (v[1] - v[0]) / (t[1] - t[0])
    if hi.any():
        out[hi] = v[-1] + (tq[hi] - t[-1]) * (v[-1] - v[-2]) / (t[-1] - t[-2])
    return out


def track_errors(gt: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The cropped ground truth and errors ``e_1 .. e_{K-1}`` of one track (steps 1-3).

    Args:
        gt: (K, 3) ground-truth ``(t, x, y)`` sorted by t.
        pred: (M, 3) predicted ``(t, x, y)`` sorted by t.

    Returns:
        ``(gt_cropped (K', 3), errors (K'-1,))`` or None when fewer than 2 samples remain.
    """
    if gt[-1, 0] > pred[-1, 0]:
        keep = (gt[:, 0] >= pred[:, 0].min()) & (gt[:, 0] <= pred[:, 0].max())
        gt = gt[keep]
    if gt.shape[0] < 2:
        return None
    px = _interp(gt[:, 0], pred[:, 0], pred[:, 1])
    py = _interp(gt[:, 0], pred[:, 0], pred[:, 2])
    err = np.hypot(gt[:, 1] - px, gt[:, 2] - py)[1:]
    return gt, err


def _age(gt: np.ndarray, err: np.ndarray, threshold: float) -> tuple[float, float | None]:
    """(relative feature age, tracking error or None) of one track (steps 4-5)."""
    bad = np.flatnonzero(err > threshold)
    if bad.size:
        j = int(bad[0])
        idx_end = j - 1 if j > 1 else 0
    else:
        idx_end = -1
    if idx_end == 0:
        return 0.0, None
    span = gt[-1, 0] - gt[0, 0]
    fa = float((gt[idx_end, 0] - gt[0, 0]) / span) if span > 0 else 1.0
    part = err[1:idx_end + 1] if idx_end != -1 else err[1:]
    return fa, float(part.mean()) if part.size else float("nan")


def _summary(fas: np.ndarray, tes: list) -> tuple[float, float, float]:
    """(inlier ratio, mean age of inliers, mean error) as the benchmark tables give them."""
    if fas.size == 0:
        return float("nan"), float("nan"), float("nan")
    inl = float((fas > 0).mean())
    if inl == 0:
        return 0.0, 0.0, 0.0
    te = [v for v in tes if v is not None and np.isfinite(v)]
    return inl, float(fas[fas > 0].mean()), float(np.mean(te)) if te else float("nan")


def feature_track_metrics(gt_rows, pred_rows, threshold: float = FEATURE_ERROR_THRESHOLD_PX
                          ) -> dict:
    """Feature age and tracking error of predicted tracks against ground truth.

    Args:
        gt_rows: (N, 4) ground-truth ``(id, t_s, x, y)``.
        pred_rows: (M, 4) predicted rows with the ground truth's ids.
        threshold: the error (px) of the headline numbers (the tables' 5 px).

    Returns:
        ``{"feature_age", "feature_age_std", "tracking_error_px", "tracking_error_std",
        "inlier_ratio", "expected_feature_age", "expected_age_per_threshold" (thresholds 1..31),
        "threshold_px", "n_gt_tracks", "n_predicted",
        "n_scored", "n_inliers", "per_track": [{"id", "feature_age", "error_px"}]}``.
    """
    gt, pred = _split(gt_rows, "gt_rows"), _split(pred_rows, "pred_rows")
    tracks = []
    for tid in sorted(pred):
        if tid not in gt:
            continue
        r = track_errors(gt[tid], pred[tid])
        if r is not None:
            tracks.append((tid, *r))
    per, fas, tes = [], [], []
    for tid, g, e in tracks:
        fa, te = _age(g, e, threshold)
        per.append({"id": tid, "feature_age": fa, "error_px": te})
        fas.append(fa)
        tes.append(te)
    fas_a = np.asarray(fas, np.float64)
    inl, age, te_mean = _summary(fas_a, tes)
    expected = []
    for thr in EXPECTED_AGE_THRESHOLDS:
        f = np.asarray([_age(g, e, thr)[0] for _, g, e in tracks], np.float64)
        i, a, _ = _summary(f, [])
        expected.append(i * a if f.size else float("nan"))
    nz = fas_a[fas_a > 0]
    te_f = [v for v in tes if v is not None and np.isfinite(v)]
    return {
        "feature_age": age,
        "feature_age_std": float(nz.std()) if nz.size else 0.0,
        "tracking_error_px": te_mean,
        "tracking_error_std": float(np.std(te_f)) if te_f else 0.0,
        "inlier_ratio": inl,
        "expected_feature_age": float(np.mean(expected)) if tracks else float("nan"),
        "expected_age_per_threshold": [float(v) for v in expected],
        "threshold_px": float(threshold),
        "n_gt_tracks": len(gt),
        "n_predicted": sum(1 for k in pred if k in gt),
        "n_scored": len(tracks),
        "n_inliers": int(nz.size),
        "per_track": per,
    }
