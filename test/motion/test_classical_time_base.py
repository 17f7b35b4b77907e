"""The classical backend's time base (issue 12): flow magnitude and tracks at any event rate.

A synthetic constant-velocity scene: random dots translating at a known velocity, each firing
events (random polarity, uniform times) on the pixel it covers; the event rate is set by the
number of events per dot and second, independently of the motion.
"""

import numpy as np
import pytest

from teto_ros.events.types import EVENT_DTYPE
from teto_ros.motion.base import get_backend

W, H = 160, 120
V = np.array([90.0, 45.0])  # px/s: 3 and 1.5 px per 30 Hz output
RATE_HZ = 30.0
PERIOD_NS = int(round(1e9 / RATE_HZ))


def _dots_events(rate: float, duration: float, seed: int = 0, v=V) -> np.ndarray:
    """Events of 2000 dots (start positions in a field larger than the frame) moving at ``v``."""
    rng = np.random.default_rng(seed)
    n_dots = 2000
    p0 = rng.uniform([-40, -30], [W + 10, H + 10], size=(n_dots, 2))
    n = int(rate * duration)
    t = np.sort(rng.uniform(0.0, duration, n))
    k = rng.integers(0, n_dots, n)
    jitter = rng.normal(0.0, 0.35, size=(n, 2))  # a dot covers about one pixel
    xy = np.rint(p0[k] + np.asarray(v)[None] * t[:, None] + jitter)
    keep = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
    ev = np.zeros(int(keep.sum()), EVENT_DTYPE)
    ev["x"], ev["y"] = xy[keep, 0], xy[keep, 1]
    ev["polarity"] = rng.integers(0, 2, ev.size)
    ev["t"] = (t[keep] * 1e9).astype(np.int64)
    return ev


def _run(ev: np.ndarray, n_outputs: int, queries=None, **opts):
    est = get_backend("classical", max_queries=0, **opts)
    est.reset(W, H)
    times = PERIOD_NS * np.arange(3, 3 + n_outputs, dtype=np.int64)
    flows, ids, tracks = [], None, []
    for k, t in enumerate(times):
        if k == 0 and queries is not None:
            ids = est.add_queries(queries, t_ns=int(t))
        window = ev[: int(np.searchsorted(ev["t"], t, side="right"))][-300_000:]
        out = est.step(None, int(t), events=window, stack_spec=(300_000, 10, "sum"))
        if k:
            flows.append(out.flow)
        if ids is not None:
            tracks.append(out.tracks.xy[out.tracks.index_of(ids)])
    return np.stack(flows), (np.stack(tracks) if tracks else None), times


def _gain(flows: np.ndarray) -> float:
    """Least-squares slope of the flow against the true displacement, inner pixels."""
    f = flows[:, 16:-16, 16:-16].reshape(-1, 2).astype(np.float64)
    g = V / RATE_HZ
    return float((f @ g).sum() / (len(f) * (g @ g)))


@pytest.mark.parametrize("rate", [0.3e6, 1e6, 5e6])
def test_flow_magnitude_is_right_at_every_event_rate(rate):
    ev = _dots_events(rate, 0.45)
    flows, _, _ = _run(ev, 10)
    assert 0.97 <= _gain(flows) <= 1.03


def test_fixed_count_images_were_biased_at_low_rates():
    # the former default (the N/4 newest events: ~250 ms at 0.3 M ev/s, overlapping images)
    # reports too short a flow; the per-period window does not
    ev = _dots_events(0.3e6, 0.45)
    old, _, _ = _run(ev, 10, bins=(-3,))
    assert _gain(old) < 0.9


def test_tracks_follow_the_dots_without_drift():
    ev = _dots_events(1e6, 1.2, seed=1)
    q = np.array([[40.0, 30.0], [80.0, 60.0], [60.0, 50.0], [30.0, 70.0]])
    _, tracks, times = _run(ev, 30, queries=q)
    dt = (times - times[0]) / 1e9
    truth = q[None] + dt[:, None, None] * V[None, None]
    err = np.linalg.norm(tracks - truth, axis=2)
    assert err[0].max() < 1e-4  # a query given at the output time is not moved by that output
    inside = (truth[..., 0] < W - 8) & (truth[..., 1] < H - 8)
    assert np.median(err[inside]) < 0.5
    assert err[inside].max() < 1.5


