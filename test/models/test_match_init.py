"""``match_radius``: windows that start from zero motion start from local matching instead."""

import torch

from teto_ros.models.alltracker import AllTracker
from teto_ros.models.alltracker_blocks import CorrPyramid
from teto_ros.models.inference import StreamingTracker
from teto_ros.models.teto import TETO, TETOConfig


def _tracker(r: int) -> AllTracker:
    torch.manual_seed(0)
    return AllTracker(seqlen=4, encoder="basic", no_split=True, dim=16, hdim=16,
                      num_blocks=1, corr_levels=2, corr_radius=2, match_radius=r).eval()


def _shifted_features(dx: int, dy: int, c: int = 32, h: int = 12, w: int = 14):
    """Random unit features and the same features moved by (dx, dy) cells (wrapped)."""
    g = torch.Generator().manual_seed(1)
    f1 = torch.nn.functional.normalize(torch.randn(1, c, h, w, generator=g), dim=1) * 40.0
    f2 = torch.roll(f1, shifts=(dy, dx), dims=(2, 3))
    return f1, f2


def test_match_flow_finds_an_integer_shift():
    f1, f2 = _shifted_features(2, -1)
    flow = _tracker(3).match_flow(CorrPyramid(f1, f2, 2, 2))
    inner = flow[0, :, 2:-2, 3:-3]  # away from the wrapped border
    assert torch.allclose(inner[0], torch.full_like(inner[0], 2.0), atol=1e-3)
    assert torch.allclose(inner[1], torch.full_like(inner[1], -1.0), atol=1e-3)


def test_flat_correlation_gives_zero_motion_inside_and_no_weight_outside_the_map():
    f = torch.zeros(1, 8, 9, 11)
    flow = _tracker(2).match_flow(CorrPyramid(f, f, 1, 2))
    assert torch.allclose(flow[0, :, 2:-2, 2:-2], torch.zeros(2, 5, 7), atol=1e-6)
    # at the left / top border only offsets that stay inside count: a mean of 0, 1, 2 = 1
    assert abs(float(flow[0, 0, 4, 0]) - 1.0) < 1e-5
    assert abs(float(flow[0, 1, 0, 5]) - 1.0) < 1e-5


def test_match_is_used_only_where_the_start_is_zero_and_is_supervised_as_iteration_0():
    net = _tracker(3)
    f1, f2 = _shifted_features(1, 1, c=16, h=8, w=8)
    zeros = torch.zeros(1, 2, 8, 8)
    fp, vp, f8, _ = net.forward_window(f1, f2[:, None], zeros, zeros, iters=2, keep_all=True,
                                       match=True)
    assert len(fp) == len(vp) == 3  # the matching flow, then the 2 iterations
    m = net.match_flow(CorrPyramid(f1, f2, 2, 2))
    up = torch.nn.functional.interpolate(m, scale_factor=8, mode="bilinear",
                                         align_corners=False) * 8
    assert torch.allclose(fp[0], up)
    fp2, _, _, _ = net.forward_window(f1, f2[:, None], zeros, zeros, iters=2, keep_all=True)
    assert len(fp2) == 2 and not torch.allclose(fp2[-1], fp[-1])
    # radius 0 (the published layouts): the match flag changes nothing
    net0 = _tracker(0)
    a = net0.forward_window(f1, f2[:, None], zeros, zeros, iters=2, match=True)[0][-1]
    b = net0.forward_window(f1, f2[:, None], zeros, zeros, iters=2)[0][-1]
    assert torch.equal(a, b)


def test_streaming_equals_the_clip_with_matching_starts():
    cfg = TETOConfig(B=4, input_size=(32, 48), seqlen=4, iters=2, base_channels=4,
                     encoder="basic", no_split=True, dim=16, hdim=16, num_blocks=1,
                     corr_levels=2, corr_radius=2, match_radius=2)
    torch.manual_seed(0)
    model = TETO(cfg).eval()
    stacks = torch.randn(1, 7, 4, 32, 48)
    with torch.no_grad():
        st = StreamingTracker(model, iters=2)
        outs = [st.push(stacks[0, t]) for t in range(7)]
        for t in range(2, 8):  # prefix semantics: frame t-1 of the clip [0, t)
            fl, _ = model(stacks[:, :t])
            assert torch.allclose(outs[t - 1][0], fl[0, t - 1], atol=1e-4), t
