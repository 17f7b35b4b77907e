"""The weight-free interpolation backends: splat, frame_flow, blend, nearest."""

from __future__ import annotations

import numpy as np
import pytest
from vfi_support import interval_of, psnr, truth

from teto_ros.vfi.base import Interval, make_interpolator, target_times
from teto_ros.vfi.splat import event_activity, splat_compose
from teto_ros.vfi.splat_kernels import forward_splat, forward_splat_numpy, load


def test_kernel_equals_numpy_reference():
    if load() is None:
        pytest.skip("numba kernels unavailable")
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 255, (37, 53, 3)).astype(np.float32)
    flow = rng.normal(0, 6, (37, 53, 2)).astype(np.float32)
    flow[0, 0] = np.nan  # dropped
    w = rng.uniform(0, 1, (37, 53)).astype(np.float32)
    w[3, 4] = 0.0
    a, n = forward_splat(img, flow, w)
    ra, rn = forward_splat_numpy(img, flow, w)
    np.testing.assert_allclose(a, ra, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(n, rn, rtol=1e-5, atol=1e-6)
    # total weight is conserved for pixels landing fully inside
    inside = np.isfinite(flow).all(axis=2)
    gy, gx = np.mgrid[0:37, 0:53]
    tx, ty = gx + flow[..., 0], gy + flow[..., 1]
    inside &= (tx >= 0) & (tx <= 52) & (ty >= 0) & (ty <= 36)
    assert n.sum() >= w[inside].sum() - 1e-3


def test_integer_shift_splat_is_exact():
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 255, (20, 30, 3)).astype(np.float32)
    flow = np.zeros((20, 30, 2), np.float32)
    flow[..., 0], flow[..., 1] = 3.0, -2.0
    a, n = forward_splat(img, flow)
    out = a[:18, 3:] / n[:18, 3:, None]
    np.testing.assert_allclose(out, img[2:, :27], atol=1e-3)
    assert n[:18, 3:].min() == pytest.approx(1.0) and n[18:].max() == 0.0


def test_identity_flows_give_the_input_frame():
    rng = np.random.default_rng(2)
    f = rng.integers(0, 256, (24, 32, 3)).astype(np.float32)
    z = np.zeros((24, 32, 2), np.float32)
    for tau in (0.25, 0.5, 0.9):
        img, hole = splat_compose(f, f, tau, z, z)
        assert not hole.any()
        np.testing.assert_array_equal(np.rint(img), f)
    g = rng.integers(0, 256, (24, 32, 3)).astype(np.float32)
    img, _ = splat_compose(f, g, 0.0, z, z)  # tau 0: only frame 0 has weight
    np.testing.assert_array_equal(np.rint(img), f)


def test_translating_texture_with_true_flow_is_reconstructed(translating_sim):
    res = translating_sim
    iv = interval_of(res, 1)
    tg = target_times(iv.t0_ns, iv.t1_ns, 4)
    gts = truth(res, tg)
    i0, i1 = iv.frame0.astype(np.float32), iv.frame1.astype(np.float32)
    c = (slice(16, -16), slice(16, -16))
    for t, gt in zip(tg, gts):
        tau = float(iv.tau(t))
        img, _ = splat_compose(i0, i1, tau, res.gt.flow(iv.t0_ns, t), res.gt.flow(iv.t1_ns, t))
        out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        assert psnr(out[c], gt[c]) > 38.0  # bilinear splatting of the exact flow


def _run(backend, iv, tg, **opts):
    return make_interpolator(backend, **opts).interpolate(iv, tg)