def test_sparse_streams_use_a_longer_baseline():
    # 0.05 M ev/s: ~1 700 events per output on a 160x120 frame, below sparse_fill x pixels;
    # two disjoint multi-period windows give a far better flow than one period's sparse image
    ev = _dots_events(0.05e6, 0.6)
    err = {}
    for m in (6, 1):
        flows, _, _ = _run(ev, 14, max_baseline=m)
        err[m] = float(np.abs(flows[:, 16:-16, 16:-16] - V / RATE_HZ).mean())
    assert err[6] < 0.5
    assert err[1] > 0.7


@pytest.mark.parametrize("field_down", [4, 1])
def test_flat_regions_are_filled_from_their_neighbours(field_down):
    # between the dots the images are flat: DIS leaves patches there, the event-weighted fill
    # (the default) brings the flow there close to the true displacement, at the default
    # field resolution (1/4) as at the processing resolution (mean error 0.20 vs 0.25 px)
    ev = _dots_events(0.3e6, 0.45)
    err = {}
    for fill in (8, 0):
        flows, _, _ = _run(ev, 10, fill_down=fill, field_down=field_down)
        err[fill] = float(np.abs(flows[:, 16:-16, 16:-16] - V / RATE_HZ).mean())
        if fill:
            assert 0.97 <= _gain(flows) <= 1.03
    assert err[8] < 0.85 * err[0]


def test_sparse_streams_read_both_windows_whole():
    # the older of the two disjoint windows must not be cut short by the events read
    est = get_backend("classical")
    assert est.substeps == 1 and est.events_needed(300_000, 10) == 150_000
    one = get_backend("classical", max_baseline=1, substeps=1)
    assert one.events_needed(300_000, 10) == 75_000
    # sub-steps (the accurate preset's) read back to the previous output: a whole stack
    assert get_backend("classical", substeps=2).events_needed(300_000, 10) == 300_000
    assert get_backend("classical", preset="accurate").events_needed(300_000, 10) == 300_000


class _CountingDis:
    """Wraps a DIS instance and counts its calc calls."""

    def __init__(self, dis):
        self.dis, self.calls = dis, 0

    def calc(self, *args):
        self.calls += 1
        return self.dis.calc(*args)


@pytest.mark.parametrize("every,calls", [(8, 2), (4, 4), (3, 6), (1, 16)])
def test_keyframe_flow_runs_every_anchor_every_outputs(every, calls):
    # 17 outputs: the first sets the keyframe, then two keyframe intervals of 8 outputs; the
    # keyframe DIS runs at every `every`-th output of an interval and at its last one
    ev = _dots_events(1e6, 0.7, seed=2)
    est = get_backend("classical", max_queries=0, anchor_every=every)
    est.reset(W, H)
    est.add_queries(np.array([[40.0, 30.0], [80.0, 60.0]]), t_ns=3 * PERIOD_NS)
    spy = est._dis_kf = _CountingDis(est._dis_kf)
    for k in range(17):
        t = PERIOD_NS * (3 + k)
        window = ev[: int(np.searchsorted(ev["t"], t, side="right"))][-300_000:]
        est.step(None, int(t), events=window, stack_spec=(300_000, 10, "sum"))
    assert spy.calls == calls


