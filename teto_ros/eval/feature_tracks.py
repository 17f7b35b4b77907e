"""Feature age and tracking error of feature tracks (EDS / EC benchmark protocol).

Tracks are rows ``(id, t_s, x, y)`` (ground truth and prediction with the same ids). For each
ground-truth track, from its first sample ``t_0`` to its last ``t_end``:

- the prediction is linearly interpolated at the ground-truth times (a time outside the
  predicted span means the prediction has ended);
- the error at sample k is ``e_k = |pred(t_k) - gt(t_k)|``; the track is *lost* at the first
  sample whose error exceeds ``threshold`` (5 px, the benchmark's) or where the prediction
  has ended;
- feature age ``FA = t_last_ok - t_0`` (seconds, ``t_last_ok`` the last sample before the
  loss) and the normalised age ``FA / (t_end - t_0)``;
- tracking error = mean of ``e_k`` over the samples before the loss.

The summary averages over ground-truth tracks (a track without a prediction has age 0 and
no error) and gives the *expected feature age*: mean normalised age × the fraction of
ground-truth tracks that are stable (normalised age > 0), the figure that penalises trackers
which drop features early (Messikommer et al., CVPR 2023).
"""

from __future__ import annotations

import numpy as np

__all__ = ["FEATURE_ERROR_THRESHOLD_PX", "FeatureTrackError", "feature_track_metrics"]

#: error threshold of the EDS/EC feature-tracking benchmark
FEATURE_ERROR_THRESHOLD_PX = 5.0


class FeatureTrackError(ValueError):
    """Track rows of the wrong shape."""


def _split(rows: np.ndarray) -> dict[int, np.ndarray]:
    rows = np.asarray(rows, np.float64).reshape(-1, 4)
    rows = rows[np.lexsort((rows[:, 1], rows[:, 0]))]
    ids = rows[:, 0].astype(np.int64)
    cuts = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    return {int(g[0, 0]): g[:, 1:] for g in np.split(rows, cuts) if g.shape[0]}


def feature_track_metrics(gt_rows, pred_rows, threshold: float = FEATURE_ERROR_THRESHOLD_PX
                          ) -> dict:
    """Feature age and tracking error of predicted tracks against ground truth.

    Args:
        gt_rows: (N, 4) ground-truth ``(id, t_s, x, y)``.
        pred_rows: (M, 4) predicted rows, same ids.
        threshold: error (px) beyond which a track is lost.

    Returns:
        ``{"feature_age_s", "feature_age_norm", "expected_feature_age", "tracking_error_px",
        "n_gt_tracks", "n_predicted", "n_stable", "threshold_px", "per_track": [...]}``.
    """
    gt_rows = np.asarray(gt_rows, np.float64)
    pred_rows = np.asarray(pred_rows, np.float64)
    for name, r in (("gt_rows", gt_rows), ("pred_rows", pred_rows)):
        if r.size and (r.ndim != 2 or r.shape[1] != 4):
            raise FeatureTrackError(f"feature_track_metrics: {name} must be (N, 4) id t x y, "
                                    f"got {r.shape}")
    gt, pred = _split(gt_rows), _split(pred_rows)
    per = []
    for tid, g in gt.items():
        t, gxy = g[:, 0], g[:, 1:]
        span = float(t[-1] - t[0])
        rec = {"id": tid, "gt_duration_s": span, "age_s": 0.0, "age_norm": 0.0,
               "error_px": float("nan"), "predicted": tid in pred}
        p = pred.get(tid)
        if p is not None and p.shape[0]:
            pt = p[:, 0]
            inside = (t >= pt[0]) & (t <= pt[-1])
            px = np.interp(t, pt, p[:, 1])
            py = np.interp(t, pt, p[:, 2])
            err = np.hypot(px - gxy[:, 0], py - gxy[:, 1])
            bad = ~inside | (err > threshold)
            lost = int(np.argmax(bad)) if bad.any() else t.shape[0]
            if lost > 0:
                rec["age_s"] = float(t[lost - 1] - t[0])
                rec["age_norm"] = rec["age_s"] / span if span > 0 else 1.0
                rec["error_px"] = float(err[:lost].mean())
        per.append(rec)
    n = len(per)
    ages = np.array([r["age_norm"] for r in per])
    errs = np.array([r["error_px"] for r in per if np.isfinite(r["error_px"])])
    stable = int((ages > 0).sum())
    fa_norm = float(ages.mean()) if n else float("nan")
    return {
        "feature_age_s": float(np.mean([r["age_s"] for r in per])) if n else float("nan"),
        "feature_age_norm": fa_norm,
        "expected_feature_age": fa_norm * stable / n if n else float("nan"),
        "tracking_error_px": float(errs.mean()) if errs.size else float("nan"),
        "n_gt_tracks": n,
        "n_predicted": int(sum(r["predicted"] for r in per)),
        "n_stable": stable,
        "threshold_px": float(threshold),
        "per_track": per,
    }