def test_splat_with_event_flow_on_a_translating_texture(translating_sim):
    res = translating_sim
    iv = interval_of(res, 1)
    tg = target_times(iv.t0_ns, iv.t1_ns, 4)
    gts = truth(res, tg)
    c = (slice(16, -16), slice(16, -16))
    score = {
        b: np.mean([psnr(f[c], g[c]) for f, g in zip(_run(b, iv, tg), gts)])
        for b in ("splat", "blend", "nearest")
    }
    held = np.mean([psnr(f[c], g[c]) for f, g in zip(_run("splat", iv, tg, hold="always"), gts)])
    assert score["splat"] > 36.0  # measured 39.0 (blend 18.5)
    # the camera moves: pixels without events (flat texture) move too; holding them in
    # place (the still-camera rule) loses (measured 37.1)
    assert score["splat"] > held + 1.0
    assert score["splat"] > score["blend"] + 10.0 and score["blend"] > score["nearest"]


def test_occlusion_handled_better_than_blend_and_frame_flow(occlusion_sim):
    res = occlusion_sim
    iv = interval_of(res, 1)
    tg = target_times(iv.t0_ns, iv.t1_ns, 4)
    gts = truth(res, tg)
    moving = [res.gt.moving_mask(t) for t in tg]
    out = {b: _run(b, iv, tg) for b in ("splat", "blend", "frame_flow")}
    out["splat_ungated"] = _run("splat", iv, tg, gate="none")
    full = {b: np.mean([psnr(f, g) for f, g in zip(fr, gts)]) for b, fr in out.items()}
    mov = {
        b: np.mean([psnr(f, g, m) for f, g, m in zip(fr, gts, moving)]) for b, fr in out.items()
    }
    # measured: splat 30.2 dB all, blend 23.6 / 14.0 (all / on the disc), frame_flow
    # 23.2 / 13.5, ungated splat 14.9 all
    assert full["splat"] > full["blend"] + 4.0 and mov["splat"] > mov["blend"] + 8.0
    assert full["splat"] > full["frame_flow"] + 4.0 and mov["splat"] > mov["frame_flow"] + 8.0
    assert full["splat"] > full["splat_ungated"] + 6.0  # the event gating is what fixes it


def test_boundary_targets_mono_frames_and_no_events(translating_sim):
    iv = interval_of(translating_sim, 1)
    for b in ("splat", "blend", "frame_flow", "nearest"):
        f = _run(b, iv, [iv.t0_ns, iv.t1_ns])
        np.testing.assert_array_equal(f[0], iv.frame0)
        np.testing.assert_array_equal(f[1], iv.frame1)
    mono = Interval(
        iv.frame0[:, :, 1], iv.frame1[:, :, 1], iv.t0_ns, iv.t1_ns, iv.events, iv.width, iv.height
    )
    tm = (iv.t0_ns + iv.t1_ns) // 2
    for b in ("splat", "blend", "frame_flow", "nearest"):
        (f,) = _run(b, mono, [tm])
        assert f.shape == mono.frame0.shape and f.dtype == np.uint8
    still = Interval(iv.frame0, iv.frame0, iv.t0_ns, iv.t1_ns, None, iv.width, iv.height)
    (f,) = _run("splat", still, [tm])
    np.testing.assert_array_equal(f, iv.frame0)  # nothing happened: the frame itself


def test_event_activity_sides():
    from teto_ros.events.types import EVENT_DTYPE

    ev = np.zeros(2, EVENT_DTYPE)
    ev["x"], ev["y"], ev["t"] = [2, 7], [2, 7], [110, 190]
    f = np.zeros((10, 10), np.uint8)
    iv = Interval(f, f, 100, 200, ev, 10, 10)
    before, after = event_activity(iv, np.array([150]), radius=1)
    assert before[0, 2, 2] and before[0, 2, 3] and not before[0, 7, 7] and not before[0, 5, 5]
    assert after[0, 7, 7] and not after[0, 2, 2]