def _object_events(rate: float, duration: float, speed: float, seed: int = 0):
    """A 36 px square of dots crossing a still, event-free background along x at ``speed``
    px/s (bouncing off the borders), plus 0.2 % uniform noise events; returns the events and
    the square's left edge x(t)."""
    rng = np.random.default_rng(seed)
    size, n_dots = 36, 400
    span = W + size

    def left(t):
        x = (speed * t - 5.0) % (2 * span)
        return np.where(x > span, 2 * span - x, x) - size

    p0 = rng.uniform(0, size, size=(n_dots, 2))
    n = int(rate * duration)
    t = rng.uniform(0.0, duration, n)
    k = rng.integers(0, n_dots, n)
    xy = p0[k] + rng.normal(0.0, 0.35, size=(n, 2))
    xy[:, 0] += left(t)
    xy[:, 1] += H / 2 - size / 2
    n_noise = n // 500
    t = np.concatenate([t, rng.uniform(0.0, duration, n_noise)])
    xy = np.rint(np.concatenate([xy, rng.uniform([0, 0], [W, H], size=(n_noise, 2))]))
    order = np.argsort(t, kind="stable")
    t, xy = t[order], xy[order]
    keep = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
    ev = np.zeros(int(keep.sum()), EVENT_DTYPE)
    ev["x"], ev["y"] = xy[keep, 0], xy[keep, 1]
    ev["polarity"] = rng.integers(0, 2, ev.size)
    ev["t"] = (t[keep] * 1e9).astype(np.int64)
    return ev, left


def _object_scores(flows, times, left):
    """(the square's flow gain over its inner pixels, mean |flow| far from it) over the steps."""
    num = den = 0.0
    far = []
    y0 = int(H / 2 - 18)
    for k, f in enumerate(flows):
        x0, x1 = left(times[k] / 1e9), left(times[k + 1] / 1e9)
        dx, xi = float(x1 - x0), int(np.floor(x0))
        inner = f[y0 + 3:y0 + 33, max(0, xi + 3):max(0, min(W, xi + 33)), 0]
        if inner.size > 50:
            num += float(inner.sum()) * dx
            den += inner.size * dx * dx
        out = np.ones((H, W), bool)
        out[y0 - 25:y0 + 61, max(0, xi - 40):max(0, xi + 76)] = False
        far.append(float(np.linalg.norm(f[out], axis=1).mean()))
    return num / den, float(np.mean(far))


def _object_run(rate: float, speed: float, **opts) -> tuple[float, float]:
    """:func:`_object_scores` of 20 outputs of the square at ``speed`` px/s, ``rate`` ev/s."""
    ev, left = _object_events(rate, 0.75, speed)
    flows, _, times = _run(ev, 20, **opts)
    return _object_scores(flows, times, left)


def test_a_still_background_gets_no_flow_from_a_fast_object():
    # objects1500 of the sweep (still camera, two fast objects): DIS's coarse levels spread the
    # objects' flow over the event-free background, EPE 19.7 px against 4.5 for zero flow; with
    # most of the view event-free the flow there fades to zero (fill_floor)
    bg = {f: _object_run(2e6, 600.0, fill_floor=f)[1] for f in (1.0, 0.0)}
    assert bg[0.0] > 4.0  # px per output: the object moves 20
    assert bg[1.0] < 0.25 * bg[0.0]


def test_a_fast_object_in_a_dense_stream_is_followed_by_sub_steps():
    # 40 px per output (1200 px/s at 30 Hz, a quarter of the frame) at 5 M events/s: over the
    # whole period DIS loses the object (gain 0.45); two sub-periods of 20 px each, composed,
    # follow it (the sweep's objects1500: gain 0.80 -> 0.94); without the fast prior, which
    # starts DIS from the last flow instead (prior_px, test_fast_motion_flow_magnitude_is_right)
    gain = {k: _object_run(5e6, 1200.0, substeps=k, prior_px=0.0)[0] for k in (2, 1)}
    assert gain[1] < 0.6
    assert 0.8 <= gain[2] <= 1.05


def test_sub_steps_wait_for_fast_motion_and_dense_events():
    # the dots at 3 px per output (below substep_px): never sub-stepped,
    # the same flow as without sub-steps
    ev = _dots_events(1e6, 0.45)
    a, _, _ = _run(ev, 6, substeps=2)
    b, _, _ = _run(ev, 6, substeps=1)
    assert np.array_equal(a, b)
    c, _, _ = _run(ev, 6, substeps=2, substep_px=0.0)  # always (the stream is dense enough)
    assert not np.array_equal(a, c)


