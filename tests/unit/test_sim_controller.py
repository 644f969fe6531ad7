"""The arm's controller in the simulator (sim/controller.py) and its /cell/command ops (sim/commands.py): the
insertion skill run lock-step with someone else's physics stepping is the same run, step for step, as the skill
stepping the cell itself; bad goals are refused with a reason; a run can be cancelled."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from arcell.cell.skills import CellArm, InsertParams, insert
from sim.cell import Cell
from sim.commands import CommandServer
from sim.controller import SkillController, insert_params_from_dict, result_from_dict, result_to_dict
from sim.params import CellParams

SPOT = np.array([0.45, 0.12, 0.0])  # bare table under the left arm (its top at z = 0), clear of the jig and tray
FINGERTIPS = 0.0074  # m the open fingertips reach below the grasp frame (arcell.cell.executor.FINGERTIP_BELOW)
# a guarded approach from 30 mm onto the table with open fingers: contact, then the force limit (the table does not
# give): 2.4 s of sim time
PARAMS = InsertParams(search_radius=0.0006, timeout=5.0)


def _cell() -> Cell:
    cell = Cell(CellParams(renderer="tiny", grasp_model="friction", real_time=False))
    down = np.diag([1.0, -1.0, -1.0, 1.0])
    down[:3, 3] = SPOT + [0.0, 0.0, 0.03]
    cell.set_arm_positions("left", cell.arm_ik("left", down))
    cell.servo_ee("left", down)
    cell.step(100)
    return cell


def _step_until_done(cell: Cell, ctl: SkillController, limit: int = 20000) -> int:
    n = 0
    while ctl.busy and n < limit:
        ctl.before_step()
        cell.step(1)
        n += 1
    return n


def test_the_controller_runs_the_skill_step_for_step_as_the_skill_stepping_the_cell():
    cell = _cell()
    try:
        t0 = cell.time_s
        direct = insert(CellArm(cell, "left"), SPOT, np.array([0.0, 0.0, -1.0]), FINGERTIPS, PARAMS)
        direct_steps = cell.steps
        direct_sim_s = cell.time_s - t0
    finally:
        cell.close()
    cell = _cell()
    try:
        ctl = SkillController(cell)
        steps0 = cell.steps
        ctl.start("left", SPOT, [0.0, 0.0, -1.0], FINGERTIPS, PARAMS)
        n = _step_until_done(cell, ctl)
        st = ctl.status()
        assert st["state"] == "done" and st["error"] is None, st
        res = result_from_dict(st["result"])
        # the same pybullet calls in the same order: the same numbers, not just the same verdict
        assert res.outcome == direct.outcome == "jammed", (res, direct)
        assert res.peak_force == direct.peak_force and res.duration == direct.duration
        assert res.depth == direct.depth and res.phases == direct.phases
        assert steps0 + n - 1 == direct_steps  # the last step ran after the skill had ended
        assert direct_sim_s > 0.5  # the run had an approach: the test is not of an instant refusal
    finally:
        cell.close()


def test_a_goal_is_checked_before_anything_moves_and_one_runs_at_a_time():
    cell = _cell()
    try:
        ctl = SkillController(cell)
        with pytest.raises(ValueError, match="unknown arm"):
            ctl.start("middle", SPOT, [0, 0, -1.0], FINGERTIPS, PARAMS)
        with pytest.raises(ValueError, match="axis must not be zero"):
            ctl.start("left", SPOT, [0, 0, 0.0], FINGERTIPS, PARAMS)
        with pytest.raises(ValueError, match="3 finite numbers"):
            ctl.start("left", [0, float("nan"), 0], [0, 0, -1.0], FINGERTIPS, PARAMS)
        with pytest.raises(ValueError, match="unknown part"):
            ctl.start("left", SPOT, [0, 0, -1.0], FINGERTIPS, PARAMS, watched="ghost")
        assert ctl.status()["state"] == "idle"
        ctl.start("left", SPOT, [0, 0, -1.0], FINGERTIPS, PARAMS)
        with pytest.raises(ValueError, match="running"):
            ctl.start("right", SPOT, [0, 0, -1.0], FINGERTIPS, PARAMS)
        for _ in range(30):  # part of the approach
            ctl.before_step()
            cell.step(1)
        assert ctl.status()["state"] == "running"
        assert ctl.cancel() and not ctl.busy
        st = ctl.status()
        assert st["state"] == "done" and st["result"] is None and st["error"] == "cancelled"
        assert not ctl.cancel()  # nothing running now
        ctl.before_step()  # a loop that goes on stepping is not blocked by an ended run
        cell.step(1)
    finally:
        cell.close()


def test_skill_params_travel_as_json_and_bad_ones_are_named():
    p = InsertParams(depth=0.02, seat_force=8.0, retries=2)
    back = insert_params_from_dict(json.loads(json.dumps(dataclasses.asdict(p))))
    assert back == p
    with pytest.raises(ValueError, match="unknown skill_params"):
        insert_params_from_dict({"depht": 0.02})
    with pytest.raises(ValueError, match="retries"):
        insert_params_from_dict({"retries": 1.5})
    with pytest.raises(ValueError, match="finite"):
        insert_params_from_dict({"depth": float("inf")})
    with pytest.raises(ValueError, match="seat_force"):  # InsertParams' own range check
        insert_params_from_dict({"seat_force": 100.0})


def test_the_command_ops_start_poll_and_cancel_the_skill():
    cell = _cell()
    try:
        srv = CommandServer(cell)
        assert srv.handle({"op": "skill_status"})["state"] == "idle"
        assert srv.handle({"op": "physics"}) == {"grasp_model": "friction", "part_collision": "hull",
                                                 "physics_hz": 240}
        d = srv.handle({"op": "hand_pose", "arm": "left"})
        T_he = np.linalg.inv(np.asarray(d["pose"])) @ np.asarray(d["ee"])
        assert 0.09 < np.linalg.norm(T_he[:3, 3]) < 0.12  # the grasp frame ~0.1 m out of the hand
        with pytest.raises(ValueError, match="tip_offset"):
            srv.handle({"op": "skill_insert", "arm": "left", "entry": SPOT.tolist(), "axis": [0, 0, -1]})
        with pytest.raises(ValueError, match="'entry' must be 3 finite numbers"):
            srv.handle({"op": "skill_insert", "arm": "left", "axis": [0, 0, -1], "tip_offset": FINGERTIPS})
        out = srv.handle({"op": "skill_insert", "arm": "left", "entry": SPOT.tolist(), "axis": [0, 0, -1],
                          "tip_offset": FINGERTIPS, "skill_params": dataclasses.asdict(PARAMS)})
        assert out["id"] == 1
        with pytest.raises(ValueError, match="servo refused"):
            srv.handle({"op": "servo", "arm": "left", "pose": cell.ee_pose("left").tolist()})
        _step_until_done(cell, srv.controller)
        st = srv.handle({"op": "skill_status"})
        assert st["state"] == "done" and st["result"]["outcome"] == "jammed"
        assert result_to_dict(result_from_dict(st["result"])) == st["result"]
        json.dumps(st)  # the answer travels as JSON
        # a servo target once the controller is free; a reset cancels a running skill
        srv.handle({"op": "servo", "arm": "left", "pose": cell.ee_pose("left").tolist()})
        srv.handle({"op": "skill_insert", "arm": "left", "entry": SPOT.tolist(), "axis": [0, 0, -1],
                    "tip_offset": FINGERTIPS})
        srv.reset()
        assert srv.handle({"op": "skill_status"})["error"] == "cancelled"
    finally:
        cell.close()
