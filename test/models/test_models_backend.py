"""The ``teto`` motion backend (registry, weights policy, degradation, outputs)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from teto_ros.models.checkpoint import save_teto_checkpoint  # noqa: E402
from teto_ros.models.teto import TETO, TETOConfig  # noqa: E402
from teto_ros.motion.base import BackendError, MotionInputError, get_backend  # noqa: E402

torch.set_num_threads(2)
H, W = 32, 48
NO_DEGRADE = dict(cpu_max_side=0, cpu_max_rate_hz=0, adaptive_rate=False)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    model = TETO(TETOConfig(B=10, seqlen=4, iters=1))
    return save_teto_checkpoint(tmp_path_factory.mktemp("teto") / "teto.pt", model)


def stacks(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.random((H, W, 10), dtype=np.float32) for _ in range(n)]


def test_refuses_random_weights():
    with pytest.raises(BackendError, match="needs trained weights"):
        get_backend("teto", use_bundled=False)
    with pytest.raises(BackendError, match="cannot load checkpoint"):
        get_backend("teto", checkpoint="/nonexistent/teto.pt")


def test_random_weights_only_on_request(caplog):
    with caplog.at_level(logging.WARNING, logger="teto_ros.motion.teto"):
        est = get_backend("teto", allow_random_weights=True, device="cpu", **NO_DEGRADE)
    assert est.random_weights and est.name == "teto"
    assert any("RANDOM WEIGHTS" in r.getMessage() for r in caplog.records)


def test_outputs_flow_and_tracks(ckpt):
    est = get_backend("teto", checkpoint=str(ckpt), device="cpu", max_queries=0, **NO_DEGRADE)
    assert not est.random_weights and est.iters == 1
    est.reset(W, H)
    ids = est.add_queries([[10.0, 12.0], [30.0, 20.0]])
    s = stacks(3)
    t0 = 1_000_000
    o0 = est.step(s[0], t0)
    assert o0.flow.shape == (H, W, 2) and o0.flow.dtype == np.float32
    assert float(np.abs(o0.flow).max()) == 0.0 and o0.t_ref_ns == t0
    assert o0.tracks.xy.tolist() == [[10.0, 12.0], [30.0, 20.0]]
    o1 = est.step(s[1], t0 + 33_000_000)
    # the previous output was the anchor: step flow == flow from the anchor
    assert np.allclose(o1.flow, o1.flow_ref, atol=1e-5)
    assert o1.t_ref_ns == t0 and "model" in o1.timing and "total" in o1.timing
    # a query added at the anchor moves with the dense anchor flow at its pixel
    assert np.allclose(o1.tracks.xy[0], [10.0, 12.0] + o1.flow_ref[12, 10], atol=1e-4)
    assert o1.tracks.ids.tolist() == ids.tolist()
    assert o1.tracks.age.tolist() == [2, 2]
    o2 = est.step(s[2], t0 + 66_000_000)
    assert np.isfinite(o2.flow).all() and o2.tracks.confidence.dtype == np.float32
    with pytest.raises(MotionInputError, match="B=10"):
        est.step(np.zeros((H, W, 4), np.float32), t0 + 99_000_000)


def test_reanchor_moves_reference(ckpt):
    est = get_backend("teto", checkpoint=str(ckpt), device="cpu", reanchor_every=2, max_queries=0,
                      **NO_DEGRADE)
    est.reset(W, H)
    s = stacks(3, seed=1)
    outs = [est.step(x, 1000 + k * 10_000_000) for k, x in enumerate(s)]
    assert [o.t_ref_ns for o in outs] == [1000, 1000, 10_001_000]
    # the third output re-anchored again: the newest frame is the anchor
    assert est.stream.frames_since_anchor == 1 and est.t_ref_ns == 20_001_000


def test_cpu_degradation(ckpt, caplog):
    with caplog.at_level(logging.WARNING, logger="teto_ros.motion.teto"):
        est = get_backend("teto", checkpoint=str(ckpt), device="cpu", cpu_max_side=24,
                          cpu_max_rate_hz=5.0,
                          adaptive_rate=False, max_queries=0)
        est.reset(W, H)
    assert (est.proc_w, est.proc_h) == (24, 16)
    assert any("degraded" in r.getMessage() for r in caplog.records)
    s = stacks(3, seed=2)
    o0 = est.step(s[0], 0)
    o1 = est.step(s[1], 50_000_000)  # 20 Hz > 5 Hz: skipped
    o2 = est.step(s[2], 250_000_000)
    assert o1.timing.get("skipped") == 1.0 and float(np.abs(o1.flow).max()) == 0.0
    assert "skipped" not in o2.timing
    assert o0.flow.shape == o2.flow.shape == (H, W, 2)  # outputs at the sensor resolution
    assert est.stream.frames_since_anchor == 2


def test_adaptive_rate_skips_while_model_is_slower(ckpt):
    est = get_backend("teto", checkpoint=str(ckpt), device="cpu", cpu_max_side=0,
                      cpu_max_rate_hz=0, max_queries=0)
    assert est.adaptive_rate  # default on a CPU
    est.reset(W, H)
    s = stacks(3, seed=3)
    est.step(s[0], 0)
    assert est._last_cost_ns > 0
    o1 = est.step(s[1], 1)  # 1 ns of event time later: faster than the model ran
    o2 = est.step(s[2], 10**12)  # 1000 s later: runs
    assert o1.timing.get("skipped") == 1.0 and "skipped" not in o2.timing


def test_bench_model_registration_and_sizes():
    import argparse

    from teto_ros.bench import model as bench_model
    from teto_ros.bench import parse_sizes

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="target")
    bench_model.register(sub)
    args = parser.parse_args(["model", "--json", "--sizes", "512x384,640x480", "--device", "cpu"])
    assert args.func is bench_model.run and args.json and args.device == "cpu"
    assert parse_sizes(args.sizes) == [(512, 384), (640, 480)]  # WIDTHxHEIGHT like every bench
    with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
        parse_sizes("512by384")