def _sim(speed: float, cell: float, contrast: float, duration: float = 1.0):
    """The project simulator's events of a textured background drifting at ``speed`` px/s
    (``cell`` px texture features, contrast threshold ``contrast``), and its ground truth."""
    from teto_ros.sim import SimConfig, make_sweep_scene, simulate

    scene = make_sweep_scene(W, H, seed=0, speed=speed, texture_cell=cell)
    cfg = SimConfig(contrast_on=contrast, contrast_off=contrast).validate()
    res = simulate(scene, duration, config=cfg, render_frames=False)
    return res.events, res.gt


def _slow_sim(contrast: float, duration: float = 1.0):
    """20 px/s (0.67 px per 30 Hz output; the sweep's slow20 at 160x120, finer texture)."""
    return _sim(20.0, 14.0, contrast, duration)


def _sim_gain(ev, gt, skip: int = 6, **opts) -> float:
    """The sweep's gain (least-squares slope of predicted on true flow, all pixels) over the
    outputs after the first ``skip`` (the speed that sets the baseline is learnt there)."""
    est = get_backend("classical", max_queries=0, **opts)
    est.reset(W, H)
    need = int(est.events_needed(300_000, 10))
    base = int(gt.sensor_t0_ns)
    times = base + PERIOD_NS * np.arange(3, int((ev["t"][-1] - base) / PERIOD_NS), dtype=np.int64)
    num = den = 0.0
    for k, t in enumerate(times):
        window = ev[: int(np.searchsorted(ev["t"], t, side="right"))][-need:]
        out = est.step(None, int(t), events=window, stack_spec=(300_000, 10, "sum"))
        if k > skip:
            g = gt.flow(int(times[k - 1]), int(t)).astype(np.float64)
            num += float((out.flow * g).sum())
            den += float((g * g).sum())
    return num / den


@pytest.mark.parametrize("contrast", [0.1, 0.04, pytest.param(0.015, marks=pytest.mark.slow)])
def test_slow_motion_flow_magnitude_is_right_at_every_event_rate(contrast):
    # the sweep's slow20 (gain 1.116): a pixel fires again only after a further contrast step,
    # so the event images of two adjacent windows are anti-correlated pixel by pixel and DIS
    # over-estimates sub-pixel displacements between them (rendered frames: gain 1.01); a
    # baseline of baseline_px (3.5 px) of the last speed, kept images of earlier outputs, is
    # unbiased. contrast 0.1 / 0.04 / 0.015: 0.13 / 0.56 / 0.98 M events/s here (measured
    # gains without the long baseline: 1.19 / 1.10 / 1.08)
    ev, gt = _slow_sim(contrast)
    assert 0.97 <= _sim_gain(ev, gt) <= 1.03
    assert _sim_gain(ev, gt, baseline_px=0.0) > 1.05


@pytest.mark.parametrize("speed, contrast", [(80.0, 0.35), (60.0, 0.3)])
def test_sparse_coarse_texture_flow_magnitude_is_right(speed, contrast):
    # the sweep's ego80_sparse (gain 0.964) at 160x120: a sparse stream (two 2-period windows)
    # of a coarse texture, whose event images are thin, speckled edges; DIS matched them short
    # (measured gains without the sparse blur and fill: 0.954 / 0.941); blurred to sparse_blur
    # and filled from the strong edges over a wider reach, the flow is unbiased
    ev, gt = _sim(speed, 24.0, contrast)
    assert 0.97 <= _sim_gain(ev, gt) <= 1.03
    assert _sim_gain(ev, gt, sparse_blur=0, sparse_fill_sigma=0, sparse_fill_power=1) < 0.96


