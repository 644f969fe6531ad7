"""Fuzz with a fixed set of bad inputs (issue 18): 37 bad products through the sequence planner's core (what
the node answers on ~/plan) and 27 bad commands through the cell's entry points (what cell_sim calls for
its services and topics). Each must be refused with a specific reason (words checked), never with a bare
exception type or a traceback, and every call runs under a timeout (a hang fails the case)."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import shutil

import numpy as np
import pytest
import trimesh
import yaml

from arcell.planning.planner import SequencePlanner, SequencePlannerParams
from arcell.products import load_product, save_product

pytestmark = pytest.mark.timeout(300)
CALL_TIMEOUT_S = 60.0  # generous for a 2-core machine under load; a hang is far beyond it


def _bounded(fn, *args):
    """fn(*args) in a worker thread; a call that does not return within CALL_TIMEOUT_S fails the test."""
    pool = concurrent.futures.ThreadPoolExecutor(1)
    try:
        return pool.submit(fn, *args).result(timeout=CALL_TIMEOUT_S)
    except concurrent.futures.TimeoutError:
        pytest.fail(f"hang: no answer within {CALL_TIMEOUT_S} s")
    finally:
        pool.shutdown(wait=False)


def _plate_mesh(folder):
    return folder / "meshes" / "plate.stl"


def _edit(spec, folder, problem):  # noqa: C901 - one branch per problem
    parts = spec["parts"]
    mesh = _plate_mesh(folder)
    if problem == "missing mesh":
        mesh.unlink()
    elif problem == "corrupt mesh":
        mesh.write_bytes(b"solid garbage\n not a mesh \x00\x01")
    elif problem == "empty mesh file":
        mesh.write_bytes(b"")
    elif problem == "not watertight":
        m = trimesh.load(str(mesh))
        trimesh.Trimesh(m.vertices, m.faces[: len(m.faces) // 2], process=False).export(str(mesh))
    elif problem == "NaN vertices":
        m = trimesh.load(str(mesh))
        v = np.asarray(m.vertices).copy()
        v[0, 0] = np.nan
        (folder / "meshes" / "plate.obj").write_text(
            "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(f"f {i + 1} {j + 1} {k + 1}\n" for i, j, k in m.faces))
        parts[1]["mesh"] = "meshes/plate.obj"
    elif problem == "mesh x100":
        m = trimesh.load(str(mesh))
        m.apply_scale(100.0)
        m.export(str(mesh))
    elif problem == "units m on mm meshes":
        spec["units"] = "m"
    elif problem == "unknown units":
        spec["units"] = "inch"
    elif problem == "zero parts":
        spec["parts"] = []
    elif problem == "parts not a list":
        spec["parts"] = {"a": 1}
    elif problem == "one part":
        spec["parts"] = parts[1:2]
        spec.pop("truth", None)
    elif problem == "duplicate ids":
        parts[1]["id"] = "motor"
    elif problem == "integer id":
        parts[1]["id"] = 7
    elif problem == "boolean id":
        parts[1]["id"] = True
    elif problem == "empty id":
        parts[1]["id"] = ""
    elif problem == "entry without id":
        parts[1] = {"mesh": parts[1]["mesh"]}
    elif problem == "no mesh key":
        del parts[1]["mesh"]
    elif problem == "interpenetrating":
        parts[1]["pose"][2][3] = -20.0
    elif problem == "unknown deformable kind":
        parts[1]["deformable"] = "jelly"
    elif problem == "negative mass":
        parts[1]["mass"] = -1.0
    elif problem == "mass not a number":
        parts[1]["mass"] = "heavy"
    elif problem == "negative density":
        parts[1]["density"] = -5.0
    elif problem == "pose wrong shape":
        parts[1]["pose"] = [[1, 2], [3, 4]]
    elif problem == "pose NaN":
        parts[1]["pose"][0][3] = float("nan")
    elif problem == "pose not rigid":
        parts[1]["pose"][0][0] = 3.0
    elif problem == "pose unknown keys":
        parts[1]["pose"] = {"xyz": [0, 0, 0], "quat": [0, 0, 0, 1]}
    elif problem == "pose xyz two numbers":
        parts[1]["pose"] = {"xyz": [0, 0], "rpy": [0, 0, 0]}
    elif problem == "pose not numeric":
        parts[1]["pose"] = {"xyz": ["a", "b", "c"], "rpy": [0, 0, 0]}
    elif problem == "fit of an unknown part":
        spec["fits"] = [{"parts": ["motor", "ghost"], "kind": "press"}]
    elif problem == "fit of a part with itself":
        spec["fits"] = [{"parts": ["motor", "motor"], "kind": "press"}]
    elif problem == "fit of an unknown kind":
        spec["fits"] = [{"parts": ["motor", "plate"], "kind": "glue"}]
    elif problem == "fit with a bad axis":
        spec["fits"] = [{"parts": ["motor", "plate"], "kind": "press", "axis": "w"}]
    elif problem == "truth of an unknown part":
        spec["truth"] = {"insertions": [["ghost", "motor"]]}
    else:
        raise AssertionError(problem)
    return spec


# problem -> words the reason must contain
PRODUCTS = {
    "missing mesh": ("part 'plate'", "not found"),
    "corrupt mesh": ("part 'plate'", "corrupt"),
    "empty mesh file": ("part 'plate'", "corrupt"),
    "not watertight": ("part 'plate'", "not watertight"),
    "NaN vertices": ("part 'plate'", "NaN"),
    "mesh x100": ("across (part 'plate'", "is `units` right?"),
    "units m on mm meshes": ("parts are", "m across", "is `units` right?"),
    "unknown units": ("unknown units 'inch'",),
    "zero parts": ("has zero parts",),
    "parts not a list": ("has zero parts",),
    "one part": ("one part ('plate')", "at least 2 parts"),
    "duplicate ids": ("part 'motor'", "duplicate part id"),
    "integer id": ("id 7 is an integer", "quote it"),
    "boolean id": ("id True is a boolean", "quote it"),
    "empty id": ("id '' is empty",),
    "entry without id": ("parts[1] needs at least id",),
    "no mesh key": ("part 'plate'", "no mesh given"),
    "interpenetrating": ("parts 'motor' and 'plate'", "interpenetrate"),
    "unknown deformable kind": ("part 'plate'", "unknown deformable kind 'jelly'"),
    "negative mass": ("part 'plate'", "mass must be a positive number"),
    "mass not a number": ("part 'plate'", "must be numbers"),
    "negative density": ("part 'plate'", "density must be a positive number"),
    "pose wrong shape": ("part 'plate'", "pose must be a 4x4 matrix"),
    "pose NaN": ("part 'plate'", "NaN or infinite"),
    "pose not rigid": ("part 'plate'", "not a rigid transform"),
    "pose unknown keys": ("part 'plate'", "unknown keys ['quat']"),
    "pose xyz two numbers": ("part 'plate'", "need 3 numbers"),
    "pose not numeric": ("part 'plate'", "not numeric"),
    "fit of an unknown part": ("fits[0]", "unknown part 'ghost'"),
    "fit of a part with itself": ("fits[0]", "cannot fit itself"),
    "fit of an unknown kind": ("fits[0]", "unknown kind 'glue'"),
    "fit with a bad axis": ("fits[0]", "axis must be x, y or z"),
    "truth of an unknown part": ("truth insertions", "unknown part 'ghost'"),
}
FILE_PROBLEMS = {  # the product.yaml itself is bad
    "invalid YAML": ("invalid YAML",),
    "YAML not a mapping": ("expected a mapping",),
    "no product.yaml": ("no product.yaml",),
    "no such product": ("no_such_product",),
}
KEPT = "; keeping the last good plan (motor_plate_bolts)"


@pytest.fixture(scope="module")
def core_and_template(tmp_path_factory):
    core = SequencePlanner(SequencePlannerParams(product="motor_plate_bolts", generations=3, iterations=1))
    ok, msg = core.plan()
    assert ok, msg
    template = tmp_path_factory.mktemp("template") / "product"
    save_product(load_product("motor_plate_bolts"), template)
    return core, template


def _plan(core, spec: str) -> str:
    before = core.data
    core.set_params(dataclasses.replace(core.params, product=spec))
    ok, msg = _bounded(core.plan, True)
    assert not ok, msg
    assert core.data is before  # the last good plan is kept
    assert "Traceback" not in msg
    head = f"cannot plan {spec!r}: "
    assert msg.startswith(head) and msg.endswith(KEPT), msg
    return msg[len(head):-len(KEPT)]


def test_at_least_30_bad_products_and_20_bad_commands():
    assert len(PRODUCTS) + len(FILE_PROBLEMS) >= 30 and len(COMMANDS) >= 20


@pytest.mark.parametrize("problem", list(PRODUCTS))
def test_bad_product(core_and_template, tmp_path, problem):
    core, template = core_and_template
    folder = tmp_path / "product"
    shutil.copytree(template, folder)
    spec = yaml.safe_load((folder / "product.yaml").read_text())
    (folder / "product.yaml").write_text(yaml.safe_dump(_edit(spec, folder, problem), sort_keys=False))
    reason = _plan(core, str(folder))
    assert all(w in reason for w in PRODUCTS[problem]), reason


@pytest.mark.parametrize("problem", list(FILE_PROBLEMS))
def test_bad_product_file(core_and_template, tmp_path, problem):
    core, _ = core_and_template
    folder = tmp_path / "product"
    folder.mkdir()
    if problem == "invalid YAML":
        (folder / "product.yaml").write_text("name: [unclosed\nparts: {")
    elif problem == "YAML not a mapping":
        (folder / "product.yaml").write_text("- just\n- a list\n")
    spec = "no_such_product" if problem == "no such product" else str(folder)
    reason = _plan(core, spec)
    assert all(w in reason for w in FILE_PROBLEMS[problem]), reason


# ------------------------------------------------------------------------------------------- commands
def _flat(tmp):
    m = trimesh.Trimesh([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0.02, 0.02, 0]], [[0, 1, 2], [1, 3, 2]], process=False)
    path = tmp / "flat.obj"
    m.export(path)
    return str(path)


def _huge(tmp):
    path = tmp / "huge.stl"
    trimesh.creation.box([46.0, 1.0, 1.0]).export(path)
    return str(path)


def _far(x, y, z):
    T = np.diag([1.0, -1.0, -1.0, 1.0])  # grasp frame pointing down
    T[:3, 3] = [x, y, z]
    return T.tolist()


# name -> (call(cell, server, tmp), words); commands go through CommandServer.handle (the ~cell_command
# service) or the Cell methods the node's services and topic callbacks call
COMMANDS = {
    "unknown op": (lambda c, s, t: s.handle({"op": "explode"}), ("unknown op 'explode'",)),
    "unknown arm": (lambda c, s, t: s.handle({"op": "ee_pose", "arm": "middle"}), ("unknown arm 'middle'",)),
    "unknown part": (lambda c, s, t: s.handle({"op": "part_pose", "part": "ghost"}), ("unknown part 'ghost'",)),
    "NaN pose": (lambda c, s, t: s.handle({"op": "plan_move", "arm": "left", "pose": [[float("nan")] * 4] * 4}),
                 ("finite 4x4",)),
    "missing pose": (lambda c, s, t: s.handle({"op": "plan_move", "arm": "left"}), ("missing 'pose'",)),
    "plan_move 10 m away": (lambda c, s, t: s.handle({"op": "plan_move", "arm": "left", "pose": _far(10, 0, 0.5)}),
                            ("10 m from the left arm's base", "unreachable")),
    "plan_move above reach": (lambda c, s, t: s.handle({"op": "plan_move", "arm": "right", "pose": _far(0, 0, 1.4)}),
                              ("unreachable for the right arm", "mm from it")),
    "plan_move negative speed": (lambda c, s, t: s.handle({"op": "plan_move", "arm": "left", "pose": _far(0.4, 0.2, 0.3),
                                                           "speed": -1.0}), ("speed must be a finite number > 0",)),
    "tray slot out of range": (lambda c, s, t: s.handle({"op": "tray_slot", "index": 999}), ("tray slot index",)),
    "unknown camera": (lambda c, s, t: s.handle({"op": "camera", "camera": "eye"}), ("unknown camera 'eye'",)),
    "spawn without id": (lambda c, s, t: s.handle({"op": "spawn", "mesh": "x.stl", "pose": np.eye(4).tolist()}),
                         ("spawn needs a part id",)),
    "spawn without mesh": (lambda c, s, t: s.handle({"op": "spawn", "part": "a", "pose": np.eye(4).tolist()}),
                           ("spawn needs a mesh file",)),
    "spawn 46 m": (lambda c, s, t: c.spawn_part("huge", _huge(t), np.eye(4)), ("part 'huge' is 46 m across", "in mm")),
    "spawn zero volume": (lambda c, s, t: c.spawn_part("flat", _flat(t), np.eye(4)), ("part 'flat' has zero volume",)),
    "spawn missing file": (lambda c, s, t: c.spawn_part("a", str(t / "none.stl"), np.eye(4)), ("not found",)),
    "place_all empty": (lambda c, s, t: s.handle({"op": "place_all", "poses": {}}), ("place_all needs poses",)),
    "fasten without a base": (lambda c, s, t: s.handle({"op": "fasten", "part": "ghost"}), ("no base part set",)),
    "joint 100 rad": (lambda c, s, t: c.follow_trajectory("left", ["left_panda_joint6"], [[100.0]], [1.0]),
                      ("'left_panda_joint6' target 100 rad", "URDF limits")),
    "joint 1e30 rad": (lambda c, s, t: c.follow_trajectory("right", ["right_panda_joint1"], [[1e30]], [1.0]),
                       ("'right_panda_joint1' target 1e+30 rad", "URDF limits")),
    "joint just past joint6": (lambda c, s, t: c.follow_trajectory("left", ["left_panda_joint6"], [[3.9]], [1.0]),
                               ("target 3.9 rad", "[-0.0873, 3.8223]")),  # pybullet_data's Panda URDF
    "finger 0.5 m": (lambda c, s, t: c.follow_trajectory("left", ["left_panda_finger_joint1"], [[0.5]], [1.0]),
                     ("target 0.5 m", "URDF limits")),
    "trajectory NaN": (lambda c, s, t: c.follow_trajectory("left", ["left_panda_joint1"], [[float("nan")]], [1.0]),
                       ("NaN",)),
    "trajectory decreasing times": (lambda c, s, t: c.follow_trajectory("left", ["left_panda_joint1"], [[0.1], [0.2]],
                                                                        [2.0, 1.0]), ("non-decreasing",)),
    "teleport past a limit": (lambda c, s, t: c.set_arm_positions("left", [-100.0, 0, 0, -2, 0, 2, 0]),
                              ("'left_panda_joint1' target -100 rad", "URDF limits")),
    "stage 1e308": (lambda c, s, t: c.set_stage_angle(1e308), ("1e+308 rad is beyond the turntable's range",)),
    "stage NaN": (lambda c, s, t: c.set_stage_angle(float("nan")), ("stage angle must be finite",)),
    "snapshot eye not 3 numbers": (lambda c, s, t: s.handle({"op": "snapshot", "eye": [1, 2]}),
                                   ("snapshot eye and target must be 3 finite numbers",)),
}


@pytest.fixture(scope="module")
def cell():
    from sim.cell import Cell
    from sim.commands import CommandServer
    from sim.params import CellParams

    c = Cell(CellParams(renderer="tiny"))
    yield c, CommandServer(c)
    c.close()


@pytest.mark.parametrize("name", list(COMMANDS))
def test_bad_command(cell, tmp_path, name):
    c, server = cell
    fn, words = COMMANDS[name]
    before = (c.part_ids(), c.stage_target, c.arm_positions("left").tolist(), c.trajectory_active("left"))

    def attempt():
        try:
            fn(c, server, tmp_path)
        except ValueError as exc:  # what the node answers (success=False) or logs with a diagnostic
            return str(exc)
        return None

    reason = _bounded(attempt)
    assert reason is not None, f"{name}: accepted"
    assert "Traceback" not in reason and all(w in reason for w in words), reason
    after = (c.part_ids(), c.stage_target, c.arm_positions("left").tolist(), c.trajectory_active("left"))
    assert after == before  # refused commands change nothing
