"""Every params/<node>.yaml loads into its node's dataclass without ROS; bad values are rejected."""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import pytest

from arcell import params

PARAMS = Path(params.PARAMS_DIR)


# params files that belong to no node module: the class they load into, by hand
NOT_A_NODE = {"scenario": ("arcell.cell.scenario", "ScenarioParams")}  # `arcell up --scenario` (load_params)
DATA_FILES = {"objects"}  # the annotator's object database (arcell.perception.objects.load_db), not parameters


def _params_class(stem: str):
    """The params dataclass of params/<stem>.yaml: NOT_A_NODE's, else arcell_nodes.<stem>'s PARAMS_CLASS or
    the one dataclass named *Params it imports. A file with none is an error, never skipped."""
    if stem in NOT_A_NODE:
        mod_name, name = NOT_A_NODE[stem]
        return getattr(importlib.import_module(mod_name), name)
    mod = importlib.import_module(f"arcell_nodes.{stem}")  # no such node: ModuleNotFoundError, the test fails
    cls = getattr(mod, "PARAMS_CLASS", None)
    if cls is None:
        found = [v for k, v in vars(mod).items()
                 if isinstance(v, type) and dataclasses.is_dataclass(v) and k.endswith("Params")]
        assert len(found) == 1, f"arcell_nodes.{stem}: expected one *Params dataclass, found {found}"
        cls = found[0]
    return cls


PARAMS_FILES = sorted(f.stem for f in PARAMS.glob("*.yaml") if f.stem not in DATA_FILES)


def test_every_params_file_is_covered():
    stems = {f.stem for f in PARAMS.glob("*.yaml")}
    assert "scenario" in PARAMS_FILES and stems == set(PARAMS_FILES) | DATA_FILES


def test_params_files_are_ros2_form():
    for f in sorted(PARAMS.glob("*.yaml")):
        if f.stem in DATA_FILES or f.stem == "supervisor":
            continue  # data files, not node parameters
        values = params.read_params_file(f, f.stem)
        assert isinstance(values, dict), f


@pytest.mark.parametrize("stem", PARAMS_FILES)
def test_params_file_loads_into_dataclass(stem):
    cls = _params_class(stem)
    p = params.load(cls, stem, PARAMS / f"{stem}.yaml")  # an unknown key or a wrong type raises ValueError
    assert isinstance(p, cls)


def test_objects_file_loads():
    from arcell.perception.objects import load_db

    assert load_db(PARAMS / "objects.yaml").get("PB-B") is not None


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
