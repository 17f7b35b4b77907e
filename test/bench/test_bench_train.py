"""``teto bench train`` measures the real trainer step of a config and prints JSON."""

import json

import yaml

from support.train import TINY_MODEL
from teto_ros.cli import main as cli_main


def test_bench_train_json(tmp_path, capsys):
    cfg = {
        "model": dict(TINY_MODEL),
        "data": {"kind": "corpus", "root": "nowhere", "T": 4, "crop_hw": [64, 64]},
        "init": {"alltracker": "weights/not_needed.pth"},
        "train": {"out_dir": str(tmp_path / "unused")},
    }
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert (
        cli_main(
            ["bench", "train", "--json", "--configs", str(path), "--steps", "1", "--threads", "1"]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["target"] == "train" and "cpu_model" in out["host"]
    (entry,) = out["configs"]
    assert entry["frames"] == 4 and entry["crop"] == "64x64" and entry["model"]["dim"] == 16
    assert entry["sec_per_step"] > 0 and entry["steps_per_s"] > 0 and entry["peak_mem_mib"] > 0
    assert not (tmp_path / "unused").exists()  # nothing written outside a temporary folder
