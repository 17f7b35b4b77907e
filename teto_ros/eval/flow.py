"""Dense optical-flow metrics.

All functions take flow fields (H, W, 2) in pixels, (dx, dy) order.

- end-point error (EPE): ``|pred - gt|_2`` per pixel;
- angular error (AE): the standard 3-D angle between (u, v, 1) and (u_gt, v_gt, 1), in
  degrees (Barron et al. / Middlebury);
- outlier rates: percentage of evaluated pixels whose EPE exceeds 1 / 2 / 3 px
  (the "1PE"/"2PE"/"3PE" of event-flow benchmarks such as DSEC).

``valid`` (H, W) bool restricts evaluation (e.g. pixels with ground truth); ``mask``
(H, W) bool gives the second region (e.g. moving objects) in :func:`flow_report`.
"""

from __future__ import annotations

import numpy as np

from .shapes import xy_pair

__all__ = ["FlowMetricError", "endpoint_error", "angular_error", "flow_metrics", "flow_report"]


class FlowMetricError(ValueError):
    """Flow arrays of wrong or mismatched shape."""


def _check(pred, gt, where: str):
    return xy_pair(pred, gt, "predicted flow", "ground-truth flow", ("H", "W"), where,
                   FlowMetricError)


def _check_mask(m, shape, where: str, name: str):
    if m is None:
        return np.ones(shape, bool)
    m = np.asarray(m, dtype=bool)
    if m.shape != shape:
        raise FlowMetricError(f"{where}: {name} shape {m.shape} != flow shape {shape}")
    return m


def endpoint_error(pred, gt) -> np.ndarray:
    """Per-pixel end-point error (H, W) float64."""
    pred, gt = _check(pred, gt, "endpoint_error")
    return np.sqrt(((pred - gt) ** 2).sum(axis=-1))


def angular_error(pred, gt) -> np.ndarray:
    """Per-pixel angular error (H, W) in degrees between (u, v, 1) and (u_gt, v_gt, 1)."""
    pred, gt = _check(pred, gt, "angular_error")
    u, v = pred[..., 0], pred[..., 1]
    ug, vg = gt[..., 0], gt[..., 1]
    num = u * ug + v * vg + 1.0
    den = np.sqrt(u * u + v * v + 1.0) * np.sqrt(ug * ug + vg * vg + 1.0)
    return np.degrees(np.arccos(np.clip(num / den, -1.0, 1.0)))


def flow_metrics(pred, gt, valid=None) -> dict:
    """EPE, AE (degrees) and 1 / 2 / 3 px outlier percentages over the ``valid`` pixels.

    Returns ``{"epe", "ae_deg", "out_1px_pct", "out_2px_pct", "out_3px_pct", "n"}``; the
    means are NaN when no pixel is evaluated (``n == 0``).
    """
    pred, gt = _check(pred, gt, "flow_metrics")
    valid = _check_mask(valid, pred.shape[:2], "flow_metrics", "valid mask")
    n = int(valid.sum())
    if n == 0:
        nan = float("nan")
        return {"epe": nan, "ae_deg": nan, "out_1px_pct": nan, "out_2px_pct": nan,
                "out_3px_pct": nan, "n": 0}
    epe = endpoint_error(pred, gt)[valid]
    ae = angular_error(pred, gt)[valid]
    return {
        "epe": float(epe.mean()),
        "ae_deg": float(ae.mean()),
        "out_1px_pct": float(100.0 * (epe > 1.0).mean()),
        "out_2px_pct": float(100.0 * (epe > 2.0).mean()),
        "out_3px_pct": float(100.0 * (epe > 3.0).mean()),
        "n": n,
    }


def flow_report(pred, gt, mask=None, valid=None) -> dict:
    """``{"all": flow_metrics over valid, "mask": flow_metrics over valid & mask}``."""
    pred, gt = _check(pred, gt, "flow_report")
    valid = _check_mask(valid, pred.shape[:2], "flow_report", "valid mask")
    out = {"all": flow_metrics(pred, gt, valid)}
    if mask is not None:
        mask = _check_mask(mask, pred.shape[:2], "flow_report", "mask")
        out["mask"] = flow_metrics(pred, gt, valid & mask)
    return out


def mean_reports(reports: list[dict]) -> dict:
    """Pixel-weighted mean of several :func:`flow_metrics` dicts (NaN-free ones)."""
    keys = ("epe", "ae_deg", "out_1px_pct", "out_2px_pct", "out_3px_pct")
    total = sum(r["n"] for r in reports)
    if total == 0:
        return {**{k: float("nan") for k in keys}, "n": 0}
    return {**{k: float(sum(r[k] * r["n"] for r in reports if r["n"]) / total) for k in keys},
            "n": int(total)}
