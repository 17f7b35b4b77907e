"""AllTracker-tiny layout and the narrower CPU students: keys, sizes, strict loading, backend."""

import pytest
import torch

from teto_ros.models.alltracker import AllTracker
from teto_ros.models.alltracker_blocks import Padder
from teto_ros.models.checkpoint import (
    CheckpointError,
    alltracker_layout,
    load_alltracker_checkpoint,
    load_teto_checkpoint,
    save_alltracker_checkpoint,
    save_teto_checkpoint,
)
from teto_ros.models.teto import TETO, ModelConfigError, TETOConfig

TINY = {"encoder": "basic", "no_split": True}
NARROW = {
    **TINY,
    "dim": 16,
    "hdim": 16,
    "num_blocks": 1,
    "base_channels": 4,
    "seqlen": 4,
    "iters": 2,
}


def _conv(cin, cout, k):
    return cin * cout * k * k + cout


def test_tiny_layout_keys_and_parameter_count():
    m = AllTracker(**TINY)
    sd = m.state_dict()
    assert not any(k.startswith(("cnn.", "dot_conv")) for k in sd)
    # the published Net(16, use_basicencoder=True, no_split=True) key names and shapes
    assert tuple(sd["fnet.conv1.weight"].shape) == (64, 3, 7, 7)
    assert tuple(sd["fnet.layer2.0.downsample.0.weight"].shape) == (96, 64, 1, 1)
    assert tuple(sd["fnet.layer4.1.conv2.weight"].shape) == (128, 128, 3, 3)
    assert tuple(sd["fnet.conv2.weight"].shape) == (256, 416, 3, 3)
    assert tuple(sd["fnet.conv3.weight"].shape) == (128, 256, 1, 1)
    assert "fnet.layer1.0.downsample.0.weight" not in sd  # stride-1 first stage
    # hand count of the residual encoder (instance norms carry no parameters)
    enc = _conv(3, 64, 7)
    enc += 4 * _conv(64, 64, 3)
    enc += _conv(64, 96, 3) + 3 * _conv(96, 96, 3) + _conv(64, 96, 1)
    enc += _conv(96, 128, 3) + 3 * _conv(128, 128, 3) + _conv(96, 128, 1)
    enc += 4 * _conv(128, 128, 3) + _conv(128, 128, 1)
    enc += _conv(416, 256, 3) + _conv(256, 128, 1)
    assert sum(p.numel() for p in m.fnet.parameters()) == enc
    # update block / heads are those of the default layout (no dot_conv)
    with torch.device("meta"):
        default = AllTracker()
    rest = sum(
        p.numel() for n, p in default.named_parameters() if not n.startswith(("cnn.", "dot_conv"))
    )
    assert sum(p.numel() for p in m.parameters()) == enc + rest


def test_tiny_official_file_loads_strictly_and_layout_is_detected(tmp_path):
    src = AllTracker(**TINY)
    path = save_alltracker_checkpoint(tmp_path / "alltracker_tiny.pth", src)
    lay = alltracker_layout(torch.load(path, weights_only=True)["model"])
    assert (
        lay["encoder"] == "basic"
        and lay["no_split"]
        and lay["dim"] == 128
        and lay["num_blocks"] == 3
    )
    got = load_alltracker_checkpoint(path)
    assert got.encoder == "basic" and got.no_split
    for k, v in src.state_dict().items():
        assert torch.equal(got.state_dict()[k], v)
    # the default file is still detected as the default layout
    lay = alltracker_layout(AllTracker(seqlen=4).state_dict())
    assert (
        lay.get("encoder", "convnext") == "convnext" and not lay["no_split"] and lay["seqlen"] == 4
    )


def test_tiny_weights_into_teto_and_mismatch_refused():
    tiny = AllTracker(**TINY)
    student = TETO(TETOConfig(**TINY))
    assert student.init_from_alltracker(tiny.state_dict()) == []
    assert torch.equal(student.tracker.fnet.conv3.weight, tiny.fnet.conv3.weight)
    with pytest.raises(CheckpointError, match="missing keys: cnn"):
        TETO(TETOConfig()).init_from_alltracker(tiny.state_dict())
    # the w/o-ConcentNet variant keeps the B-channel stem zero
    nc = TETO(TETOConfig(variant="no_concentnet", **TINY))
    assert nc.init_from_alltracker(tiny.state_dict()) == ["fnet.conv1.weight"]
    assert float(nc.tracker.fnet.conv1.weight.detach().abs().sum()) == 0.0


