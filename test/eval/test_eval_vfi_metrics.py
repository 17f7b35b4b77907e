"""VFI metrics: PSNR, SSIM (known answers), averaging modes, LPIPS from local weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from teto_ros.eval.vfi import LPIPS, MetricError, average, psnr, ssim


def test_psnr_known_answers():
    a = np.zeros((8, 8, 3), np.uint8)
    b = np.full((8, 8, 3), 0.1, np.float64)
    assert psnr(b, a.astype(np.float64)) == pytest.approx(20.0)  # MSE 0.01
    c = a.copy()
    c[0, 0] = 255  # one pixel off by 1 on [0, 1]: MSE = 1/64
    assert psnr(c, a) == pytest.approx(10 * np.log10(64))
    m = np.zeros((8, 8), bool)
    m[4:, 4:] = True
    assert psnr(c, a, mask=m) == 100.0  # identical where it counts
    with pytest.raises(MetricError, match="shapes differ"):
        psnr(a, a[:4])


def test_ssim_known_answers():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (32, 40, 3))
    assert ssim(x, x) == pytest.approx(1.0)
    # constant images a, b: variances 0, so SSIM = (2ab + C1) / (a^2 + b^2 + C1)
    a, b = np.full((20, 20), 0.2), np.full((20, 20), 0.6)
    c1 = 0.01**2
    assert ssim(a, b) == pytest.approx((2 * 0.2 * 0.6 + c1) / (0.04 + 0.36 + c1), rel=1e-9)
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    s = ssim(x, y)
    assert 0 < s < 1 and s == pytest.approx(ssim(y, x))
    assert ssim(x, y, channels="y") != s
    with pytest.raises(MetricError, match="smaller than the 11px window"):
        ssim(x[:8], y[:8])


def test_average_modes():
    v = [1.0, 2.0, 3.0, 10.0]
    assert average(v) == 4.0
    assert average(v, sequences=["a", "a", "a", "b"], mode="per_sequence") == 6.0
    with pytest.raises(MetricError, match="one sequence id per value"):
        average(v, mode="per_sequence")


_CONVS = [(0, 3, 64, 11), (3, 64, 192, 5), (6, 192, 384, 3), (8, 384, 256, 3), (10, 256, 256, 3)]


def _weights(tmp_path):
    g = torch.Generator().manual_seed(0)
    bb = {}
    for i, cin, cout, k in _CONVS:
        bb[f"features.{i}.weight"] = (
            torch.randn(cout, cin, k, k, generator=g) * (2 / (cin * k * k)) ** 0.5
        )
        bb[f"features.{i}.bias"] = torch.randn(cout, generator=g) * 0.01
    bb["classifier.1.weight"] = torch.zeros(4, 4)  # ignored, as in torchvision's file
    heads = {
        f"lin{j}.model.1.weight": torch.rand(1, c[2], 1, 1, generator=g)
        for j, c in enumerate(_CONVS)
    }
    torch.save(bb, tmp_path / "alexnet.pth")
    torch.save(heads, tmp_path / "alex.pth")
    return bb, heads


def _reference(bb, heads, x, y):
    """LPIPS with torchvision's AlexNet layer sequence (features[0:12]) as modules."""
    nn = torch.nn
    feats = nn.Sequential(
        nn.Conv2d(3, 64, 11, 4, 2),
        nn.ReLU(),
        nn.MaxPool2d(3, 2),
        nn.Conv2d(64, 192, 5, padding=2),
        nn.ReLU(),
        nn.MaxPool2d(3, 2),
        nn.Conv2d(192, 384, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(384, 256, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(256, 256, 3, padding=1),
        nn.ReLU(),
    )
    feats.load_state_dict(
        {k[len("features.") :]: v for k, v in bb.items() if k.startswith("features.")}
    )
    taps = (1, 4, 7, 9, 11)
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def run(a):
        t = (torch.from_numpy(a.transpose(2, 0, 1))[None].float() / 255 * 2 - 1 - shift) / scale
        out = []
        for i, layer in enumerate(feats):
            t = layer(t)
            if i in taps:
                out.append(t / (t.pow(2).sum(1, keepdim=True).sqrt() + 1e-10))
        return out

    with torch.no_grad():
        return sum(
            float((heads[f"lin{j}.model.1.weight"] * (a - b) ** 2).sum(1).mean())
            for j, (a, b) in enumerate(zip(run(x), run(y)))
        )


def test_lpips_loads_local_weights_and_matches_the_reference(tmp_path):
    bb, heads = _weights(tmp_path)
    m = LPIPS(tmp_path / "alexnet.pth", tmp_path / "alex.pth")
    rng = np.random.default_rng(1)
    x = rng.integers(0, 256, (64, 64, 3)).astype(np.uint8)
    y = np.clip(x.astype(int) + rng.integers(-40, 40, x.shape), 0, 255).astype(np.uint8)
    assert m(x, x) == 0.0
    d = m(x, y)
    assert d > 0 and d == pytest.approx(m(y, x), rel=1e-5)
    assert d == pytest.approx(_reference(bb, heads, x, y), rel=1e-4)


def test_lpips_refuses_without_or_with_wrong_weights(tmp_path):
    bb, heads = _weights(tmp_path)
    with pytest.raises(MetricError, match="weights are needed .* Nothing is downloaded"):
        LPIPS(None, tmp_path / "alex.pth")
    with pytest.raises(MetricError, match="not found"):
        LPIPS(tmp_path / "nope.pth", tmp_path / "alex.pth")
    del heads["lin4.model.1.weight"]
    torch.save(heads, tmp_path / "bad.pth")
    with pytest.raises(MetricError, match="lacks key.*lin4.model.1.weight"):
        LPIPS(tmp_path / "alexnet.pth", tmp_path / "bad.pth")
    bb["features.3.weight"] = bb["features.3.weight"][:10]
    torch.save(bb, tmp_path / "badbb.pth")
    with pytest.raises(MetricError, match=r"features.3.weight has shape \(10, 64, 5, 5\)"):
        LPIPS(tmp_path / "badbb.pth", tmp_path / "alex.pth")


def test_fid_from_stats_known_answer():
    from teto_ros.eval.vfi import fid_from_stats

    assert fid_from_stats([0, 0], np.eye(2), [1, 0], np.eye(2)) == pytest.approx(1.0)
    # S1 = I, S2 = 4 I: Tr(I + 4I - 2 * 2I) = 2 * (1 + 4 - 4) = 2
    assert fid_from_stats([0, 0], np.eye(2), [0, 0], 4 * np.eye(2)) == pytest.approx(2.0)


@pytest.mark.slow
def test_fid_loads_the_inception_layout_and_refuses_without(tmp_path):
    from teto_ros.eval.vfi import FID, _inception_modules

    torch.manual_seed(0)
    net = _inception_modules()()
    for m in net.modules():  # non-trivial BN statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    state = dict(net.state_dict())
    state["fc.weight"], state["fc.bias"] = torch.zeros(1008, 2048), torch.zeros(1008)
    assert (
        "Mixed_7c.branch3x3dbl_3b.conv.weight" in state and "Conv2d_1a_3x3.bn.running_var" in state
    )
    torch.save(state, tmp_path / "inception.pth")
    fid = FID(tmp_path / "inception.pth")
    loaded = fid.model.state_dict()
    for k, v in net.state_dict().items():  # every tensor in place (strict layout)
        assert torch.equal(loaded[k], v), k
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (40, 48, 3)).astype(np.uint8) for _ in range(2)]
    f = fid.features(frames)
    assert f.shape == (2, 2048) and np.isfinite(f).all() and (f >= 0).all()  # after ReLU + pool
    with pytest.raises(MetricError, match="Inception weights are needed"):
        FID(None)
    del state["Mixed_6b.branch1x1.conv.weight"]
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(MetricError, match="missing .*Mixed_6b.branch1x1.conv.weight"):
        FID(tmp_path / "bad.pth")
