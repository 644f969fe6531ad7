"""The executor's physics path over ROS: the cell_sim node in its own process (friction grasps, collision pieces),
the executor in this one over RosPort, as ``arcell up --scenario NAME --physics`` runs it.

motor_plate_bolts as ``arcell bench build`` plans it (the sequence planner's core, the scenario's repair and
Algorithm 1's fixing plan): the plate is located by the camera arm's hand-eye look over ROS (camera frames on
request from the camera topic, arcell.cell.locator.PocketLocator), picked by friction and put on the jig by the
arm; then the motor: the sub-assembly (the plate) lowered onto it by the compliant skill, which runs in cell_sim's
arm controller (sim.controller) on the wrist wrench, not in this process."""

from __future__ import annotations

import pytest

from arcell.params import PARAMS_DIR
from tests.ros.graph import start_node, stop

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(1500)]

PRODUCT = "motor_plate_bolts"
OPEN_FINGER_REACH = 0.0084  # m: the open Panda fingers' lowest point below the grasp frame (their links' bounding boxes)


def _plan(tmp_path):
    from arcell.cell.scenario import _execution_plan, _export
    from arcell.planning.planner import SequencePlanner, SequencePlannerParams

    planner = SequencePlanner(SequencePlannerParams(product=PRODUCT))
    ok, msg = planner.plan(warm_start=False)
    assert ok, msg
    product, meshes = _export(PRODUCT, tmp_path / "product")
    order, dirs, _info, fixing = _execution_plan(product, planner.data, [])
    return product, meshes, order, dirs, fixing["steps"]


def test_the_plate_is_put_on_the_jig_and_lowered_onto_the_motor_by_the_arms_over_ros(tmp_path):
    from arcell.cell import assembly as asm
    from arcell.cell.executor import ExecParams, Executor
    from arcell.cell.locator import PocketLocator
    from arcell_nodes.cell_link import CellLink, RosPort

    product, meshes, order, dirs, fix = _plan(tmp_path)
    assert order[:2] == ["plate", "motor"], order  # the plan the in-process bench build runs
    proc = start_node("cell_sim", tmp_path / "logs", params_file=PARAMS_DIR / "cell_sim.yaml",
                      params={"grasp_model": "friction", "part_collision": "pieces",
                              "collision_cache": str(tmp_path / "collision"), "real_time": "false",
                              "camera_rate_hz": 0.0, "clock_rate_hz": 25.0})
    link = CellLink(node_name="test_cell_physics")
    locate = None
    try:
        port = RosPort(link)
        link.sim_time(timeout=120.0)  # the node is up
        assert port.grasp_model() == "friction"
        params = ExecParams(insertion="skill", seed=0)
        locate = PocketLocator(port, product, lift=params.lift, camera_arm=params.camera_arm)
        ex = Executor(port, product, meshes, params, locate=locate)

        rec = ex.start(order[0], fix[0])
        # the plate: located by the hand-eye look (frames over ROS), picked by friction, put on the bed by the arm
        assert rec.success and rec.method == "arm" and rec.shortcuts == [], (rec.shortcuts, rec.note)
        assert locate.looks and locate.looks[-1]["found"], locate.looks
        # by the truth (scoring only): the plate where the plan put it on the bed (the frame the executor believes)
        planned = ex.state.T_world_product @ product.part("plate").pose
        e_mm, e_deg = asm.pose_error(port.part_pose("plate"), planned)
        assert e_mm <= 2.0 and e_deg <= 2.0, (e_mm, e_deg)

        # the motor: the plate carried aside, the motor put on the bed, the plate lowered over its shaft by the
        # skill in cell_sim's controller; by the arms, no teleport
        rec2 = ex.step(1, order[1], dirs[1], fix[0])  # step k takes fixing step k - 1 (bench build, the scenario)
        print(f"plate: {e_mm:.2f} mm / {e_deg:.2f} deg from its planned pose on the bed; motor: {rec2.method} "
              f"{rec2.success} {rec2.insertion} {rec2.seated_depth_mm} mm deep, {rec2.shortcuts} "
              f"{rec2.position_error_mm} mm / {rec2.angle_error_deg} deg; {rec2.note}")
        # the skill's outcome, from cell_sim's controller: the plate's bore all the way down the motor's 21 mm shaft
        assert rec2.insertion == "seated" and rec2.seated_depth_mm >= 20.0, rec2.note
        kinds = {k.split(":", 1)[0] for k in rec2.shortcuts}
        assert not {"rebase", "placed", "pose_truth"} & kinds, rec2.shortcuts  # the arms did the rebase itself
        # Not asserted: the step's success. In 2 of 4 runs here it was arm-built within 2 mm / 2 deg (0.03 mm /
        # 0.38 deg, 0.12 mm / 1.06 deg); in one the jig did not hold the motor after the seat and the step went on
        # scripted (arm_hold, refix), in one the plate rested 25 deg tilted on the motor after the seat: the flat-out
        # cell steps an uncounted number of physics steps between two commands, so runs differ (the seat's outcome
        # after the skill is the executor's business, not this port's)
    finally:
        if locate is not None:
            locate.close()
        link.close()
        stop(proc)


