"""The matching probe (teto_ros.train.match_probe): targets, loss and readout on hand cases."""

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import yaml
from support.train import TINY_MODEL

from teto_ros.models.alltracker import AllTracker
from teto_ros.models.alltracker_blocks import CorrPyramid
from teto_ros.models.checkpoint import load_teto_checkpoint, save_teto_checkpoint
from teto_ros.models.teto import TETO, TETOConfig
from teto_ros.train.match_probe import (
    MatchProbe,
    block_displacement,
    main,
    match_cross_entropy,
    match_targets,
)


def _offsets(r: int):
    d = torch.arange(-r, r + 1)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    return dx.reshape(-1), dy.reshape(-1)


def test_block_displacement_is_the_visible_mean_in_cells():
    flow = torch.zeros(1, 2, 16, 16)
    flow[:, 0], flow[:, 1] = 3.0, 1.0
    flow[0, 0, :8, :4] = 50.0  # hidden pixels of block (0, 0) do not count
    vis = torch.ones(1, 16, 16)
    vis[0, :8, :4] = 0.0
    disp, share = block_displacement(flow, vis, 8)
    assert disp.shape == (1, 2, 2, 2)
    assert torch.allclose(disp[0, 0], torch.full((2, 2), 3 / 8))
    assert torch.allclose(disp[0, 1], torch.full((2, 2), 1 / 8))
    assert torch.allclose(share[0], torch.tensor([[0.5, 1.0], [1.0, 1.0]]))


def test_targets_are_the_bilinear_split_over_the_window():
    dx, dy = _offsets(1)
    disp = torch.tensor([0.25, -0.5]).view(1, 2, 1, 1)
    t = match_targets(disp, dx, dy)[0, 0]
    want = {(0, 0): 0.375, (1, 0): 0.125, (0, -1): 0.375, (1, -1): 0.125}
    for k in range(9):
        assert abs(float(t[k]) - want.get((int(dx[k]), int(dy[k])), 0.0)) < 1e-6
    assert abs(float(t.sum()) - 1.0) < 1e-6
    outside = match_targets(torch.tensor([1.5, 0.0]).view(1, 2, 1, 1), dx, dy)[0, 0]
    assert abs(float(outside.sum()) - 0.5) < 1e-6  # half of it falls beyond offset +1


def test_cross_entropy_is_least_at_the_target_and_skips_cells_it_cannot_supervise():
    dx, dy = _offsets(1)
    disp = torch.tensor([[0.25, 0.0], [-0.5, 2.0]]).T.reshape(1, 2, 2, 1)  # cell 1: outside
    t = match_targets(disp, dx, dy)  # (1, 2, 9)
    ok = torch.tensor([[True, True]])
    exact = torch.log(t.clamp_min(1e-12))
    ce = match_cross_entropy(exact, t, ok)
    ent = -(t[0, 0] * torch.log(t[0, 0].clamp_min(1e-12))).sum()
    assert abs(float(ce) - float(ent)) < 1e-5  # only cell 0 counts; CE = its entropy
    flat = torch.zeros(1, 2, 9)
    assert float(match_cross_entropy(flat, t, ok)) > float(ce)
    assert abs(float(match_cross_entropy(flat, t, ok)) - torch.log(torch.tensor(9.0))) < 1e-5
    assert match_cross_entropy(flat, t, torch.tensor([[False, True]])) is None


def test_match_logits_peak_at_an_integer_shift_and_mask_offsets_off_the_map():
    torch.manual_seed(0)
    net = AllTracker(seqlen=4, encoder="basic", no_split=True, dim=16, hdim=16, num_blocks=1,
                     corr_levels=1, corr_radius=1, match_radius=2)
    g = torch.Generator().manual_seed(1)
    f1 = torch.nn.functional.normalize(torch.randn(1, 32, 8, 10, generator=g), dim=1) * 40
    f2 = torch.roll(f1, shifts=(1, -2), dims=(2, 3))  # content moves by dx -2, dy +1
    c, dx, dy = net.match_logits(CorrPyramid(f1, f2, 1, 1))
    assert c.shape == (1, 80, 25)
    k = c[0, 4 * 10 + 5].argmax()
    assert (int(dx[k]), int(dy[k])) == (-2, 1)
    corner = c[0, 0]  # cell (0, 0): negative offsets leave the map
    assert torch.isinf(corner[(dx < 0) | (dy < 0)]).all()
    assert torch.isfinite(corner[(dx >= 0) & (dy >= 0)]).all()


