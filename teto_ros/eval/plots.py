"""PNG plots of evaluation results (matplotlib, headless Agg backend), written atomically.

Four kinds: per-threshold curves (TAP δ / Jaccard, OATS), per-scene bars, an error heat map
over one frame, and IEI densities. Each function takes plain numbers and a target path.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from teto_ros.io.atomic import atomic_file

__all__ = ["plot_curves", "plot_bars", "plot_heatmap", "plot_iei"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)  # headless: no display needed
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _pyplot().close(fig)
    with atomic_file(path) as f:
        f.write(buf.getvalue())
    return Path(path)


def plot_curves(path, x, series: dict[str, list[float]], xlabel: str, ylabel: str,
                title: str, ylim=(0.0, 1.0)) -> Path:
    """Line plot of several series over thresholds.

    Args:
        path: PNG to write.
        x: the thresholds.
        series: ``{label: values}``.
        xlabel: x-axis label.
        ylabel: y-axis label.
        title: plot title.
        ylim: y range (None: automatic).

    Returns:
        The path written.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    for label, ys in series.items():
        ax.plot(list(x), list(ys), marker="o", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_xticks(list(x))
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    if len(series) > 1:
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_bars(path, labels: list[str], values: dict[str, list[float]], ylabel: str,
              title: str) -> Path:
    """Grouped bars: one group per label (e.g. scene), one bar per series.

    Args:
        path: PNG to write.
        labels: group names.
        values: ``{series: one value per label}``.
        ylabel: y-axis label.
        title: plot title.

    Returns:
        The path written.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(labels) + 2), 3.4))
    n = max(1, len(values))
    width = 0.8 / n
    xs = np.arange(len(labels))
    for i, (name, vals) in enumerate(values.items()):
        ax.bar(xs + (i - (n - 1) / 2) * width, vals, width, label=name)
    ax.set_xticks(xs)
    ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    if n > 1:
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_heatmap(path, image, title: str, label: str, vmax: float | None = None) -> Path:
    """A per-pixel error map (e.g. flow EPE over one frame); NaN shown as blank.

    Args:
        path: PNG to write.
        image: (H, W) values.
        title: plot title.
        label: colour-bar label.
        vmax: colour range end (default: the 99th percentile).

    Returns:
        The path written.
    """
    plt = _pyplot()
    a = np.asarray(image, np.float64)
    fin = a[np.isfinite(a)]
    top = vmax if vmax is not None else (float(np.percentile(fin, 99)) if fin.size else 1.0)
    h, w = a.shape
    fig, ax = plt.subplots(figsize=(5.2, 5.2 * h / max(w, 1) + 0.6))
    im = ax.imshow(a, cmap="inferno", vmin=0.0, vmax=max(top, 1e-6))
    ax.set_title(title)
    ax.axis("off")
    fig.colorbar(im, ax=ax, label=label, fraction=0.046, pad=0.04)
    return _save(fig, path)


def plot_iei(path, result: dict, title: str = "Inter-event interval densities",
             log: bool = True) -> Path:
    """IEI densities of :func:`teto_ros.eval.iei.iei_compare` on the shared range (left, the
    appendix's figure) and, when present, on the shared log range (right, density per decade;
    without it, the densities of IEI / set mean).

    Args:
        path: PNG to write.
        result: the ``iei_compare`` dict.
        title: plot title.
        log: log-scaled density axis.

    Returns:
        The path written.
    """
    plt = _pyplot()
    edges = np.asarray(result["edges_us"])
    centres = 0.5 * (edges[1:] + edges[:-1])
    right = "log_edges_us" if "log_edges_us" in result else (
        "shape_edges_rel" if "shape_edges_rel" in result else None)
    fig, axes = plt.subplots(1, 2 if right else 1, figsize=(12.0 if right else 5.6, 4.2))
    ax = axes[0] if right else axes
    styles = {}
    for k, name in enumerate(result["sets"]):
        pooled = "pooled" in name or name == "simulated"
        styles[name] = {"color": f"C{k}", "lw": 2.0 if pooled else 1.0,
                        "ls": "-" if (pooled or name.startswith("real")) else "--"}
    for name, s in result["sets"].items():
        d = np.asarray(s["density"], np.float64)
        ax.step(centres, np.where(d > 0, d, np.nan) if log else d, where="mid",
                label=f"{name} (mean {s['mean'] / 1e3:.1f} ms, n={s['n']})", **styles[name])
    ax.set_xlabel("inter-event interval (µs)")
    ax.set_ylabel("density (1/µs)")
    if log:
        ax.set_yscale("log")
    ax.set_title(f"{title}\n(appendix: {len(centres)} linear bins)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6.5)
    if right:
        ax2 = axes[1]
        rel = np.asarray(result[right])
        mid = np.sqrt(rel[1:] * rel[:-1])
        key = "log_density" if right == "log_edges_us" else "shape_density"
        for name, s in result["sets"].items():
            d = np.asarray(s[key], np.float64)
            ax2.step(mid, np.where(d > 0, d, np.nan), where="mid", label=name, **styles[name])
        ax2.set_xscale("log")
        ax2.set_xlabel("inter-event interval (µs)" if key == "log_density"
                       else "IEI / the set's mean IEI")
        ax2.set_ylabel("fraction per decade")
        ax2.set_title("the same, shared log range (not in the appendix)" if key == "log_density"
                      else "shape: each set scaled by its mean (not in the appendix)",
                      fontsize=9)
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=6.5)
    fig.tight_layout()
    return _save(fig, path)