def _kernel_case(seed: int, h: int, w: int):
    """Random frames and (before, after, keep) masks for the kernel-vs-reference tests."""
    if load() is None:
        pytest.skip("numba kernels unavailable")
    rng = np.random.default_rng(seed)
    i0 = rng.uniform(0, 255, (h, w, 3)).astype(np.float32)
    i1 = rng.uniform(0, 255, (h, w, 3)).astype(np.float32)
    masks = tuple(rng.uniform(size=(h, w)) < p for p in (0.6, 0.6, 0.2))
    return rng, i0, i1, masks


def test_compose_kernel_equals_numpy_reference():
    from teto_ros.vfi.splat_kernels import compose, compose_numpy

    rng, i0, i1, (before, after, keep) = _kernel_case(3, 23, 31)
    h, w = i0.shape[:2]
    acc = rng.uniform(0, 255, (h, w, 3)).astype(np.float32)
    wsum = rng.uniform(0, 1, (h, w)).astype(np.float32)
    wsum[rng.uniform(size=(h, w)) < 0.2] = 0.0  # holes
    acc *= wsum[..., None]
    args = (acc, wsum, i0, i1, 0.3, before, after, keep, 0.2, 4.0, 1e-8)
    a, b = compose(*args), compose_numpy(*args)
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1  # float32 rounding at .5
    assert (a != b).mean() < 0.01


def test_importance_kernel_equals_numpy_reference():
    from teto_ros.vfi.splat_kernels import importance, importance_numpy

    if load() is None:
        pytest.skip("numba kernels unavailable")
    rng = np.random.default_rng(4)
    h, w = 29, 41
    a = rng.uniform(0, 255, (h, w, 3)).astype(np.float32)
    b = rng.uniform(0, 255, (h, w, 3)).astype(np.float32)
    fab = rng.normal(0, 4, (h, w, 2)).astype(np.float32)  # some leave the image: border
    fba = rng.normal(0, 4, (h, w, 2)).astype(np.float32)
    fab[2, 3] = np.nan
    k = importance(a, b, fab, fba, 20.0, 1.0, -12.0)
    r = importance_numpy(a, b, fab, fba, 20.0, 1.0, -12.0)
    np.testing.assert_allclose(k, r, rtol=1e-4, atol=1e-9)
    assert k[2, 3] == pytest.approx(np.exp(-12.0))
    # by hand: zero flows, equal frames -> photometric and flow errors 0 -> weight 1
    z = np.zeros((h, w, 2), np.float32)
    np.testing.assert_array_equal(importance(a, a, z, z, 20.0, 1.0, -12.0), 1.0)
    # a uniform 10-level difference: Z = -20 * 10 / 255
    one = importance(a, a + 10.0, z, z, 20.0, 1.0, -12.0)
    np.testing.assert_allclose(one, np.exp(-20.0 * 10.0 / 255.0), rtol=1e-5)


def test_fused_frame_kernel_equals_numpy_reference():
    from teto_ros.vfi.splat_kernels import splat_frame, splat_frame_numpy

    rng, i0, i1, (before, after, keep) = _kernel_case(5, 31, 37)
    h, w = i0.shape[:2]
    f0 = rng.normal(0, 3, (h, w, 2)).astype(np.float32)
    f1 = rng.normal(0, 3, (h, w, 2)).astype(np.float32)
    w0, w1 = (rng.uniform(0, 1, (h, w)).astype(np.float32) for _ in range(2))
    for masks in ((before, after, keep), (None, None, None)):
        args = (i0, i1, 0.3, f0, f1, w0, w1, *masks, 0.2, 4.0, 1e-8)
        a, b = splat_frame(*args), splat_frame_numpy(*args)
        assert np.abs(a.astype(int) - b.astype(int)).max() <= 1  # float32 rounding at .5
        assert (a != b).mean() < 0.01
    # a pixel with no event before t does not move: with frame 0's gates closed, tau 0 and
    # no check against frame 1, the frame is frame 0 itself
    shut = np.zeros((h, w), bool)
    out = splat_frame(i0, i1, 0.0, f0, f1, w0, w1, shut, None, None, 0.0, 0.0, 1e-8)
    np.testing.assert_array_equal(out, np.clip(np.floor(i0 + 0.5), 0, 255).astype(np.uint8))
    # without hold the gates only drive the check: with the check off (an infinite
    # tolerance) the frame is the plain splat, kernel and reference alike
    args = (i0, i1, 0.3, f0, f1, w0, w1, shut, shut, None, 0.0, 1e9, 1e-8)
    plain = splat_frame(i0, i1, 0.3, f0, f1, w0, w1, None, None, None, 0.0, 0.0, 1e-8)
    np.testing.assert_array_equal(splat_frame(*args, hold=False), plain)
    ref = splat_frame_numpy(*args, hold=False)
    assert np.abs(ref.astype(int) - plain.astype(int)).max() <= 1
    assert not np.array_equal(splat_frame(*args), plain)  # with hold the pixels stay


