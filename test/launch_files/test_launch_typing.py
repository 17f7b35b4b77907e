"""The launch files, run with stand-ins for launch / launch_ros: every argument has a
description, and every non-string parameter they set is typed (``rate:=2`` must reach a
double parameter as 2.0; issue 10, item 11)."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]


class _Rec:
    """Records its constructor's arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration(_Rec):
    pass


class ParameterValue(_Rec):
    pass


class DeclareLaunchArgument(_Rec):
    pass


class Node(_Rec):
    pass


def _run_launch_file(name, monkeypatch, share):
    mods = {
        "launch": types.SimpleNamespace(LaunchDescription=lambda items: list(items)),
        "launch.actions": types.SimpleNamespace(DeclareLaunchArgument=DeclareLaunchArgument),
        "launch.substitutions": types.SimpleNamespace(LaunchConfiguration=LaunchConfiguration),
        "launch_ros": types.SimpleNamespace(),
        "launch_ros.actions": types.SimpleNamespace(Node=Node),
        "launch_ros.parameter_descriptions": types.SimpleNamespace(ParameterValue=ParameterValue),
        "ament_index_python": types.SimpleNamespace(),
        "ament_index_python.packages": types.SimpleNamespace(
            get_package_share_directory=lambda pkg: str(share)),
    }
    for k, v in mods.items():
        monkeypatch.setitem(sys.modules, k, v)
    spec = importlib.util.spec_from_file_location(f"launch_{name}", ROOT / "launch" / name)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.generate_launch_description()


CONFIG = {"tracker_node": "tracker.yaml", "bag_player": "bag_player.yaml"}


def _declared_types(node: str) -> dict:
    params = yaml.safe_load((ROOT / "config" / CONFIG[node]).read_text())[node]
    types_ = {k: type(v) for k, v in params["ros__parameters"].items()}
    types_["use_sim_time"] = bool  # every rclpy node declares it
    return types_


@pytest.mark.parametrize("name", ["tracker.launch.py", "bag_tracker.launch.py"])
def test_launch_arguments_have_descriptions_and_parameters_are_typed(name, monkeypatch,
                                                                    tmp_path):
    items = _run_launch_file(name, monkeypatch, tmp_path)
    args = [i for i in items if isinstance(i, DeclareLaunchArgument)]
    nodes = [i for i in items if isinstance(i, Node)]
    assert args and nodes
    for a in args:
        assert a.kwargs.get("description"), f"{name}: launch argument {a.args[0]} undocumented"
    for n in nodes:
        declared = _declared_types(n.kwargs["executable"])
        for entry in n.kwargs["parameters"]:
            if not isinstance(entry, dict):
                continue
            for key, value in entry.items():
                want = declared[key]
                if want is str:
                    assert isinstance(value, LaunchConfiguration), (name, key)
                else:
                    assert isinstance(value, ParameterValue), f"{name}: {key} is untyped"
                    assert value.kwargs["value_type"] is want, (name, key)
    if name == "bag_tracker.launch.py":
        assert sorted(n.kwargs["executable"] for n in nodes) == ["bag_player", "tracker_node"]
        for n in nodes:  # both on the DDS profile argument, named as their executables
            assert n.kwargs["name"] == n.kwargs["executable"] and n.kwargs["package"] == "teto_ros"
            env = n.kwargs["additional_env"]["FASTDDS_DEFAULT_PROFILES_FILE"]
            assert isinstance(env, LaunchConfiguration) and env.args[0] == "dds_profile"
        player = next(n for n in nodes if n.kwargs["executable"] == "bag_player")
        p = player.kwargs["parameters"][1]
        assert p["rate"].kwargs["value_type"] is float
        assert p["publish_clock"].args[0].args[0] == "use_sim_time"
