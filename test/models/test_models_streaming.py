"""Streaming inference equals the batch computation; queries inside a clip (backward pass)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from teto_ros.models.alltracker import AllTracker
from teto_ros.models.alltracker_blocks import Padder
from teto_ros.models.inference import (RGBFrontEnd, StreamingTracker, sample_maps, track_queries,
                                       visible_from_visconf)
from teto_ros.models.teto import TETO, TETOConfig

torch.set_num_threads(2)
H, W = 32, 48


@pytest.fixture(scope="module")
def rgb_model():
    torch.manual_seed(0)
    return RGBFrontEnd(AllTracker(seqlen=4).eval())


def test_streaming_equals_batch_over_prefix(rgb_model):
    """Output for frame t of the stream == batch sliding windows over frames [0, t]."""
    torch.manual_seed(1)
    T = 7  # S=4, stride 2: windows 0, 2, 4 -> the init shift is exercised twice
    video = torch.rand(T, 3, H, W) * 255
    core = rgb_model.core
    padder = Padder(H, W)
    with torch.no_grad():
        fmaps = rgb_model.embed(video, padder)[None]
    stream = StreamingTracker(rgb_model, iters=2)
    for t in range(T):
        flow, vis = stream.push(video[t])
        assert flow.shape == (2, H, W) and vis.shape == (2, H, W)
        if t == 0:
            assert float(flow.abs().max()) == 0.0 and float(vis.min()) == 1.0
            continue
        with torch.no_grad():
            bf, bv = core.track_fmaps(fmaps[:, : t + 1], padder, iters=2)
        assert torch.allclose(flow, bf[0, -1], atol=1e-4, rtol=1e-4), t
        assert torch.allclose(vis, bv[0, -1], atol=1e-5), t
    # features of old frames are dropped: at most one window kept
    assert len(stream.frames) <= core.seqlen


def test_streaming_complete_windows_match_full_batch(rgb_model):
    """Frames whose first covering window is complete get exactly the full-clip batch output."""
    torch.manual_seed(2)
    T = 6
    video = torch.rand(1, T, 3, H, W) * 255
    with torch.no_grad():
        bf, bv = rgb_model.core.forward_sliding(video, iters=1)
    stream = StreamingTracker(rgb_model, iters=1)
    outs = [stream.push(video[0, t]) for t in range(T)]
    # window [0, 4) is complete at t = 3, window [2, 6) at t = 5
    for t in (3, 5):
        assert torch.allclose(outs[t][0], bf[0, t], atol=1e-4, rtol=1e-4)


def test_streaming_rejects_geometry_change(rgb_model):
    stream = StreamingTracker(rgb_model, iters=1)
    stream.push(torch.zeros(3, H, W))
    with pytest.raises(ValueError, match="reset"):
        stream.push(torch.zeros(3, H + 8, W))


def test_sample_maps_bilinear():
    maps = torch.arange(12, dtype=torch.float32).view(1, 1, 3, 4)  # value = 4*y + x
    xy = torch.tensor([[1.0, 1.0], [2.5, 0.5], [3.0, 2.0]])
    out = sample_maps(maps, xy)
    assert out.shape == (1, 3, 1)
    assert out[0, :, 0].tolist() == pytest.approx([5.0, 4.5, 11.0])


def test_visibility_threshold():
    vc = np.array([[0.9, 0.9], [0.9, 0.6], [1.0, 0.61]])
    assert visible_from_visconf(vc).tolist() == [True, False, True]  # 0.81, 0.54, 0.61 > 0.6


def test_track_queries_forward_and_backward():
    torch.manual_seed(0)
    model = TETO(TETOConfig(B=4, seqlen=4)).eval()
    T = 5
    stacks = torch.rand(T, 4, H, W)
    queries = [[0, 10.0, 12.0], [2, 20.0, 8.0], [2, 5.0, 5.0]]
    tracks, vis, visconf = track_queries(model, stacks, queries, iters=1)
    assert tracks.shape == (T, 3, 2) and vis.shape == (T, 3) and visconf.shape == (T, 3, 2)
    assert tracks[0, 0].tolist() == [10.0, 12.0] and tracks[2, 1].tolist() == [20.0, 8.0]
    assert vis[0, 0] and vis[2, 1] and vis[2, 2]
    padder = Padder(H, W)
    with torch.no_grad():
        fm = model.embed(stacks, padder)[None]
        fwd, fvc = model.core.track_fmaps(fm, padder, 1)
        bwd, bvc = model.core.track_fmaps(fm[:, :3].flip(1), padder, 1)
    # query at frame 0, integer pixel: the dense trajectory of that pixel
    assert np.allclose(tracks[3, 0], fwd[0, 3, :, 12, 10].numpy() + [10, 12], atol=1e-4)
    # query at frame 2: frames 0 and 1 from the backward pass over the reversed clip [2, 1, 0]
    assert np.allclose(tracks[0, 1], bwd[0, 2, :, 8, 20].numpy() + [20, 8], atol=1e-4)
    assert np.allclose(visconf[1, 1], bvc[0, 1, :, 8, 20].numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="query frames"):
        track_queries(model, stacks, [[7, 1.0, 1.0]])
