"""Inter-event interval (IEI) analysis, as the TETO paper's appendix defines it.

``IEI_j^x = t_{j+1}^x - t_j^x``: the time between consecutive events at the same pixel x
(either polarity). The values of all pixels and sequences of a set are pooled, and each set's
density is estimated with ``B = 200`` uniform bins over a shared range ``[0, IEI_max]``::

    f(b) = n(b) / (N · Δb),  Δb = IEI_max / B,  N = number of IEI values

so that ``Σ f(b) Δb = 1`` when every value lies in the range (the default ``IEI_max`` is the
largest value of all sets, which makes that exact; a smaller ``iei_max`` shows the short
intervals better and the fraction left out is reported). :class:`IeiAccumulator` takes the
events in time-ordered chunks (intervals across chunk borders count), holding one time per
pixel.
"""

from __future__ import annotations

import numpy as np

__all__ = ["IEI_BINS", "IeiAccumulator", "inter_event_intervals", "iei_density", "iei_compare",
           "iei_shape", "iei_stats"]

#: the appendix's number of bins
IEI_BINS = 200


class IeiAccumulator:
    """Per-pixel inter-event intervals of a stream given in time-ordered chunks.

    Args:
        width: sensor width.
        height: sensor height.
    """

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)
        self._last = np.full(self.width * self.height, -1, np.int64)
        self._parts: list[np.ndarray] = []
        self.n_events = 0

    def add(self, events: np.ndarray) -> np.ndarray:
        """Add a chunk (EVENT_DTYPE, sorted by t, after the previous chunk).

        Args:
            events: the chunk.

        Returns:
            The chunk's new intervals in ns (int64).
        """
        n = events.shape[0]
        if n == 0:
            return np.zeros(0, np.int64)
        x = events["x"].astype(np.int64)
        y = events["y"].astype(np.int64)
        ok = (x < self.width) & (y < self.height)
        pix = (y * self.width + x)[ok]
        t = events["t"][ok].astype(np.int64)
        order = np.argsort(pix, kind="stable")  # stable: time order kept within a pixel
        sp, st = pix[order], t[order]
        same = sp[1:] == sp[:-1]
        within = (st[1:] - st[:-1])[same]
        first = np.concatenate(([True], ~same))
        last = np.concatenate((~same, [True]))
        prev = self._last[sp[first]]
        across = (st[first] - prev)[prev >= 0]
        self._last[sp[last]] = st[last]
        out = np.concatenate((across, within))
        self._parts.append(out)
        self.n_events += int(pix.shape[0])
        return out

    def intervals(self) -> np.ndarray:
        """Every interval so far (ns, int64)."""
        return np.concatenate(self._parts) if self._parts else np.zeros(0, np.int64)


def inter_event_intervals(events: np.ndarray, width: int, height: int) -> np.ndarray:
    """Per-pixel inter-event intervals (ns) of one time-sorted event array.

    Args:
        events: EVENT_DTYPE, sorted by t.
        width: sensor width.
        height: sensor height.

    Returns:
        The intervals, int64 ns (order: by pixel, then time).
    """
    acc = IeiAccumulator(width, height)
    return acc.add(events)


def iei_density(intervals, bins: int = IEI_BINS, iei_max: float | None = None):
    """The appendix's density estimate ``n(b) / (N Δb)`` over ``[0, iei_max]``.

    Args:
        intervals: IEI values (any unit; the density is per that unit).
        bins: number of uniform bins B.
        iei_max: range end (default: the largest value).

    Returns:
        ``(edges (B + 1,), density (B,))``.
    """
    v = np.asarray(intervals, np.float64)
    top = float(v.max()) if iei_max is None and v.size else float(iei_max or 1.0)
    top = top if top > 0 else 1.0
    edges = np.linspace(0.0, top, bins + 1)
    counts, _ = np.histogram(v, bins=edges)
    width = top / bins
    dens = counts / (v.size * width) if v.size else np.zeros(bins)
    return edges, dens


def iei_stats(intervals) -> dict:
    """``{"n", "mean", "median", "p90", "p99", "below_1pct_mean"}`` of IEI values (their unit;
    the last is the fraction of intervals shorter than 1 % of the mean: bursts)."""
    v = np.asarray(intervals, np.float64)
    if v.size == 0:
        nan = float("nan")
        return {"n": 0, "mean": nan, "median": nan, "p90": nan, "p99": nan,
                "below_1pct_mean": nan}
    p50, p90, p99 = np.percentile(v, [50, 90, 99])
    m = float(v.mean())
    return {"n": int(v.size), "mean": m, "median": float(p50), "p90": float(p90),
            "p99": float(p99), "below_1pct_mean": float((v < 0.01 * m).mean())}


#: log-spaced range of IEI / (the set's mean IEI) of :func:`iei_shape`
SHAPE_RANGE = (1e-4, 1e2)


def iei_shape(intervals, bins: int = 60, rel_range=SHAPE_RANGE) -> tuple[np.ndarray, np.ndarray]:
    """The density of ``IEI / mean(IEI)`` over log-spaced bins (per decade).

    Not part of the appendix: a view that takes out each set's overall rate (the mean), so
    that sets of very different event rates or lengths can be compared by their shape
    (bursts, periodic gaps, tails).

    Args:
        intervals: IEI values (any unit).
        bins: number of log-spaced bins.
        rel_range: ``(lo, hi)`` of IEI / mean.

    Returns:
        ``(edges (B + 1,) of IEI / mean, density (B,) = n(b) / (N · Δlog10 b))``.
    """
    v = np.asarray(intervals, np.float64)
    edges = np.logspace(np.log10(rel_range[0]), np.log10(rel_range[1]), bins + 1)
    if v.size == 0 or v.mean() <= 0:
        return edges, np.zeros(bins)
    counts, _ = np.histogram(v / v.mean(), bins=edges)
    return edges, counts / (v.size * np.diff(np.log10(edges)))


def iei_compare(sets: dict[str, np.ndarray], bins: int = IEI_BINS,
                iei_max_us: float | None = None) -> dict:
    """Densities of several IEI sets (ns values) over one shared range, in µs.

    Args:
        sets: ``{name: intervals in ns}`` (e.g. ``{"real": ..., "simulated": ...}``).
        bins: number of bins.
        iei_max_us: shared range end in µs (default: the largest value of all sets).

    Returns:
        ``{"iei_max_us", "bins", "edges_us", "shape_edges_rel", "sets": {name: {stats (µs),
        "density", "shape_density" (:func:`iei_shape`), "outside_fraction"}}, "mean_ratio":
        {name: mean / mean of the first set}}``.
    """
    us = {k: np.asarray(v, np.float64) / 1000.0 for k, v in sets.items()}
    if iei_max_us is None:
        iei_max_us = max((float(v.max()) for v in us.values() if v.size), default=1.0)
    out: dict = {"iei_max_us": float(iei_max_us), "bins": int(bins), "sets": {}}
    for name, v in us.items():
        edges, dens = iei_density(v, bins, iei_max_us)
        out["edges_us"] = edges.tolist()
        rel_edges, shape = iei_shape(v)
        out["shape_edges_rel"] = rel_edges.tolist()
        out["sets"][name] = {**iei_stats(v), "density": dens.tolist(),
                             "shape_density": shape.tolist(),
                             "outside_fraction": float((v > iei_max_us).mean()) if v.size
                             else 0.0}
    names = list(us)
    base = out["sets"][names[0]]["mean"] if names else float("nan")
    out["mean_ratio"] = {k: out["sets"][k]["mean"] / base if base else float("nan")
                         for k in names}
    return out
