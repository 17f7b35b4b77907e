"""Bench-like training clips (``kind: scenes``, ``teto_ros.train.scenes``)."""

import numpy as np
import pytest

from teto_ros.train.scenes import SEED_BASE, SceneClipDataset


def _small(**kw):
    args = dict(length=8, T=3, crop_hw=(32, 40), bins=4, n_events=256, speed_range=(2.0, 3.0),
                seed=5)
    args.update(kw)
    return SceneClipDataset(**args)


def _bench_sim(prm: dict, w: int, h: int, frames: int):
    """A clip's scene simulated independently of the dataset, as the bench simulates its
    cases: (scene, simulation result, sensor time of output 0) for ``frames`` 30 Hz outputs."""
    from teto_ros.sim import make_scene, simulate

    scene = make_scene(prm["preset"], width=w, height=h, seed=prm["scene_seed"],
                       **prm["overrides"])
    res = simulate(scene, prm["warmup_s"] + (frames - 1) / 30 + 1e-3, render_frames=False)
    return scene, res, int(res.gt.sensor_t0_ns) + int(round(prm["warmup_s"] * 1e9))


def test_clip_is_the_bench_stacks_and_the_exact_motion():
    from teto_ros.events.buffer import EventBuffer
    from teto_ros.events.stack import ExpStacker

    ds = _small()
    s = ds[2]
    prm = s.meta
    assert prm["scene_seed"] >= SEED_BASE  # never a bench test / selection seed
    assert 2.0 <= prm["overrides"]["speed"] <= 3.0
    assert s.stacks.shape == (3, 4, 32, 40) and s.gt["flow"].shape == (3, 2, 32, 40)
    # the times are the output times at 30 Hz
    assert np.array_equal(s.times_ns.numpy(), np.array([0, 33333333, 66666666]))
    # rebuild the case as teto bench track does: buffer + ExpStacker at the output times
    _, res, t0 = _bench_sim(prm, 40, 32, 3)
    buf = EventBuffer(capacity=10**6)
    buf.append(res.events)
    stacker = ExpStacker(40, 32, n=256, bins=4)
    for k, dt in enumerate((0, 33333333, 66666666)):
        want = np.array(stacker(buf.window_before(t0 + dt, 256))).transpose(2, 0, 1)
        assert np.array_equal(s.stacks[k].numpy(), want)
        flow = res.gt.flow(t0, t0 + dt).transpose(2, 0, 1)
        vis = s.gt["vis"][k].numpy() > 0.5
        assert np.allclose(s.gt["flow"][k].numpy()[:, vis], flow[:, vis], atol=1e-3)
    assert np.abs(s.gt["flow"][0].numpy()).max() < 1e-4  # frame 0: the query frame
    # the mean motion over two outputs is what speed 2-3 gives at 40 px wide (~0.1-0.2 px/frame
    # per unit speed), i.e. not zero
    assert float(np.linalg.norm(s.gt["flow"][2].numpy(), axis=0).mean()) > 0.1


def test_cache_round_trip_and_determinism(tmp_path):
    fresh = _small()[1]
    ds = _small(cache_dir=str(tmp_path))
    first = ds[1]  # generated and written
    files = list(tmp_path.rglob("*.npz"))
    assert len(files) == 1
    again = ds[1]  # read back
    for a in (first, again):
        assert np.array_equal(a.stacks.numpy(), fresh.stacks.numpy())
        assert np.array_equal(a.gt["flow"].numpy(), fresh.gt["flow"].numpy())
        assert np.array_equal(a.gt["vis"].numpy(), fresh.gt["vis"].numpy())
        assert np.array_equal(a.object_mask.numpy(), fresh.object_mask.numpy())


def test_cache_folder_depends_on_every_clip_parameter(tmp_path):
    base = _small(cache_dir=str(tmp_path))._cache_path(3)
    assert base.parent.name == "s5_T3_40x32_B4_N256_r30_v2-3"  # defaults: the readable name
    others = {_small(cache_dir=str(tmp_path), **kw)._cache_path(3).parent
              for kw in ({"preset_weights": (0.0, 1.0, 0.0)}, {"objects_range": (2, 2)},
                         {"cell_range": (8.0, 12.0)}, {"warmup_range": (0.1, 0.1)})}
    assert len(others) == 4 and base.parent not in others
    # prefix_range is applied after the cache (the stored clip is the whole one)
    assert _small(cache_dir=str(tmp_path), prefix_range=(2, 3))._cache_path(3) == base


