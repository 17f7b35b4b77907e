"""ProcessEstimator: a backend in a child process gives the in-process backend's outputs,
reports its errors with their types, survives the child dying, and cleans up."""

import os
import signal

import numpy as np
import pytest

from teto_ros.motion.base import BackendError, MotionInputError, get_backend
from teto_ros.motion.remote import ProcessEstimator
from teto_ros.sim.synthetic import SyntheticStream

W, H = 120, 90
OPTS = {"max_proc_width": 120}
QCFG = {"max_queries": 16, "seeding": "grid"}


def _windows(k, n=20_000):
    s = SyntheticStream(W, H, rate_eps=1e6, seed=4)
    ev = s.events(20_000 + 8_000 * k, s.t, s.t + 60_000_000)
    return [ev[: 20_000 + 8_000 * i][-n:] for i in range(k)]


@pytest.fixture(scope="module")
def remote():
    est = ProcessEstimator("classical", options=OPTS, query_cfg=QCFG)
    yield est
    est.close()


def test_same_outputs_as_in_process(remote):
    from teto_ros.motion.queries import QueryManager

    local = get_backend("classical", queries=QueryManager(**QCFG), **OPTS)
    assert remote.name == "classical" and remote.events_only
    # the window cap N/4, twice over: the sparse path's two disjoint windows are read whole
    assert remote.events_needed(20_000, 10) == local.events_needed(20_000, 10) == 10_000
    for est in (remote, local):
        est.reset(W, H)
    wins = _windows(5)
    for i, win in enumerate(wins):
        t = int(win["t"][-1])
        if i == 1:
            ids = [e.add_queries([[30.0, 40.0], [60.5, 20.25]], t_ns=t) for e in (remote, local)]
            assert np.array_equal(ids[0], ids[1])
        if i == 3:
            assert remote.remove_queries(ids[0][:1]) == local.remove_queries(ids[1][:1]) == 1
        for e in (remote, local):
            e.want_flow_ref = i != 2  # off once: the reference restarts, in both
        a = remote.step(None, t, events=win, stack_spec=(20_000, 10, "sum"))
        b = local.step(None, t, events=win, stack_spec=(20_000, 10, "sum"))
        assert a.flow.dtype == np.float32 and np.array_equal(a.flow, b.flow)
        assert (a.flow_ref is None) == (b.flow_ref is None) == (i == 2)
        if b.flow_ref is not None:
            assert np.array_equal(a.flow_ref, b.flow_ref) and a.t_ref_ns == b.t_ref_ns
        for f in ("ids", "xy", "visible", "confidence", "age"):
            assert np.array_equal(getattr(a.tracks, f), getattr(b.tracks, f)), f
    assert np.abs(a.flow).max() > 0


def test_errors_keep_their_type_and_the_child_serves_on(remote):
    remote.reset(W, H)
    win = _windows(1)[0]
    bad = win.copy()
    bad["x"][-1] = W + 3
    with pytest.raises(MotionInputError, match="outside the 120x90 sensor"):
        remote.step(None, int(bad["t"][-1]), events=bad, stack_spec=(20_000, 10, "sum"))
    out = remote.step(None, int(win["t"][-1]), events=win, stack_spec=(20_000, 10, "sum"))
    assert out.flow.shape == (H, W, 2)
    with pytest.raises(MotionInputError, match="EVENT_DTYPE"):
        remote.step(None, 0, events=np.zeros(3, np.float32), stack_spec=(20_000, 10, "sum"))


def test_a_killed_child_is_reported_once_then_restarted(remote):
    remote.reset(W, H)
    w1, w2 = _windows(2)
    spec = (20_000, 10, "sum")
    remote.step(None, int(w1["t"][-1]), events=w1, stack_spec=spec)
    pid, restarts = remote.pid, remote.restarts
    os.kill(pid, signal.SIGKILL)
    with pytest.raises(BackendError, match="died"):
        remote.step(None, int(w2["t"][-1]), events=w2, stack_spec=spec)
    out = remote.step(None, int(w2["t"][-1]), events=w2, stack_spec=spec)
    assert remote.restarts == restarts + 1 and remote.pid not in (None, pid)
    assert not out.flow.any()  # a fresh child: first step of a new stream


def test_unknown_backend_and_close():
    bad = ProcessEstimator.__new__(ProcessEstimator)
    with pytest.raises(BackendError, match="unknown motion backend"):
        bad.__init__("nope")
    assert bad.pid is None  # the child that refused is gone
    est = ProcessEstimator("classical", options=OPTS, query_cfg=QCFG)
    pid = est.pid
    est.close()
    assert est.pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_pipeline_with_estimator_process_matches_in_process():
    from teto_ros.contract.params import PipelineConfig
    from teto_ros.motion.pipeline import TrackingPipeline

    s = SyntheticStream(W, H, rate_eps=1e6, seed=2)
    evs = [s.events(1_000, s.t + k * 1_000_000, s.t + (k + 1) * 1_000_000) for k in range(120)]
    cfg = PipelineConfig(n_events=20_000, rate_hz=50.0, max_tracks=16, backend_options=dict(OPTS))
    outs = []
    for proc in (True, False):
        p = TrackingPipeline(cfg, estimator_process=proc)
        try:
            got = []
            for e in evs:
                p.push_events(e, W, H)
                got += p.process_due(render=())
            outs.append(got)
        finally:
            p.close()
        if proc:
            assert p.estimator.pid is None  # closed with the pipeline
    assert len(outs[0]) == len(outs[1]) > 3
    for a, b in zip(*outs):
        assert a.t_sensor_ns == b.t_sensor_ns and np.array_equal(a.flow, b.flow)
        assert np.array_equal(a.tracks.xy, b.tracks.xy)