def _clip(T: int = 3, H: int = 64, W: int = 64, shift: int = 8):
    """A sample whose frame t is frame 0 moved by t * shift px along x (exact tracks)."""
    g = torch.Generator().manual_seed(2)
    base = torch.rand(1, 3, H, W + shift * T, generator=g) * 255
    rgb = torch.cat([base[..., shift * (T - t):shift * (T - t) + W] for t in range(T)])
    flow = torch.zeros(T, 2, H, W)
    flow[:, 0] = torch.arange(T).view(T, 1, 1).float() * shift
    return SimpleNamespace(rgb=rgb, stacks=torch.zeros(T, TINY_MODEL["B"], H, W),
                           gt={"flow": flow, "vis": torch.ones(T, H, W)})


def test_probe_steps_lower_the_loss_and_the_readout_scores_zero_motion_by_hand():
    torch.manual_seed(0)
    model = TETO(TETOConfig(**{**TINY_MODEL, "input_size": (64, 64)})).train()
    probe = MatchProbe(model, input="rgb", radius=2, lr=1e-3)
    s = _clip()
    before = float(probe.loss(s).detach())
    for _ in range(5):
        probe.step([s])
    assert float(probe.loss(s).detach()) < before
    ev = probe.evaluate([s])
    assert abs(ev["zero"] - (8 + 16) / 2) < 1e-5  # frames 1, 2 move 8 and 16 px everywhere
    assert ev["match_epe"] >= 0


def test_probe_refuses_inputs_it_cannot_run():
    model = TETO(TETOConfig(**{**TINY_MODEL, "input_size": (64, 64)}))
    with pytest.raises(ValueError, match="input must be one of"):
        MatchProbe(model, input="frames")
    with pytest.raises(ValueError, match="radius"):
        MatchProbe(model, radius=0)
    nc = TETO(TETOConfig(**{**TINY_MODEL, "input_size": (64, 64), "variant": "no_concentnet"}))
    with pytest.raises(ValueError, match="concentnet"):
        MatchProbe(nc, input="stacks")


def test_command_line_runs_on_simulated_clips_and_logs_json(tmp_path, capsys):
    root = Path(__file__).resolve().parents[2]
    cfg = yaml.safe_load((root / "config/train/scenes_cpu.yaml").read_text())
    clips = {"kind": "scenes", "length": 4, "T": 3, "crop_hw": [48, 64], "bins": 4,
             "n_events": 512, "rate_hz": 30.0, "cache_dir": str(tmp_path / "cache")}
    cfg["model"] = {**TINY_MODEL, "input_size": [48, 64]}
    cfg["init"] = {"alltracker": None, "checkpoint": None}
    cfg["data"] = {**clips, "seed": 0}
    cfg["val"] = {**clips, "seed": 99, "every": 100, "samples": 1, "grid_step": 8}
    cfg["train"]["out_dir"] = str(tmp_path / "run")
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    ck = save_teto_checkpoint(tmp_path / "s.pt", TETO(TETOConfig(**cfg["model"])))
    out = tmp_path / "probe.jsonl"
    assert main([str(tmp_path / "c.yaml"), str(ck), "--steps", "2", "--batch", "1",
                 "--train-clips", "2", "--eval-ids", "0", "--eval-every", "1",
                 "--out", str(out)]) == 0
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["step"] for r in recs] == [0, 1, 2]
    assert recs[0]["input"] == "stacks" and recs[0]["n_events"] == 512
    assert all(r["zero"] == recs[0]["zero"] > 0 for r in recs)  # the same clip each time
    assert capsys.readouterr().out.count("match_epe") == 3
    cached = sorted(str(p) for p in (tmp_path / "cache").rglob("*.npz"))
    assert len(cached) >= 2  # the training clips drawn (of 0, 1) and val clip 0
    (Path(cached[0]).parent / ".0000007.123.tmp.npz").write_bytes(b"")  # an interrupted write
    assert main([str(tmp_path / "c.yaml"), str(ck), "--steps", "1", "--batch", "1",
                 "--cached-only", "--eval-ids", "0", "--save", str(tmp_path / "m.pt")]) == 0
    saved = load_teto_checkpoint(tmp_path / "m.pt")
    assert saved.config.match_radius == 3 and saved.config.extra["match_probe"]["steps"] == 1
    start = TETO(TETOConfig(**cfg["model"]))
    start.load_state_dict(torch.load(ck, weights_only=True)["model"])
    moved = {k for k, v in saved.state_dict().items() if not torch.equal(v, start.state_dict()[k])}
    assert moved and all(k.startswith(("concentration.", "tracker.fnet.")) for k in moved)
    now = sorted(str(p) for p in (tmp_path / "cache").rglob("[0-9]*.npz"))
    assert now == cached  # no clip simulated anew, the temporary file not read
