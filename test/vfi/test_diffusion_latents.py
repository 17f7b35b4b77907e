"""TETO-VFI latent space and model bundle on a tiny random model folder built here."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("diffusers", reason="diffusers is not installed (requirements-vfi.txt)")
pytest.importorskip("transformers", reason="transformers is not installed (requirements-vfi.txt)")

from diffusion_support import one_torch_thread  # noqa: E402, F401

from teto_ros.vfi.diffusion import latents as L  # noqa: E402
from teto_ros.vfi.diffusion import pipeline as P  # noqa: E402
from teto_ros.vfi.diffusion.tiny import build_tiny_model_dir, tiny_config  # noqa: E402


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return build_tiny_model_dir(tmp_path_factory.mktemp("tiny_vfi"))


@pytest.fixture(scope="module")
def vm(tiny_dir):
    return P.load_vfi_model(tiny_dir, prompt="a video", transformer_config=tiny_config())


def test_forward_splat_integer_shift_and_coverage():
    z = torch.arange(2 * 3 * 4, dtype=torch.float32).view(1, 2, 3, 4)
    flow = torch.zeros(1, 2, 3, 4)
    flow[:, 0] = 1.0  # one latent pixel to the right
    warped, cov = L.forward_splat(z, flow)
    assert torch.equal(warped[..., 1:], z[..., :-1])
    assert torch.equal(warped[..., 0], torch.zeros(1, 2, 3))  # hole: nothing landed
    assert torch.equal(cov[0, 0], torch.tensor([[0.0, 1, 1, 1]] * 3))
    flow[:, 0] = 0.5  # half-way: each destination averages its two sources
    warped, cov = L.forward_splat(z, flow)
    torch.testing.assert_close(warped[0, 0, 0, 1:], torch.tensor([0.5, 1.5, 2.5]))


def test_warped_prior_blends_by_time_and_falls_back_to_the_cross_fade():
    z0, z1 = torch.zeros(2, 3, 4), torch.ones(2, 3, 4)
    zero = torch.zeros(3, 2, 3, 4)
    tau = torch.tensor([0.25, 0.5, 0.75])
    prior = L.warped_prior(z0, z1, zero, zero, tau)
    torch.testing.assert_close(prior, tau.view(3, 1, 1, 1).expand(3, 2, 3, 4))
    f = torch.zeros(3, 2, 3, 4)
    f[:, 0] = 10.0  # both sources leave the grid: plain cross-fade everywhere
    torch.testing.assert_close(L.warped_prior(z0, z1, f, f, tau), prior)
    f1 = torch.zeros(3, 2, 3, 4)  # only z1 covers: z1 wins wherever z0 left
    out = L.warped_prior(z0, z1, f, f1, tau)
    torch.testing.assert_close(out, torch.ones_like(out))


def test_flow_to_latent_scales_vectors():
    flow = torch.zeros(1, 16, 32, 2)
    flow[..., 0], flow[..., 1] = 8.0, -4.0
    lat = L.flow_to_latent(flow, (2, 4))
    assert lat.shape == (1, 2, 2, 4)
    assert torch.all(lat[:, 0] == 1.0) and torch.all(lat[:, 1] == -0.5)


def test_inp_condition_layout():
    z0, z1 = torch.full((16, 2, 3), 3.0), torch.full((16, 2, 3), 5.0)
    zm = torch.full((2, 16, 2, 3), 7.0)
    y = L.inp_condition(z0, z1, zm)
    assert y.shape == (20, 4, 2, 3)
    assert y[:4, 0].eq(1).all() and y[:4, -1].eq(1).all() and y[:4, 1:3].eq(0).all()
    assert y[4:, 0].eq(3).all() and y[4:, 1:3].eq(7).all() and y[4:, 3].eq(5).all()


def test_codec_encodes_each_frame_alone_and_normalises_in_one_place(vm):
    g = torch.Generator().manual_seed(0)
    frames = torch.rand(1, 3, 3, 32, 48, generator=g) * 2 - 1
    z = vm.codec.encode(frames)
    assert z.shape == (1, 16, 3, 4, 6)
    alone = vm.codec.encode(frames[:, 1:2])
    torch.testing.assert_close(z[:, :, 1:2], alone, atol=1e-5, rtol=1e-5)
    raw = vm.codec.vae.encode(frames[:, 1].unsqueeze(2)).latent_dist.mode()
    torch.testing.assert_close(vm.codec.denormalize(alone), raw, atol=1e-5, rtol=1e-5)
    assert vm.codec.decode(z).shape == (1, 3, 3, 32, 48)


def test_model_bundle_prompt_and_clip_shapes(vm):
    assert vm.text_embeds.shape == (1, 512, 16)
    n = 3  # "a video" + </s>
    assert vm.text_embeds[0, :n].abs().sum() > 0 and vm.text_embeds[0, n:].abs().sum() == 0
    assert vm.stride == 16
    assert P.clip_features(vm.image_encoder, torch.zeros(3, 32, 48)).shape == (1, 5, 8)


def test_refusal_names_missing_components(tmp_path, tiny_dir):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        P.check_model_dir(tmp_path / "none")
    with pytest.raises(FileNotFoundError, match=r"lacks: transformer weights .*, vae/, "
                                                r"text_encoder/, tokenizer/, image_encoder/"):
        P.check_model_dir(tmp_path)


def test_components_are_frozen(vm):
    """The VAE, the image encoder and the base transformer train nothing (the LoRA adapters
    are the only trainable parameters, test_diffusion_core); the text embedding is a
    constant."""
    for name, mod in (("transformer", vm.transformer), ("vae", vm.codec.vae),
                      ("image_encoder", vm.image_encoder)):
        assert not any(p.requires_grad for p in mod.parameters()), name
    assert not vm.codec.vae.training and not vm.image_encoder.training
    assert not vm.text_embeds.requires_grad


def test_motion_masks_are_vae_encoded_into_the_condition(vm):
    """The InP condition's 16 masked-video channels at the targets are the VAE latents of
    the event motion masks (+1 moving, -1 elsewhere), at the boundaries those of the
    frames; another mask changes exactly those target channels."""
    g = torch.Generator().manual_seed(3)
    x0, x1 = torch.rand(3, 32, 48, generator=g) * 2 - 1, torch.rand(3, 32, 48, generator=g) * 2 - 1
    flows = torch.zeros(2, 32, 48, 2)
    masks = torch.zeros(2, 32, 48, dtype=torch.bool)
    masks[0, 8:20, 10:30] = True
    masks[1, 12:28, 20:40] = True
    tau = torch.tensor([1 / 3, 2 / 3])
    clip = P.prepare_clip(vm, x0, x1, tau, flows, flows, masks)
    want = vm.codec.encode(L.mask_images(masks)[None])[0]  # C, K, h, w
    torch.testing.assert_close(clip.cond[0, 4:, 1:-1], want)
    torch.testing.assert_close(clip.cond[0, 4:, [0, -1]], clip.known[0])
    other = P.prepare_clip(vm, x0, x1, tau, flows, flows, torch.zeros_like(masks))
    assert not torch.allclose(other.cond[0, 4:, 1:-1], clip.cond[0, 4:, 1:-1])
    torch.testing.assert_close(other.cond[0, :4], clip.cond[0, :4])
    torch.testing.assert_close(other.cond[0, 4:, [0, -1]], clip.cond[0, 4:, [0, -1]])


def test_prepare_and_sample_shapes_and_pinned_boundaries(vm):
    g = torch.Generator().manual_seed(1)
    x0, x1 = torch.rand(3, 32, 48, generator=g) * 2 - 1, torch.rand(3, 32, 48, generator=g) * 2 - 1
    k = 2
    flows = torch.zeros(k, 32, 48, 2)
    masks = torch.zeros(k, 32, 48, dtype=torch.bool)
    masks[:, 8:20, 10:30] = True
    clip = P.prepare_clip(vm, x0, x1, torch.tensor([1 / 3, 2 / 3]), flows, flows, masks)
    assert clip.prior.shape == (1, 16, 4, 4, 6) and clip.cond.shape == (1, 20, 4, 4, 6)
    torch.testing.assert_close(clip.prior[:, :, [0, -1]], clip.known)
    out = P.sample(vm, clip, steps=2, strength=1.0, generator=torch.Generator().manual_seed(0))
    assert out.shape == clip.prior.shape
    torch.testing.assert_close(out[:, :, [0, -1]], clip.known)  # sigma 0 at the end
    sig = P.sigma_schedule(4, 1.0)
    assert sig[0] == 1.0 and sig[-1] == 0.0 and torch.all(sig[1:] < sig[:-1])
