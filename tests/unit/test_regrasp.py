"""The fixing plan's moves done by the arms (issue 13 point 5; arcell.cell.regrasp and the executor's skill path).

The in-process tests run a small product of their own, peg_cap: a 30 x 24 x 15 mm base with a 10 mm peg 12 mm
tall and a 40 x 34 x 20 mm cap with a blind 11 mm bore 14 mm deep, 0.5 mm radial clearance. Both
footprints are rectangles, not squares: the grasp closes across a footprint's principal axis, which a square's
footprint does not define (a diagonal grasp on corners let the base go 5-8 mm from where the hand put it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arcell.cell import regrasp
from arcell.cell.assembly import relative_error
from arcell.frames import rot_z, translation
from arcell.products.builtin import box, cyl, make_part, union
from arcell.products.model import Product

UP = np.eye(3).tolist()


def peg_cap(clearance: float = 0.5) -> Product:
    base = union(box(-15, 15, -12, 12, -15, 0), cyl(5.0, -1.0, 12.0))
    cap = box(-20, 20, -17, 17, 0, 20) - cyl(5.0 + clearance, -1.0, 14.0)
    parts = [make_part("base", "peg base", translation((0, 0, -7.5)), world=base),
             make_part("cap", "cap with a bore", translation((0, 0, 10)), world=cap)]
    return Product(name="peg_cap", parts=parts, truth={"insertions": [("base", "cap")]})


def test_a_posture_change_is_a_turn_about_the_vertical_or_a_tilt():
    R0 = np.eye(3)
    assert regrasp.turn_about_vertical(R0, rot_z(0.7)[:3, :3]) == pytest.approx(0.7)
    assert regrasp.turn_about_vertical(rot_z(0.2)[:3, :3], rot_z(-0.5)[:3, :3]) == pytest.approx(-0.7)
    flip = np.diag([1.0, -1.0, -1.0])  # over about x: what case_study_1's rebase onto the bolt asks
    assert regrasp.turn_about_vertical(R0, flip) is None
    assert regrasp.tilt_deg(R0, flip) == pytest.approx(180.0)
    quarter = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    assert regrasp.turn_about_vertical(R0, quarter) is None
    assert regrasp.tilt_deg(R0, quarter) == pytest.approx(90.0)


def test_the_grasp_faces_the_arm_and_hold_params_are_checked():
    home = np.diag([1.0, -1.0, -1.0, 1.0])  # the arms' home: hand x along world x, z down
    g = translation([0.5, 0.0, 0.1]) @ np.diag([-1.0, 1.0, -1.0, 1.0])  # the same grasp, pads swapped
    T = regrasp.facing(g, home)
    assert T[:3, 0] @ home[:3, 0] == pytest.approx(1.0)
    assert np.allclose(T[:3, 3], g[:3, 3]) and abs(T[:3, 1] @ g[:3, 1]) == pytest.approx(1.0)
    assert np.allclose(regrasp.facing(home, home), home)
    with pytest.raises(ValueError):
        regrasp.HoldParams(lift=0.0)
    with pytest.raises(ValueError):
        regrasp.HoldParams(aside=math.nan)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """The collision pieces, cut once per module."""
    return tmp_path_factory.mktemp("collision")


def _cell(cache):
    from sim.cell import Cell
    from sim.params import CellParams

    return Cell(CellParams(grasp_model="friction", part_collision="pieces", collision_cache=str(cache),
                           real_time=False, renderer="tiny"))


def _meshes(product: Product, folder) -> dict[str, str]:
    from arcell.products.format import mesh_file, save_product

    save_product(product, folder, units="m")
    return {p.id: str(folder / mesh_file(p.id)) for p in product.parts}


def test_rebase_by_the_arms_lowers_the_cap_onto_the_new_base(tmp_path, cache):
    """Table 4.2 Case 2 on the physics path: the cap is on the jig, the base comes next as the new base. The
    camera arm lifts the cap off (a friction grasp), the assembly arm puts the base on the bed, the cap goes
    down onto its peg by the skill: no teleport, the record has no rebase / refix / arm_hold / placed shortcut,
    and the truth (scoring only) has the cap on the base within the step's tolerance."""
    from arcell.cell.executor import DirectPort, ExecParams, Executor

    product = peg_cap()
    cell = _cell(cache)
    try:
        ex = Executor(DirectPort(cell), product, _meshes(product, tmp_path / "p"), ExecParams(insertion="skill"))
        first = ex.start("cap", {"rotation": UP, "fixed_parts": ["cap"]})
        rec = ex.step(1, "base", "+z", {"rotation": UP, "fixed_parts": ["base"], "up": "+z"})
        err = relative_error(product, "cap", cell.part_pose("cap"), "base", cell.part_pose("base"))
        held = cell.held_parts()
    finally:
        cell.close()
    assert first.success, first.note
    kinds = {k.split(":", 1)[0] for k in rec.shortcuts}
    assert not kinds & {"rebase", "refix", "arm_hold", "placed", "pose_truth", "grasp_constraint", "join", "fasten"}, \
        rec.shortcuts
    assert kinds <= {"tray_truth"}  # the pick of the base from the tray: no detector in this test (issue 14)
    assert rec.success, rec.note
    assert rec.insertion == "seated" and rec.touching == ["base"], rec.note
    assert "right arm holds the sub-assembly by cap" in rec.note
    assert held == ["base"]  # the jig holds the new base
    assert ex.state.members == ["base", "cap"] and not ex.state.frame_truth
    assert err[0] <= ex.p.tolerance_mm and err[1] <= ex.p.tolerance_deg, err
    assert rec.position_error_mm == pytest.approx(err[0], abs=0.2)  # the record judges the cap on its new base