def test_sparse_keyframe_flow_keeps_tracks_from_drifting():
    # slow, sparse, coarse texture (0.01 M ev/s here): the keyframe flow that re-anchors the
    # tracks is made as the step flow (blurred images, the sparse fill); from DIS's raw flow the
    # anchored tracks drifted (the sweep's slow20: median error after 2 s 1.7 -> 0.7 px)
    ev, gt = _sim(20.0, 24.0, 0.35, duration=2.0)
    gx, gy = np.meshgrid(np.linspace(20, W - 20, 6), np.linspace(20, H - 20, 5))
    q = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)
    base = int(gt.sensor_t0_ns)
    times = base + PERIOD_NS * np.arange(3, int((ev["t"][-1] - base) / PERIOD_NS), dtype=np.int64)
    err = {}
    for fill in (True, False):
        est = get_backend("classical", max_queries=0, sparse_kf_fill=fill)
        est.reset(W, H)
        need = int(est.events_needed(300_000, 10))
        for k, t in enumerate(times):
            if k == 3:  # once the speed that sets the baseline is known
                ids = est.add_queries(q, t_ns=int(t))
            window = ev[: int(np.searchsorted(ev["t"], t, side="right"))][-need:]
            out = est.step(None, int(t), events=window, stack_spec=(300_000, 10, "sum"))
        truth, vis = gt.tracks(q, int(times[3]), times[-1:])
        e = np.linalg.norm(out.tracks.xy[out.tracks.index_of(ids)] - truth[:, -1], axis=1)
        err[fill] = float(np.median(e[vis[:, -1]]))
    assert err[True] < 1.6  # (measured 1.2)
    assert err[False] > 2.5  # (measured 3.3)


def test_long_baselines_wait_for_slow_motion():
    # the dots at 3 px per output: never a speed-driven baseline (baseline_px 3.5 px), the
    # flow is exactly that of baseline_px 0; at 0.67 px per output it is used, and the dots
    # (events at random times, no anti-correlation) keep an unbiased, better flow
    ev = _dots_events(1e6, 0.45)
    a, _, _ = _run(ev, 8)
    b, _, _ = _run(ev, 8, baseline_px=0.0)
    assert np.array_equal(a, b)
    slow = V / 5
    ev = _dots_events(1e6, 0.6, v=slow)
    err = {}
    for bpx in (3.5, 0.0):
        flows, _, _ = _run(ev, 14, baseline_px=bpx)
        f = flows[6:, 16:-16, 16:-16].reshape(-1, 2).astype(np.float64)
        g = slow / RATE_HZ
        assert 0.95 <= float((f @ g).sum() / (len(f) * (g @ g))) <= 1.05
        err[bpx] = float(np.abs(f - g).mean())
    assert err[3.5] < 0.5 * err[0.0]


def _fast_dots(rate: float, v=(1200.0, 600.0), w: int = 320, h: int = 240,
               duration: float = 0.4, seed: int = 0) -> np.ndarray:
    """Events of dots crossing a ``w`` x ``h`` frame at ``v`` px/s (the dots start where they
    cross the frame during ``duration``); ``rate``: events per second inside the frame."""
    rng = np.random.default_rng(seed)
    v = np.asarray(v)
    lo, hi = -v * duration - 10, np.array([w + 10, h + 10])
    share = w * h / float(np.prod(hi - lo))  # of the dots' area inside the frame
    n_dots = int(w * h / 20 / share)
    p0 = rng.uniform(lo, hi, size=(n_dots, 2))
    n = int(rate * duration / share)
    t = np.sort(rng.uniform(0.0, duration, n))
    k = rng.integers(0, n_dots, n)
    xy = np.rint(p0[k] + v[None] * t[:, None] + rng.normal(0.0, 0.35, size=(n, 2)))
    keep = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    ev = np.zeros(int(keep.sum()), EVENT_DTYPE)
    ev["x"], ev["y"] = xy[keep, 0], xy[keep, 1]
    ev["polarity"] = rng.integers(0, 2, ev.size)
    ev["t"] = (t[keep] * 1e9).astype(np.int64)
    return ev


def _fast_flows(ev: np.ndarray, n_outputs: int = 10, w: int = 320, h: int = 240, **opts):
    est = get_backend("classical", max_queries=0, **opts)
    est.reset(w, h)
    flows = []
    for k in range(n_outputs):
        t = PERIOD_NS * (3 + k)
        window = ev[: int(np.searchsorted(ev["t"], t, side="right"))][-300_000:]
        out = est.step(None, int(t), events=window, stack_spec=(300_000, 10, "sum"))
        flows.append(out.flow)
    return np.stack(flows[1:])