def test_fused_frame_kernel_follows_the_affine_models_like_the_reference():
    """Where ``follow`` is set a pixel moves by its frame's affine map instead of its flow
    (kernel and numpy reference alike); a pixel held in place by ``hold`` stays."""
    from teto_ros.vfi.splat_kernels import affine_flow, splat_frame, splat_frame_numpy

    rng, i0, i1, (before, after, _) = _kernel_case(8, 29, 41)
    h, w = i0.shape[:2]
    f0, f1 = (rng.normal(0, 3, (h, w, 2)).astype(np.float32) for _ in range(2))
    w0, w1 = (rng.uniform(0.1, 1, (h, w)).astype(np.float32) for _ in range(2))
    m0 = np.array([[1.01, 0.02, 1.5], [-0.01, 0.99, -2.25]])
    m1 = np.array([[0.98, 0.0, -0.75], [0.03, 1.0, 0.5]])
    fol = tuple(rng.uniform(size=(h, w)) < 0.5 for _ in range(2))
    for hold in (False, True):
        args = (i0, i1, 0.4, f0, f1, w0, w1, before, after, None, 0.2, 4.0, 1e-8)
        a = splat_frame(*args, hold=hold, models=(m0, m1), follow=fol)
        b = splat_frame_numpy(*args, hold=hold, models=(m0, m1), follow=fol)
        assert np.abs(a.astype(int) - b.astype(int)).max() <= 1 and (a != b).mean() < 0.01
    # following everywhere is splatting along the maps' own flows
    every = (np.ones((h, w), bool), np.ones((h, w), bool))
    args = (i0, i1, 0.4, f0, f1, w0, w1, None, None, None, 0.0, 0.0, 1e-8)
    a = splat_frame(*args, models=(m0, m1), follow=every)
    b = splat_frame(i0, i1, 0.4, affine_flow(m0, h, w), affine_flow(m1, h, w), w0, w1,
                    None, None, None, 0.0, 0.0, 1e-8)
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1 and (a != b).mean() < 0.01
    # without models the flows are used: same as no follow mask at all
    np.testing.assert_array_equal(
        splat_frame(*args, models=None, follow=every), splat_frame(*args)
    )
    with pytest.raises(ValueError, match="follow0"):
        splat_frame(*args, models=(m0, m1), follow=(np.ones((3, 3), bool), every[1]))


def test_fit_affine_recovers_the_dominant_motion_despite_outliers():
    from teto_ros.vfi.ego import fit_affine
    from teto_ros.vfi.splat_kernels import affine_flow

    h, w = 120, 160
    true = np.array([[1.02, -0.03, 4.0], [0.025, 0.99, -3.0]])
    flow = affine_flow(true, h, w)
    rng = np.random.default_rng(1)
    bad = rng.uniform(size=(h, w)) < 0.35  # a third of the pixels move otherwise
    flow[bad] += rng.normal(0, 8, (int(bad.sum()), 2)).astype(np.float32)
    flow[40:70, 50:90] = (12.0, 0.0)  # and an object
    got = fit_affine(flow)
    assert got is not None
    np.testing.assert_allclose(got[:, :2], true[:, :2], atol=1e-4)  # measured 1e-5
    np.testing.assert_allclose(got[:, 2], true[:, 2], atol=0.01)  # measured 0.002 px
    # no dominant motion: pure noise gives no map
    assert fit_affine(rng.normal(0, 20, (h, w, 2)).astype(np.float32)) is None


