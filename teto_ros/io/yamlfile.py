"""Reading the project's YAML files (node parameters, training configs) with one error style."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml


def read_yaml(path: str | os.PathLike, what: str, error: type[Exception] = ValueError) -> Any:
    """Parse a YAML file, naming the file in every error.

    Args:
        path: the file.
        what: what the file is (e.g. ``"training config"``), named when it does not exist.
        error: the exception type raised for invalid YAML.

    Returns:
        The parsed document (``{}`` for an empty file).

    Raises:
        FileNotFoundError: no such file.
        error: the file is not valid YAML (the message names the file and the parser's reason).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    try:
        return yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise error(f"{p}: not valid YAML ({exc})") from None
