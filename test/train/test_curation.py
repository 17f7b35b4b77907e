"""Motion-aware curation: the exact mask of hand-built flows, RANSAC under 40 % outliers,
density crops, the pool round trip, sequence sampling and query allocation ratios."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from support.train import simulate_corpus
from teto_ros.events.types import make_events
from teto_ros.train.curation import (
    MotionSampler,
    Pool,
    PoolEntry,
    allocate_queries,
    curate_window,
    density_crops,
    fit_affine_flow,
    object_mask,
    sequence_probabilities,
)
from teto_ros.train.data import DataError

H, W, T = 96, 128, 16
# ego flow per frame: a small rotation + zoom + translation (px per frame, as a flow field)
A_V = np.array([[0.004, -0.006, 0.8], [0.006, 0.004, -0.3]])
OBJ_V = (1.5, 1.0)  # extra object motion per frame
SQ = (slice(30, 60), slice(50, 90))  # the moving square: 30 x 40 px


def hand_flows(noise=0.05, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    vx = A_V[0, 0] * xx + A_V[0, 1] * yy + A_V[0, 2]
    vy = A_V[1, 0] * xx + A_V[1, 1] * yy + A_V[1, 2]
    vx[SQ] += OBJ_V[0]
    vy[SQ] += OBJ_V[1]
    t = np.arange(T)[:, None, None]
    flow = np.stack([t * vx, t * vy], 1) + rng.normal(0, noise, (T, 2, H, W))
    flow[0] = 0
    return flow.astype(np.float32), np.ones((T, H, W), np.float32), np.ones((T, H, W), np.float32)


def test_curation_hand_built_flows_exact_mask():
    flow, vis, conf = hand_flows()
    mask, info = curate_window(flow, vis, conf)
    assert info["t_ref"] == 14
    # the exact mask: the square less its 4 corner pixels, which the 3x3 elliptical opening
    # (OpenCV's 3x3 ellipse is a cross) removes
    want = np.zeros((H, W), bool)
    want[SQ] = True
    for y, x in ((30, 50), (30, 89), (59, 50), (59, 89)):
        want[y, x] = False
    assert mask is not None and np.array_equal(mask, want)
    assert info["fraction"] == pytest.approx(want.mean())
    # the fitted ego model is the per-frame affine scaled to the reference frame
    assert np.allclose(np.array(info["affine"]), 14 * A_V, atol=0.02)


def test_curation_rejects_small_or_no_object_motion():
    flow, vis, conf = hand_flows()
    yy, xx = np.mgrid[0:H, 0:W]
    flow2 = flow.copy()
    flow2[:, :, SQ[0], SQ[1]] -= (
        np.arange(T)[:, None, None, None] * np.array(OBJ_V)[None, :, None, None]
    )
    mask, info = curate_window(flow2, vis, conf)  # ego motion only
    assert mask is None and info["fraction"] < 0.05
    # a 10 x 12 px object (120 px) is below the 200 px component size: removed
    flow3, _, _ = hand_flows()
    flow3[:, :, 30:60, 50:90] = flow2[:, :, 30:60, 50:90]
    flow3[:, 0, 40:50, 60:72] += np.arange(T)[:, None, None] * 1.5
    mask, _ = curate_window(flow3, vis, conf)
    assert mask is None
    # invisible / unconfident teacher pixels are gated out of the residual
    flow, vis, conf = hand_flows()
    vis[14][SQ] = 0.0
    mask, info = curate_window(flow, vis, conf)
    assert mask is None


def test_ransac_with_40_percent_outliers():
    rng = np.random.default_rng(1)
    n = 5000
    xy = rng.uniform([0, 0], [W, H], (n, 2))
    a = np.array([[0.05, -0.08, 11.0], [0.07, 0.03, -6.0]])
    fl = xy @ a[:, :2].T + a[:, 2] + rng.normal(0, 0.3, (n, 2))
    bad = rng.random(n) < 0.4
    fl[bad] = rng.uniform(-30, 30, (int(bad.sum()), 2))
    got = fit_affine_flow(xy, fl)
    pred = xy @ got[:, :2].T + got[:, 2]
    truth = xy @ a[:, :2].T + a[:, 2]
    assert np.abs(pred - truth).max() < 0.1
    assert fit_affine_flow(xy[:2], fl[:2]) is None


def test_gated_threshold_median_mad():
    # residual known per pixel: zero flow, zero model; vis/conf gate
    flow = np.zeros((2, 20, 20))
    flow[0] = np.arange(400).reshape(20, 20) / 100.0
    conf = np.full((20, 20), 0.5)
    vis = np.ones((20, 20))
    vis[0] = 0.4
    mask, rg, tau = object_mask(flow, vis, conf, np.zeros((2, 3)), min_component=0)
    want = flow[0] * (vis >= 0.5) * 0.25
    assert np.allclose(rg, want, atol=1e-6)
    med = np.median(want)
    assert tau == pytest.approx(med + 4 * 1.4826 * np.median(np.abs(want - med)), rel=1e-5)


def test_density_crops_top3():
    # events piled into three 16 px patches of a 128 x 96 sensor, densest first
    xs = np.r_[np.full(300, 100), np.full(200, 8), np.full(100, 60), np.full(5, 120)]
    ys = np.r_[np.full(300, 90), np.full(200, 8), np.full(100, 40), np.full(5, 10)]
    ev = make_events(xs, ys, np.ones(xs.size), np.arange(xs.size))
    crops = density_crops(ev, (128, 96), (32, 24), patch=16)
    # patch centres (104, 88), (8, 8), (56, 40) -> crops clamped into the sensor
    assert crops == [(88, 72, 32, 24), (0, 0, 32, 24), (40, 28, 32, 24)]


def test_pool_round_trip(tmp_path):
    m = np.zeros((24, 32), bool)
    m[3:9, 4:30] = True
    pool = Pool(
        [
            PoolEntry("a", 3, (1, 2, 32, 24), m, float(m.mean()), (1.0, 2.0, 32.0, 24.0)),
            PoolEntry("b", 0, (0, 0, 32, 24), ~m, float((~m).mean())),
        ],
        {"a": 0.5, "b": 1.0},
        {"T": 4},
    )
    p = pool.save(tmp_path / "pool.npz")
    back = Pool.load(p)
    assert [(e.scene, e.start, e.crop) for e in back.entries] == [
        ("a", 3, (1, 2, 32, 24)),
        ("b", 0, (0, 0, 32, 24)),
    ]
    assert np.array_equal(back.entries[0].mask, m) and np.array_equal(back.entries[1].mask, ~m)
    assert back.motion_ratio == {"a": 0.5, "b": 1.0} and back.params == {"T": 4}
    (tmp_path / "x.npz").write_bytes(b"nope")
    with pytest.raises(DataError, match="not a curation pool"):
        Pool.load(tmp_path / "x.npz")


class _FakeDataset:
    def __init__(self, seqs, ratios):
        self.items = [(s, 0, k) for k, s in enumerate(seqs)]
        self.scene_names = [f"s{i}" for i in range(max(seqs) + 1)]
        self.pool = Pool([], {f"s{i}": r for i, r in enumerate(ratios)})

    def __len__(self):
        return len(self.items)

    def sequence_of(self, i):
        return self.items[i][0]


def test_motion_sampler_softmax_weights():
    ratios = [0.0, 0.5, 1.0]
    p = sequence_probabilities(ratios)
    e = np.exp(np.array(ratios) / 2.0)
    assert np.allclose(p, e / e.sum())
    ds = _FakeDataset([0, 0, 0, 1, 2, 2], ratios)  # scene 0 has 3 items: still p[0] overall
    sampler = MotionSampler(ds, 30000, seed=3)
    idx = np.array(list(sampler))
    seq = np.array([ds.sequence_of(i) for i in idx])
    assert np.allclose(np.bincount(seq, minlength=3) / idx.size, p, atol=0.01)
    assert np.allclose(
        np.bincount(idx[seq == 0], minlength=3)[:3] / (seq == 0).sum(), 1 / 3, atol=0.02
    )
    assert list(MotionSampler(ds, 50, seed=3)) == list(MotionSampler(ds, 50, seed=3))


def test_query_allocation_ratios():
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(48, 64, dtype=torch.bool)
    mask[10:20, 30:40] = True  # 100 of 3072 pixels
    q = allocate_queries(1000, (48, 64), mask, step=6000, generator=g)
    x, y = q[:, 0].long(), q[:, 1].long()
    inside = mask[y, x]
    # 900 from the mask, 100 uniform (of which ~3 % land in the mask by chance)
    assert bool(inside[:900].all()) and 0 <= int(inside[900:].sum()) <= 10
    assert q.shape == (1000, 2) and bool((q[:, 0] < 64).all() and (q[:, 1] < 48).all())
    before = allocate_queries(1000, (48, 64), mask, step=5999, generator=g)
    assert float(mask[before[:, 1].long(), before[:, 0].long()].float().mean()) < 0.08
    none = allocate_queries(
        10, (48, 64), torch.zeros(48, 64, dtype=torch.bool), step=10**6, generator=g
    )
    assert none.shape == (10, 2)


def test_teto_curate_on_a_simulated_corpus(tmp_path, capsys):
    import json

    from teto_ros.cli import main as teto_main
    from teto_ros.train.data import CorpusDataset

    c = tmp_path / "c"
    simulate_corpus(c, 1, 128, 96, 10, fps=(30, 30), seed=4, bag=False)
    capsys.readouterr()
    pool_path = tmp_path / "pool.npz"
    args = [
        "curate",
        str(c),
        "--out",
        str(pool_path),
        "--teacher",
        "oracle",
        "--frames",
        "8",
        "--crop",
        "64",
        "96",
        "--patch",
        "32",
        "--every",
        "3",
        "--previews",
        str(tmp_path / "prev"),
    ]
    assert teto_main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    pool = Pool.load(pool_path)
    assert summary["entries"] == len(pool.entries) > 0
    assert pool.motion_ratio["scene_0000"] > 0 and pool.params["teacher"] == "oracle"
    assert len(list((tmp_path / "prev").glob("*.png"))) == len(pool.entries)
    ds = CorpusDataset(c, T=8, crop_hw=(64, 96), n_events=500, bins=4, pool=pool_path)
    assert len(ds) == len(pool.entries)
    gt = ds.cache(0).ground_truth
    for i in range(len(ds)):
        s = ds[i]
        e = pool.entries[i]
        assert s.meta["start"] == e.start and tuple(s.meta["crop"]) == e.crop
        assert (
            torch.equal(s.object_mask, torch.from_numpy(e.mask))
            and s.object_mask.float().mean() >= 0.05
        )
        # the mask lies on the simulator's moving objects (the oracle teacher: exact flows)
        x0, y0, w, h = e.crop
        moving = gt.moving_mask(int(s.times_ns[0]))[y0 : y0 + h, x0 : x0 + w]
        assert (moving & e.mask).sum() / e.mask.sum() > 0.7
    assert teto_main(args) == 1
    assert "exists already" in capsys.readouterr().err
    with pytest.raises(DataError, match="crop 64x96 != crop_hw 48x96"):
        CorpusDataset(c, T=8, crop_hw=(48, 96), n_events=500, bins=4, pool=pool_path)
