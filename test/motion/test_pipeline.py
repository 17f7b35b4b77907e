"""The ROS-free tracking pipeline: event-time clock, coalescing, restarts, stamps, config."""

from __future__ import annotations

import numpy as np
import pytest

from teto_ros.events.types import EVENT_DTYPE
from teto_ros.contract.params import (PARAM_SPECS, PipelineConfig, PipelineConfigError,
                                      validate_value)
from teto_ros.motion.pipeline import TrackingPipeline


from teto_ros.motion.base import Estimator, MotionOutput  # noqa: E402

W, H = 64, 48
MS = 1_000_000


class StubEstimator(Estimator):
    """Records what the pipeline hands it; flow = (t_ns - t_prev) / 1e6 in x (known answer)."""

    name = "stub"

    def __init__(self):
        super().__init__(max_queries=4, seeding="grid")
        self.calls = []
        self.resets = []
        self.t_prev = None

    def reset(self, width, height):
        super().reset(width, height)
        self.resets.append((width, height))
        self.t_prev = None

    def step(self, stack, t_ns, events=None):
        self._require_reset()
        self.calls.append((int(t_ns), stack.shape, 0 if events is None else len(events),
                           None if events is None or not len(events) else int(events["t"][-1])))
        flow = np.zeros((self.height, self.width, 2), np.float32)
        if self.t_prev is not None:
            flow[..., 0] = (t_ns - self.t_prev) / 1e6
        self.t_prev = t_ns
        self.queries.update(self.queries.xy + np.float32([1.0, 0.0]))
        self.queries.reseed(t_ns=t_ns)
        return MotionOutput(t_ns=int(t_ns), flow=flow, flow_ref=None, t_ref_ns=int(t_ns),
                            tracks=self.queries.trackset(), timing={"total": 0.0})


def events_between(t0_ns, t1_ns, n, seed=0, w=W, h=H):
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["x"] = rng.integers(0, w, n)
    ev["y"] = rng.integers(0, h, n)
    ev["polarity"] = rng.integers(0, 2, n)
    ev["t"] = np.sort(rng.integers(t0_ns, t1_ns, n))
    return ev


def small_config(**kw):
    base = dict(n_events=2_000, bins=4, rate_hz=100.0, mask_n_wide=200, mask_n_narrow=20,
                render_events=500)
    base.update(kw)
    return PipelineConfig.from_mapping(base)


def packets(t0, t1, per_ms=100, step_ms=1, seed=0):
    """1 ms packets of uniformly timed events over [t0, t1) ns."""
    out = []
    for k, ts in enumerate(range(t0, t1, step_ms * MS)):
        out.append(events_between(ts, ts + step_ms * MS, per_ms * step_ms, seed=seed + k))
    return out


def test_offline_clock_outputs_at_exact_ticks_and_known_flow():
    est = StubEstimator()
    p = TrackingPipeline(small_config(), estimator=est)
    t0 = 5_000 * MS
    outs = []
    for pk in packets(t0, t0 + 100 * MS):
        p.push_events(pk, W, H, stamp_ns=int(pk["t"][0]) + 7_000_000_000)
        outs += p.process_due(render=("mask", "event_frame", "flow_viz", "tracks_viz", "history"))
    first_t = int(packets(t0, t0 + MS)[0]["t"][0])
    # 100 Hz over ~100 ms of events: ticks at first_t +
    # 10 ms * k while an event at/after it has arrived
    expect = [first_t + 10 * MS * k for k in range(1, 11) if first_t
              + 10 * MS * k <= p.buffer.t_last]
    assert [o.t_sensor_ns for o in outs] == expect
    assert [o.index for o in outs] == list(range(len(expect)))
    assert p.dropped_outputs == 0
    # every stack was built from events at or before the tick only, at most N of them
    for (t, shape, n, t_ev_last), o in zip(est.calls, outs):
        assert shape == (H, W, 4) and 0 < n <= 2_000 and t_ev_last <= t
    # known answer from the stub: 10 ms between outputs -> flow x = 10
    assert outs[0].flow[..., 0].max() == 0.0
    np.testing.assert_allclose(outs[1].flow[..., 0], 10.0)
    # stamps: header offset 7 s is recovered exactly (EMA of a constant offset)
    for o in outs:
        assert o.t_ros_ns == o.t_sensor_ns + 7_000_000_000
    o = outs[-1]
    assert o.mask.shape == (H, W) and o.mask.dtype == bool
    assert o.event_frame.shape == (H, W, 3) and o.event_frame.dtype == np.uint8
    assert o.flow_viz.shape == (H, W, 3) and o.tracks_viz.shape == (H, W, 3)
    assert o.mask_t_sensor_ns <= o.t_sensor_ns
    # tracks advance by one pixel per output in the stub; history keeps the trail
    assert 1 <= len(o.tracks) <= 4
    trail = o.history[int(o.tracks.ids[0])]
    assert trail.shape[1] == 2 and np.all(np.diff(trail[:, 0]) == 1.0)


