"""The executor's physics insertion path (ExecParams.insertion 'skill'): friction grasps, parts colliding through
convex pieces, insertion by the compliant skill on the wrist wrench, nothing joined or fastened.

The geometry the path plans from (entry depth, a grasp whose fingertips clear the mates at the seat) is checked
against case_study_1's dimensions (arcell.products.builtin: block p5 30 mm tall, plates p3, p2 5 mm, the bolt p1
from 2 mm above p5's bottom to its head's top 6 mm above p2; all along the product's y, turned to point down).
The wrong-order test runs the cell in-process: a plate sent down after the bolt whose head closes its path."""

from __future__ import annotations

import numpy as np
import pytest

from arcell.cell.executor import FINGERTIP_BELOW, DirectPort, ExecParams, Executor
from arcell.cell.scenario import _export
from arcell.frames import translation
from arcell.products import load_product

# case_study_1 in the posture its fixing plan uses for the -y insertions: product y up (jig z)
UP_Y = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
FIX = {"rotation": UP_Y, "fixed_parts": ["p5"], "fixed_part": "p5", "posture": "+y", "up": "+y"}


def _planned(members: list[str]) -> Executor:
    """An executor in the skill path that believes ``members`` sit where the plan put them (no cell needed)."""
    ex = Executor(None, load_product("case_study_1"), {}, ExecParams(insertion="skill"))
    T = np.eye(4)
    T[:3, :3] = UP_Y
    ex.state.T_world_product = translation([0.5, 0.2, 0.1]) @ T
    ex.state.members = list(members)
    return ex


def _target(ex: Executor, part_id: str) -> np.ndarray:
    return ex.state.T_world_product @ ex.product.part(part_id).pose


def test_the_planned_fingertips_are_the_friction_grasps_box_pads():
    from sim.robot import FINGER_BOXES

    (_, _, z), (_, _, sz) = FINGER_BOXES[-1]  # the pad: its lower face, down the finger from its joint
    assert FINGERTIP_BELOW == pytest.approx(0.0584 + z + sz / 2 - 0.105, abs=1e-9)  # joint 58.4 mm, grasp frame 105


def test_exec_params_reject_an_unknown_insertion_mode():
    with pytest.raises(ValueError, match="insertion"):
        ExecParams(insertion="teleport")
    with pytest.raises(ValueError):
        ExecParams(insertion="skill", seat_tol_mm=float("nan"))


def test_entry_depth_is_the_travel_inside_the_mates_under_the_part():
    ex = _planned(["p5"])
    depth, entry = ex._entry("p1", _target(ex, "p1"))  # the bolt's tip 2 mm above p5's bottom, p5's top 30 mm up
    assert depth == pytest.approx(0.028, abs=1e-6)
    assert entry == pytest.approx(0.1 + 0.030, abs=1e-6)  # p5's top
    ex = _planned(["p5", "p3"])
    assert ex._entry("p1", _target(ex, "p1"))[0] == pytest.approx(0.033, abs=1e-6)
    # a plate that sits on its mate (no bore): it meets it min_entry_depth below the planned entry
    ex = _planned(["p5"])
    assert ex._entry("p3", _target(ex, "p3"))[0] == pytest.approx(ex.p.min_entry_depth)
    # the wrong order: the bolt's head (6 mm above p2's top, 46 mm up) under the lower plate's footprint
    ex = _planned(["p5", "p1"])
    assert ex._entry("p3", _target(ex, "p3"))[0] == pytest.approx(0.046 - 0.030, abs=1e-6)


def test_each_piece_of_a_part_meets_the_mates_under_its_own_outline():
    # motor_plate_bolts (arcell.products.builtin): the plate's top 5 mm above the motor's, the two bolts' tips 6 mm
    # below it, the motor's 3 mm shaft up to 20 mm between them (x = -12, +12 mm). The hull of the pair's outline
    # takes in the shaft: an entry 26 mm up. Each bolt's own outline meets the plate: 11 mm of travel
    ex = Executor(None, load_product("motor_plate_bolts"), {}, ExecParams(insertion="skill"))
    ex.state.T_world_product = translation([0.5, 0.0, 0.1])
    ex.state.members = ["motor", "plate"]
    assert len(ex._pieces("bolts")) == 2 and len(ex._pieces("plate")) == 1
    depth, entry = ex._entry("bolts", _target(ex, "bolts"))
    assert depth == pytest.approx(0.011, abs=1e-6)
    assert entry == pytest.approx(0.1 + 0.005, abs=1e-6)  # the plate's top


