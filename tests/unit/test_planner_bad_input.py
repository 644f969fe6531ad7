"""Bad input for the sequence planner's service core (what the node answers on ~/plan, ~/replan) and `arcell plan`:
success=False naming the part and the problem, the last good plan kept; the CLI exits non-zero."""

from __future__ import annotations

import dataclasses

import pytest
import trimesh
import yaml

from arcell.planning.planner import SequencePlanner, SequencePlannerParams
from arcell.products import load_product, save_product
from tests.unit.test_fuzz import _edit


def _break(folder, problem: str) -> None:
    """Damage a saved motor_plate_bolts folder in one way (the fuzz test's damage, plus a Latin-1 STL)."""
    spec = yaml.safe_load((folder / "product.yaml").read_text())
    mesh = folder / "meshes" / "plate.stl"
    if problem == "binary STL with a Latin-1 header":
        m = trimesh.load(str(mesh))
        raw = trimesh.exchange.stl.export_stl(m)
        head = b"solid caf\xe9 \xff"  # over the 80-byte header: needs charset_normalizer in trimesh
        mesh.write_bytes(head + raw[len(head):])
    else:
        spec = _edit(spec, folder, problem)
    (folder / "product.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))


# problem -> words the reason itself must contain (the defect and the part as the reason names it). The
# message ends with "; keeping the last good plan (motor_plate_bolts)": that suffix contains "motor",
# "plate" and "bolts" whatever the reason, so only the reason (the text before it) is checked.
PROBLEMS = {
    "missing mesh": ("part 'plate'", "mesh file", "not found"),
    "corrupt mesh": ("part 'plate'", "corrupt"),
    "not watertight": ("part 'plate'", "not watertight"),
    "NaN vertices": ("part 'plate'", "NaN"),
    "zero parts": ("product 'motor_plate_bolts'", "has zero parts"),
    "one part": ("product 'motor_plate_bolts'", "one part ('plate')", "at least 2 parts"),
    "duplicate ids": ("part 'motor'", "duplicate part id"),
    "interpenetrating": ("parts 'motor' and 'plate'", "interpenetrate"),
    "unknown units": ("unknown units 'inch'",),
}
CASES = list(PROBLEMS)
KEPT = "; keeping the last good plan (motor_plate_bolts)"


def _reason(msg: str, spec: str) -> str:
    """The reason of 'cannot plan SPEC: REASON; keeping the last good plan (NAME)'."""
    head = f"cannot plan {spec!r}: "
    assert msg.startswith(head) and msg.endswith(KEPT), msg
    return msg[len(head):-len(KEPT)]


@pytest.fixture(scope="module")
def good_core():
    core = SequencePlanner(SequencePlannerParams(product="motor_plate_bolts", generations=5, iterations=1))
    ok, msg = core.plan()
    assert ok, msg
    return core


@pytest.mark.parametrize("problem", CASES)
def test_bad_product_keeps_the_last_good_plan(good_core, tmp_path, problem):
    folder = tmp_path / "product"
    save_product(load_product("motor_plate_bolts"), folder)
    _break(folder, problem)
    before = good_core.data
    good_core.set_params(dataclasses.replace(good_core.params, product=str(folder)))
    ok, msg = good_core.plan(warm_start=True)
    assert not ok
    reason = _reason(msg, str(folder))
    assert all(w in reason for w in PROBLEMS[problem]), msg
    assert good_core.data is before
    assert not good_core.stale  # a failed folder is not retried until it changes on disk
    good_core.set_params(dataclasses.replace(good_core.params, product="motor_plate_bolts"))


@pytest.mark.parametrize("problem", ["corrupt mesh", "interpenetrating", "unknown units"])
def test_cli_plan_exits_non_zero_with_the_message(tmp_path, capsys, problem):
    from arcell.cli.main import main

    folder = tmp_path / "product"
    save_product(load_product("motor_plate_bolts"), folder)
    _break(folder, problem)
    assert main(["plan", str(folder), "--quiet", "--generations", "2", "--iterations", "1"]) != 0
    err = capsys.readouterr().err
    head = f"arcell plan: cannot plan {str(folder)!r}: "
    assert err.startswith(head), err
    assert all(w in err[len(head):] for w in PROBLEMS[problem]), err


def test_a_small_hole_is_repaired_and_planned(tmp_path):
    """Three missing triangles (a vendor STL's typical defect) are closed on load; the product plans."""
    folder = tmp_path / "product"
    save_product(load_product("motor_plate_bolts"), folder)
    mesh = folder / "meshes" / "plate.stl"
    m = trimesh.load(str(mesh))
    trimesh.Trimesh(m.vertices, m.faces[:-3], process=False).export(str(mesh))
    core = SequencePlanner(SequencePlannerParams(product=str(folder), generations=5, iterations=1))
    ok, msg = core.plan()
    assert ok, msg
    assert core.product.repairs["plate"].holes_closed >= 1


def test_binary_stl_with_a_latin1_header_plans(tmp_path):
    """trimesh sniffs STL headers with charset_normalizer: without it such a file says 'No module named ...'."""
    folder = tmp_path / "product"
    save_product(load_product("motor_plate_bolts"), folder)
    _break(folder, "binary STL with a Latin-1 header")
    core = SequencePlanner(SequencePlannerParams(product=str(folder), generations=3, iterations=1))
    ok, msg = core.plan()
    assert ok, msg


def test_a_cancelled_plan_leaves_neither_its_ray_layers_nor_a_plan():
    """A plan cancelled in the optimiser (the worker's PlanCancelled, raised from progress) drops what it added
    to the relation cache, as a failed plan does: arcell bench memory saw RSS +112 % after one, kept."""
    from arcell.planning.worker import PlanCancelled

    core = SequencePlanner(SequencePlannerParams(product="motor_plate_bolts", generations=5, iterations=2))
    assert core.plan()[0]
    before, held = core.data, core.cache.mark()

    def cancel(phase, frac):
        if phase == "optimise" and frac >= 0.5:
            raise PlanCancelled("a new product")

    core.set_params(dataclasses.replace(core.params, product="case_study_1"))
    with pytest.raises(PlanCancelled):
        core.plan(progress=cancel)
    assert core.cache.mark() == held and core.data is before
