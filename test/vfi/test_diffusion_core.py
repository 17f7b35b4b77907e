"""TETO-VFI diffusion backbone: key conversion, strict loading, attention supervision, LoRA.

All on tiny random configurations (19 layers, 12 heads) built here.
"""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("diffusers", reason="diffusers is not installed (requirements-vfi.txt)")
pytest.importorskip("peft", reason="peft is not installed (requirements-vfi.txt)")
from diffusers import WanTransformer3DModel  # noqa: E402
from diffusion_support import one_torch_thread  # noqa: E402, F401
from safetensors.torch import save_file  # noqa: E402

from teto_ros.vfi.diffusion import attention as A  # noqa: E402
from teto_ros.vfi.diffusion.config import IN_CHANNELS, TEXT_LEN, tiny_transformer_config  # noqa: E402
from teto_ros.vfi.diffusion.convert import (  # noqa: E402
    diffusers_to_original,
    load_transformer,
    original_to_diffusers,
)
from teto_ros.vfi.diffusion.lora import attach_lora, lora_modules  # noqa: E402

CFG = tiny_transformer_config()


def _model(seed=0):
    torch.manual_seed(seed)
    m = WanTransformer3DModel(**CFG).eval()
    with torch.no_grad():  # diffusers zero-inits nothing here, but make every tensor distinct
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return m


def _inputs(frames=3, h=8, w=12, seed=1):
    g = torch.Generator().manual_seed(seed)
    return dict(
        hidden_states=torch.randn(1, IN_CHANNELS, frames, h, w, generator=g),
        timestep=torch.tensor([500.0]),
        encoder_hidden_states=torch.randn(1, TEXT_LEN, CFG["text_dim"], generator=g),
        encoder_hidden_states_image=torch.randn(1, 5, CFG["image_dim"], generator=g),
        return_dict=False,
    )


def _save_original(model, folder):
    folder.mkdir(parents=True, exist_ok=True)
    orig = diffusers_to_original(model.state_dict())
    save_file({k: v.contiguous() for k, v in orig.items()},
              str(folder / "diffusion_pytorch_model.safetensors"))
    return orig


def test_converter_names_are_the_original_wan_ones():
    orig = diffusers_to_original(_model().state_dict())
    for key in ("blocks.18.self_attn.q.weight", "blocks.0.cross_attn.k_img.bias",
                "blocks.3.cross_attn.norm_k_img.weight", "blocks.0.norm3.weight",
                "blocks.0.ffn.0.weight", "blocks.0.ffn.2.bias", "blocks.7.modulation",
                "head.head.weight", "head.modulation", "img_emb.proj.0.weight",
                "img_emb.proj.1.weight", "img_emb.proj.3.bias", "img_emb.proj.4.bias",
                "text_embedding.2.weight", "time_embedding.0.bias",
                "time_projection.1.weight", "patch_embedding.weight"):
        assert key in orig, key
    assert not [k for k in orig if "attn1" in k or "to_q" in k or "condition_embedder" in k]
    # 19 blocks x (self 10 + cross 15 + norm3 2 + ffn 4 + modulation 1) + 23 outside the blocks
    assert len(orig) == 19 * 32 + 23


def test_converter_round_trip_keys_and_outputs(tmp_path):
    model = _model()
    orig = _save_original(model, tmp_path / "transformer")
    assert original_to_diffusers(orig).keys() == model.state_dict().keys()
    loaded = load_transformer(tmp_path, CFG)
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with torch.no_grad():
        assert torch.equal(model(**_inputs())[0], loaded(**_inputs())[0])


def test_converter_accepts_a_wrapper_prefix_and_refuses_unknown_missing_and_shape(tmp_path):
    orig = diffusers_to_original(_model().state_dict())
    pref = {f"model.diffusion_model.{k}": v for k, v in orig.items()}
    assert original_to_diffusers(pref).keys() == original_to_diffusers(orig).keys()
    with pytest.raises(ValueError, match="ref_conv.weight"):
        original_to_diffusers({**orig, "ref_conv.weight": torch.zeros(1)})
    d = tmp_path / "missing"
    d.mkdir()
    save_file({k: v.contiguous() for k, v in orig.items() if k != "head.head.bias"},
              str(d / "x.safetensors"))
    with pytest.raises(ValueError, match=r"1 missing \(e.g. \['proj_out.bias'\]"):
        load_transformer(d, CFG)
    with pytest.raises(ValueError, match="in_channels must be 36"):
        load_transformer(d, {**CFG, "in_channels": 16})
    cfg = {**CFG, "ffn_dim": 64}
    save_file({k: v.contiguous() for k, v in orig.items()}, str(d / "x.safetensors"))
    with pytest.raises(ValueError, match=r"ffn.net.0.proj.bias has shape \(32,\), the conf"):
        load_transformer(d, cfg)


