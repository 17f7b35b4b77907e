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

Beside the appendix's linear bins, :func:`iei_compare` gives each set's density over one
shared **log** range (``[1 µs, IEI_max]``, density per decade): on linear bins over a range
set by the longest interval, nearly every value of a short recording falls in the first bin.
:func:`simulate_matched` runs the simulator at a real recording's resolution and length with
its scene speed chosen so that the event rate matches the recording's (the per-pixel IEI
scales with the per-pixel rate, so sets of different rates compare their rates, not their
timing). Neither is in the appendix; both are marked so where they are shown.
"""

from __future__ import annotations

import numpy as np

__all__ = ["IEI_BINS", "IeiAccumulator", "inter_event_intervals", "iei_density", "iei_compare",
           "iei_log_density", "iei_shape", "iei_stats", "simulate_matched"]

#: the appendix's number of bins
IEI_BINS = 200
#: "short" intervals of :meth:`IeiAccumulator.activity` (1 ms)
SHORT_NS = 1_000_000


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
        #: events per pixel so far (flat, row-major)
        self.counts = np.zeros(self.width * self.height, np.int64)
        #: intervals shorter than :data:`SHORT_NS` per pixel so far
        self.short_counts = np.zeros(self.width * self.height, np.int64)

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
        owner = np.concatenate((sp[first][prev >= 0], sp[1:][same]))
        self.short_counts += np.bincount(owner[out < SHORT_NS], minlength=self.counts.shape[0])
        self._parts.append(out)
        self.n_events += int(pix.shape[0])
        self.counts += np.bincount(pix, minlength=self.counts.shape[0])
        return out

    def activity(self, top: float = 0.01) -> dict:
        """Where the intervals come from: ``{"active_pixels", "active_fraction",
        "top_share", "short_fraction_rest"}``: the share of all intervals that the ``top``
        fraction of the most active pixels gives (hot or flickering pixels make it large),
        and the fraction of intervals under :data:`SHORT_NS` among the other pixels."""
        c = self.counts
        active = int((c > 0).sum())
        n_iv = int(np.maximum(c - 1, 0).sum())
        k = max(1, int(round(top * active))) if active else 0
        order = np.argsort(c, kind="stable")[::-1]
        top_pix = order[:k]
        top_iv = int(np.maximum(c[top_pix] - 1, 0).sum()) if k else 0
        rest_iv = n_iv - top_iv
        rest_short = int(self.short_counts.sum() - self.short_counts[top_pix].sum())
        return {"active_pixels": active, "active_fraction": active / max(c.shape[0], 1),
                "top_share": top_iv / n_iv if n_iv else float("nan"),
                "short_fraction_rest": rest_short / rest_iv if rest_iv else float("nan")}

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


def iei_log_density(intervals, lo: float, hi: float, bins: int = 60):
    """Density per decade of IEI values over log-spaced bins ``[lo, hi]`` (same unit).

    Args:
        intervals: IEI values (> 0 counted; a 0 interval falls below ``lo``).
        lo: range start (> 0).
        hi: range end.
        bins: number of log-spaced bins.

    Returns:
        ``(edges (B + 1,), n(b) / (N · Δlog10 b) (B,))`` with N all values, so the density
        integrates (over log10) to the fraction inside the range.
    """
    v = np.asarray(intervals, np.float64)
    top = max(hi, lo * 10)
    edges = np.logspace(np.log10(lo), np.log10(top), bins + 1)
    edges[0], edges[-1] = lo, top  # exact ends (10 ** log10(x) may miss x by an ulp)
    if v.size == 0:
        return edges, np.zeros(bins)
    counts, _ = np.histogram(v, bins=edges)
    return edges, counts / (v.size * np.diff(np.log10(edges)))


#: the log range's start (µs): the time quantum of the sensors' streams
LOG_RANGE_START_US = 1.0


def iei_compare(sets: dict[str, np.ndarray], bins: int = IEI_BINS,
                iei_max_us: float | None = None, log_bins: int = 60) -> dict:
    """Densities of several IEI sets (ns values) over one shared range, in µs.

    Args:
        sets: ``{name: intervals in ns}`` (e.g. ``{"real": ..., "simulated": ...}``).
        bins: number of bins.
        iei_max_us: shared range end in µs (default: the largest value of all sets).

        log_bins: bins of the shared log range ``[1 µs, iei_max_us]``.

    Returns:
        ``{"iei_max_us", "bins", "edges_us", "log_edges_us", "shape_edges_rel", "sets": {name:
        {stats (µs), "below_1ms", "density", "log_density" (:func:`iei_log_density`),
        "below_log_range" (intervals under 1 µs, e.g. two events at one time), "shape_density"
        (:func:`iei_shape`), "outside_fraction"}}, "mean_ratio": {name: mean / mean of the
        first set}}``.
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
        log_edges, log_dens = iei_log_density(v, LOG_RANGE_START_US, iei_max_us, log_bins)
        out["log_edges_us"] = log_edges.tolist()
        out["sets"][name] = {**iei_stats(v), "below_1ms": float((v < 1000.0).mean())
                             if v.size else float("nan"), "density": dens.tolist(),
                             "log_density": log_dens.tolist(),
                             "below_log_range": float((v < LOG_RANGE_START_US).mean())
                             if v.size else 0.0,
                             "shape_density": shape.tolist(),
                             "outside_fraction": float((v > iei_max_us).mean()) if v.size
                             else 0.0}
    names = list(us)
    base = out["sets"][names[0]]["mean"] if names else float("nan")
    out["mean_ratio"] = {k: out["sets"][k]["mean"] / base if base else float("nan")
                         for k in names}
    return out