def test_grasp_keeps_the_fingertips_above_the_mates_at_the_seat():
    # the bolt into p5 and p3, held across its 14 mm head: the fingertips stop finger_clearance above p3's top
    # (35 mm up) beside it, so the grasp frame (FINGERTIP_BELOW above the tips) rises over the head's top (46 mm)
    ex = _planned(["p5", "p3"])
    depth, why = ex._grasp_depth("p1", _target(ex, "p1"))
    assert why == "" and ex._grasp_axis == 0
    assert depth == pytest.approx(0.046 - (0.035 + ex.p.finger_clearance) - FINGERTIP_BELOW, abs=1e-6)
    # nothing beside: the pads' middle on the widest section, the head (5 mm tall), not the default 12 mm
    ex = _planned([])
    assert ex._grasp_depth("p1", _target(ex, "p1"))[0] == pytest.approx(0.005, abs=1e-6)
    assert ex._grasp_depth("p5", _target(ex, "p5"))[0] == pytest.approx(ex.p.grasp_depth)
    # p3 onto p5: across its 40 mm the fingers come down flush beside p5's sides (the pads stop above p5: 3.5 mm of
    # edge between them); across its 60 mm they pass 10 mm outside p5 and hold its whole 5 mm edge: that axis wins
    ex = _planned(["p5"])
    depth, why = ex._grasp_depth("p3", _target(ex, "p3"))
    assert why == "" and ex._grasp_axis == 1 and depth == pytest.approx(0.005, abs=1e-6)
    # p2 onto p3, flush on all four sides: the flat pads hold the 5 mm plate's edge above p3 (their tips
    # finger_clearance above it, the grasp frame FINGERTIP_BELOW above the tips: over the plate's top)
    ex = _planned(["p5", "p3"])
    depth, why = ex._grasp_depth("p2", _target(ex, "p2"))
    assert why == "" and depth == pytest.approx(0.005 - ex.p.finger_clearance - FINGERTIP_BELOW, abs=1e-6)
    # a plate thinner than MIN_GRASP_DEPTH + finger_clearance on flush mates has no collision-free grasp: reported
    ex.p = ExecParams(insertion="skill", finger_clearance=0.0025)
    depth, why = ex._grasp_depth("p2", _target(ex, "p2"))
    assert depth is None and "no collision-free grasp" in why


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """The collision pieces, cut once for every seed (cutting case_study_1's block, bolt and plate cold costs
    more than the run)."""
    return tmp_path_factory.mktemp("collision")


def _jam(seed: int, tmp_path, cache):
    """case_study_1 in-process, physics path: p5 on the jig by the arm, the bolt p1 put in by the scripted
    primitive (the set-up: the part that closes the path), then the plate p3 by the arm and the skill."""
    from sim.cell import Cell
    from sim.params import CellParams

    product, meshes = _export("case_study_1", tmp_path / "p")
    cell = Cell(CellParams(grasp_model="friction", part_collision="pieces", collision_cache=str(cache),
                           real_time=False, renderer="tiny"))
    try:
        ex = Executor(DirectPort(cell), product, meshes, ExecParams(insertion="skill", seed=seed))
        base = ex.start("p5", FIX)
        bolt = ex.scripted_step(1, "p1", "test set-up: the bolt first")
        plate = ex.step(2, "p3", "-y", FIX)
        left = cell.part_ids()
    finally:
        cell.close()
    return base, bolt, plate, left


def _check_jam(base, bolt, plate, left):
    assert base.success and not any(k.startswith(("grasp_constraint", "pose_truth", "placed")) for k in base.shortcuts)
    assert bolt.method == "scripted"
    # the plate stops on the bolt's head: the skill says jammed or found no seat (a force/contact verdict, not a
    # timeout), the hand stopped far above its seat, and the contact query names the head's part
    assert not plate.success
    assert plate.insertion in ("jammed", "not_found"), plate.note
    assert plate.blocked_by == ["p1"], plate.note
    assert "blocked by p1" in plate.note and "above its seat" in plate.note
    assert "p3" not in left  # taken back out and set aside, not left on the assembly
    assert not any(k.startswith(("join", "fasten", "in_hand_truth", "grasp_constraint")) for k in plate.shortcuts)


def test_wrong_order_jams_on_contact_and_names_the_blocking_part(tmp_path, cache):
    _check_jam(*_jam(0, tmp_path, cache))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_wrong_order_jams_in_every_seed(seed, tmp_path, cache):
    """With the default-suite seed 0: 5 of 5 seeds (tray presentation yaw and offset change with the seed)."""
    _check_jam(*_jam(seed, tmp_path, cache))
