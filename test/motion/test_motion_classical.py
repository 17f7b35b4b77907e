"""The classical backend on synthetic stacks with a known translation."""

import cv2
import numpy as np
import pytest

from teto_ros.motion.base import (
    ESTIMATORS_BUILT,
    BackendOptionError,
    MotionInputError,
    check_backend,
    get_backend,
)
from teto_ros.motion.classical import stack_to_image

W, H = 160, 120


def _pattern(seed=0):
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.random((H + 40, W + 40)).astype(np.float32), (0, 0), 2.0)
    gx = cv2.Sobel(big, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(big, cv2.CV_32F, 0, 1)
    return np.sqrt(gx * gx + gy * gy)  # edge-like "event" magnitude


def _stack_at(base, dx, dy, bins=10):
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    img = cv2.warpAffine(base, m, (base.shape[1], base.shape[0]),
                         flags=cv2.INTER_LINEAR)[20 : 20 + H, 20 : 20 + W]
    # nested stacks: larger bins hold more events -> scale up
    return np.stack([img * (2.0 ** (b - bins + 1)) for b in range(bins)],
                    axis=2).astype(np.float32)


def test_constant_translation_flow_tracks_and_reference():
    base = _pattern()
    est = get_backend("classical", max_queries=20, seeding="grid", ref_interval_s=None)
    est.reset(W, H)
    user = est.add_queries([[80.0, 60.0]])
    v = np.array([2.0, -1.0])
    outs = [est.step(_stack_at(base, *(v * k)), int(k * 33_333_333)) for k in range(4)]
    o0, o = outs[0], outs[-1]
    np.testing.assert_array_equal(o0.flow, 0)
    assert o.flow.shape == (H, W, 2) and o.flow.dtype == np.float32
    inner = o.flow[15:-15, 15:-15].reshape(-1, 2)
    np.testing.assert_allclose(np.median(inner, axis=0), v, atol=0.25)
    # flow from the reference (first output) accumulates 3 steps
    assert o.t_ref_ns == 0
    np.testing.assert_allclose(np.median(o.flow_ref[20:-20, 20:-20].reshape(-1, 2), axis=0),
                               3 * v, atol=0.5)
    # the user query moved with the pattern and stays confident
    tr = o.tracks.select(user)
    np.testing.assert_allclose(tr.xy[0], [80 + 3 * v[0], 60 + 3 * v[1]], atol=0.6)
    assert tr.visible[0] and tr.confidence[0] > 0.5 and tr.age[0] == 4
    assert len(o.tracks) <= 21
    assert {"image", "flow", "tracks", "accumulate", "total"} <= set(o.timing)


def test_downscaled_processing_upsamples_flow():
    base = _pattern(1)
    est = get_backend("classical", max_proc_width=80, max_queries=0)
    est.reset(W, H)
    assert est.proc_size == (80, 60)
    est.step(_stack_at(base, 0, 0), 0)
    o = est.step(_stack_at(base, 4.0, 2.0), 33_000_000)
    assert o.flow.shape == (H, W, 2)
    np.testing.assert_allclose(np.median(o.flow[20:-20, 20:-20].reshape(-1, 2), axis=0),
                               [4.0, 2.0], atol=0.5)


def test_reference_moves_every_interval():
    est = get_backend("classical", ref_interval_s=0.05, max_queries=0)
    est.reset(W, H)
    z = np.zeros((H, W, 10), np.float32)
    t_refs = [est.step(z, int(t * 1e6)).t_ref_ns for t in (0, 30, 60, 90)]
    assert t_refs == [0, 0, 60_000_000, 60_000_000]


def test_empty_stacks_give_zero_flow_and_bad_input_errors():
    est = get_backend("classical")
    with pytest.raises(MotionInputError, match="before reset"):
        est.step(np.zeros((H, W, 10), np.float32), 0)
    est.reset(W, H)
    o = est.step(np.zeros((H, W, 10), np.float32), 0)
    o = est.step(np.zeros((H, W, 10), np.float32), 10)
    assert np.abs(o.flow).max() == 0
    with pytest.raises(MotionInputError, match="reset to"):
        est.step(np.zeros((10, 10, 10), np.float32), 20)
    with pytest.raises(MotionInputError, match="before the previous output"):
        est.step(np.zeros((H, W, 10), np.float32), 5)
    with pytest.raises(MotionInputError, match="unknown option"):
        get_backend("classical", dis_presett="fast")
    with pytest.raises(MotionInputError, match="bin index"):
        stack_to_image(np.zeros((4, 4, 3), np.float32), bins=(5,))


@pytest.mark.parametrize("opts, words", [
    ({"dis_preset": "warp"}, "dis_preset must be one of ['fast', 'medium', 'ultrafast']"),
    ({"max_proc_width": 8}, "max_proc_width must be >= 16, got 8"),
    ({"bins": "most"}, "bins must be 'auto' or a list"),
    ({"bins": ["a"]}, "bins must be 'auto' or a list"),
    ({"bins": []}, "bins must name at least one stack bin"),
    ({"window": "frames"}, "window must be 'period' or 'bins', got 'frames'"),
    ({"window_max_events": 0}, "window_max_events must be >= 1, got 0"),
    ({"window_min_events": 0}, "window_min_events must be >= 1, got 0"),
    ({"sparse_fill": -1.0}, "need sparse_fill >= 0 and max_baseline >= 1, got -1.0, 6"),
    ({"max_baseline": 0}, "need sparse_fill >= 0 and max_baseline >= 1, got 0.1, 0"),
    ({"anchor_tol": 0.0}, "anchor_tol > 0 and anchor_every >= 1, got 8, 0.0, 4"),
    ({"anchor_every": 0}, "anchor_tol > 0 and anchor_every >= 1, got 8, 2.0, 0"),
    ({"field_down": 3}, "field_down must be 1, 2 or 4 and at most 4"),
    ({"preset": "fastest"}, "preset must be one of ['accurate', 'live'], got 'fastest'"),
    ({"field_down": 4, "dis_preset": "medium"}, "field_down must be 1, 2 or 4 and at most 2"),
    ({"fill_level": 1.5}, "0 < fill_level <= 1, got 8, 2.0, 1.5"),
    ({"fill_floor": -1}, "fill_floor >= 0 (0: off), 0 <= still_share <= 1 and still_sigma > 0, "
                         "got -1, 0.25, 0.5"),
    ({"still_share": 2}, "0 <= still_share <= 1 and still_sigma > 0, got 1.0, 2, 0.5"),
    ({"substeps": 9}, "need 1 <= substeps <= 8 and substep_px >= 0, got 9, 8.0"),
    ({"substep_px": -1.0}, "need 1 <= substeps <= 8 and substep_px >= 0, got 1, -1.0"),
    ({"max_proc_width": "wide"}, "option max_proc_width must be int, got 'wide'"),
    ({"warp": 1}, "unknown option(s) warp"),
])
def test_bad_options_are_refused_by_the_check_and_the_build_alike(opts, words):
    """check_backend (what tracker_node's on_set calls) refuses what __init__ refuses, with the
    same one error type and message, and builds nothing."""
    built = dict(ESTIMATORS_BUILT)
    with pytest.raises(BackendOptionError) as checked:
        check_backend("classical", opts)
    assert words in str(checked.value)
    assert dict(ESTIMATORS_BUILT) == built
    if "must be int" not in words:  # a string width: the build's int() raises ValueError
        with pytest.raises(BackendOptionError) as building:
            get_backend("classical", **opts)
        assert str(building.value) == str(checked.value)


def test_good_options_pass_the_check_without_building():
    built = dict(ESTIMATORS_BUILT)
    for opts in ({}, {"dis_preset": "fast", "max_proc_width": 320.0, "bins": [-2, -1]},
                 {"bins": "auto", "window": "bins"}, {"bins": -3, "window_max_events": None},
                 {"fill_down": 0, "fill_level": 1.0, "anchor_steps": 0}):
        check_backend("classical", opts)
    assert dict(ESTIMATORS_BUILT) == built


def test_stack_to_image_is_uint8_and_scale_invariant():
    st = _stack_at(_pattern(2), 0, 0)
    a = stack_to_image(st)
    b = stack_to_image(st * 7.0)
    assert a.dtype == np.uint8 and a.shape == (H, W)
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


def test_corner_seeding_and_reset_reference():
    base = _pattern(3)
    est = get_backend("classical", max_queries=15, seeding="corners", ref_interval_s=None)
    est.reset(W, H)
    o = est.step(_stack_at(base, 0, 0), 0)
    assert 0 < len(o.tracks) <= 15
    assert (o.tracks.xy[:, 0] >= 0).all() and (o.tracks.xy[:, 0] <= W - 1).all()
    est.step(_stack_at(base, 1.0, 0), 10)
    est.reset_reference()
    o = est.step(_stack_at(base, 2.0, 0), 20)
    assert o.t_ref_ns == 20 and np.abs(o.flow_ref).max() == 0


def test_auto_bins_pick_the_stacks_around_one_output_period():
    from teto_ros.events.types import make_events

    # 1000 events, one per ms: stack c (of 10) holds 1000 // 2**(9 - c) events = that many ms
    n = 1000
    ev = make_events(np.zeros(n), np.zeros(n), np.ones(n), np.arange(n) * 1_000_000)
    est = get_backend("classical")
    # period 33 ms: spans 1, 3, 6, 14, 30, 61, ... ms -> channel 5 (61 ms) is the first >= 33
    assert est._auto_bins(ev, 10, 33_000_000) == (4 - 10, 5 - 10)
    assert est._auto_bins(ev, 10, 10**12) == (-2, -1)  # slow stream: the two largest
    assert est._auto_bins(ev, 10, 1) == (-10, -9)
    with pytest.raises(MotionInputError, match="'auto'"):
        get_backend("classical", bins="best")
    a = get_backend("classical", bins="auto", max_queries=0)
    a.reset(W, H)
    st = _stack_at(_pattern(4), 0, 0)
    a.step(st, 0, events=ev)
    a.step(st, 33_000_000, events=ev)
    assert a.last_bins == (-6, -5)


def _stripe_events(w, h, n, seed=0):
    from teto_ros.sim.synthetic import SyntheticStream

    s = SyntheticStream(w, h, seed=seed)
    ev = s.events(n, s.t, s.t + 60_000_000)
    return ev


@pytest.mark.parametrize("mode", ["sum", "latest"])
def test_planes_from_events_equal_the_stack_channels(mode):
    from teto_ros.events.stack import exp_stack
    from teto_ros.motion.classical import stack_planes_from_events

    w, h = 96, 64
    ev = _stripe_events(w, h, 30_000)
    for n, nb in ((20_000, 10), (20_000, 4), (50_000, 6)):
        # 50 000 > count: channels clipped to the count
        st = exp_stack(ev, w, h, n=n, bins=nb, mode=mode)
        for bins in ((-3, -2), (-1,), (0, 2, -1)):
            planes = stack_planes_from_events(ev, w, h, n, nb, mode, bins)
            for b, p in zip(bins, planes):
                assert p.dtype == np.float32 and np.array_equal(p, np.abs(st[:, :, b])), (n, nb, b)
    bad = ev.copy()
    bad["x"][-1] = w
    with pytest.raises(MotionInputError, match="outside the 96x64 sensor"):
        stack_planes_from_events(bad, w, h, 20_000, 10, mode)
    with pytest.raises(MotionInputError, match="out of range"):
        stack_planes_from_events(ev, w, h, 20_000, 4, mode, (-5,))


@pytest.mark.parametrize("size", [(96, 64), (200, 120)])
def test_events_only_step_equals_stack_step(size):
    """step(None, events=..., stack_spec=...) gives bit-identical outputs to step(stack)."""
    from teto_ros.events.stack import exp_stack

    w, h = size
    ev = _stripe_events(w, h, 80_000, seed=3)
    a = get_backend("classical", max_proc_width=100)
    b = get_backend("classical", max_proc_width=100)
    a.reset(w, h)
    b.reset(w, h)
    n, nb = 20_000, 10
    for k in range(4):
        win = ev[: 20_000 + 15_000 * k][-n:]
        t = int(win["t"][-1])
        oa = a.step(exp_stack(win, w, h, n=n, bins=nb), t, events=win)
        ob = b.step(None, t, events=win, stack_spec=(n, nb, "sum"))
        assert np.array_equal(oa.flow, ob.flow) and np.array_equal(oa.flow_ref, ob.flow_ref)
        assert (np.array_equal(oa.tracks.xy, ob.tracks.xy)
                and np.array_equal(oa.tracks.visible, ob.tracks.visible))
    with pytest.raises(MotionInputError, match="stack_spec"):
        b.step(None, t + 1, events=win)


@pytest.mark.parametrize("mode", ["sum", "latest"])
def test_plane_maker_kernel_equals_numpy_planes(mode, monkeypatch):
    """The numba PlaneMaker gives exactly stack_planes_from_events' planes, call after call
    (its scratch is left zero), and refuses out-of-sensor events the same way."""
    from teto_ros.motion.classical import PlaneMaker, stack_planes_from_events

    w, h = 96, 64
    pm = PlaneMaker(w, h)
    if not pm.uses_kernel:
        pytest.skip("numba kernels unavailable")
    for seed, (n, nb, bins) in enumerate(((20_000, 10, (-3, -2)), (20_000, 4, (-1,)),
                                          (50_000, 6, (0, 2, -1)),
                                          (20_000, 10, (-3, -2)))):
        ev = _stripe_events(w, h, 30_000, seed=seed)
        want = stack_planes_from_events(ev, w, h, n, nb, mode, bins)
        got = pm.planes(ev, n, nb, mode, bins)
        for a, b in zip(got, want):
            assert a.dtype == np.float32 and np.array_equal(a, b), (n, nb, bins)
        assert not pm._scratch.any()
    bad = _stripe_events(w, h, 1000)
    bad["y"][-1] = h
    with pytest.raises(MotionInputError, match="outside the 96x64 sensor"):
        pm.planes(bad, 1000, 10, mode, (-3, -2))
    monkeypatch.setenv("TETO_STACK_BACKEND", "numpy")
    assert not PlaneMaker(w, h).uses_kernel


def test_plane_maker_saturates_a_hot_pixel_at_int16():
    """The one documented difference: a pixel's net count saturates at 32767 (tanh(x / mean) is
    1.0 there either way)."""
    from teto_ros.events.types import EVENT_DTYPE
    from teto_ros.motion.classical import PlaneMaker, stack_planes_from_events

    pm = PlaneMaker(8, 8)
    if not pm.uses_kernel:
        pytest.skip("numba kernels unavailable")
    ev = np.zeros(40_000, EVENT_DTYPE)
    ev["x"], ev["y"], ev["polarity"], ev["t"] = 3, 5, 1, np.arange(40_000)
    ref = stack_planes_from_events(ev, 8, 8, 40_000, 1, "sum", (-1,))[0]
    got = pm.planes(ev, 40_000, 1, "sum", (-1,))[0]
    assert ref[5, 3] == 40_000 and got[5, 3] == 32_767
    ref[5, 3] = 32_767
    assert np.array_equal(got, ref)


@pytest.mark.parametrize("mode", ["sum", "latest"])
def test_plane_maker_image_equals_the_planes_path_bit_for_bit(mode):
    """PlaneMaker.image (counts while scattering, tanh from a lookup table, one pass) gives the
    uint8 image of _planes_to_image(planes) exactly: one and several channels, blur on and
    off, a saturated hot pixel, call after call (the scratch is left zero); downscaled it is
    the planes path itself."""
    from teto_ros.events.types import EVENT_DTYPE
    from teto_ros.motion.classical import PlaneMaker, _planes_to_image

    w, h = 96, 64
    pm = PlaneMaker(w, h)
    if not pm.uses_kernel:
        pytest.skip("numba kernels unavailable")
    for seed, (n, nb, bins, sigma) in enumerate(
            ((20_000, 10, (-3,), 1.0), (20_000, 10, (-3, -2), 1.0),
                                                 (50_000, 6, (0, 2, -1), 0.0),
             (20_000, 4, (-1,), 2.5))):
        ev = _stripe_events(w, h, 30_000, seed=seed)
        want = _planes_to_image([p.copy() for p in pm.planes(ev, n, nb, mode, bins)], (w, h),
                                sigma)
        got = pm.image(ev, n, nb, mode, bins, (w, h), sigma)
        assert got.dtype == np.uint8 and got.shape == (h, w) and got.any()
        assert np.array_equal(got, want), (n, nb, bins, sigma)
        assert not pm._scratch.any()
    hot = np.zeros(40_000, EVENT_DTYPE)
    hot["x"], hot["y"], hot["polarity"], hot["t"] = 3, 5, 1, np.arange(40_000)
    # a few other pixels, so the scale is not the hot one's
    hot["x"][::7] = np.arange(hot["x"][::7].size) % w
    want = _planes_to_image([p.copy() for p in pm.planes(hot, 40_000, 1, mode, (-1,))], None, 1.0)
    assert np.array_equal(pm.image(hot, 40_000, 1, mode, (-1,), None, 1.0), want)
    bad = _stripe_events(w, h, 1000)
    bad["x"][-3] = w
    with pytest.raises(MotionInputError, match="outside the 96x64 sensor"):
        pm.image(bad, 1000, 10, mode, (-3, -2), None, 1.0)
    assert not pm._scratch.any()  # left clean for the next call
    ev = _stripe_events(w, h, 30_000, seed=9)
    small = pm.image(ev, 20_000, 10, mode, (-3, -2), (48, 32), 1.0)
    assert np.array_equal(small, _planes_to_image(
        [p.copy() for p in pm.planes(ev, 20_000, 10, mode, (-3, -2))],
                                                  (48, 32), 1.0))


def test_warmup_leaves_a_usable_estimator():
    est = get_backend("classical")
    est.warmup()
    est.reset(96, 64)
    ev = _stripe_events(96, 64, 30_000)
    out = est.step(None, int(ev["t"][-1]), events=ev, stack_spec=(20_000, 10, "sum"))
    assert out.flow.shape == (64, 96, 2) and not out.flow.any()  # first step of the real stream
    assert len(out.tracks) and int(out.tracks.ids.min()) == 0  # warming up took no track ids


def test_field_resolution_follows_dis_finest_scale():
    # ULTRAFAST computes its flow at 1/4 of the processing resolution: the default field is
    # that resolution (a 640x480 sensor: 160x120), field_down=1 keeps the processing one
    est = get_backend("classical", max_queries=0)
    est.reset(640, 480)
    assert est.proc_size == (640, 480) and est.field_size == (160, 120)
    est1 = get_backend("classical", max_queries=0, field_down=1)
    est1.reset(1280, 720)
    assert est1.proc_size == est1.field_size == (640, 360)
    # the same translation at either field resolution, flow in sensor pixels
    base = _pattern(2)
    meds = []
    for d in (4, 1):
        e = get_backend("classical", max_queries=0, field_down=d)
        e.reset(W, H)
        e.step(_stack_at(base, 0, 0), 0)
        o = e.step(_stack_at(base, 3.0, -1.5), 33_000_000)
        assert o.flow.shape == (H, W, 2)
        meds.append(np.median(o.flow[20:-20, 20:-20].reshape(-1, 2), axis=0))
    np.testing.assert_allclose(meds[0], [3.0, -1.5], atol=0.3)
    # MEDIUM computes its flow at 1/2: that is its default field
    med = get_backend("classical", max_queries=0, dis_preset="medium")
    med.reset(640, 480)
    assert med.field_down == 2 and med.field_size == (320, 240)
    np.testing.assert_allclose(meds[0], meds[1], atol=0.3)
    for bad in ({"field_down": 3}, {"field_down": 8}, {"field_down": 4, "dis_preset": "medium"}):
        with pytest.raises(BackendOptionError, match="field_down"):
            get_backend("classical", **bad)


def test_presets_set_refinement_and_anchoring_unless_given():
    live = get_backend("classical")
    assert (live.preset, live.refine_iters, live.anchor_every, live.substeps) == ("live", 0, 4, 1)
    acc = get_backend("classical", preset="accurate")
    assert (acc.refine_iters, acc.anchor_every, acc.substeps) == (1, 1, 2)
    mixed = get_backend("classical", preset="accurate", anchor_every=2)
    assert (mixed.refine_iters, mixed.anchor_every) == (1, 2)
    with pytest.raises(BackendOptionError, match="preset"):
        get_backend("classical", preset="fastest")


def test_a_sparse_step_without_recent_events_has_a_finite_time():
    """Issue 10 (corrupted time words, seen as numpy's "Mean of empty slice" in teto track):
    a sparse stream whose last events lie between 2m and m output periods back made the two
    window image from an empty recent window, so its mean time was NaN. The step now uses the
    newest events instead: no warning, finite flow and time."""
    import warnings

    w, h = 96, 64
    ev = _stripe_events(w, h, 2_000, seed=4)  # sparse: 2 000 events in 60 ms
    est = get_backend("classical")
    est.reset(w, h)
    p = 33_333_333
    t_e = int(ev["t"][-1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for t in (t_e, t_e + 7 * p, t_e + 8 * p):  # the last: nothing in the 6 periods before
            out = est.step(None, t, events=ev, stack_spec=(8_000, 10, "sum"))
            assert np.isfinite(out.flow).all(), t
