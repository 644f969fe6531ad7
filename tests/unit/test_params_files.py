"""Every params/<node>.yaml loads into its node's dataclass without ROS; bad values are rejected."""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import pytest

from arcell import params

PARAMS = Path(params.PARAMS_DIR)


def _node_param_classes():
    """(node name, params dataclass) of every node module with a params file.

    The class is the node module's PARAMS_CLASS, or else the one dataclass named *Params it imports.
    """
    out = []
    for yaml_file in sorted(PARAMS.glob("*.yaml")):
        node = yaml_file.stem
        try:
            mod = importlib.import_module(f"arcell_nodes.{node}")
        except ModuleNotFoundError:
            continue
        cls = getattr(mod, "PARAMS_CLASS", None)
        if cls is None:
            found = [v for k, v in vars(mod).items()
                     if isinstance(v, type) and dataclasses.is_dataclass(v) and k.endswith("Params")]
            cls = found[0] if len(found) == 1 else None
        if cls is not None:
            out.append((node, cls))
    return out


def test_params_files_are_ros2_form():
    for f in sorted(PARAMS.glob("*.yaml")):
        if f.stem in ("objects", "supervisor"):
            continue  # data files, not node parameters
        values = params.read_params_file(f, f.stem)
        assert isinstance(values, dict), f


@pytest.mark.parametrize("node,cls", _node_param_classes())
def test_params_file_loads_into_dataclass(node, cls):
    p = params.load(cls, node)
    assert dataclasses.is_dataclass(p)


def test_coerce_rejects_wrong_types():
    @dataclasses.dataclass(frozen=True)
    class P:
        rate: float = params.doc("rate in Hz", default=1.0)
        name: str = params.doc("a name", default="x")
        flag: bool = params.doc("a flag", default=False)
        n: int = params.doc("a count", default=1)
        seq: list[str] = params.doc("names", default_factory=list)

    assert params.from_dict(P, {"rate": 2}).rate == 2.0
    for bad in ({"rate": "fast"}, {"name": 3}, {"flag": 1}, {"n": 1.5}, {"n": True}, {"seq": "a"}, {"nope": 1}):
        with pytest.raises(ValueError):
            params.from_dict(P, bad)
