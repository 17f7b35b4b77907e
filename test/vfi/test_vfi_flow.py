"""Event flow to target times and motion masks (teto_ros.vfi.flow)."""

from __future__ import annotations

import numpy as np
import pytest
from vfi_support import interval_of

from teto_ros.events.mask import motion_mask
from teto_ros.vfi.base import Interval, VfiError, target_times
from teto_ros.vfi.flow import event_flows, motion_masks, reverse_events

C = slice(16, -16)  # interior: the texture entering at the border has no flow to find


def test_reverse_events_round_trip(translating_sim):
    ev = translating_sim.events[:5000]
    t0, t1 = int(ev["t"][0]), int(ev["t"][-1])
    rev = reverse_events(ev, t0, t1)
    assert np.all(np.diff(rev["t"]) >= 0)
    assert rev["t"][0] == t0 and rev["t"][-1] == t1
    np.testing.assert_array_equal(rev["polarity"], 1 - ev["polarity"][::-1])
    back = reverse_events(rev, t0, t1)
    np.testing.assert_array_equal(back, ev)


@pytest.mark.parametrize(
    "i", [0, 1]
)  # 0: no events before t0 (clipped windows), 1: context both sides
def test_event_flow_matches_known_translation(translating_sim, i):
    res = translating_sim
    iv = interval_of(res, i)
    if i == 0:
        assert iv.events_before.size == 0
    tg = target_times(iv.t0_ns, iv.t1_ns, 4)
    f0, f1, f01, f10 = event_flows(iv, tg, return_full=True)
    assert f0.shape == f1.shape == (3, 120, 160, 2) and f0.dtype == np.float32
    for k, tk in enumerate(tg):
        g0, g1 = res.gt.flow(iv.t0_ns, tk), res.gt.flow(iv.t1_ns, tk)
        # 300 px/s over 12.5 ms steps: 3.75 .. 11.25 px; the event flow is within ~0.5 px
        assert np.abs(f0[k][C, C] - g0[C, C]).mean() < 0.7, k
        assert np.abs(f1[k][C, C] - g1[C, C]).mean() < 0.7, k
    assert np.abs(f01[C, C] - res.gt.flow(iv.t0_ns, iv.t1_ns)[C, C]).mean() < 0.7
    assert np.abs(f10[C, C] - res.gt.flow(iv.t1_ns, iv.t0_ns)[C, C]).mean() < 0.7


def test_resample_is_piecewise_linear_in_time_at_any_times():
    from teto_ros.vfi.flow import _resample

    flows = [np.full((2, 3, 2), v, np.float32) for v in (0.0, 1.0, 3.0)]
    at = np.array([0.0, 5.0, 10.0, 15.0, 20.0, 25.0])
    out = _resample(flows, np.array([0.0, 10.0, 20.0]), at)
    assert [float(f[0, 0, 0]) for f in out] == [0.0, 0.5, 1.0, 2.0, 3.0, 4.0]  # extrapolated
    out = _resample(flows, np.array([0.0, 10.0, 20.0]), at[1:3])  # from at[0] = 5
    assert [float(f[1, 2, 1]) for f in out] == [0.0, 0.5]


def test_event_flow_with_fewer_event_images_than_targets(translating_sim):
    """x8: 7 targets from 5 event images per direction (the default max_steps)."""
    res = translating_sim
    iv = interval_of(res, 1)
    tg = target_times(iv.t0_ns, iv.t1_ns, 8)
    f0, f1 = event_flows(iv, tg)
    assert f0.shape == (7, 120, 160, 2)
    for k, tk in enumerate(tg):
        assert np.abs(f0[k][C, C] - res.gt.flow(iv.t0_ns, tk)[C, C]).mean() < 0.7, k
        assert np.abs(f1[k][C, C] - res.gt.flow(iv.t1_ns, tk)[C, C]).mean() < 0.7, k


def test_event_flow_at_the_boundaries_and_without_events(translating_sim):
    iv = interval_of(translating_sim, 1)
    f0, f1 = event_flows(iv, [iv.t0_ns, iv.t1_ns])
    assert np.abs(f0[0]).max() == 0.0 and np.abs(f1[1]).max() == 0.0  # the frame itself
    still = Interval(iv.frame0, iv.frame0, iv.t0_ns, iv.t1_ns, None, iv.width, iv.height)
    z0, z1 = event_flows(still, [iv.t0_ns + 10])
    assert z0.shape == (1, 120, 160, 2) and not z0.any() and not z1.any()
    with pytest.raises(VfiError, match="outside the interval"):
        event_flows(iv, [iv.t1_ns + 1])


def test_motion_masks_are_the_two_scale_mask(occlusion_sim):
    iv = interval_of(occlusion_sim, 1)
    tg = target_times(iv.t0_ns, iv.t1_ns, 2)
    m = motion_masks(iv, tg)
    assert m.shape == (1, 120, 160) and m.dtype == bool
    ref = motion_mask(iv.all_events(), tg[0], 160, 120)
    np.testing.assert_array_equal(m[0], ref)
    moving = occlusion_sim.gt.moving_mask(tg[0])
    assert m[0][moving].mean() > 0.3 and m[0][~moving].mean() < 0.1  # where the disc is


# native / downscaled images; fewer event images than targets (resampled at the targets)
@pytest.mark.parametrize("opts", [{}, {"max_proc_width": 80}, {"max_steps": 3}])
def test_shared_images_equal_stepping_each_direction(translating_sim, monkeypatch, opts):
    """The classical path builds each event image once for both directions; stepping the
    estimator on the forward and on the reversed stream gives the same flows (only events
    tied at a window's edge and the rounding of the resampling differ)."""
    import teto_ros.vfi.flow as F

    iv = interval_of(translating_sim, 1)
    tg = target_times(iv.t0_ns, iv.t1_ns, 4)
    fast = F.event_flows(iv, tg, return_full=True, **opts)
    monkeypatch.setattr(F, "_shares_images", lambda est: False)
    slow = F.event_flows(iv, tg, return_full=True, **opts)
    for a, b in zip(fast, slow):
        assert a.shape == b.shape and a.dtype == np.float32
        assert np.abs(a - b).mean() < 0.02 and np.abs(a - b).max() < 0.5
