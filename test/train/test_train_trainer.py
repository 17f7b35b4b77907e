"""The trainer: a step lowers the loss, exact resume, DDP equivalence, CLI smoke run, refusals."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from support.train import TINY_MODEL, simulate_corpus
from teto_ros.cli import main as cli_main
from teto_ros.models.checkpoint import load_teto_checkpoint, save_teto_checkpoint
from teto_ros.models.teto import TETO, TETOConfig
from teto_ros.train.config import ConfigError, load_train_config
from teto_ros.train.trainer import Trainer, TrainStateError, make_lr_lambda

ROOT = Path(__file__).resolve().parents[2]
MODEL = {**TINY_MODEL, "iters": 2, "input_size": [64, 64]}
DATA = {"kind": "synthetic", "length": 8, "T": 4, "crop_hw": [64, 64], "bins": 4}


def _config(tmp_path, name="cfg", **sections):
    cfg = {
        "model": dict(MODEL),
        "data": dict(DATA),
        "teacher": {"name": "synthetic"},
        "loss": {"queries": 64, "object_from_step": 1},
        "optim": {"lr": 1e-3, "warmup_steps": 1, "schedule": "cosine"},
        "train": {
            "steps": 4,
            "batch_size": 1,
            "out_dir": str(tmp_path / f"{name}_out"),
            "checkpoint_every": 2,
            "log_every": 1,
            "threads": 1,
            "progress": False,
            "tensorboard": False,
        },
    }
    for sec, vals in sections.items():
        cfg.setdefault(sec, {}).update(vals)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _params(path):
    return {k: v for k, v in load_teto_checkpoint(path).named_parameters()}


def test_one_step_lowers_the_loss_on_a_fixed_batch(tmp_path):
    tr = Trainer(load_train_config(_config(tmp_path)), device="cpu")
    batch, _ = tr._sample(0, 0)

    def loss_now():
        return tr.sample_loss(batch, torch.Generator().manual_seed(7), 0)

    before, _ = loss_now()
    tr.optimizer.zero_grad()
    before.backward()
    tr.optimizer.step()
    with torch.no_grad():
        after, _ = loss_now()
        before = before.detach()
    assert float(after) < float(before)


def test_exact_resume(tmp_path):
    full = Trainer(load_train_config(_config(tmp_path, "full")), device="cpu")
    full.run()
    part_cfg = load_train_config(_config(tmp_path, "part"))
    Trainer(part_cfg, device="cpu", max_steps=2).run()
    resumed = Trainer(load_train_config(_config(tmp_path, "part")), resume=True, device="cpu")
    assert resumed.step == 2
    resumed.run()
    a = _params(tmp_path / "full_out" / "last.pt")
    b = _params(tmp_path / "part_out" / "last.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k

    # the logged losses of steps 3-4 are identical too
    def losses(p):
        recs = [json.loads(x) for x in (p / "log.jsonl").read_text().splitlines()]
        return {r["step"]: r["loss"] for r in recs if r["kind"] == "train"}

    la, lb = losses(tmp_path / "full_out"), losses(tmp_path / "part_out")
    assert la == lb and sorted(la) == [1, 2, 3, 4]
    state = torch.load(tmp_path / "part_out" / "resume.pt", weights_only=True)
    assert state["step"] == 4 and "optimizer" in state and "rng" in state


def test_resume_of_a_state_saved_before_a_layout_field_existed(tmp_path):
    """A layout field added later (match_radius) reads as its default in an older state;
    a real difference is still refused, naming the key."""
    Trainer(load_train_config(_config(tmp_path, "old")), device="cpu", max_steps=1).run()
    rp = tmp_path / "old_out" / "resume.pt"
    st = torch.load(rp, weights_only=True)
    del st["model_config"]["match_radius"]
    torch.save(st, rp)
    assert Trainer(load_train_config(_config(tmp_path, "old")), resume=True,
                   device="cpu").step == 1
    with pytest.raises(TrainStateError, match="keys: match_radius"):
        Trainer(load_train_config(_config(tmp_path, "old", model={"match_radius": 2})),
                resume=True, device="cpu")


def test_lr_schedule():
    lam = make_lr_lambda({"warmup_steps": 2, "schedule": "cosine", "min_lr_ratio": 0.1}, 12)
    assert [lam(0), lam(1)] == [0.5, 1.0]
    assert lam(2) == pytest.approx(1.0) and lam(12) == pytest.approx(0.1)
    assert lam(7) == pytest.approx(0.55)
    lin = make_lr_lambda({"warmup_steps": 0, "schedule": "linear", "min_lr_ratio": 0.0}, 10)
    assert lin(5) == pytest.approx(0.5)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_two_gloo_processes_equal_one_process(tmp_path):
    """2 CPU ranks x 1 sample == 1 process x 2 samples (same global batch), after 2 steps."""
    common = {"train": {"steps": 2, "batch_size": 2, "checkpoint_every": 2}}
    one = _config(tmp_path, "one", **common)
    two = _config(tmp_path, "two", **common)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes",
        "1",
        "--nproc_per_node",
        "2",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(_free_port()),
        "-m",
        "teto_ros",
        "train",
        str(two),
        "--device",
        "cpu",
    ]
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "terminate called" not in proc.stderr, proc.stderr[-3000:]  # no abort at rank exit
    Trainer(load_train_config(one), device="cpu").run()
    a = _params(tmp_path / "one_out" / "last.pt")
    b = _params(tmp_path / "two_out" / "last.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    start = json.loads((tmp_path / "two_out" / "log.jsonl").read_text().splitlines()[0])
    assert start["world_size"] == 2


def test_cli_two_step_smoke_run_with_validation_and_plot(tmp_path, capsys):
    cfg = _config(
        tmp_path, "smoke", val={**DATA, "kind": "synthetic", "seed": 5, "every": 2, "samples": 1}
    )
    rc = cli_main(["train", str(cfg), "--max-steps", "2", "--plot", "--set", "train.steps=10"])
    assert rc == 0
    out = tmp_path / "smoke_out"
    recs = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    kinds = [r["kind"] for r in recs]
    assert kinds[0] == "start" and kinds.count("train") == 2 and kinds.count("val") == 2
    val = [r for r in recs if r["kind"] == "val"][-1]
    for key in ("flow_epe", "delta_avg", "oa", "aj"):
        assert key in val and key in val["zero"]
    assert (out / "loss_curves.png").read_bytes()[:4] == b"\x89PNG"
    model = load_teto_checkpoint(out / "last.pt")  # weights-only TETO format
    assert model.config.dim == 16 and model.config.extra["train"]["step"] == 2
    assert (out / "best.pt").is_file()
    assert "step 2/10" in capsys.readouterr().err


@pytest.mark.parametrize(
    "sections, match",
    [
        ({"optimizer": {"lr": 1}}, "unknown section 'optimizer'"),
        ({"optim": {"learning_rate": 1}}, "unknown key optim.learning_rate"),
        ({"optim": {"lr": "fast"}}, "optim.lr must be a number"),
        ({"optim": {"schedule": "step"}}, "optim.schedule must be one of"),
        ({"train": {"steps": 0}}, "train.steps must be >= 1"),
        ({"data": {"kind": "bags"}}, "data.kind must be 'corpus', 'synthetic' or 'scenes'"),
        ({"model": {"widht": 3}}, "unknown model key"),
        ({"model": {"encoder": "resnet"}}, "encoder must be one of"),
        ({"train": {"precision": "bf16"}}, "bf16 needs CUDA"),
        ({"train": {"detach_context": "yes"}}, "train.detach_context must be true or false"),
        ({"model": {"stride": 4, "encoder": "convnext"}}, "stride must be 8, or 4"),
    ],
)
def test_bad_configs_are_refused_with_the_key(tmp_path, sections, match):
    with pytest.raises(ConfigError, match=match):
        Trainer(load_train_config(_config(tmp_path, **sections)), device="cpu")


def test_detach_context_reaches_the_model(tmp_path):
    cfg = load_train_config(_config(tmp_path, train={"detach_context": True}))
    tr = Trainer(cfg, device="cpu")
    assert tr.model.tracker.detach_context is True
    assert Trainer(load_train_config(_config(tmp_path, name="b")),
                   device="cpu").model.tracker.detach_context is False


def test_cli_error_is_one_line(tmp_path, capsys):
    rc = cli_main(["train", str(_config(tmp_path, optim={"lr": "fast"}))])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "optim.lr" in err[0] and "Traceback" not in err[0]
    assert cli_main(["train", str(tmp_path / "missing.yaml")]) == 1


def test_mismatched_checkpoints_are_refused(tmp_path):
    other = TETO(TETOConfig(**{**MODEL, "dim": 24, "hdim": 24}))
    ck = save_teto_checkpoint(tmp_path / "other.pt", other)
    with pytest.raises(TrainStateError, match="dim"):
        Trainer(load_train_config(_config(tmp_path, init={"checkpoint": str(ck)})), device="cpu")
    from teto_ros.models.alltracker import AllTracker
    from teto_ros.models.checkpoint import save_alltracker_checkpoint

    at = save_alltracker_checkpoint(tmp_path / "alltracker.pth", AllTracker(seqlen=4))
    with pytest.raises(TrainStateError, match="tracker layout"):
        Trainer(load_train_config(_config(tmp_path, init={"alltracker": str(at)})), device="cpu")
    # resume: no state yet, then a state saved by a different model
    with pytest.raises(FileNotFoundError, match="resume"):
        Trainer(load_train_config(_config(tmp_path, "r")), resume=True, device="cpu")
    Trainer(load_train_config(_config(tmp_path, "r")), device="cpu", max_steps=2).run()
    changed = _config(tmp_path, "r", model={"num_blocks": 2})
    with pytest.raises(TrainStateError, match="num_blocks"):
        Trainer(load_train_config(changed), resume=True, device="cpu")


@pytest.mark.slow
def test_tiny_cpu_config_two_step_smoke_run_on_a_simulated_corpus(tmp_path):
    """`teto train config/train/tiny_cpu.yaml` on a 2-scene corpus: frames teacher, oracle val."""
    corpus = tmp_path / "corpus"
    simulate_corpus(corpus, 2, 128, 64, 14, val=1, fps=(40, 60), seed=3, bag=False)
    out = tmp_path / "run"
    sets = [
        f"data.root={corpus}",
        f"val.root={corpus}",
        f"train.out_dir={out}",
        "data.n_events=1024",
        "val.n_events=1024",
        "val.crop_hw=[64,128]",
        "val.samples=1",
        "train.progress=false",
        "train.tensorboard=false",
        "loss.queries=64",
    ]
    args = ["train", str(ROOT / "config/train/tiny_cpu.yaml"), "--max-steps", "2"]
    assert cli_main(args + [x for s in sets for x in ("--set", s)]) == 0
    recs = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    start = recs[0]
    assert start["config"]["teacher"]["name"] == "frames" and start["params"] == 600_005
    train = [r for r in recs if r["kind"] == "train"]
    assert [r["step"] for r in train] == [2] and all(r["loss"] > 0 for r in train)
    vals = [r for r in recs if r["kind"] == "val"]
    assert [v["step"] for v in vals] == [0, 2] and vals[0]["zero"]["flow_epe"] >= 0
    model = load_teto_checkpoint(out / "last.pt")
    assert model.config.encoder == "basic" and model.config.dim == 32
