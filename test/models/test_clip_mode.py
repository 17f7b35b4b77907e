"""The reference ``Net.forward`` over a whole clip (mode="clip") beside the sliding path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from teto_ros.models.alltracker import AllTracker, window_starts
from teto_ros.models.alltracker_blocks import Padder

H = W = 64


def reference_net_forward(core, fmaps, padder, iters):
    """Net.forward's loop as the reference writes it: a store of 1/8 estimates per frame,
    unvisited frames filled from the nearest visited one, each window overwriting its frames."""
    B, T, C, h, w = fmaps.shape
    S = core.seqlen
    starts = window_starts(T, S, S // 2)
    Tp = starts[-1] + S
    fm = torch.cat([fmaps, fmaps[:, -1:].expand(B, Tp - T, C, h, w)], 1)
    f8 = torch.zeros(B, Tp, 2, h, w)
    v8 = torch.zeros(B, Tp, 2, h, w)
    out_f = torch.zeros(B, Tp, 2, H, W)
    out_v = torch.zeros(B, Tp, 2, H, W)
    visits = np.zeros(Tp)
    for ind in starts:
        ara = slice(ind, ind + S)
        fp, vp, nf8, nv8 = core.forward_window(
            fm[:, 0], fm[:, ara], v8[:, ara].reshape(-1, 2, h, w), f8[:, ara].reshape(-1, 2, h, w),
            iters)
        out_f[:, ara] = padder.unpad(fp[-1]).reshape(B, S, 2, H, W)
        out_v[:, ara] = padder.unpad(torch.sigmoid(vp[-1])).reshape(B, S, 2, H, W)
        f8[:, ara] = nf8.reshape(B, S, 2, h, w)
        v8[:, ara] = nv8.reshape(B, S, 2, h, w)
        visits[ind:ind + S] += 1
        valid = np.flatnonzero(visits > 0)
        for idx in np.flatnonzero(visits == 0):
            near = valid[np.argmin(np.abs(valid - idx))]
            f8[:, idx] = f8[:, near]
            v8[:, idx] = v8[:, near]
    return out_f[:, :T], out_v[:, :T]


def test_clip_mode_is_the_reference_loop_and_differs_only_on_overlaps():
    T = 9  # three windows of 4: frames 2-3 and 4-5 overlap, 8 is padded
    torch.manual_seed(0)
    core = AllTracker(seqlen=4, dim=32, hdim=32, num_blocks=1).eval()
    padder = Padder(H, W)
    fmaps = torch.randn(1, T, 2 * core.dim, H // 8, W // 8)
    with torch.no_grad():
        ref_f, ref_v = reference_net_forward(core, fmaps, padder, iters=2)
        clip_f, clip_v = core.track_fmaps(fmaps, padder, iters=2, mode="clip")
        sl_f, sl_v = core.track_fmaps(fmaps, padder, iters=2)
    assert torch.allclose(clip_f, ref_f, atol=1e-5) and torch.allclose(clip_v, ref_v, atol=1e-6)
    # frames covered by one window only are the same in both modes; overlaps differ
    S, st = 4, 2
    starts = window_starts(T, S, st)
    cover = np.zeros(T, int)
    for s in starts:
        cover[s:min(s + S, T)] += 1
    for t in range(T):
        same = torch.allclose(clip_f[:, t], sl_f[:, t], atol=1e-6)
        assert same == (cover[t] == 1), t
    with pytest.raises(ValueError, match="mode must be"):
        core.track_fmaps(fmaps, padder, mode="nope")


def test_forward_clip_rgb():
    torch.manual_seed(0)
    core = AllTracker(seqlen=4, dim=32, hdim=32, num_blocks=1).eval()
    video = torch.rand(1, 6, 3, H, W) * 255
    with torch.no_grad():
        f, v = core.forward_clip(video, iters=1)
        fs, _ = core.forward_sliding(video, iters=1)
    assert f.shape == fs.shape == (1, 6, 2, H, W)
    assert torch.equal(f[:, :2], fs[:, :2]) and not torch.equal(f[:, 2:4], fs[:, 2:4])
