"""ConcentrationNet, AllTracker architecture, TETO, checkpoints (small inputs, CPU)."""

from __future__ import annotations

import math

import pytest
import torch

from teto_ros.models.alltracker import AllTracker, window_starts
from teto_ros.models.alltracker_blocks import CorrPyramid, Padder, sincos_time_embedding
from teto_ros.models.checkpoint import (
    CheckpointError,
    load_alltracker_checkpoint,
    load_alltracker_state_dict,
    load_teto_checkpoint,
    read_checkpoint_config,
    save_alltracker_checkpoint,
    save_teto_checkpoint,
)
from teto_ros.models.concentration import ConcentrationNet, concentration_param_count
from teto_ros.models.teto import TETO, ModelConfigError, TETOConfig

torch.set_num_threads(2)

H, W = 32, 48  # padded to 64 x 64 inside the models: 8 x 8 features


def nparams(m) -> int:
    return sum(p.numel() for p in m.parameters())


# ----------------------------------------------------------------------------- ConcentrationNet


def test_concentration_shape_and_param_count():
    net = ConcentrationNet(10).eval()
    x = torch.randn(2, 10, H, W)
    y = net(x)
    assert y.shape == (2, 3, H, W)
    # hand count: 7 blocks of 3 conv3x3 (no bias) + BN, final 1x1 conv 16 -> 3
    def block(ci, co):
        return 9 * ci * co + 2 * 9 * co * co + 6 * co
    expect = (block(10, 16) + block(16, 32) + block(32, 64) + block(64, 128) + block(192, 64)
              + block(96, 32) + block(48, 16) + 16 * 3 + 3)
    assert expect == 733_971
    assert nparams(net) == expect == concentration_param_count()
    assert 0.5e6 < nparams(net) < 0.8e6  # "about 0.6 M" in the paper
    # three Conv-BN-LeakyReLU(0.1) per block
    kinds = [type(m).__name__ for m in net.inc]
    assert kinds == ["Conv2d", "BatchNorm2d", "LeakyReLU"] * 3
    assert net.inc[2].negative_slope == pytest.approx(0.1)


def test_concentration_kaiming_init():
    torch.manual_seed(0)
    net = ConcentrationNet(10)
    w = net.down3[0].weight  # (128, 64, 3, 3): fan_in 576
    gain = math.sqrt(2.0 / (1 + 0.1**2))
    assert float(w.detach().std()) == pytest.approx(gain / math.sqrt(64 * 9), rel=0.05)
    assert (float(net.inc[1].weight.detach().min()) == 1.0
            and float(net.inc[1].bias.detach().abs().max()) == 0.0)


def test_concentration_rejects_bad_input():
    net = ConcentrationNet(10)
    with pytest.raises(ValueError, match="expected"):
        net(torch.zeros(1, 8, 64, 64))
    with pytest.raises(ValueError, match="multiples of 8"):
        net(torch.zeros(1, 10, 60, 64))


# ----------------------------------------------------------------------------- AllTracker layout

OFFICIAL_SHAPES = {
    "time_emb": (1, 16, 128),
    "cnn.features.0.0.weight": (96, 3, 4, 4),
    "cnn.features.0.1.weight": (96,),
    "cnn.features.1.0.block.0.weight": (96, 1, 7, 7),
    "cnn.features.1.0.block.2.weight": (96,),
    "cnn.features.1.0.block.3.weight": (384, 96),
    "cnn.features.1.0.block.5.weight": (96, 384),
    "cnn.features.1.0.layer_scale": (96, 1, 1),
    "cnn.features.2.0.weight": (96,),
    "cnn.features.2.1.weight": (192, 96, 2, 2),
    "cnn.features.3.2.block.0.weight": (192, 1, 7, 7),
    "cnn.features.4.1.weight": (384, 192, 3, 3),
    "cnn.features.5.8.block.5.bias": (384,),
    "dot_conv.weight": (256, 384, 1, 1),
    "upsample_weight.0.weight": (256, 128, 3, 3),
    "upsample_weight.2.weight": (576, 256, 1, 1),
    "flow_head.2.weight": (2, 256, 3, 3),
    "visconf_head.0.weight": (256, 128, 3, 3),
    "update_block.motion_encoder.convc1.weight": (512, 405, 1, 1),
    "update_block.motion_encoder.convc2.weight": (192, 512, 3, 3),
    "update_block.motion_encoder.convf1.weight": (256, 2, 5, 5),
    "update_block.motion_encoder.convf2.weight": (64, 256, 3, 3),
    "update_block.motion_encoder.conv.weight": (126, 256, 3, 3),
    "update_block.compressor.weight": (128, 386, 1, 1),
    "update_block.refine.0.layer_scale": (128, 1),
    "update_block.refine.0.block.attn.to_q.weight": (128, 128),
    "update_block.refine.0.block.attn.to_q.bias": (128,),
    "update_block.refine.0.block.attn.to_kv.weight": (256, 128),
    "update_block.refine.0.block.attn.to_out.weight": (128, 128),
    "update_block.refine.0.block.mlp.fc1.weight": (512, 128),
    "update_block.refine.0.block.mlp.fc2.weight": (128, 512),
    "update_block.refine.1.layer_scale": (128, 1, 1),
    "update_block.refine.5.block.3.weight": (512, 128),
    "update_block.final_conv.weight": (128, 128, 1, 1),
}


