"""Loss and validation curves of a training run as a PNG (``teto train CONFIG --plot``)."""

from __future__ import annotations

import json
from pathlib import Path

from teto_ros.io.atomic import atomic_file

__all__ = ["read_log", "plot_log"]


def read_log(path) -> list[dict]:
    """The records of a ``log.jsonl`` (a bad line is an error naming its number).

    Args:
        path: the log file.

    Returns:
        The records in file order.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training log not found: {path}")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{n}: not a JSON record ({exc.msg})") from exc
    return out


def plot_log(log_path, png_path) -> Path:
    """Write loss terms, learning rate and validation metrics against the step.

    Args:
        log_path: ``OUT/log.jsonl``.
        png_path: the PNG to write (atomically).

    Returns:
        The PNG path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read_log(log_path)
    tr = [r for r in recs if r.get("kind") == "train"]
    va = [r for r in recs if r.get("kind") == "val"]
    if not tr and not va:
        raise ValueError(f"{log_path}: no train or val records to plot")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    steps = [r["step"] for r in tr]
    for key in sorted({k for r in tr for k in r if k == "loss" or k.startswith("loss_")}):
        axes[0].plot(steps, [r.get(key) for r in tr], label=key)
    axes[0].set_yscale("log")
    axes[0].set_title("training loss")
    axes[1].plot(steps, [r.get("lr") for r in tr], color="k")
    axes[1].set_title("learning rate")
    if va:
        vs = [r["step"] for r in va]
        ax = axes[2]
        ax.plot(vs, [r.get("flow_epe") for r in va], "o-", label="student flow EPE (px)")
        ax.plot(vs, [r["zero"].get("flow_epe") for r in va], "--", label="zero motion EPE")
        ax2 = ax.twinx()
        ax2.plot(
            vs,
            [r.get("delta_avg") for r in va],
            "s-",
            color="tab:green",
            label="student TAP delta_avg",
        )
        ax2.plot(
            vs,
            [r["zero"].get("delta_avg") for r in va],
            ":",
            color="tab:green",
            label="zero delta_avg",
        )
        ax.legend(loc="upper left", fontsize=8)
        ax2.legend(loc="upper right", fontsize=8)
    axes[2].set_title("validation (held-aside scenes)")
    for ax in axes:
        ax.set_xlabel("step")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    png_path = Path(png_path)
    with atomic_file(png_path) as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)
    return png_path
