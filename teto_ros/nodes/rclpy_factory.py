"""The message factory of the live nodes: rclpy messages from the installed Python message
packages (imported lazily), with the interface of
:class:`teto_ros.contract.messages.RosbagsFactory` (see :mod:`teto_ros.contract.messages`)."""

from __future__ import annotations

import array
import importlib
from typing import Any

import numpy as np

from teto_ros.contract.errors import ConversionError
from teto_ros.contract.messages import _split_type


class RclpyFactory:
    """Builds rclpy messages from the installed Python message packages (imported lazily)."""

    byte_as_bytes = True  # rclpy represents the ROS ``byte`` type as a 1-byte bytes object

    def __init__(self) -> None:
        self._classes: dict[str, type] = {}

    def cls(self, typename: str) -> type:
        c = self._classes.get(typename)
        if c is None:
            pkg, name = _split_type(typename)
            try:
                c = getattr(importlib.import_module(f"{pkg}.msg"), name)
            except (ImportError, AttributeError) as exc:
                raise ConversionError(f"message type {typename} is not importable: {exc}") from exc
            self._classes[typename] = c
        return c

    def u8(self, buf: Any) -> array.array:
        out = array.array("B")
        out.frombytes(memoryview(np.ascontiguousarray(np.frombuffer(buf, dtype=np.uint8))))
        return out

    def __call__(self, typename: str, **fields: Any) -> Any:
        return self.cls(typename)(**fields)

    def points(self, xyz: np.ndarray) -> list:
        cls = self.cls("geometry_msgs/msg/Point")
        return [cls(x=x, y=y, z=z) for x, y, z in np.asarray(xyz, np.float64).tolist()]

    def colors(self, rgba: np.ndarray) -> list:
        cls = self.cls("std_msgs/msg/ColorRGBA")
        return [cls(r=r, g=g, b=b, a=a) for r, g, b, a in np.asarray(rgba, np.float32).tolist()]

    def cdr_equals(self, raw: bytes, msg: Any, typename: str) -> bool:
        """Whether ``raw`` deserialises (rclpy) to a message equal to ``msg``: Fast CDR leaves
        alignment padding uninitialised, so bytes are not compared."""
        from rclpy.serialization import deserialize_message

        return bool(deserialize_message(raw, type(msg)) == msg)
