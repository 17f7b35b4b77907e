"""interpolation_node's YAML and launch file (ROS-free checks)."""

from __future__ import annotations

import ast
import py_compile
from pathlib import Path

import yaml

from teto_ros.vfi.pipeline import NODE_PARAMS

ROOT = Path(__file__).resolve().parents[2]


def test_yaml_holds_every_declared_parameter_with_its_default_type():
    data = yaml.safe_load((ROOT / "config" / "interpolation.yaml").read_text())
    assert list(data) == ["interpolation_node"]
    params = data["interpolation_node"]["ros__parameters"]
    assert set(params) == set(NODE_PARAMS)
    for name, (default, _) in NODE_PARAMS.items():
        assert type(params[name]) is type(default), name
        assert params[name] == default, name  # the file documents the defaults


def test_launch_file_compiles_and_starts_the_node(tmp_path):
    path = ROOT / "launch" / "interpolation.launch.py"
    py_compile.compile(str(path), cfile=str(tmp_path / "x.pyc"), doraise=True)
    src = path.read_text()
    tree = ast.parse(src)
    assert "generate_launch_description" in [
        n.name for n in tree.body if isinstance(n, ast.FunctionDef)
    ]
    assert 'executable="interpolation_node"' in src and "interpolation.yaml" in src
