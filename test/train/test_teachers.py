"""Teachers: known flow of a translating texture (frames), exact tracks with occlusion (oracle),
the cache, the config factory."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from support.train import simulate_corpus
from teto_ros.bench.frames_ref import FramesTracker
from teto_ros.motion.base import MotionInputError
from teto_ros.sim.groundtruth import GroundTruth
from teto_ros.sim.scene import AffineMotion, Layer, Scene
from teto_ros.sim.textures import make_texture
from teto_ros.train.teachers import (
    CachedTeacher,
    FramesTeacher,
    OracleTeacher,
    TeacherError,
    make_teacher,
)

H, W, T = 48, 64, 5
V = (1.25, -0.75)  # px per frame


def translating_rgb(v=V, t=T):
    """(T, 3, H, W) frames of a texture moving by v px per frame (subpixel: bicubic warps)."""
    rgb, _ = make_texture({"kind": "mixed", "seed": 3, "cell": 9.0}, H + 40, W + 40)
    big = (rgb * 255).astype(np.float32)
    frames = []
    for k in range(t):
        m = np.float32(
            [[1, 0, 20 - v[0] * k], [0, 1, 20 - v[1] * k]]
        )  # output(x) = big(x + 20 - v k)
        frames.append(cv2.warpAffine(big, m, (W, H), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP))
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).clamp(0, 255)


def test_frames_teacher_translating_texture():
    out = FramesTeacher()({"rgb": translating_rgb()[None]})
    assert out.flow.shape == (1, T, 2, H, W) and out.vis.shape == out.conf.shape == (1, T, H, W)
    assert out.flow.dtype == torch.float32
    assert torch.equal(out.flow[0, 0], torch.zeros(2, H, W)) and out.vis[0, 0].all()
    k = T - 1
    # interior points (they stay in the crop): flow = k v within a tenth of a pixel
    inner = (slice(8, H - 8), slice(8, W - 8))
    err = (
        (out.flow[0, k, 0][inner] - k * V[0]).abs().median(),
        (out.flow[0, k, 1][inner] - k * V[1]).abs().median(),
    )
    assert max(float(e) for e in err) < 0.1
    assert float(out.vis[0, k][inner].mean()) > 0.95 and float(out.conf[0, k][inner].mean()) > 0.8
    # points that leave the crop (moving right by 5 px: the last 5 columns) are not visible
    assert (
        float(out.vis[0, k][:, W - 4 :].max()) == 0.0
        and float(out.conf[0, k][:, W - 4 :].max()) == 0.0
    )
    assert float(out.conf.min()) >= 0.0 and float(out.conf.max()) <= 1.0


def test_frames_teacher_occlusion_by_fb_consistency():
    # frames 0..2 translate; frame 3 is another texture: tracks cannot go on (all lost)
    rgb = translating_rgb(t=4)
    other, _ = make_texture({"kind": "noise", "seed": 9, "cell": 5.0}, H, W)
    rgb[3] = torch.from_numpy(other * 255).permute(2, 0, 1)
    out = FramesTeacher()({"rgb": rgb[None]})
    assert float(out.vis[0, 2, 8:-8, 8:-8].mean()) > 0.9
    assert float(out.vis[0, 3].mean()) < 0.5 and float(out.conf[0, 3].mean()) < 0.5


def sliding_scene():
    """Background moving right 60 px/s; a static square object (centre 32, 24, half-size 8)."""
    bg = Layer("background", "background", {"kind": "flat"}, AffineMotion(velocity=(60.0, 0.0)))
    obj = Layer(
        "box",
        "object",
        {"kind": "flat"},
        AffineMotion(),
        center=(32.0, 24.0),
        size=(8.0, 8.0),
        shape_n=40.0,
        independent=True,
    )
    return GroundTruth(Scene(W, H, [bg, obj]), 0, 0, 10**9)


def test_oracle_teacher_exact_tracks_and_occlusion():
    gt = sliding_scene()
    times = torch.tensor([0, 50_000_000, 100_000_000], dtype=torch.int64)  # 0, 3, 6 px of motion
    crop = [4, 2, 56, 44]
    batch = {
        "gt": [{"ground_truth": gt}],
        "meta": [{"scene": "s", "crop": crop}],
        "times_ns": times[None],
    }
    out = OracleTeacher()(batch)
    assert out.flow.shape == (1, 3, 2, 44, 56)
    obj = torch.from_numpy(gt.moving_mask(0)[2:46, 4:60])
    fx = out.flow[0, 2, 0]
    assert torch.allclose(fx[~obj], torch.full_like(fx[~obj], 6.0), atol=1e-4)
    assert float(fx[obj].abs().max()) == 0.0 and float(out.flow[0, :, 1].abs().max()) < 1e-4
    # a background point 2 px left of the box is behind the box after 3 px of motion
    y, x = 24 - 2, 32 - 8 - 2 - 4  # crop coordinates
    assert out.vis[0, :, y, x].tolist() == [1.0, 0.0, 0.0]
    # points leaving the crop on the right are not visible; object points always are
    assert out.vis[0, 2, 10, 55] == 0.0 and bool(out.vis[0, :, obj].all())
    assert torch.equal(out.conf, torch.ones_like(out.conf))
    with pytest.raises(TeacherError, match="no simulator ground truth"):
        OracleTeacher()({"gt": [None], "meta": [{"scene": "bag"}], "times_ns": times[None]})


def test_cached_teacher_and_factory(tmp_path):
    rgb = translating_rgb(t=3)[None]
    meta = [{"scene": "s", "frame_indices": [0, 1, 2], "crop": [0, 0, W, H]}]
    cached = make_teacher({"name": "frames", "preset": "fast", "cache_dir": str(tmp_path)})
    assert isinstance(cached, CachedTeacher) and cached.name == "frames"
    a = cached({"rgb": rgb, "meta": meta})
    assert len(list(tmp_path.glob("*.npz"))) == 1
    b = cached({"rgb": torch.zeros_like(rgb), "meta": meta})  # served from the cache
    assert torch.equal(a.flow, b.flow) and torch.equal(a.vis, b.vis)
    assert torch.equal(a.flow, FramesTeacher(preset="fast")({"rgb": rgb}).flow)
    with pytest.raises(TeacherError, match="must be one of alltracker, frames, oracle"):
        make_teacher({"name": "raft"})
    with pytest.raises(TeacherError, match="bad options"):
        make_teacher({"name": "frames", "iters": 3})
    with pytest.raises(TeacherError, match="preset must be one of"):
        make_teacher({"name": "frames", "preset": "slow"})


def test_teachers_on_a_corpus_batch(tmp_path):
    from teto_ros.train.data import CorpusDataset, collate_samples

    simulate_corpus(tmp_path / "c", 1, 96, 72, 6, fps=(120, 120), seed=2, bag=False)
    ds = CorpusDataset(tmp_path / "c", T=4, crop_hw=(48, 64), n_events=1000, bins=4)
    batch = collate_samples([ds[0]])
    oracle = OracleTeacher()(batch)
    gt = batch["gt"][0]["ground_truth"]
    x0, y0, w, h = batch["meta"][0]["crop"]
    t = batch["times_ns"][0].tolist()
    ref = torch.from_numpy(gt.flow(t[0], t[3])[y0 : y0 + h, x0 : x0 + w]).permute(2, 0, 1)
    assert torch.allclose(
        oracle.flow[0, 3], ref, atol=1e-3
    )  # same time domain and crop as the flow GT
    frames = FramesTeacher()(batch)
    vis = (oracle.vis[0, 3] > 0) & (frames.vis[0, 3] > 0)
    epe = (frames.flow[0, 3] - oracle.flow[0, 3]).norm(dim=0)[vis]
    assert float(vis.float().mean()) > 0.5 and float(epe.median()) < 0.5


def test_frames_teacher_photometric_check_sees_occlusion():
    # a static flat square over the moving texture: background points just left of it go
    # under it by frame 4; the smooth DIS flow passes the forward-backward check there, the
    # photometric check against frame 0 catches most of them
    rgb = translating_rgb()
    rgb[:, :, 16:32, 24:40] = 128.0
    under = (slice(18, 30), slice(19, 23))  # x + 4 * 1.25 lands inside the square
    free = (slice(18, 30), slice(2, 14))
    photo = FramesTeacher()({"rgb": rgb[None]})
    fb_only = FramesTeacher(photo_tol=0)({"rgb": rgb[None]})
    assert float(fb_only.vis[0, 4][under].mean()) == 1.0
    assert float(photo.vis[0, 4][under].mean()) < 0.75
    assert float(photo.vis[0, 4][free].mean()) == 1.0
    with pytest.raises(TeacherError, match="photo_sigma > 0"):
        FramesTeacher(photo_sigma=0)


def test_frames_tracker_online_equals_the_teacher_on_a_translating_texture():
    rgb = translating_rgb()
    frames = rgb.permute(0, 2, 3, 1).round().to(torch.uint8).numpy()  # (T, H, W, 3) uint8
    trk = FramesTracker(seeding="none")
    trk.reset(W, H)
    xy0 = np.array([[20.0, 20.0], [33.0, 25.0], [W - 3.0, 24.0]], np.float32)
    ids = trk.add_queries(xy0, t_ns=0)
    outs = [trk.step_rgb(frames[k], k * 10**7) for k in range(T)]
    # step flow = the known translation (interior median within 0.1 px), anchor = frame 0
    inner = (slice(8, H - 8), slice(8, W - 8))
    for o in outs[1:]:
        assert abs(float(np.median(o.flow[inner][..., 0])) - V[0]) < 0.1
        assert abs(float(np.median(o.flow[inner][..., 1])) - V[1]) < 0.1
    assert outs[0].t_ref_ns == 0 and np.abs(outs[0].flow).max() == 0.0
    # flow_ref and the tracks are the offline teacher's chained tracks of the same pixels
    ref = FramesTeacher().track(torch.from_numpy(frames).permute(0, 3, 1, 2).float())
    last = outs[-1]
    np.testing.assert_allclose(last.flow_ref.transpose(2, 0, 1), ref[0][-1], atol=1e-4)
    tr = last.tracks
    idx = tr.index_of(ids)
    assert (idx >= 0).all()
    k = T - 1
    np.testing.assert_allclose(tr.xy[idx[:2]], xy0[:2] + k * np.float32(V), atol=0.1)
    # the interior queries stay visible with the teacher's confidence; the one at the right
    # border leaves the image after 3 steps of 1.25 px and is lost for good
    yi, xi = xy0[:2, 1].astype(int), xy0[:2, 0].astype(int)
    np.testing.assert_allclose(tr.confidence[idx[:2]], ref[2][-1][yi, xi], atol=1e-4)
    assert tr.visible[idx[:2]].all() and not tr.visible[idx[2]]
    assert ref[1][-1][24, W - 3] == 0.0
    with pytest.raises(MotionInputError, match="step_rgb"):
        trk.step(np.zeros((H, W, 10), np.float32), 10**9)
    with pytest.raises(MotionInputError, match="uint8"):
        trk.step_rgb(frames[0].astype(np.float32), 10**9)