def test_narrow_student_forward_and_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    model = TETO(TETOConfig(B=10, **NARROW)).eval()
    x = torch.randn(1, 6, 10, 40, 56)
    with torch.no_grad():
        fl, vc = model(x)
    assert fl.shape == (1, 6, 2, 40, 56) and vc.shape == (1, 6, 2, 40, 56)
    path = save_teto_checkpoint(tmp_path / "narrow.pt", model)
    back = load_teto_checkpoint(path)
    assert back.config.dim == 16 and back.config.encoder == "basic" and back.config.num_blocks == 1
    with torch.no_grad():
        fl2, _ = back.eval()(x)
    assert torch.equal(fl, fl2)
    with pytest.raises(CheckpointError, match="dim=16"):
        load_teto_checkpoint(path, expect={"dim": 32})


def test_backend_loads_a_narrow_checkpoint(tmp_path):
    from teto_ros.motion.base import get_backend

    model = TETO(TETOConfig(B=10, **NARROW))
    path = save_teto_checkpoint(tmp_path / "narrow.pt", model)
    est = get_backend("teto", checkpoint=str(path), device="cpu")
    assert est.model.config.dim == 16 and est.iters == 2 and est.model.seqlen == 4


def test_bad_layout_values_refused():
    with pytest.raises(ModelConfigError, match="encoder"):
        TETOConfig(encoder="resnet")
    with pytest.raises(ModelConfigError, match="multiples of 8"):
        TETOConfig(dim=20)
    with pytest.raises(ModelConfigError, match="num_blocks"):
        TETOConfig(num_blocks=0)


def test_stride4_student_upsamples_by_4_and_round_trips(tmp_path):
    torch.manual_seed(0)
    model = TETO(TETOConfig(B=10, stride=4, **NARROW)).eval()
    assert model.tracker.upsample_weight[2].out_channels == 4 * 4 * 9
    x = torch.randn(1, 6, 10, 40, 56)
    with torch.no_grad():
        fmap = model.embed(x[0], Padder(40, 56))
        fl, _ = model(x)
    assert fmap.shape[-2:] == (64 // 4, 64 // 4)  # padded 64x64 at 1/4
    assert fl.shape == (1, 6, 2, 40, 56)
    # the convex upsampling of a constant 1/4 flow of (1, -2) cells is (4, -8) px everywhere
    data = torch.tensor([1.0, -2.0]).view(1, 2, 1, 1).expand(1, 2, 5, 6)
    up = model.tracker.upsample_data(data, torch.randn(1, 16 * 9, 5, 6), 4)
    assert up.shape == (1, 2, 20, 24)
    assert torch.allclose(up[:, :, 4:-4, 4:-4], torch.tensor([4.0, -8.0]).view(1, 2, 1, 1))
    path = save_teto_checkpoint(tmp_path / "s4.pt", model)
    back = load_teto_checkpoint(path)
    assert back.config.stride == 4
    with torch.no_grad():
        assert torch.equal(back.eval()(x)[0], fl)
    with pytest.raises(ModelConfigError, match="stride"):
        TETOConfig(stride=4)  # the ConvNeXt encoder is 1/8 only
    with pytest.raises(ModelConfigError, match="stride"):
        TETOConfig(stride=2, **TINY)


def test_detach_context_keeps_outputs_and_cuts_only_the_context_gradient():
    torch.manual_seed(0)
    model = AllTracker(**{k: v for k, v in NARROW.items() if k not in ("base_channels", "iters")})
    fm = torch.randn(1, 4, 16, 8, 8)
    grads, outs = [], []
    for detach in (False, True):
        model.detach_context = detach
        f = fm.clone().requires_grad_(True)
        flows, _ = model.track_fmaps(f, Padder(64, 64), iters=2)
        flows.square().mean().backward()
        grads.append(f.grad)
        outs.append(flows.detach())
    assert torch.equal(outs[0], outs[1])  # a training switch: the forward pass is unchanged
    # target frames enter through the correlation only: the same gradient either way
    assert torch.allclose(grads[0][:, 1:], grads[1][:, 1:], atol=1e-7)
    # the anchor loses its flow / context-feature path (and keeps its correlation path)
    assert not torch.allclose(grads[0][:, 0], grads[1][:, 0])
    assert grads[1][:, 0].abs().sum() > 0
