"""``io.yamlfile.read_yaml``: the one reader of the project's YAML files and its errors."""

from __future__ import annotations

import pytest

from teto_ros.io.yamlfile import read_yaml
from teto_ros.train.config import ConfigError, load_train_config


def test_read_yaml_document_empty_missing_invalid(tmp_path):
    good, empty, bad = tmp_path / "a.yaml", tmp_path / "e.yaml", tmp_path / "b.yaml"
    good.write_text("a: 1\nb: [2, 3]\n")
    empty.write_text("")
    bad.write_text("a: [1, 2\n")
    assert read_yaml(good, "x") == {"a": 1, "b": [2, 3]}
    assert read_yaml(empty, "x") == {}
    with pytest.raises(FileNotFoundError, match=r"training config not found: .*nope\.yaml"):
        read_yaml(tmp_path / "nope.yaml", "training config")
    with pytest.raises(ValueError, match=r"b\.yaml: not valid YAML"):
        read_yaml(bad, "x")
    with pytest.raises(ConfigError, match=r"b\.yaml: not valid YAML"):  # the caller's type
        load_train_config(bad)