class _JigOnly:
    """A port that only says where the jig is: the executor decides before it moves anything."""

    def jig_top(self):
        return translation([0.55, 0.0, 0.06])


def test_moves_one_hand_cannot_do_stay_scripted_and_say_why():
    from arcell.cell.assembly import mount_pose
    from arcell.cell.executor import ExecParams, ExecState, Executor
    from arcell.cell.report import StepRecord

    product = peg_cap()
    ex = Executor(_JigOnly(), product, {}, ExecParams(insertion="skill"))
    T = mount_pose(product, np.eye(3), ["cap"], _JigOnly().jig_top())
    quarter = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    flip = np.diag([1.0, -1.0, -1.0])
    for R, words in ((quarter, "refix_tilt"), (flip, "tilt of 180 deg needs a regrasp")):
        ex.state = ExecState(members=["cap"], T_world_product=T, rotation=np.eye(3), fixed=("cap",))
        rec = StepRecord(index=1, part="base", direction="+z", arm="left")
        assert ex._refix_by_arms({"rotation": R.tolist(), "fixed_parts": ["cap"]}, rec) is None
        assert words in rec.note and rec.method == "arm" and not rec.shortcuts  # nothing done yet: no label
    rec = StepRecord(index=1, part="base", direction="+z", arm="left")
    assert ex._new_base_by_arms("base", {"rotation": flip.tolist(), "fixed_parts": ["base"]}, rec) is None
    assert "must tilt 180 deg onto the new base" in rec.note


def test_refix_by_the_arms_turns_the_cap_a_quarter_about_the_vertical(tmp_path, cache):
    """The re-fix on the physics path: vent, the camera arm grasps the cap, lifts it, turns it 90 deg about the
    vertical in short moves, sets it on the bed, vacuum on. No refix shortcut; by the truth (scoring only) the cap
    lies in its new posture within the step's tolerance, held by the jig."""
    from arcell.cell.assembly import mount_pose, pose_error
    from arcell.cell.executor import DirectPort, ExecParams, Executor
    from arcell.cell.report import StepRecord

    product = peg_cap()
    R = rot_z(np.pi / 2)[:3, :3]
    cell = _cell(cache)
    try:
        ex = Executor(DirectPort(cell), product, _meshes(product, tmp_path / "p"), ExecParams(insertion="skill"))
        assert ex.start("cap", {"rotation": UP, "fixed_parts": ["cap"]}).success
        rec = StepRecord(index=1, part="base", direction="+z", arm="left")
        ok = ex._refix({"rotation": R.tolist(), "fixed_parts": ["cap"], "up": "+z"}, rec)
        planned = ex.state.T_world_product @ product.part("cap").pose
        err = pose_error(cell.part_pose("cap"), planned)
        held = cell.held_parts()
        jig = cell.jig_top_pose()
    finally:
        cell.close()
    assert ok, rec.note
    assert not rec.shortcuts and "re-fixed by the right arm (turned about the vertical" in rec.note
    assert held == ["cap"] and np.allclose(ex.state.rotation, R)
    # the belief is the fixing plan's posture set on the bed's surface, not a simulator read
    assert np.allclose(planned, mount_pose(product, R, ["cap"], jig, sink=0.0) @ product.part("cap").pose)
    assert err[0] <= ex.p.tolerance_mm and err[1] <= ex.p.tolerance_deg, err
