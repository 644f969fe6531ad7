"""The cell's scene kept in a file and restored into a new Cell (sim/state.py), without ROS."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim.cell import Cell
from sim.commands import CommandServer
from sim.params import CellParams
from sim.state import SCHEMA, SceneStateFile
from tests.unit.test_sim_cell import _bar, _lift_box, _up


@pytest.fixture
def cells():
    made = []

    def new():
        c = Cell(CellParams(renderer="tiny"))
        made.append(c)
        return c, CommandServer(c)
    yield new
    for c in made:
        c.close()


def _scene(cell: Cell, cmd: CommandServer) -> None:
    """A base held by the evacuated jig with a cap fastened on it, a part in a tray holder, one anchored,
    the stage turned, the left arm moved, the right gripper closed on nothing."""
    top = cell.jig_top_pose()
    cell.spawn_part("base", _bar([0.04, 0.10, 0.02]), _up(top, 0.001), mass=0.2)
    cell.spawn_part("cap", _bar([0.03, 0.03, 0.01]), _up(top, 0.0215), mass=0.05)
    cell.spawn_part("spare", _bar([0.02, 0.02, 0.04]), cell.tray_slot_pose(0), mass=0.05)
    cell.spawn_part("block", _bar([0.05, 0.05, 0.05]), cell.tray_slot_pose(2), mass=0.3)
    cell.step(120)
    cell.set_vacuum(True)
    for op in ({"op": "set_base", "part": "base"}, {"op": "fasten", "part": "cap", "to": "base"},
               {"op": "hold_in_tray", "part": "spare"}):
        cmd.handle(op)
    cell.anchor_part("block")
    cell.set_stage_angle(0.7)
    q = np.array(cell.params.arm_home)
    q[0] += 0.3
    cell.set_arm_positions("left", q)
    cell.set_gripper("right", True)
    cell.step(240)


def _restore(new, path):
    cell, cmd = new()
    report = SceneStateFile(path).restore(cell, cmd)
    return cell, cmd, report


def test_a_saved_scene_comes_back_in_a_new_cell_and_stays_put(cells, tmp_path):
    cell, cmd = cells()
    _scene(cell, cmd)
    keeper = SceneStateFile(tmp_path / "cell.state.json")
    keeper.save(cell, cmd.assembly)
    state = json.loads(keeper.path.read_text())
    assert state["schema"] == SCHEMA and not list(tmp_path.glob(".*tmp*"))  # written beside, then renamed
    poses = {pid: cell.part_pose(pid) for pid in cell.part_ids()}
    q_left = cell.arm_positions("left")

    new, new_cmd, report = _restore(cells, keeper.path)
    assert not report.error and not report.failed and report.dropped == []
    assert new.part_ids() == ["base", "cap", "spare", "block"] == report.parts
    # a pose is saved to 1e-9 (rounded in the JSON) and rebuilt through the part's COM offset: float error only
    for pid, T in poses.items():
        np.testing.assert_allclose(new.part_pose(pid), T, atol=1e-6)
        assert new.part_mass(pid) == pytest.approx(cell.part_mass(pid))
        assert np.linalg.norm(new.part_velocity(pid)[0]) == 0.0
    assert new.time_s == pytest.approx(cell.time_s) and new.steps == cell.steps
    assert new.vacuum and new.held_parts() == ["base"] == report.held
    assert new_cmd.assembly.members == ["base", "cap"] and report.fastened == ["cap"]
    assert sorted(new_cmd.assembly.holders) == ["spare"] and new.anchored_parts() == ["block"]
    assert new.stage_target == 0.7 and new.stage_angle() == pytest.approx(cell.stage_angle(), abs=1e-9)
    np.testing.assert_allclose(new.arm_positions("left"), q_left, atol=1e-9)
    assert new.gripper_closed("right") and not new.gripper_closed("left")

    # what holds them holds: a second of physics moves no part more than the resting jitter of the old cell
    # (the jammed bed, the fastener, the holder, the anchor: the 1 mm of the issue)
    new.step(240)
    cell.step(240)
    for pid, T in poses.items():
        assert np.linalg.norm(new.part_pose(pid)[:3, 3] - T[:3, 3]) < 1e-3, pid
        assert np.linalg.norm(new.part_pose(pid)[:3, 3] - cell.part_pose(pid)[:3, 3]) < 1e-3, pid
    assert new.held_parts() == ["base"]


def test_a_grasp_in_progress_is_reported_dropped_and_not_remade(cells, tmp_path):
    cell, cmd = cells()
    _lift_box(cell, 0.05)
    assert cell.grasped_part("right") == "box"
    keeper = SceneStateFile(tmp_path / "s.json")
    keeper.save(cell, cmd.assembly)
    new, _, report = _restore(cells, keeper.path)
    assert report.dropped == ["right arm: grasp of box (gripper open, the part where it was)"]
    assert "dropped by the restart" in report.summary()
    np.testing.assert_allclose(new.part_pose("box"), cell.part_pose("box"), atol=1e-6)
    assert not new.gripper_closed("right")
    new.step(240)
    assert new.grasped_part("right") is None and new.part_pose("box")[2, 3] < 0.03  # it fell: dropped


def test_structure_changes_save_at_once_poses_at_the_rate(cells, tmp_path):
    cell, cmd = cells()
    keeper = SceneStateFile(tmp_path / "s.json", rate_hz=5.0)
    assert keeper.tick(cell, cmd.assembly, now=100.0)  # the first tick saves
    assert not keeper.tick(cell, cmd.assembly, now=100.1)  # nothing changed, within the period
    cell.spawn_part("p", _bar([0.02, 0.02, 0.02]), cell.tray_slot_pose(1), mass=0.05)
    assert keeper.tick(cell, cmd.assembly, now=100.11)  # a new part: at once
    assert [p["id"] for p in keeper.load()["parts"]] == ["p"]
    assert not keeper.tick(cell, cmd.assembly, now=100.2)
    assert keeper.tick(cell, cmd.assembly, now=100.32)  # a period (0.2 s) after the last save
    assert (keeper.saves, keeper.structure_saves) == (3, 2)
    cmd.handle({"op": "hold_in_tray", "part": "p"})
    assert keeper.tick(cell, cmd.assembly, now=100.33)
    cell.remove_part("p")
    cmd.part_removed("p")
    assert keeper.tick(cell, cmd.assembly, now=100.34) and keeper.load()["parts"] == []
    # one mesh file per mesh, written once
    assert len(list((tmp_path / "s.json.meshes").glob("*.npz"))) == 1


def test_a_bad_state_file_leaves_an_empty_cell_that_works(cells, tmp_path):
    path = tmp_path / "s.json"
    path.write_text("{not json")
    cell, cmd, report = _restore(cells, path)
    assert "not JSON" in report.error and cell.part_ids() == []
    path.write_text(json.dumps({"schema": "something/9"}))
    assert "not an arcell.cell_state/1 file" in _restore(cells, path)[2].error
    assert _restore(cells, tmp_path / "none.json")[2] is None  # no file: nothing to restore

    # a part whose mesh file is gone is skipped with the reason; the others come back
    src, src_cmd = cells()
    src.spawn_part("a", _bar([0.02, 0.02, 0.02]), src.tray_slot_pose(0), mass=0.05)
    src.spawn_part("b", _bar([0.03, 0.02, 0.02]), src.tray_slot_pose(1), mass=0.05)
    keeper = SceneStateFile(path)
    keeper.save(src, src_cmd.assembly)
    gone = next(p for p in keeper.load()["parts"] if p["id"] == "b")["mesh"]
    (tmp_path / "s.json.meshes" / gone).unlink()
    cell, cmd, report = _restore(cells, path)
    assert report.parts == ["a"] and list(report.failed) == ["b"] and cell.part_ids() == ["a"]
    cell.step(10)


def test_cell_params_take_a_state_file_and_check_the_rate():
    assert CellParams().state_file == ""
    with pytest.raises(ValueError, match="state_rate_hz"):
        CellParams(state_rate_hz=0.0)


def test_a_sliding_jig_comes_back_where_it_slid(tmp_path):
    P = CellParams(renderer="tiny", jig_fixed=False)
    cell = Cell(P)
    new = Cell(P)
    try:
        cmd = CommandServer(cell)
        pos, quat = cell.client.getBasePositionAndOrientation(cell.jig)
        cell.client.resetBasePositionAndOrientation(cell.jig, [pos[0] + 0.05, pos[1], pos[2]], quat)  # slid 5 cm
        cell.spawn_part("p", _bar([0.03, 0.08, 0.02]), _up(cell.jig_top_pose(), 0.001), mass=0.1)
        cell.step(120)
        cell.set_vacuum(True)
        keeper = SceneStateFile(tmp_path / "s.json")
        keeper.save(cell, cmd.assembly)
        report = keeper.restore(new, CommandServer(new))
        assert not report.error and report.held == ["p"]
        np.testing.assert_allclose(new.jig_top_pose(), cell.jig_top_pose(), atol=1e-6)
        new.step(120)
        assert np.linalg.norm(new.part_pose("p")[:3, 3] - cell.part_pose("p")[:3, 3]) < 1e-3
    finally:
        cell.close()
        new.close()