def test_ego_mask_flags_the_object_not_the_flat_or_smeared_background():
    """Known answer: background shifted by (3, 1) px, a 20 px textured square moving by
    (-6, 0); the event flow is right on the object and wrong (smeared with the object's
    motion) on a band of background around it and in a flat region. The mask is the object
    (its rows and columns that stay inside it), not the band and not the flat region."""
    import cv2

    from teto_ros.vfi.ego import ego_mask
    from teto_ros.vfi.splat_kernels import affine_flow

    h, w = 80, 100
    rng = np.random.default_rng(2)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (h + 20, w + 20)).astype(np.float32), (0, 0), 1.2)
    tex[60:, :40] = 128.0  # flat region
    obj = cv2.GaussianBlur(rng.uniform(0, 255, (20, 20)).astype(np.float32), (0, 0), 1.0)
    i0 = tex[10 : 10 + h, 10 : 10 + w].copy()
    i1 = tex[9 : 9 + h, 7 : 7 + w].copy()  # i1(p + (3, 1)) = i0(p)
    i0[30:50, 50:70] = obj
    i1[30:50, 44:64] = obj
    model = np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 1.0]])
    f01 = affine_flow(model, h, w)
    f01[22:58, 42:78] = (-6.0, 0.0)  # smear: the object's motion on a 8 px band around it
    f01[60:, :40] = (10.0, 5.0)  # wrong flow where nothing can be matched
    m = ego_mask(i0, i1, f01, model)
    assert m[33:47, 53:67].all()  # the object
    assert not m[60:, :40].any()  # flat: both warps agree
    band = np.zeros((h, w), bool)
    band[22:58, 42:78] = True
    band[28:52, 48:72] = False
    assert m[band].mean() < 0.1  # the smeared background is explained by the map
    assert m.sum() < 1.3 * 400


def test_ego_compensation_on_an_object_passing_in_front_of_a_moving_texture(ego_occlusion_sim):
    """A fast disc over a translating texture: with the fitted background motion splat is
    better overall than without it, as good on the disc, far better than blend there; the
    mask finds the disc and the map is the texture's motion."""
    res = ego_occlusion_sim
    iv = interval_of(res, 1)
    tg = target_times(iv.t0_ns, iv.t1_ns, 4)
    gts = truth(res, tg)
    moving = [res.gt.moving_mask(t) for t in tg]
    ego = make_interpolator("splat")
    out = {"splat": ego.interpolate(iv, tg), "blend": _run("blend", iv, tg)}
    out["splat_noego"] = _run("splat", iv, tg, ego=False)
    full = {b: np.mean([psnr(f, g) for f, g in zip(fr, gts)]) for b, fr in out.items()}
    mov = {
        b: np.mean([psnr(f, g, m) for f, g, m in zip(fr, gts, moving)]) for b, fr in out.items()
    }
    # measured: splat 24.33 / 24.64 dB (all / on the disc), without ego 23.15 / 24.64,
    # blend 18.46 / 14.14
    assert full["splat"] > full["splat_noego"] + 0.6
    assert mov["splat"] > mov["splat_noego"] - 0.1
    assert mov["splat"] > mov["blend"] + 8.0 and full["splat"] > full["blend"] + 4.0
    e = ego.last_ego
    assert e is not None
    disc = res.gt.moving_mask(iv.t0_ns)
    assert (e.mask0 & disc).sum() > 0.7 * disc.sum()  # measured 0.81
    assert not e.follow0[disc].any()  # the disc keeps its event flow
    # the map at the middle target vs the texture's true shift (200, 100) px/s x 25 ms
    mid = e.models0[1] @ np.array([80.0, 60.0, 1.0]) - (80.0, 60.0)
    np.testing.assert_allclose(mid, (5.0, 2.5), atol=1.5)


