"""Node parameters as frozen dataclasses, loaded from ROS 2 params files without ROS.

Each node has one dataclass (defaults, one-line field docs in ``metadata['doc']``,
``__post_init__`` validation raising ValueError). ``params/<node>.yaml`` is in
ROS 2 form: ``<node>: ros__parameters: {...}``.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import yaml

PARAMS_DIR = Path(__file__).resolve().parents[1] / "params"


def doc(text: str, default=dataclasses.MISSING, default_factory=dataclasses.MISSING):
    """A dataclass field with a one-line description (used as the ROS ParameterDescriptor)."""
    kw = {"metadata": {"doc": text}}
    if default is not dataclasses.MISSING:
        kw["default"] = default
    if default_factory is not dataclasses.MISSING:
        kw["default_factory"] = default_factory
    return dataclasses.field(**kw)


def field_types(cls) -> dict[str, type]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def coerce(name: str, typ, value):
    """Check ``value`` against a field type (bool, int, float, str, list[...]); ints widen to float."""
    origin = typing.get_origin(typ)
    if origin in (list, tuple):
        (inner, *_) = typing.get_args(typ) or (str,)
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"parameter {name!r} must be a list, got {type(value).__name__}")
        items = [coerce(name, inner, v) for v in value]
        return tuple(items) if origin is tuple else items
    if typ is bool:
        if not isinstance(value, bool):
            raise ValueError(f"parameter {name!r} must be a bool, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"parameter {name!r} must be an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"parameter {name!r} must be a number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ValueError(f"parameter {name!r} must be a string, got {value!r}")
        return value
    return value


def from_dict(cls, values: dict):
    """Build ``cls`` from a flat dict, rejecting unknown keys and wrong types."""
    types = field_types(cls)
    unknown = sorted(set(values) - set(types))
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown parameter(s) {unknown}")
    kwargs = {k: coerce(k, types[k], v) for k, v in values.items()}
    return cls(**kwargs)


def read_params_file(path: str | Path, node_name: str) -> dict:
    """The ``ros__parameters`` dict of ``node_name`` in a ROS 2 params file (``/**`` also matches)."""
    data = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a ROS 2 params file")
    out: dict = {}
    for key in ("/**", node_name, f"/{node_name}"):
        section = data.get(key)
        if section is None:
            continue
        if not isinstance(section, dict) or not isinstance(section.get("ros__parameters", {}), dict):
            raise ValueError(f"{path}: section {key!r} has no ros__parameters mapping")
        out.update(section.get("ros__parameters") or {})
    return out


def load(cls, node_name: str, path: str | Path | None = None):
    """Load ``params/<node_name>.yaml`` (or ``path``) into ``cls``."""
    path = Path(path) if path is not None else PARAMS_DIR / f"{node_name}.yaml"
    return from_dict(cls, read_params_file(path, node_name))


def from_ros_args(cls, node_name: str, argv: list[str]):
    """What a node's ``cls`` params will be, read from its command line without ROS: the ``--params-file``
    files and ``-p name:=value`` overrides after ``--ros-args``, for the node name ``-r __node:=`` gives
    (else ``node_name``). Keys ``cls`` lacks are skipped, as a ROS node skips undeclared parameters.
    A guess ahead of the node (a spare preparing its helpers): the node must compare it with the params
    it really got. ValueError on a value ``cls`` refuses."""
    files: list[str] = []
    over: dict = {}
    ros = False
    args = iter(argv)
    for a in args:
        if a == "--ros-args":
            ros = True
        elif a == "--":
            ros = False
        elif ros and a == "--params-file":
            files.append(next(args, ""))
        elif ros and a in ("-p", "--param"):
            name, sep, value = next(args, "").partition(":=")
            if sep:
                over[name] = yaml.safe_load(value)
        elif ros and a in ("-r", "--remap"):
            src, sep, dst = next(args, "").partition(":=")
            if sep and src == "__node":
                node_name = dst
    values: dict = {}
    for f in files:
        values.update(read_params_file(f, node_name))
    values.update(over)
    types = field_types(cls)
    return from_dict(cls, {k: v for k, v in values.items() if k in types})
