"""Launch files compile; config YAMLs match the parameters the nodes declare (ROS-free)."""

from __future__ import annotations

import ast
import py_compile
from pathlib import Path

import pytest
import yaml

from teto_ros.contract.params import NODE_PARAMS, PARAMS, PipelineConfig, validate_value

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["tracker.launch.py", "bag_tracker.launch.py"])
def test_launch_files_compile_and_use_launch_ros_node(name, tmp_path):
    path = ROOT / "launch" / name
    py_compile.compile(str(path), cfile=str(tmp_path / "x.pyc"), doraise=True)
    tree = ast.parse(path.read_text())
    funcs = [n.name for n in tree.body if isinstance(n, ast.FunctionDef)]
    assert "generate_launch_description" in funcs
    src = path.read_text()
    assert "from launch_ros.actions import Node" in src
    assert '"tracker_node"' in src  # the Node actions themselves: test_launch_typing.py
    assert "get_package_share_directory(\"teto_ros\")" in src


def _node_params(path: Path, node: str) -> dict:
    data = yaml.safe_load(path.read_text())
    assert list(data) == [node]
    return data[node]["ros__parameters"]


def test_tracker_yaml_matches_declared_parameters():
    params = _node_params(ROOT / "config" / "tracker.yaml", "tracker_node")
    # every pipeline parameter is in the file with a valid value of the declared type
    for name, spec in PARAMS.items():
        assert name in params, f"tracker.yaml lacks {name}"
        value = params[name]
        assert type(value) is spec.type, (
            f"{name}: YAML type {type(value).__name__} != {spec.type.__name__}")
        assert validate_value(name, value) == value
    cfg = PipelineConfig.from_mapping({k: v for k, v in params.items() if k in PARAMS})
    assert (cfg.n_events, cfg.bins, cfg.rate_hz, cfg.mask_n_wide,
            cfg.mask_n_narrow) == (300_000, 10, 30.0, 10_000, 1_000)
    # every other key is a node parameter of the table, with its type and default
    assert set(params) == set(PARAMS) | set(NODE_PARAMS)
    for name, spec in NODE_PARAMS.items():
        assert type(params[name]) is spec.type and params[name] == spec.default, name
    for name, spec in PARAMS.items():
        assert params[name] == spec.default, name
    assert params["event_topic"] == "/event_camera/events"


def test_bag_player_yaml():
    params = _node_params(ROOT / "config" / "bag_player.yaml", "bag_player")
    src = (ROOT / "teto_ros" / "nodes" / "bag_player.py").read_text()
    for name in params:
        assert f'declare_parameter("{name}"' in src
    assert params["rate"] == 1.0 and params["loop"] is False