def test_refusal_without_weights(tmp_path):
    with pytest.raises(FileNotFoundError, match="no \\*.safetensors"):
        load_transformer(tmp_path, CFG)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_transformer(tmp_path / "nope", CFG)
    (tmp_path / "bad.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="bad.safetensors: not a readable weight file"):
        load_transformer(tmp_path, CFG)


def test_diffusers_pin_is_checked_against_the_installed_release(monkeypatch):
    """requirements-vfi.txt pins the release the tests run against (>= 0.35); require()
    refuses an older one with a clear error."""
    import importlib.metadata
    from pathlib import Path

    import teto_ros.vfi.diffusion as D

    have = importlib.metadata.version("diffusers")
    assert D._release(have) >= D.MIN_DIFFUSERS == (0, 35)
    pins = (Path(__file__).parents[2] / "requirements-vfi.txt").read_text().splitlines()
    assert f"diffusers=={have}" in pins  # the installed release is the pinned one
    assert D._release("0.42.1") == (0, 42, 1) and D._release("0.35.0.dev0") == (0, 35, 0)
    assert D._release("1.0.0rc1") == (1, 0, 0)
    D.require()
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.34.2")
    with pytest.raises(ImportError, match=r"needs diffusers >= 0\.35, found 0\.34\.2"):
        D.require()


def test_trajectory_queries_start_in_the_boundary_frames_and_follow_the_flows():
    """clip_queries: forward queries in frame 0 and backward ones in the last frame, their
    targets the query pixel moved by the event flow to every frame, in token units
    ((px + 0.5) / stride - 0.5); a track that leaves the image is invisible there, a query
    off the grid is dropped."""
    from teto_ros.vfi.diffusion.attention import queries_from_tracks
    from teto_ros.vfi.diffusion.train import clip_queries

    h, w, stride, k = 32, 48, 8, 2
    flows = {"f0t": torch.zeros(k, h, w, 2), "f1t": torch.zeros(k, h, w, 2),
             "f01": torch.zeros(h, w, 2), "f10": torch.zeros(h, w, 2)}
    flows["f0t"][0, ..., 0], flows["f0t"][1, ..., 0], flows["f01"][..., 0] = 4.0, 8.0, 12.0
    flows["f10"][..., 1], flows["f1t"][0, ..., 1], flows["f1t"][1, ..., 1] = -6.0, -4.0, -2.0
    grid = (k + 2, h // stride, w // stride)
    q = clip_queries(flows, 16, grid, stride, torch.Generator().manual_seed(0))
    fwd, bwd = q.direction == 0, q.direction == 1
    assert fwd.any() and bwd.any()
    assert (q.frame[fwd] == 0).all() and (q.frame[bwd] == k + 1).all()
    dx = q.target[fwd, :, 0] - q.target[fwd, :1, 0]  # token units: px / stride
    torch.testing.assert_close(dx, torch.tensor([0.0, 0.5, 1.0, 1.5]).expand_as(dx))
    dy = q.target[bwd, :, 1] - q.target[bwd, -1:, 1]
    torch.testing.assert_close(dy, torch.tensor([-0.75, -0.5, -0.25, 0.0]).expand_as(dy))
    # the query token is the query frame's position rounded to the grid
    gh, gw = grid[1:]
    qpos = q.target[torch.arange(len(q.token)), q.frame].round().long()
    torch.testing.assert_close(q.token, q.frame * gh * gw + qpos[:, 1] * gw + qpos[:, 0])
    # known answer: pixel (12, 5) -> token ((12.5 / 8) - 0.5, (5.5 / 8) - 0.5) = (1.0625,
    # 0.1875), rounded (1, 0): token 1; a track leaving the image and an off-grid query
    tr = torch.tensor([[[12.0, 5.0], [60.0, 5.0]], [[-20.0, 3.0], [1.0, 3.0]]])
    vis = torch.tensor([[True, False], [False, True]])
    qq = queries_from_tracks(tr, vis, torch.tensor([0, 0]), (2, 4, 6), 8, torch.tensor([0, 0]))
    assert qq.token.tolist() == [1]
    torch.testing.assert_close(qq.target[0, 0], torch.tensor([1.0625, 0.1875]))
    assert qq.visible.tolist() == [[True, False]]


def _queries(grid=(3, 4, 6), n=5, seed=2):
    g = torch.Generator().manual_seed(seed)
    n_f, gh, gw = grid
    qf = torch.tensor([0, 0, 0, n_f - 1, n_f - 1])[:n]
    xy = torch.stack([torch.randint(0, gw, (n,), generator=g),
                      torch.randint(0, gh, (n,), generator=g)], -1)
    token = qf * gh * gw + xy[:, 1] * gw + xy[:, 0]
    target = xy[:, None].float() + torch.randn(n, n_f, 2, generator=g)
    visible = torch.ones(n, n_f, dtype=torch.bool)
    visible[0, 1] = False
    return A.TrajectoryQueries(grid, token, target, visible, (qf > 0).long())


def test_attention_processor_output_equals_stock_and_loss_has_grad():
    model = _model()
    with torch.no_grad():
        ref = model(**_inputs())[0]
    proc = A.install_trajectory_processor(model)
    assert model.blocks[18].attn1.processor is proc
    with torch.no_grad():
        assert torch.equal(model(**_inputs())[0], ref)  # no queries: stock path
    proc.set_queries(_queries())
    out = model(**_inputs())[0]
    assert torch.equal(out.detach(), ref)
    assert proc.loss is not None and proc.loss.requires_grad and torch.isfinite(proc.loss)
    proc.loss.backward()
    assert model.blocks[18].attn1.to_q.weight.grad.abs().sum() > 0
    assert model.blocks[18].attn1.to_v.weight.grad is None  # values never enter the loss


def test_attention_processor_rows_equal_the_full_attention_map():
    """The recomputed rows (RoPE, head split) equal the stock attention of those heads."""
    model = _model()
    attn = model.blocks[18].attn1
    proc = A.install_trajectory_processor(model)
    qs = _queries()
    proc.set_queries(qs)
    cap = {}
    hooks = [attn.norm_q.register_forward_hook(lambda m, i, o: cap.__setitem__("q", o)),
             attn.norm_k.register_forward_hook(lambda m, i, o: cap.__setitem__("k", o)),
             attn.to_v.register_forward_hook(lambda m, i, o: cap.__setitem__("v", o)),
             attn.to_out[0].register_forward_pre_hook(lambda m, i: cap.__setitem__("o", i[0])),
             model.rope.register_forward_hook(lambda m, i, o: cap.__setitem__("rope", o))]
    with torch.no_grad():
        model(**_inputs())
    for h in hooks:
        h.remove()
    heads = list(A.ATTN_HEADS)
    cos, sin = cap["rope"]
    q = A._rope(cap["q"][0].unflatten(-1, (12, -1)), cos[0], sin[0])[:, heads]  # L,3,d
    k = A._rope(cap["k"][0].unflatten(-1, (12, -1)), cos[0], sin[0])[:, heads]
    v = cap["v"][0].unflatten(-1, (12, -1))[:, heads]
    full = torch.einsum("lhd,mhd->hlm", q, k) / q.shape[-1] ** 0.5  # the full map, test only
    stock = cap["o"][0].unflatten(-1, (12, -1))[:, heads]
    mine = torch.einsum("hlm,mhd->lhd", full.softmax(-1), v)
    torch.testing.assert_close(mine, stock, atol=1e-5, rtol=1e-4)
    # per-frame soft-argmax of the full map's rows at the query tokens
    rows = full[:, qs.token].unflatten(-1, (3, 24)).softmax(-1)  # 3,N,F,24
    ys, xs = torch.meshgrid(torch.arange(4.0), torch.arange(6.0), indexing="ij")
    expect = torch.stack([(rows * xs.reshape(-1)).sum(-1), (rows * ys.reshape(-1)).sum(-1)], -1)
    got = A.soft_argmax_correspondence(q[qs.token], k, qs.grid)  # N,3,F,2
    torch.testing.assert_close(got, expect.permute(1, 0, 2, 3), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(proc.loss, A.trajectory_loss(got, qs))


def test_trajectory_loss_hand_computed():
    grid = (3, 1, 4)
    target = torch.zeros(2, 3, 2)
    qs = A.TrajectoryQueries(grid, token=torch.tensor([0, 8]), target=target,
                             visible=torch.tensor([[1, 1, 0], [1, 1, 1]], dtype=torch.bool),
                             direction=torch.tensor([0, 1]))
    pred = torch.zeros(2, 1, 3, 2)
    pred[0, 0, 0] = 9.0   # the query frame of query 0: ignored
    pred[0, 0, 1, 0] = 0.5  # Huber 0.125
    pred[0, 0, 2] = 7.0   # invisible: ignored
    pred[1, 0, 0, 1] = 3.0  # Huber 3 - 0.5 = 2.5; frame 1 exact; frame 2 is its query frame
    # forward: mean over 1 pair = 0.125; backward: mean over 2 pairs = 1.25
    assert A.trajectory_loss(pred, qs).item() == pytest.approx((0.125 + 1.25) / 2)


def test_lora_attaches_to_the_named_modules_only():
    model = _model()
    with torch.no_grad():
        ref = model(**_inputs())[0]
    names = attach_lora(model)
    expect = sorted(f"blocks.{i}.{a}.{p}" for i in range(19) for a in ("attn1", "attn2")
                    for p in ("to_q", "to_k", "to_v", "to_out.0"))
    assert names == expect == lora_modules(model)
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert trainable and all(".lora_A." in n or ".lora_B." in n for n in trainable)
    assert len(trainable) == 2 * len(expect)
    assert model.blocks[0].attn1.to_q.lora_A["teto_vfi"].weight.shape == (32, 144)
    with torch.no_grad():  # B starts at zero: the adapted model is the base model
        assert torch.equal(model(**_inputs())[0], ref)


def test_attention_loss_trains_the_lora_adapters():
    """A few AdamW steps on the attention loss alone lower it: the gradient reaches LoRA."""
    model = _model()
    attach_lora(model)
    proc = A.install_trajectory_processor(model)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=3e-3)
    qs = _queries()
    losses = []
    for _ in range(6):
        proc.set_queries(qs)
        model(**_inputs())
        opt.zero_grad()
        proc.loss.backward()
        opt.step()
        losses.append(proc.loss.item())
    assert losses[-1] < 0.5 * losses[0], losses