def _fast_gain(flows: np.ndarray, v=(1200.0, 600.0), skip: int = 1) -> float:
    """The gain over the inner pixels of the flows after the first ``skip``."""
    f = flows[skip:, 32:-32, 32:-32].reshape(-1, 2).astype(np.float64)
    g = np.asarray(v) / RATE_HZ
    return float((f @ g).sum() / (len(f) * (g @ g)))


@pytest.mark.parametrize("v", [(1200.0, 600.0), (1500.0, 750.0)])
def test_fast_motion_flow_magnitude_is_right(v):
    # 45 / 56 px per output (30 Hz) on a 320x240 frame at 3 M events/s: from zero DIS finds
    # only a few px of its coarsest level (gain 0.01 here; the sweep's ego1500, 50 px per
    # output: 0.56); started from the last output's flow (prior_px; the stream's first flow
    # from a phase-correlation shift) it is right from the first flow on. (Scored after the
    # first flow: the stream's first image spans all the events before it, so its mean time
    # does not describe it.)
    ev = _fast_dots(3e6, v=v)
    on, off = _fast_flows(ev), _fast_flows(ev, prior_px=0.0)
    assert 0.97 <= _fast_gain(on, v=v) <= 1.03
    assert _fast_gain(off, v=v) < 0.5


def test_a_wrong_fast_prior_does_not_perpetuate_itself():
    # 45 px per output at 0.3 M events/s: streaks of a few events per dot, which no flow maps
    # onto each other; a prior that the images do not bear out (_PRIOR_FIT) is dropped, so the
    # flow stays near the zero-start DIS's instead of locking onto a wrong one (gain -0.5
    # before that check)
    ev = _fast_dots(0.3e6)
    assert abs(_fast_gain(_fast_flows(ev))) < 0.3


def test_fast_priors_wait_for_fast_motion():
    # the dots at 3 px per output (below prior_px 8): DIS starts from zero, the flow is exactly
    # that of prior_px 0; a stream whose first flow is slow never takes the phase correlation's
    ev = _dots_events(1e6, 0.45)
    a, _, _ = _run(ev, 8)
    b, _, _ = _run(ev, 8, prior_px=0.0)
    assert np.array_equal(a, b)


class _InitSpy:
    """Wraps a DIS instance and counts its calls with and without an initial flow."""

    def __init__(self, dis):
        self.dis, self.given, self.zero = dis, 0, 0

    def calc(self, a, b, init):
        if init is None:
            self.zero += 1
        else:
            self.given += 1
        return self.dis.calc(a, b, init)


def test_the_backward_dis_from_zero_is_never_given_an_initial_flow():
    # OpenCV's DIS (4.13) starts every later call without an initial flow from its last result
    # once it has been given one: the sub-steps' backward flow, started from the negated
    # forward flow, must run on its own instance, or the backward flow of every later output
    # without sub-steps starts from a stale flow (the accurate preset did until the sixth
    # session)
    ev, left = _object_events(5e6, 0.75, 1200.0)
    est = get_backend("classical", max_queries=0, substeps=2, prior_px=0.0)
    est.reset(W, H)
    zero = est._dis_b = _InitSpy(est._dis_b)
    given = est._dis_bp = _InitSpy(est._dis_bp)
    xs = np.arange(8.0, W - 8.0, 12.0)
    est.add_queries(np.stack([xs, np.full_like(xs, H / 2)], axis=1), t_ns=3 * PERIOD_NS)
    for k in range(20):
        t = PERIOD_NS * (3 + k)
        window = ev[: int(np.searchsorted(ev["t"], t, side="right"))][-300_000:]
        est.step(None, int(t), events=window, stack_spec=(300_000, 10, "sum"))
    assert given.given > 0 and given.zero == 0  # sub-stepped outputs ran (fast object)
    assert zero.given == 0 and zero.zero > 0  # outputs without sub-steps: DIS from zero