def test_event_activity_equals_per_target_counting():
    """First / last event times spread over the disc equal counting the events on each side
    of every target and dilating (the definition)."""
    import cv2

    from teto_ros.events.types import EVENT_DTYPE

    rng = np.random.default_rng(6)
    h, w, n = 30, 40, 400
    ev = np.zeros(n, EVENT_DTYPE)
    ev["x"], ev["y"] = rng.integers(0, w, n), rng.integers(0, h, n)
    ev["t"] = np.sort(rng.integers(1000, 2000, n))
    f = np.zeros((h, w), np.uint8)
    iv = Interval(f, f, 1000, 2000, ev, w, h)
    tk = np.array([1000, 1250, 1500, 1999])
    for radius in (0, 2):
        before, after = event_activity(iv, tk, radius=radius)
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        for k, t in enumerate(tk):
            b = np.zeros((h, w), np.uint8)
            a = np.zeros((h, w), np.uint8)
            b[ev["y"][ev["t"] <= t], ev["x"][ev["t"] <= t]] = 1
            a[ev["y"][ev["t"] > t], ev["x"][ev["t"] > t]] = 1
            np.testing.assert_array_equal(before[k], cv2.dilate(b, ker) > 0)
            np.testing.assert_array_equal(after[k], cv2.dilate(a, ker) > 0)


def test_motion_mask_takes_disoccluded_background_from_the_frame_that_shows_it(
    occlusion_sim, translating_sim
):
    """The disc passes in front of a static texture. On the background that the disc covers
    in either input frame but not at the target (disoccluded or about to be covered), the
    strict event check inside the motion masks gives the pixel of the frame that shows it."""
    from teto_ros.vfi.splat import dynamic_region

    res = occlusion_sim
    iv = interval_of(res, 1)
    tg = target_times(iv.t0_ns, iv.t1_ns, 4)
    gts = truth(res, tg)
    ends = res.gt.moving_mask(iv.t0_ns) | res.gt.moving_mask(iv.t1_ns)
    occl = [ends & ~res.gt.moving_mask(t) for t in tg]
    score = {
        name: np.mean([psnr(f, g, m) for f, g, m in zip(_run("splat", iv, tg, **kw), gts, occl)])
        for name, kw in (("mask", {}), ("no_mask", {"use_mask": False}))
    }
    # measured: 22.02 dB with the mask, 21.61 without (blend 18.62)
    assert score["mask"] > score["no_mask"] + 0.25
    region = dynamic_region(iv)
    assert region is not None and region[ends].mean() > 0.9 and region.mean() < 0.3
    # a moving camera: events everywhere, the mask cannot tell independent motion: unused
    assert dynamic_region(interval_of(translating_sim, 1)) is None


def test_threads_do_not_change_the_frames(ego_occlusion_sim, occlusion_sim):
    """The flow directions, importance maps and targets' splats side by side give the same
    frames as one thread (moving and still camera); bad counts are refused."""
    for res in (ego_occlusion_sim, occlusion_sim):
        iv = interval_of(res, 1)
        tg = target_times(iv.t0_ns, iv.t1_ns, 8)
        one = _run("splat", iv, tg, threads=1)
        many = make_interpolator("splat", threads=3)
        try:
            for a, b in zip(one, many.interpolate(iv, tg)):
                np.testing.assert_array_equal(a, b)
        finally:
            many.close()
    with pytest.raises(ValueError, match="threads must be >= 1"):
        make_interpolator("splat", threads=0)
