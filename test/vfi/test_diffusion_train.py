"""``teto train-vfi`` and the diffusion interpolator on a tiny random model and a tiny BS-ERGB
sequence written here (random weights: only code paths, shapes and bookkeeping are checked)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import yaml

pytest.importorskip("diffusers", reason="diffusers is not installed (requirements-vfi.txt)")
pytest.importorskip("peft", reason="peft is not installed (requirements-vfi.txt)")

from diffusion_support import one_torch_thread  # noqa: E402, F401

from teto_ros.cli import main  # noqa: E402
from teto_ros.events.types import EVENT_DTYPE  # noqa: E402
from teto_ros.vfi.base import Interval, VfiError, make_interpolator  # noqa: E402
from teto_ros.vfi.diffusion.lora import lora_modules  # noqa: E402
from teto_ros.vfi.diffusion.tiny import build_tiny_model_dir, tiny_config  # noqa: E402
from teto_ros.vfi.diffusion.train import CKPT_FORMAT, load_checkpoint  # noqa: E402

W, H = 96, 64
FRAME_US = 10_000
SPEED = 3  # px per frame


def _frame(t_frames: float) -> np.ndarray:
    rng = np.random.default_rng(0)
    img = (rng.random((H, W)) * 80 + 40).astype(np.uint8)
    x0 = int(round(20 + SPEED * t_frames))
    img[20:40, x0:x0 + 16] = 230
    return np.repeat(img[..., None], 3, 2)


def _events(i: int) -> np.ndarray:
    """Edge events of the moving square between frames i and i + 1 (20 sub-steps)."""
    out = []
    for s in range(20):
        tf = i + s / 20
        x = 20 + SPEED * tf
        for xe, pol in ((x + 16, 1), (x, 0)):
            ys = np.arange(20, 40)
            ev = np.zeros(ys.size, EVENT_DTYPE)
            ev["x"], ev["y"], ev["polarity"] = int(xe), ys, pol
            ev["t"] = int(round(tf * FRAME_US)) * 1000  # ns
            out.append(ev)
    return np.concatenate(out)


def write_bs_ergb(root, n_frames=5):
    """One BS-ERGB-layout sequence: images/%06d.png + timestamp.txt (us), events/%06d.npz."""
    (root / "images").mkdir(parents=True)
    (root / "events").mkdir()
    for i in range(n_frames):
        cv2.imwrite(str(root / "images" / f"{i:06d}.png"), _frame(i)[..., ::-1])
    (root / "images" / "timestamp.txt").write_text(
        "".join(f"{i * FRAME_US}\n" for i in range(n_frames)))
    for i in range(n_frames - 1):
        ev = _events(i)
        np.savez(root / "events" / f"{i:06d}.npz", x=(ev["x"] * 32).astype(np.uint16),
                 y=(ev["y"] * 32).astype(np.uint16), timestamp=ev["t"] // 1000,  # us
                 polarity=ev["polarity"].astype(np.int8))
    return root


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return build_tiny_model_dir(tmp_path_factory.mktemp("tiny_vfi_train"))


def _config(tmp_path, tiny_dir, **kw):
    data = write_bs_ergb(tmp_path / "data" / "seq0")
    cfg = {"model_dir": str(tiny_dir), "data": str(data.parent), "out": "run", "steps": 1,
           "size": [64, 96], "ratios": [2], "n_queries": 8, "device": "cpu",
           "transformer_config": tiny_config(), "gradient_checkpointing": True, **kw}
    path = tmp_path / "train_vfi.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.slow
def test_train_vfi_one_step_checkpoint_log_and_resume(tmp_path, tiny_dir, capsys):
    cfg = _config(tmp_path, tiny_dir)
    assert main(["train-vfi", str(cfg)]) == 0
    run = tmp_path / "run"
    (rec,) = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert rec["step"] == 1 and rec["ratio"] == 2 and rec["sequence"] == "seq0"
    assert np.isfinite(rec["loss_fm"]) and rec["loss_attn"] > 0
    assert rec["loss"] == pytest.approx(rec["loss_fm"] + 0.01 * rec["loss_attn"], rel=1e-6)
    ck = load_checkpoint(run / "last.pt")
    assert ck["format"] == CKPT_FORMAT and ck["step"] == 1
    assert (run / "checkpoints" / "step_000001.pt").is_file() and (run / "config.yaml").is_file()
    names = lora_modules_of_config()
    assert sorted({k.rsplit(".lora_", 1)[0] for k in ck["lora"]}) == names
    # the one AdamW step moved the (zero-initialised) B matrices
    assert any(v.abs().sum() > 0 for k, v in ck["lora"].items() if ".lora_B." in k)
    assert main(["train-vfi", str(cfg), "--steps", "2"]) == 0
    lines = (run / "log.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2]
    assert "resumed from" in capsys.readouterr().out
    # the trained adapters load into the interpolator (strict keys and shapes)
    interp = make_interpolator("diffusion", model_dir=str(tiny_dir), lora=str(run / "last.pt"),
                               steps=1, size=(64, 96), device="cpu",
                               transformer_config=tiny_config())
    ck2 = load_checkpoint(run / "last.pt")
    got = interp.vm.transformer.state_dict()
    assert all(torch.equal(got[k], v) for k, v in ck2["lora"].items())
    iv = Interval(_frame(0), _frame(1), 0, FRAME_US * 1000, _events(0), W, H)
    assert interp.interpolate(iv, [FRAME_US * 500])[0].shape == (H, W, 3)
    with pytest.raises(VfiError, match="not a teto_vfi_lora checkpoint"):
        torch.save({"x": 1}, tmp_path / "bad.pt")
        make_interpolator("diffusion", model_dir=str(tiny_dir), lora=str(tmp_path / "bad.pt"),
                          device="cpu", transformer_config=tiny_config())


def lora_modules_of_config():
    from diffusers import WanTransformer3DModel

    from teto_ros.vfi.diffusion.lora import attach_lora

    m = WanTransformer3DModel(**tiny_config())
    attach_lora(m)
    return lora_modules(m)


def test_train_vfi_refuses_without_weights_and_bad_config(tmp_path, tiny_dir, capsys):
    cfg = _config(tmp_path, tmp_path / "no_model")
    assert main(["train-vfi", str(cfg)]) == 1
    err = capsys.readouterr().err.strip()
    assert "TETO-VFI needs local weights" in err and len(err.splitlines()) == 1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"model_dir": "m", "data": "d", "out": "o", "stepz": 3}))
    assert main(["train-vfi", str(bad)]) == 1
    assert "unknown key(s) stepz" in capsys.readouterr().err


def test_diffusion_interpolator_shapes_boundaries_and_refusal(tiny_dir, tmp_path):
    with pytest.raises(VfiError, match="needs model_dir"):
        make_interpolator("diffusion")
    with pytest.raises(VfiError, match="does not exist"):
        make_interpolator("diffusion", model_dir=str(tmp_path / "none"))
    interp = make_interpolator("diffusion", model_dir=str(tiny_dir), steps=2, size=(64, 96),
                               device="cpu", transformer_config=tiny_config())
    iv = Interval(_frame(0), _frame(1), 0, FRAME_US * 1000, _events(0), W, H)
    targets = [0, FRAME_US * 1000 // 3, 2 * FRAME_US * 1000 // 3]
    out = interp.interpolate(iv, targets)
    assert len(out) == 3 and np.array_equal(out[0], iv.frame0)
    assert all(f.shape == (H, W, 3) and f.dtype == np.uint8 for f in out)
    again = interp.interpolate(iv, targets)  # seeded: the same frames
    assert all(np.array_equal(a, b) for a, b in zip(out, again))
    interp.close()


def test_train_vfi_on_a_bag(tmp_path, tiny_dir):
    from teto_ros.sim import make_scene, simulate
    from teto_ros.sim.record import write_sim_bag
    from teto_ros.vfi.diffusion.train import BagSequence

    res = simulate(make_scene("ego_objects", W, H, 0), 0.05, frame_rate=100.0)
    bag = tmp_path / "bag"
    write_sim_bag(res, bag)
    seq = BagSequence(bag)
    assert len(seq) == len(res.frame_times_ns) and (seq.width, seq.height) == (W, H)
    ev = np.concatenate([seq.events_between(i) for i in range(len(seq) - 1)])
    assert np.all(np.diff(ev["t"]) >= 0) and ev.size > 0  # half-open intervals: no repeats
    assert ev["t"][0] >= seq.image_time_ns(0) and ev["t"][-1] < seq.image_time_ns(len(seq) - 1)
    cfg = _config(tmp_path, tiny_dir, data=str(bag), out="bag_run", ratios=[1])
    assert main(["train-vfi", str(cfg)]) == 0
    (rec,) = [json.loads(x) for x in (tmp_path / "bag_run" / "log.jsonl").read_text().splitlines()]
    assert rec["sequence"] == "bag" and rec["ratio"] == 1 and rec["loss_attn"] > 0