def test_lazy_rendering_skips_unrequested_images():
    p = TrackingPipeline(small_config(), estimator=StubEstimator())
    p.push_events(events_between(0, 30 * MS, 3000), W, H)
    outs = p.process_due(render=())
    assert len(outs) >= 2
    assert all(o.mask is None and o.event_frame is None and o.flow_viz is None
               and o.tracks_viz is None
               for o in outs)
    assert "render" not in outs[0].timing and "stack" in outs[0].timing


def test_live_coalescing_counts_dropped_outputs():
    est = StubEstimator()
    p = TrackingPipeline(small_config(), estimator=est)
    p.push_events(events_between(0, 1 * MS, 100), W, H)
    assert p.due_count() == 0 and p.process_latest() is None
    # a burst covering 55 ms -> 5 ticks due; live mode computes only the newest
    p.push_events(events_between(1 * MS, 56 * MS, 5000, seed=1), W, H)
    t_first = int(events_between(0, 1 * MS, 100)["t"][0])
    n_due = p.due_count()
    assert n_due == (p.buffer.t_last - (t_first + 10 * MS)) // (10 * MS) + 1
    out = p.process_latest(render=())
    assert out.t_sensor_ns == t_first + 10 * MS * n_due
    assert p.dropped_outputs == n_due - 1
    assert p.process_latest() is None
    assert len(est.calls) == 1


def test_geometry_change_and_time_reset_restart_the_stream():
    est = StubEstimator()
    p = TrackingPipeline(small_config(), estimator=est)
    p.push_events(events_between(100 * MS, 130 * MS, 3000), W, H)
    assert len(p.process_due(render=())) >= 2
    assert est.resets == [(W, H)]
    # new geometry: buffer cleared, estimator reset to the new size
    p.push_events(events_between(130 * MS, 160 * MS, 3000, w=32, h=16), 32, 16)
    outs = p.process_due(render=())
    assert outs and outs[0].motion.flow.shape == (16, 32, 2)
    assert est.resets[-1] == (32, 16) and p.geometry_changes == 1
    # sensor time jumps back by 100 ms (publisher
    # restart / bag loop): confirmed by the next message
    n_before = p.outputs
    p.push_events(events_between(20 * MS, 35 * MS, 1500, w=32, h=16), 32, 16)
    assert p.time_resets == 0  # one message is not enough (could be garbage)
    p.push_events(events_between(35 * MS, 50 * MS, 1500, w=32, h=16, seed=1), 32, 16)
    assert p.time_resets == 1
    outs = p.process_due(render=())
    assert outs and outs[0].t_sensor_ns < 60 * MS and p.outputs > n_before
    assert len(est.resets) == 3