def simulate_matched(scene: str, width: int, height: int, duration_s: float,
                     target_events: int, seed: int = 0, noise_hz: float = 0.1,
                     tolerance: float = 0.1, max_runs: int = 4):
    """The simulator at a recording's resolution and length, its event rate matched.

    The scene's motion scale (``speed``) is searched with full-length runs: the rate is taken
    as ``a · speed^k`` through the last two runs (log-log secant; k = 2 before there are two),
    stopping within ``tolerance`` or after ``max_runs``; the closest run is returned. Background
    noise is ``noise_hz`` per pixel, capped at a quarter of the target rate, so that the
    matched events are mostly the scene's.

    Args:
        scene: a :func:`teto_ros.sim.make_scene` preset.
        width: sensor width of the recording.
        height: sensor height.
        duration_s: its length in seconds (event time).
        target_events: its event count.
        seed: scene seed.
        noise_hz: per-pixel noise rate before the cap.
        tolerance: relative rate error at which the search stops.
        max_runs: most simulator runs.

    Returns:
        ``(SimResult, info)``; ``info``: ``speed``, ``noise_hz``, ``target_rate``, ``rate``,
        ``runs`` ``[[speed, rate], ...]``.
    """
    from teto_ros.sim import make_scene, simulate

    duration_s = max(float(duration_s), 1e-3)
    target = max(float(target_events), 1.0) / duration_s
    noise = min(float(noise_hz), 0.25 * target / (width * height))
    runs: list[tuple[float, float, object]] = []
    speed = 0.05
    for _ in range(max(1, int(max_runs))):
        res = simulate(make_scene(scene, width, height, seed=seed, speed=speed), duration_s,
                       render_frames=False, noise_rate_hz=noise)
        r = res.events.shape[0] / duration_s
        runs.append((speed, r, res))
        if abs(r / target - 1.0) <= tolerance:
            break
        k = 2.0  # a first guess: the rate grows about as the square of the speed here
        if len(runs) >= 2:
            (s1, r1, _), (s2, r2, _) = runs[-2], runs[-1]
            if r1 > 0 and r2 > 0 and r1 != r2 and s1 != s2:
                k = float(np.clip(np.log(r2 / r1) / np.log(s2 / s1), 0.5, 4.0))
        speed = float(np.clip(speed * (target / max(r, 1.0)) ** (1.0 / k), 1e-3, 4.0))
    best = min(runs, key=lambda run: abs(np.log(max(run[1], 1.0) / target)))
    return best[2], {"speed": best[0], "noise_hz": noise, "target_rate": target,
                     "rate": best[1], "runs": [[float(a), float(b)] for a, b, _ in runs]}