def test_speeds_presets_and_refusals():
    ds = _small(length=400, speed_range=(0.7, 4.5), preset_weights=(0.8, 0.1, 0.1))
    prm = [ds.params(i) for i in range(400)]
    sp = np.array([p["overrides"]["speed"] for p in prm])
    assert sp.min() >= 0.7 and sp.max() <= 4.5
    assert 0.25 < np.mean(sp > 2.0) < 0.65  # log-uniform: ~47 % above 2
    share = np.mean([p["preset"] == "ego_objects" for p in prm])
    assert 0.7 < share < 0.9
    assert all(p["preset"] == "ego_only" or 1 <= p["overrides"]["n_objects"] <= 4 for p in prm)
    with pytest.raises(ValueError, match="speed_range"):
        _small(speed_range=(0.0, 1.0))
    with pytest.raises(ValueError, match="preset_weights"):
        _small(preset_weights=(1.0, 0.0))
    with pytest.raises(IndexError):
        _small()[8]


def test_prefix_padding_is_what_the_live_tracker_computes():
    """Frame L-1 of the training forward over a padded clip == the streaming output at L-1."""
    import torch
    from support.train import TINY_MODEL

    from teto_ros.models.inference import StreamingTracker
    from teto_ros.models.teto import TETO, TETOConfig

    full = _small(T=7, bins=4, n_events=256, crop_hw=(32, 48))
    ds = _small(T=7, bins=4, n_events=256, crop_hw=(32, 48), prefix_range=(3, 7))
    lens = [ds.params(i)["prefix"] for i in range(8)]
    assert min(lens) >= 3 and max(lens) <= 7 and len(set(lens)) > 1
    i = next(k for k, n in enumerate(lens) if n < 6)  # window 1 padded, window 2 all padding
    L, s, ref = lens[i], ds[i], full[i]
    for key, a, b in (("stacks", s.stacks, ref.stacks), ("flow", s.gt["flow"], ref.gt["flow"]),
                      ("vis", s.gt["vis"], ref.gt["vis"])):
        assert torch.equal(a[:L], b[:L]), key
        assert all(torch.equal(a[j], b[L - 1]) for j in range(L, 7)), key
    torch.manual_seed(0)
    model = TETO(TETOConfig(**{**TINY_MODEL, "input_size": (32, 48)})).eval()  # S 4, stride 2
    for n in (L, 6, 7):  # 6, 7: the last window starts at 2 resp. 4 and is initialised
        x = torch.cat([ref.stacks[:n], ref.stacks[n - 1:n].expand(7 - n, -1, -1, -1)])
        stream = StreamingTracker(model, iters=1)
        with torch.no_grad():
            fl, _ = model(x[None], iters=1)
            outs = [stream.push(x[k]) for k in range(n)]
        assert torch.allclose(fl[0, n - 1], outs[-1][0], atol=1e-4), n


def test_rgb_frames_are_the_bench_renders_and_teach_the_motion(tmp_path):
    """``rgb: true`` renders each output's frame as the bench renders its RGB references, is
    padded like the stacks, leaves the cache unchanged, and the ``frames`` teacher on it
    recovers the exact motion far better than zero motion."""
    import torch

    from teto_ros.sim.render import Renderer
    from teto_ros.train.teachers import make_teacher
    from teto_ros.train.synthetic import collate_synthetic

    kw = dict(length=4, T=6, crop_hw=(64, 80), bins=4, n_events=512, speed_range=(2.0, 2.0),
              preset_weights=(0, 1, 0), seed=3, cache_dir=str(tmp_path))
    plain = SceneClipDataset(**kw)[0]
    ds = SceneClipDataset(rgb=True, **kw)
    s = ds[0]  # read back from the cache plain wrote
    assert len(list(tmp_path.rglob("*.npz"))) == 1
    assert np.array_equal(s.stacks.numpy(), plain.stacks.numpy())
    assert not plain.rgb.any() and s.rgb.shape == (6, 3, 64, 80) and s.rgb.dtype == torch.float32
    scene, res, t0 = _bench_sim(s.meta, 80, 64, 6)
    ren = Renderer(scene)
    for k in range(6):
        want = ren.render_rgb8(res.gt.tau(t0 + s.times_ns[k].item()))
        assert np.array_equal(s.rgb[k].permute(1, 2, 0).numpy(), want.astype(np.float32))
    out = make_teacher({"name": "frames"})(collate_synthetic([s]))
    flow = out.flow[0, -1].numpy()  # (2, H, W) from frame 0 to frame 5
    gt, vis = s.gt["flow"][-1].numpy(), s.gt["vis"][-1].numpy() > 0.5
    epe = np.linalg.norm(flow - gt, axis=0)[vis].mean()
    zero = np.linalg.norm(gt, axis=0)[vis].mean()
    assert zero > 1.0 and epe < 0.3 * zero, (epe, zero)
    # padding: a prefix of L frames repeats frame L-1's image too
    ds_p = SceneClipDataset(rgb=True, prefix_range=(3, 3), **kw)
    p = ds_p[0]
    assert torch.equal(p.rgb[3], p.rgb[2]) and torch.equal(p.rgb[5], p.rgb[2])
    assert torch.equal(p.rgb[2], SceneClipDataset(rgb=True, **{**kw, "cache_dir": None})[0].rgb[2])