def test_forward_gap_resyncs_instead_of_bursting():
    p = TrackingPipeline(small_config(max_gap_s=0.05), estimator=StubEstimator())
    p.push_events(events_between(0, 25 * MS, 1000), W, H)
    n1 = len(p.process_due(render=()))
    p.push_events(events_between(10_000 * MS, 10_001 * MS, 100), W, H)  # 10 s later
    assert p.process_due(render=()) == [] and p.clock_resyncs == 0  # held until confirmed
    p.push_events(events_between(10_001 * MS, 10_002 * MS, 100, seed=1), W, H)
    outs = p.process_due(render=())
    assert p.clock_resyncs == 1
    assert len(outs) == 1 and 10_000 * MS < outs[0].t_sensor_ns <= p.buffer.t_last
    assert n1 == 2


def test_single_wild_time_message_is_rejected_not_reset():
    """One message with garbage times (forward or backward) must not restart tracking."""
    est = StubEstimator()
    p = TrackingPipeline(small_config(), estimator=est)
    base = 10_000 * MS
    outs = []
    for k in range(40):
        t0 = base + k * MS
        if k == 15:
            t0 += 100_000 * MS  # corrupt time words: +100 s
        elif k == 25:
            t0 -= 5_000 * MS  # corrupt time words: -5 s
        p.push_events(events_between(t0, t0 + MS, 100, seed=k), W, H)
        outs += p.process_due(render=())
    assert p.time_resets == 0 and p.clock_resyncs == 0
    assert (p.pipeline_faults["time_jump_rejected"] == 2
            and p.pipeline_faults["events_rejected"] == 200)
    assert len(est.resets) == 1 and len(outs) == 3
    assert np.all(np.diff([o.t_sensor_ns for o in outs]) == 10 * MS)