def test_alltracker_key_layout_and_counts():
    m = AllTracker()
    sd = m.state_dict()
    for k, shape in OFFICIAL_SHAPES.items():
        assert k in sd, k
        assert tuple(sd[k].shape) == shape, k
    assert len(sd) == 236
    assert not any(k.startswith("update_block.refine.6") for k in sd)
    assert "cnn.features.6.0.weight" not in sd  # no 4th ConvNeXt stage
    # hand count of the encoder: ConvNeXt block(d) =
    # dw7x7 (49d+d) + LN 2d + MLP (8d^2+5d) + scale d
    block = lambda d: 8 * d * d + 58 * d  # noqa: E731
    stem = 3 * 96 * 16 + 96 + 2 * 96
    down1 = 2 * 96 + 96 * 192 * 4 + 192
    down2 = 2 * 192 + 192 * 384 * 9 + 384
    cnn = stem + 3 * block(96) + down1 + 3 * block(192) + down2 + 9 * block(384)
    assert nparams(m.cnn) == cnn == 12_716_640
    assert nparams(m) == 16_476_962
    assert m.corr_channels == 405


def test_time_embedding_known_values():
    e = sincos_time_embedding(128, 16)
    assert e.shape == (1, 16, 128)
    assert (torch.allclose(e[0, 0, :64], torch.zeros(64))
            and torch.allclose(e[0, 0, 64:], torch.ones(64)))
    assert float(e[0, 3, 0]) == pytest.approx(math.sin(3.0), abs=1e-6)
    assert float(e[0, 3, 64 + 1]) == pytest.approx(math.cos(3.0 * 10000 ** (-1 / 64)), abs=1e-6)


def test_corr_lookup_order_and_values():
    # one feature channel: fmap1 = 1, fmap2 = x ramp -> corr(p, q) = x_q
    h, w = 16, 16
    f1 = torch.ones(1, 1, h, w)
    f2 = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(1, 1, h, w).contiguous()
    pyr = CorrPyramid(f1, f2, levels=2, radius=1)
    coords = AllTracker.coords_grid(1, h, w, "cpu", torch.float32).clone()
    out = pyr(coords)  # (1, 2*9, h, w)
    assert out.shape == (1, 18, h, w)
    y, x = 5, 7
    # level 0, channel k = i*3 + j: sampled at (x + i - 1, y + j - 1): the first axis moves x
    assert out[0, :9, y, x].tolist() == pytest.approx([6, 6, 6, 7, 7, 7, 8, 8, 8])
    # border clamping at x = 0
    assert out[0, :3, 3, 0].tolist() == pytest.approx([0, 0, 0])
    # level 1: the ramp area-pooled is 2j + 0.5 at column j; x = 7 -> 3.5: between 6.5 and 8.5
    assert float(out[0, 9 + 4, y, x]) == pytest.approx(7.5)


def test_upsample_constant_flow():
    flow = torch.full((1, 2, 4, 6), 1.5)
    mask = torch.randn(1, 576, 4, 6)
    up = AllTracker.upsample_data(flow, mask)
    assert up.shape == (1, 2, 32, 48)
    # interior pixels: a convex combination of equal neighbours, times 8
    assert torch.allclose(up[:, :, 8:-8, 8:-8], torch.full_like(up[:, :, 8:-8, 8:-8], 12.0),
                          atol=1e-5)


