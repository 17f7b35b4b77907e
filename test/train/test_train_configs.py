"""Every shipped training config loads, and one whose init checkpoint is in the repository
builds its student from it (the layout fits)."""

from pathlib import Path

import pytest

from teto_ros.train.config import load_train_config
from teto_ros.train.trainer import build_model

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "config/train").glob("*.yaml"))


def test_the_configs_are_found():
    names = {p.name for p in CONFIGS}
    assert {"tiny_cpu.yaml", "teto.yaml", "scenes_cpu.yaml", "matchpre_cpu.yaml"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_loads_and_its_repository_init_fits(path, monkeypatch):
    cfg = load_train_config(path)
    init = cfg["init"].get("checkpoint")
    if not init or not (ROOT / init).is_file():
        return  # scratch, AllTracker weights or a run's local file: nothing in the repo to fit
    monkeypatch.chdir(ROOT)
    model, info = build_model(cfg)
    assert info["init"] == "teto_checkpoint"
    assert model.config.match_radius == cfg["model"].get("match_radius", 0)