def test_stats_and_faults_from_messages():
    """Messages go through the real StreamDecoder; garbage is counted, never raised."""
    from teto_ros.events.codecs import encode_evt3

    class Stamp:
        def __init__(self, ns):
            self.sec, self.nanosec = divmod(ns, 1_000_000_000)

    class Header:
        def __init__(self, ns):
            self.stamp, self.frame_id = Stamp(ns), "cam"

    class Packet:
        def __init__(self, payload, seq, stamp_ns, encoding="evt3", width=W, height=H):
            self.header, self.width, self.height, self.seq = Header(stamp_ns), width, height, seq
            self.time_base, self.encoding, self.is_bigendian = 0, encoding, False
            self.events = np.frombuffer(payload, np.uint8)

    p = TrackingPipeline(small_config(), estimator=StubEstimator())
    ev = events_between(1_000 * MS, 1_040 * MS, 4000)
    payload = encode_evt3(ev)
    p.push_message(Packet(payload, 0, 50_000_000_000))
    p.push_message(Packet(b"\x01\x02\x03", 1, 50_010_000_000))  # odd byte count
    # seq gap + unknown encoding
    p.push_message(Packet(payload[:100], 5, 50_020_000_000, encoding="nonsense"))
    s = p.stats()
    assert s["messages"] == 3 and s["events_in"] == 4000
    assert s["faults_total"] >= 2 and s["lost_messages"] >= 3
    outs = p.process_due(render=())
    assert len(outs) >= 3
    # ROS time of the output = stamp of the first message
    # + (t - first sensor time); evt3 has us resolution
    o = outs[0]
    assert o.t_ros_ns == 50_000_000_000 + (o.t_sensor_ns - int(ev["t"][0]) // 1000 * 1000)


def test_config_validation_messages():
    assert PipelineConfig().validate().n_events == 300_000
    with pytest.raises(PipelineConfigError, match="'bins' = 0 is below its minimum 1"):
        PipelineConfig.from_mapping({"bins": 0})
    with pytest.raises(PipelineConfigError, match="must be one of"):
        PipelineConfig.from_mapping({"backend": "magic"})
    with pytest.raises(PipelineConfigError, match="unknown tracker parameter"):
        PipelineConfig.from_mapping({"nonsense": 1})
    with pytest.raises(PipelineConfigError, match="must be an integer"):
        validate_value("n_events", 3.5)
    with pytest.raises(PipelineConfigError, match="must not exceed"):
        PipelineConfig.from_mapping({"mask_n_narrow": 20_000})
    with pytest.raises(PipelineConfigError, match="finite"):
        validate_value("rate_hz", float("nan"))
    assert validate_value("rate_hz", 30) == 30.0
    assert {s.name for s in PARAM_SPECS} >= {"backend", "checkpoint", "n_events", "bins",
                                             "rate_hz", "max_tracks",
                                             "grid_spacing", "reseed_every", "mask_n_wide",
                                             "mask_n_narrow"}


def test_reconfigure_restarts_with_new_rate():
    est = StubEstimator()
    p = TrackingPipeline(small_config(), estimator=est)
    p.push_events(events_between(0, 50 * MS, 3000), W, H)
    assert len(p.process_due(render=())) >= 4
    p.reconfigure(small_config(rate_hz=50.0))
    p.push_events(events_between(50 * MS, 100 * MS, 3000, seed=3), W, H)
    outs = p.process_due(render=())
    assert len(outs) >= 2
    assert np.all(np.diff([o.t_sensor_ns for o in outs]) == 20 * MS)


def test_classical_backend_through_pipeline_on_simulated_translation():
    """The real default backend: flow between outputs matches a known translation (sim GT)."""
    from teto_ros import sim
    scene = sim.make_scene("ego_only", width=160, height=120, seed=1, speed=3.0)
    res = sim.simulate(scene, 0.25)
    p = TrackingPipeline(PipelineConfig.from_mapping(
        dict(n_events=30_000, rate_hz=20.0, max_tracks=32,
                                                          mask_n_wide=2_000, mask_n_narrow=200)))
    ev = res.events
    outs = []
    for chunk in np.array_split(ev, 50):
        p.push_events(chunk, 160, 120)
        outs += p.process_due(render=("mask",))
    assert len(outs) >= 4
    from teto_ros.eval.flow import flow_metrics

    epes, mags = [], []
    for a, b in zip(outs[1:-1], outs[2:]):
        gt = res.gt.flow(a.t_sensor_ns, b.t_sensor_ns)
        epes.append(flow_metrics(b.flow, gt)["epe"])
        mags.append(float(np.linalg.norm(gt, axis=2).mean()))
    # much better than predicting zero motion
    assert np.mean(epes) < 0.6 * np.mean(mags), (epes, mags)


def test_teto_backend_plugs_into_the_pipeline():
    """The learned backend through the same pipeline (random weights: shapes/plumbing only)."""
    pytest.importorskip("torch", reason="torch not installed")
    from teto_ros.motion.base import BackendError

    with pytest.raises(BackendError, match="checkpoint"):  # the bundled weights turned off
        TrackingPipeline(PipelineConfig.from_mapping(dict(backend="teto"),
                                                     backend_options={"use_bundled": False}))
    cfg = PipelineConfig.from_mapping(dict(backend="teto", n_events=5_000, rate_hz=30.0,
                                           mask_n_wide=500,
                                           mask_n_narrow=50, render_events=500, max_tracks=8),
                                      backend_options={"allow_random_weights": True})
    p = TrackingPipeline(cfg)
    outs = []
    for k in range(8):
        p.push_events(events_between(k * 5 * MS, (k + 1) * 5 * MS, 1000, seed=k, w=96, h=64), 96,
                      64)
        outs += p.process_due(render=("mask",))
    assert len(outs) == 1 and p.last_error is None
    assert outs[0].flow.shape == (64, 96, 2) and np.isfinite(outs[0].flow).all()
    assert 0 < len(outs[0].tracks) <= 8


def test_overlay_uses_camera_frame_stamped_at_or_before_the_output():
    p = TrackingPipeline(small_config(), estimator=StubEstimator())
    for k, t in enumerate((5 * MS, 12 * MS, 40 * MS)):  # ROS = sensor time here (no header stamps)
        p.set_image(np.full((H, W, 3), 10 * (k + 1), np.uint8), stamp_ns=t)
    p.push_events(events_between(0, 25 * MS, 2000), W, H)
    outs = p.process_due(render=("tracks_viz",))
    first = int(events_between(0, 25 * MS, 2000)["t"][0])
    assert [o.t_sensor_ns for o in outs] == [first + 10 * MS, first + 20 * MS]
    # output at ~10 ms -> frame stamped 5 ms (value
    # 10); at ~20 ms -> frame stamped 12 ms (value 20)
    assert [int(np.median(o.tracks_viz)) for o in outs] == [10, 20]
    p.set_image(None)
    p.push_events(events_between(25 * MS, 35 * MS, 500, seed=2), W, H)
    out = p.process_due(render=("tracks_viz", "event_frame"))[0]
    # falls back to events
    assert np.array_equal(np.median(out.tracks_viz), np.median(out.event_frame))


def test_skip_due_when_nobody_listens_then_restart_estimator():
    est = StubEstimator()
    p = TrackingPipeline(small_config(), estimator=est)
    p.push_events(events_between(0, 35 * MS, 2000), W, H)
    assert p.skip_due() == 3 and p.idle_skipped == 3 and p.due_count() == 0 and est.calls == []
    p.push_events(events_between(35 * MS, 60 * MS, 2000, seed=1), W, H)
    outs = p.process_due(render=())
    assert len(outs) == 2 and len(est.resets) == 1
    assert outs[0].flow[..., 0].max() == 0.0  # restarted: no flow across the idle gap
    assert p.stats()["idle_skipped_outputs"] == 3 and p.dropped_outputs == 0


def test_classical_events_only_path_equals_the_stacked_path():
    """The pipeline skips the full stack for an events_only estimator: outputs are identical."""
    from teto_ros.sim.synthetic import SyntheticStream

    cfg = dict(n_events=20_000, mask_n_wide=2_000, mask_n_narrow=200, render_events=2_000,
               max_tracks=16)
    pa, pb = TrackingPipeline(PipelineConfig(**cfg)), TrackingPipeline(PipelineConfig(**cfg))
    pb.estimator.events_only = False  # instance override: the ExpStacker path
    assert pa.estimator.events_only is True
    s = SyntheticStream(120, 90, rate_eps=600_000, seed=7)
    outs_a, outs_b = [], []
    for _ in range(200):
        ev = s.events(600, s.t, s.t + 1_000_000)
        s.t += 1_000_000
        pa.push_events(ev, 120, 90)
        pb.push_events(ev, 120, 90)
        outs_a += pa.process_due(render=())
        outs_b += pb.process_due(render=())
    assert len(outs_a) == len(outs_b) >= 5
    for oa, ob in zip(outs_a, outs_b):
        assert oa.t_sensor_ns == ob.t_sensor_ns and np.array_equal(oa.flow, ob.flow)
        assert np.array_equal(oa.tracks.xy, ob.tracks.xy)


def test_each_output_counts_latency_from_the_packet_that_completed_it():
    """A burst makes several outputs due at once: each one's ``arrival`` is that of the first
    packet whose events reached its tick, not that of the packet that completed an earlier one."""
    p = TrackingPipeline(small_config(), estimator=StubEstimator())
    pks = packets(0, 60 * MS)
    first = int(pks[0]["t"][0])
    arrivals = {}
    for k, pk in enumerate(pks):  # packet k "arrives" at k seconds
        before = p.buffer.t_last if len(p.buffer) else None
        p.push_events(pk, W, H, arrival=float(k))
        for j in range(1, 7):  # the packet that first reaches each tick of the 10 ms grid
            tick = first + 10 * MS * j
            if (before is None or before < tick) and p.buffer.t_last >= tick:
                arrivals[tick] = float(k)
    outs = p.process_due(render=())  # 5 outputs due at once, each with its own packet
    assert [o.t_sensor_ns for o in outs] == sorted(t for t in arrivals if t <= p.buffer.t_last)
    assert [o.arrival for o in outs] == [arrivals[o.t_sensor_ns] for o in outs]
    assert len(set(o.arrival for o in outs)) == len(outs) >= 5
    # live coalescing: the newest tick is computed, with the arrival of the packet that reached it
    for k, pk in enumerate(packets(60 * MS, 95 * MS, seed=100)):
        p.push_events(pk, W, H, arrival=100.0 + k)
    out = p.process_latest(render=())
    k_reach = next(k for k, pk in enumerate(packets(60 * MS, 95 * MS, seed=100))
                   if pk["t"][-1] >= out.t_sensor_ns)
    assert out.arrival == 100.0 + k_reach and p.dropped_outputs >= 2
    assert len(p.clock._arrivals) == 0  # nothing kept for ticks already taken


def test_a_slow_estimator_does_not_move_the_output_grid():
    """Outputs left behind (a slow first step, a busy worker) are coalesced on the same 1/rate
    grid; only a pause of the stream itself re-synchronises."""
    p = TrackingPipeline(small_config(max_gap_s=0.05), estimator=StubEstimator())
    t0 = 1_000 * MS
    pks = packets(t0, t0 + 300 * MS)
    for pk in pks:  # 300 ms of events, nothing computed meanwhile (> max_gap_s behind)
        p.push_events(pk, W, H)
    first = int(pks[0]["t"][0])
    out = p.process_latest(render=())
    assert p.clock_resyncs == 0 and p.dropped_outputs > 20
    assert (out.t_sensor_ns - first) % (10 * MS) == 0 and out.t_sensor_ns <= p.buffer.t_last
    # a real pause of the stream (200 ms without events) skips to the first tick after it
    p.push_events(events_between(t0 + 500 * MS, t0 + 501 * MS, 100), W, H)
    p.push_events(events_between(t0 + 501 * MS, t0 + 502 * MS, 100, seed=1), W, H)
    outs = p.process_due(render=())
    assert (p.clock_resyncs == 1 and len(outs) == 0
            or all((o.t_sensor_ns - first) % (10 * MS) == 0 for o in outs))
    p.push_events(events_between(t0 + 502 * MS, t0 + 530 * MS, 500, seed=2), W, H)
    outs += p.process_due(render=())
    assert outs and all((o.t_sensor_ns - first) % (10 * MS) == 0 for o in outs)
    assert outs[0].t_sensor_ns >= t0 + 500 * MS


def test_backend_options_parameter_is_a_json_object_and_rebuilds_the_estimator():
    from teto_ros.contract.params import parse_backend_options

    cfg = PipelineConfig.from_mapping({"backend_options": '{"refine_iters": 1, "bins": [-3, -2]}'})
    assert cfg.backend_options == {"refine_iters": 1, "bins": [-3, -2]}
    assert validate_value("backend_options", "{}") == "{}"
    for bad, msg in (("{nope", "not valid JSON"), ("[1, 2]", "must be a JSON object")):
        with pytest.raises(PipelineConfigError, match=msg):
            validate_value("backend_options", bad)
    assert parse_backend_options("") == {}
    p = TrackingPipeline(PipelineConfig())
    est = p.estimator
    assert (est.bins, est.refine_iters) == ((-3,), 0)  # the classical defaults (docs/motion.md)
    p.reconfigure(PipelineConfig.from_mapping(
        {"backend_options": '{"refine_iters": 1, "bins": [-3, -2]}'}))
    assert p.estimator is not est and (p.estimator.bins, p.estimator.refine_iters) == ((-3, -2), 1)