def test_padder_round_trip():
    p = Padder(64, 96)
    assert p.padded == (64, 128) and p.pad_ == [16, 16, 0, 0]
    x = torch.randn(2, 3, 64, 96)
    xp = p.pad(x)
    assert xp.shape == (2, 3, 64, 128)
    assert torch.equal(p.unpad(xp), x)
    assert torch.equal(xp[..., :16], x[..., :1].expand(-1, -1, -1, 16))  # replicate
    assert Padder(480, 640).padded == (512, 640)


def test_window_starts():
    assert window_starts(16) == [0]
    assert window_starts(17) == [0, 8]
    assert window_starts(24) == [0, 8]
    assert window_starts(25) == [0, 8, 16]
    assert window_starts(5) == [0]


# ----------------------------------------------------------------------------- forward


@pytest.fixture(scope="module")
def small_tracker():
    torch.manual_seed(0)
    return AllTracker(seqlen=4).eval()


def test_alltracker_forward_shapes_and_determinism(small_tracker):
    torch.manual_seed(1)
    video = torch.rand(1, 5, 3, H, W) * 255
    with torch.no_grad():
        f1, v1 = small_tracker.forward_sliding(video, iters=1)
        f2, v2 = small_tracker.forward_sliding(video, iters=1)
    assert f1.shape == (1, 5, 2, H, W) and v1.shape == (1, 5, 2, H, W)
    assert torch.equal(f1, f2) and torch.equal(v1, v2)
    assert torch.isfinite(f1).all() and (v1 >= 0).all() and (v1 <= 1).all()
    # two frames: optical-flow mode, frame 0 is the anchor
    with torch.no_grad():
        f, v = small_tracker.forward_sliding(video[:, :2], iters=1)
    assert f.shape == (1, 2, 2, H, W) and float(f[:, 0].abs().max()) == 0.0


def test_teto_forward_and_every_parameter_gets_gradient():
    torch.manual_seed(0)
    model = TETO(TETOConfig(B=10, seqlen=4, iters=2)).train()
    stacks = torch.rand(1, 4, 10, H, W)
    fl, vc, preds = model(stacks, keep_all=True)
    assert fl.shape == (1, 4, 2, H, W) and vc.shape == (1, 4, 2, H, W)
    loss = sum(p.abs().mean() for fp, vp in preds for p in fp + vp)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None
               or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    zero = [n for n, p in model.named_parameters() if float(p.grad.abs().max()) == 0.0]
    assert not zero, zero
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)
    before = model.concentration.inc[0].weight.detach().clone()
    opt.step()
    assert not torch.equal(before, model.concentration.inc[0].weight)


def test_teto_no_concentnet_variant():
    torch.manual_seed(0)
    model = TETO(TETOConfig(B=10, seqlen=4, variant="no_concentnet"))
    assert model.concentration is None
    stem = model.tracker.cnn.features[0][0]
    assert stem.weight.shape == (96, 10, 4, 4) and float(stem.weight.detach().abs().max()) == 0.0
    # init from RGB AllTracker weights: everything but the stem weight is loaded
    rgb = AllTracker(seqlen=4)
    skipped = model.init_from_alltracker(rgb.state_dict())
    assert skipped == ["cnn.features.0.0.weight"]
    assert float(stem.weight.detach().abs().max()) == 0.0
    assert torch.equal(stem.bias, rgb.cnn.features[0][0].bias)
    assert torch.equal(model.tracker.dot_conv.weight, rgb.dot_conv.weight)
    with torch.no_grad():
        fl, vc = model.eval()(torch.rand(1, 3, 10, H, W), iters=1)
    assert fl.shape == (1, 3, 2, H, W)
    assert nparams(model) == nparams(rgb) + 96 * 7 * 16


@pytest.fixture(scope="module")
def teto_small():
    torch.manual_seed(0)
    return TETO(TETOConfig(B=10, seqlen=4, input_size=(64, 96))).eval()


def test_teto_config_validation(teto_small):
    with pytest.raises(ModelConfigError, match="variant"):
        TETOConfig(variant="bogus")
    with pytest.raises(ModelConfigError, match="seqlen"):
        TETOConfig(seqlen=5)
    m = teto_small
    with pytest.raises(ModelConfigError, match="expected"):
        m(torch.zeros(1, 3, 8, H, W))


