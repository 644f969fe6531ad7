"""Declare a node's parameter dataclass on an rclpy node and keep it validated on every set."""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node

from arcell.params import coerce, field_types


class ParamBinding:
    """Holds the current frozen params object of a node; rejects invalid sets with a reason.

    on_change(new_params) runs after a set was accepted.
    """

    def __init__(self, node: Node, cls, on_change: Callable | None = None):
        self._node = node
        self._cls = cls
        self._types = field_types(cls)
        self._on_change = on_change
        defaults = cls()
        values = {}
        for f in dataclasses.fields(cls):
            desc = ParameterDescriptor(description=f.metadata.get("doc", f.name))
            default = getattr(defaults, f.name)
            if isinstance(default, tuple):
                default = list(default)
            param = node.declare_parameter(f.name, default, desc)
            values[f.name] = coerce(f.name, self._types[f.name], _plain(param.value))
        # Invalid params-file values surface here as ValueError: the node logs and exits
        # non-zero so the supervisor names it.
        self.params = cls(**values)
        node.add_on_set_parameters_callback(self._validate)
        node.add_post_set_parameters_callback(self._applied)

    def _candidate(self, parameters):
        values = {f.name: getattr(self.params, f.name) for f in dataclasses.fields(self._cls)}
        for p in parameters:
            if p.name not in self._types:
                continue
            values[p.name] = coerce(p.name, self._types[p.name], _plain(p.value))
        return self._cls(**values)

    def _validate(self, parameters) -> SetParametersResult:
        try:
            self._candidate(parameters)
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _applied(self, parameters) -> None:
        self.params = self._candidate(parameters)
        if self._on_change is not None:
            try:
                self._on_change(self.params)
            except Exception as exc:  # a bad reaction must not take the node down
                self._node.get_logger().error(f"applying parameters failed: {exc}")


def _plain(value):
    """rclpy gives array parameters as array.array / numpy: make them lists."""
    if isinstance(value, (str, bytes, bool, int, float)) or value is None:
        return value
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, typing.Iterable):
        return list(value)
    return value