def test_ros_port_reads_the_wrist_and_fingers_from_topics_and_runs_the_skill_in_cell_sim(tmp_path):
    """Every physics method of RosPort against a cell_sim node with friction grasps (no parts): the finger opening
    from /cell/joint_states, the wrench from /cell/<arm>/wrench, a servo target, a camera frame on request, and the
    skill run by cell_sim's controller: open fingers driven down onto the table stop on it, at the force limit."""
    import numpy as np

    from arcell.cell.executor import FINGERTIP_BELOW, run_insert
    from arcell.cell.graph import LinkError
    from arcell.cell.skills import InsertParams
    from arcell_nodes.cell_link import CellLink, RosPort

    proc = start_node("cell_sim", tmp_path / "logs", params_file=PARAMS_DIR / "cell_sim.yaml",
                      params={"grasp_model": "friction", "real_time": "false", "camera_rate_hz": 0.0,
                              "clock_rate_hz": 25.0})
    link = CellLink(node_name="test_ros_port_physics")
    try:
        port = RosPort(link)
        link.sim_time(timeout=120.0)
        assert port.grasp_model() == "friction"
        port.gripper("left", False)
        assert port.gripper_width("left") == pytest.approx(0.08, abs=0.003)  # open: 2 x 40 mm
        assert np.allclose(port.wrench("left"), 0.0)  # an empty hand in the air touches nothing
        spot = np.array([0.45, 0.12, 0.0])  # bare table (top at z = 0) under the left arm, clear of the jig and tray
        down = np.diag([1.0, -1.0, -1.0, 1.0])
        down[:3, 3] = spot + [0.0, 0.0, 0.03]
        far = down.copy()
        far[:3, 3] = [2.0, 0.0, 0.5]
        assert port.move("left", far) is False  # out of reach: a failed move, as in-process, not a LinkError
        assert port.move("left", down)
        above = down.copy()
        above[2, 3] += 0.01
        port.servo("left", above)
        port.wait(0.5)
        assert port.ee_pose("left")[2, 3] == pytest.approx(above[2, 3], abs=0.002)
        port.servo("left", down)
        port.wait(0.5)
        K, T_cam = port.camera("hand_eye")
        assert K[0, 0] == pytest.approx(615.0) and T_cam.shape == (4, 4)
        img = port.image("hand_eye")
        assert img.shape == (480, 640, 3) and img.dtype == np.uint8 and img.std() > 1.0
        # bad goals: refused with the reason, and the node serves on
        with pytest.raises(LinkError, match="unknown skill_params"):
            link.cmd("skill_insert", arm="left", entry=spot.tolist(), axis=[0, 0, -1], tip_offset=0.01,
                     skill_params={"depht": 0.01})
        with pytest.raises(LinkError, match="axis must not be zero"):
            link.cmd("skill_insert", arm="left", entry=spot.tolist(), axis=[0, 0, 0], tip_offset=0.01)
        t0 = port.sim_time()
        res, touched = run_insert(port, "left", spot, np.array([0.0, 0.0, -1.0]), FINGERTIP_BELOW,
                                  InsertParams(search_radius=0.0006, timeout=5.0))
        p = InsertParams()
        assert res.outcome == "jammed" and res.peak_force > p.max_force, res
        assert touched == set()
        # the open fingers stopped on the table: the grasp frame their reach above it (OPEN_FINGER_REACH, less what
        # the contact gives at the force limit: 1 mm in-process)
        assert port.ee_pose("left")[2, 3] == pytest.approx(OPEN_FINGER_REACH, abs=0.002)
        assert port.sim_time() - t0 >= res.duration > 0.3  # it approached 2 cm at 10 mm/s at most
        # the arm holds the skill's last target, below the table top: the table pushes the hand up. In world axes
        # (the topic's hand frame has z down: RosPort turns it by the hand's pose)
        assert port.wrench("left")[2] > p.contact_force
        assert link.cmd("skill_status")["state"] == "done"
    finally:
        link.close()
        stop(proc)