# ----------------------------------------------------------------------------- checkpoints


def test_teto_checkpoint_round_trip(tmp_path, teto_small):
    model = teto_small
    path = save_teto_checkpoint(tmp_path / "teto.pt", model, extra={"note": "unit test"})
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temp file
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "teto_ros" and raw["version"] == 1
    assert raw["config"]["B"] == 10 and raw["config"]["input_size"] == [64, 96]
    assert raw["config"]["extra"]["note"] == "unit test"
    cfg = read_checkpoint_config(path)
    assert cfg.variant == "concentnet" and cfg.seqlen == 4
    loaded = load_teto_checkpoint(path, expect={"B": 10, "variant": "concentnet"}).eval()
    for (k1, v1), (k2, v2) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2)
    x = torch.rand(1, 3, 10, H, W)
    with torch.no_grad():
        a = model(x, iters=1)[0]
        b = loaded(x, iters=1)[0]
    assert torch.equal(a, b)


def test_teto_checkpoint_refusals(tmp_path, teto_small):
    model = teto_small
    path = save_teto_checkpoint(tmp_path / "teto.pt", model)
    with pytest.raises(CheckpointError, match="B=10 but 8"):
        load_teto_checkpoint(path, expect={"B": 8})
    raw = torch.load(path, weights_only=True)
    # a shape mismatch names the key
    bad = dict(raw, model=dict(raw["model"]))
    bad["model"]["tracker.dot_conv.weight"] = torch.zeros(10, 384, 1, 1)
    torch.save(bad, tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match="tracker.dot_conv.weight"):
        load_teto_checkpoint(tmp_path / "shape.pt")
    # a missing key
    miss = dict(raw, model={k: v for k, v in raw["model"].items()
                            if k != "tracker.flow_head.2.bias"})
    torch.save(miss, tmp_path / "miss.pt")
    with pytest.raises(CheckpointError, match="missing keys: tracker.flow_head.2.bias"):
        load_teto_checkpoint(tmp_path / "miss.pt")
    # a config that disagrees with the weights (B=8 header, B=10 weights)
    hdr = dict(raw, config=dict(raw["config"], B=8))
    torch.save(hdr, tmp_path / "hdr.pt")
    with pytest.raises(CheckpointError, match="concentration.inc.0.weight"):
        load_teto_checkpoint(tmp_path / "hdr.pt")
    # wrong format / version / not a torch file / missing file
    torch.save({"model": raw["model"]}, tmp_path / "plain.pt")
    with pytest.raises(CheckpointError, match="not a teto_ros checkpoint"):
        load_teto_checkpoint(tmp_path / "plain.pt")
    torch.save(dict(raw, version=99), tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="version 99"):
        load_teto_checkpoint(tmp_path / "v99.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="weights-only"):
        load_teto_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError):
        load_teto_checkpoint(tmp_path / "nope.pt")


def test_official_layout_strict_load(tmp_path):
    torch.manual_seed(3)
    src = AllTracker()
    path = save_alltracker_checkpoint(tmp_path / "alltracker.pth", src)
    raw = torch.load(path, weights_only=True)
    assert set(raw) == {"model"}
    # what a user of the official file does
    dst = AllTracker()
    dst.load_state_dict(raw["model"], strict=True)
    for k, v in src.state_dict().items():
        assert torch.equal(v, dst.state_dict()[k])
    m2 = load_alltracker_checkpoint(path)
    assert (torch.equal(m2.dot_conv.weight, src.dot_conv.weight)
            and m2.time_emb.device.type == "cpu")
    assert all(p.device.type == "cpu" for p in m2.parameters())
    # a DataParallel-style prefix is accepted
    torch.save({"model": {"module." + k: v for k, v in raw["model"].items()}}, tmp_path / "dp.pth")
    assert set(load_alltracker_state_dict(tmp_path / "dp.pth")) == set(raw["model"])
    # mismatched official-layout file is refused
    bad = dict(raw["model"])
    bad["update_block.compressor.weight"] = torch.zeros(128, 384, 1, 1)
    torch.save({"model": bad}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match="update_block.compressor.weight"):
        load_alltracker_checkpoint(tmp_path / "bad.pth")
