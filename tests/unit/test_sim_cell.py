"""The PyBullet cell core (sim/cell.py) without ROS: stage, soft jig, arms, gripper, parts, cameras."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sim import names as sim_names
from sim.cell import Cell
from sim.params import CellParams


@pytest.fixture
def cell():
    c = Cell(CellParams(renderer="tiny"))
    yield c
    c.close()


def _bar(extents) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents)
    m.apply_translation([0, 0, extents[2] / 2])  # part frame at the middle of its bottom face
    return m


def _up(T, z):
    T = np.array(T, dtype=float)
    T[2, 3] += z
    return T


def test_joint_names_match_the_message_contract():
    from arcell_msgs_py import names

    assert sim_names.ARMS == names.ARMS and sim_names.CAMERAS == names.CAMERAS
    assert sim_names.STAGE_JOINT == names.STAGE_JOINT
    for arm in names.ARMS:
        assert sim_names.arm_joint_names(arm) == names.arm_joint_names(arm)
        assert sim_names.finger_joint_names(arm) == names.finger_joint_names(arm)


def test_joint_state_covers_both_arms_and_the_stage(cell):
    js = cell.joint_state()
    assert js.names == tuple(sim_names.all_joint_names())
    assert js.positions.shape == js.velocities.shape == (19,)
    np.testing.assert_allclose(js.positions[:7], cell.params.arm_home, atol=1e-6)


def test_stage_turns_to_the_commanded_angle_at_its_speed_limit(cell):
    cell.set_stage_angle(1.2)
    cell.step(int(0.5 * 240))
    assert 0.3 < cell.stage_angle() < 0.5 + 0.05  # 1 rad/s limit
    cell.step(int(1.5 * 240))
    assert cell.stage_angle() == pytest.approx(1.2, abs=0.01)
    R = cell.stage_top_pose()[:3, :3]
    assert np.arctan2(R[1, 0], R[0, 0]) == pytest.approx(1.2, abs=0.01)
    with pytest.raises(ValueError, match="finite"):
        cell.set_stage_angle(float("nan"))
    assert cell.stage_target == 1.2


def test_a_part_on_the_turntable_turns_with_it(cell):
    cell.spawn_part("box", _bar([0.04, 0.04, 0.04]), _up(cell.stage_top_pose() @ _tx(0.05), 0.002), mass=0.1)
    cell.step(60)
    p0 = cell.part_pose("box")[:3, 3] - cell.stage_top_pose()[:3, 3]
    cell.set_stage_angle(np.pi / 2)
    cell.step(480)
    p1 = cell.part_pose("box")[:3, 3] - cell.stage_top_pose()[:3, 3]
    assert np.degrees(np.arctan2(p1[1], p1[0]) - np.arctan2(p0[1], p0[0])) == pytest.approx(90, abs=5)


def _tx(x):
    T = np.eye(4)
    T[0, 3] = x
    return T


def test_a_part_dropped_on_the_vented_jig_settles_into_it(cell):
    top = cell.jig_top_pose()
    cell.spawn_part("bar", _bar([0.03, 0.12, 0.03]), _up(top, 0.02), mass=0.2)
    cell.step(240)
    p0 = cell.part_pose("bar")
    cell.step(120)
    # at rest: the soft contact jitters by micrometres only
    assert np.linalg.norm(cell.part_pose("bar")[:3, 3] - p0[:3, 3]) < 2e-4
    sink = top[2, 3] - cell.part_pose("bar")[2, 3]
    assert 0.0005 < sink < 0.006  # sank into the compliant bed, not through it
    assert abs(cell.part_pose("bar")[0, 3] - top[0, 3]) < 0.005


def _held_after_push(cell, extents, force, height) -> tuple[bool, float]:
    top = cell.jig_top_pose()
    cell.spawn_part("p", _bar(extents), _up(top, 0.001), mass=0.2)
    cell.step(120)
    cell.set_vacuum(True)
    assert cell.held_parts() == ["p"]
    T0 = cell.part_pose("p")
    cell.push("p", [force, 0, 0], T0[:3, 3] + [-extents[0] / 2, 0, height], duration=0.5)
    cell.step(150)
    moved = float(np.linalg.norm(cell.part_pose("p")[:3, 3] - T0[:3, 3]))
    return "p" in cell.held_parts(), moved


def test_vacuum_holds_both_postures_under_a_small_push(cell):
    assert _held_after_push(cell, [0.03, 0.03, 0.12], 1.0, 0.10) == (True, pytest.approx(0.0, abs=1e-3))
    cell.reset()
    assert _held_after_push(cell, [0.03, 0.12, 0.03], 1.0, 0.02) == (True, pytest.approx(0.0, abs=1e-3))


def test_a_larger_push_dislodges_the_tall_posture_but_not_the_low_wide_one(cell):
    held, moved = _held_after_push(cell, [0.03, 0.03, 0.12], 10.0, 0.10)
    assert not held and moved > 0.02 and cell.dislodged_parts() == {"p": "tip"}
    cell.reset()
    held, moved = _held_after_push(cell, [0.03, 0.12, 0.03], 10.0, 0.02)
    assert held and moved < 1e-3


def test_venting_releases_and_the_vented_jig_does_not_hold(cell):
    cell.spawn_part("p", _bar([0.03, 0.12, 0.03]), _up(cell.jig_top_pose(), 0.001), mass=0.2)
    cell.step(120)
    cell.set_vacuum(True)
    cell.set_vacuum(False)
    assert not cell.vacuum and cell.held_parts() == []
    T0 = cell.part_pose("p")
    cell.push("p", [10.0, 0, 0], T0[:3, 3] + [-0.015, 0, 0.02], duration=0.3)
    cell.step(100)
    assert np.linalg.norm(cell.part_pose("p")[:3, 3] - T0[:3, 3]) > 0.01


def test_spawn_rejects_bad_meshes_ids_and_poses(cell, tmp_path):
    with pytest.raises(ValueError, match="not found"):
        cell.spawn_part("a", str(tmp_path / "missing.stl"), np.eye(4))
    bad = tmp_path / "corrupt.stl"
    bad.write_bytes(b"solid x\n facet garbage \x00\x01\x02")
    with pytest.raises(ValueError):
        cell.spawn_part("a", str(bad), np.eye(4))
    with pytest.raises(ValueError, match="NaN"):
        cell.spawn_part("a", _bar([0.02] * 3), np.full((4, 4), np.nan))
    good = tmp_path / "cube.stl"
    _bar([0.02] * 3).export(good)
    cell.spawn_part("a", str(good), _up(np.eye(4), 0.3), mass=0.05)
    with pytest.raises(ValueError, match="exists"):
        cell.spawn_part("a", str(good), np.eye(4))
    assert cell.part_ids() == ["a"]
    np.testing.assert_allclose(cell.part_pose("a")[:3, 3], [0, 0, 0.3], atol=1e-6)
    cell.remove_part("a")
    with pytest.raises(ValueError, match="unknown part"):
        cell.remove_part("a")


def test_a_flat_fixed_mesh_spawns_without_a_numpy_warning(cell):
    """A marker's printed cells are a flat sheet: no volume, so no division by it (was a RuntimeWarning)."""
    import warnings

    sheet = trimesh.Trimesh([[0, 0, 0], [0.02, 0, 0], [0.02, 0.02, 0], [0, 0.02, 0]], [[0, 1, 2], [0, 2, 3]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cell.spawn_part("sheet", sheet, _up(np.eye(4), 0.1), fixed=True)
        cell.spawn_part("cube", _bar([0.02] * 3), _up(np.eye(4), 0.3))
    assert cell.part_ids() == ["sheet", "cube"]


def test_ik_reaches_a_pose_and_the_arm_moves_there(cell):
    T = cell.ee_pose("right")
    T[:3, 3] = [0.45, -0.25, 0.25]
    q = cell.arm_ik("right", T)
    assert np.linalg.norm(cell.fk("right", q)[:3, 3] - T[:3, 3]) < 1e-3
    assert cell.move_arm_to("right", T)
    assert np.linalg.norm(cell.ee_pose("right")[:3, 3] - T[:3, 3]) < 0.005
    R_err = cell.ee_pose("right")[:3, :3].T @ T[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 2.0


def test_trajectories_are_validated_and_followed(cell):
    names = cell.arms["left"].joint_names
    with pytest.raises(ValueError, match="unknown joint"):
        cell.follow_trajectory("left", ["right_panda_joint1"], [[0.0]], [1.0])
    with pytest.raises(ValueError, match="positions must be"):
        cell.follow_trajectory("left", names, [[0.0] * 6], [1.0])
    with pytest.raises(ValueError, match="NaN"):
        cell.follow_trajectory("left", names[:1], [[float("nan")]], [1.0])
    with pytest.raises(ValueError, match="one time per waypoint"):
        cell.follow_trajectory("left", names[:1], [[0.1], [0.2]], [1.0])
    with pytest.raises(ValueError, match="unknown arm"):
        cell.follow_trajectory("middle", names[:1], [[0.1]], [1.0])
    cell.follow_trajectory("left", names[:1], [[0.4]], [0.5])
    cell.step(240)
    assert cell.arm_positions("left")[0] == pytest.approx(0.4, abs=0.01)
    assert not cell.trajectory_active("left")


def _lift_box(c: Cell, mass: float) -> tuple[float, float, float]:
    """Grasp a 30 mm box from above with the right hand, lift it 12 cm: (width while held, box height
    after the lift, world z force at the wrist once still)."""
    xy = np.array([0.45, -0.15])
    T = np.eye(4)
    T[:2, 3] = xy
    c.spawn_part("box", _bar([0.03, 0.03, 0.05]), T, mass=mass)
    c.step(30)
    down = np.diag([1.0, -1.0, -1.0, 1.0])  # approach straight down
    down[:3, 3] = [*xy, 0.12]
    assert c.move_arm_to("right", down)
    down[2, 3] = 0.03
    assert c.move_arm_linear("right", down, speed=0.2)
    c.set_gripper("right", True)
    c.step(120)
    width = c.gripper_width("right")
    down[2, 3] = 0.15
    c.move_arm_linear("right", down, speed=0.1)
    c.step(120)
    return width, c.part_pose("box")[2, 3], c.wrench_world("right")[2]


def test_gripper_grasps_lifts_and_releases_a_part(cell):
    # the default 'constraint' grasp: the part is fixed to the hand once both fingers touch it
    _, z, _ = _lift_box(cell, 0.05)
    assert cell.grasped_part("right") == "box" and z > 0.08
    cell.set_gripper("right", False)
    cell.step(240)
    assert cell.grasped_part("right") is None and cell.part_pose("box")[2, 3] < 0.03


@pytest.mark.parametrize("finger_friction, held", [(1.2, True), (0.05, False)])
def test_a_friction_grasp_holds_by_friction_alone_and_the_wrist_feels_the_weight(finger_friction, held):
    # 0.5 kg (4.9 N) squeezed at 40 N per finger: friction 1.2 x 0.8 (pad x part) holds up to 77 N,
    # 0.05 x 0.8 only 3.2 N, so it slips out; no constraint joins hand and part either way
    c = Cell(CellParams(renderer="tiny", grasp_model="friction", finger_friction=finger_friction))
    try:
        constraints = c.client.getNumConstraints()
        width, z, fz = _lift_box(c, 0.5)
        assert c.client.getNumConstraints() == constraints
        if held:
            # the fingers stop on the 30 mm box, held off it by Bullet's collision margins (part hull and
            # finger mesh: 0.8 mm a side measured here), less the contact slop
            assert 0.0295 < width < 0.0325, width
            assert c.grasped_part("right") == "box" and z > 0.1
            # the part hangs from the pads: the wrist carries its weight (solver residual: a few %)
            assert fz == pytest.approx(-0.5 * 9.81, rel=0.03)
            c.set_gripper("right", False)
            c.step(240)
            assert c.grasped_part("right") is None and c.part_pose("box")[2, 3] < 0.03
            assert np.array_equal(c.wrench("right"), np.zeros(6))  # nothing touches the hand
        else:
            assert c.grasped_part("right") is None and z < 0.03 and abs(fz) < 1e-9
    finally:
        c.close()


def test_render_matches_the_camera_model(cell):
    cell.spawn_part("cube", _bar([0.05, 0.05, 0.05]), cell.jig_top_pose(), mass=0.1, rgba=[1, 0, 0, 1])
    cell.step(60)
    for cam in sim_names.CAMERAS:
        w, h, *_ = cell.intrinsics(cam)
        T_cam = cell.camera_pose(cam)
        R = T_cam[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    rgb, mask, depth = cell.render("overhead")
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert mask.shape == (480, 640) and mask.dtype == np.int32
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    body = cell.body_id("cube")
    assert cell.body_names()[body] == "cube"
    assert (mask == body).sum() > 200
    top_centre = cell.part_pose("cube") @ np.array([0, 0, 0.05, 1.0])
    u, v = cell.camera_model("overhead").project(cell.camera_pose("overhead"), top_centre[:3])[0]
    assert mask[int(round(v)), int(round(u))] == body
    assert rgb[int(v), int(u), 0] > 150 and rgb[int(v), int(u), 1] < 60
    z_cam = (np.linalg.inv(cell.camera_pose("overhead")) @ top_centre)[2]
    assert depth[int(round(v)), int(round(u))] == pytest.approx(z_cam, abs=0.005)


def test_a_render_mirror_reproduces_the_physics_cell(cell):
    cell.spawn_part("cube", _bar([0.05, 0.05, 0.05]), cell.stage_top_pose(), mass=0.1)
    cell.set_stage_angle(0.7)
    cell.follow_trajectory("right", cell.arms["right"].joint_names[:1], [[-0.4]], [0.5])
    cell.step(240)
    mirror = Cell(cell.params, render_only=True)
    try:
        mirror.apply_kinematic_state(cell.kinematic_state(), cell.part_specs())
        np.testing.assert_allclose(mirror.camera_pose("hand_eye"), cell.camera_pose("hand_eye"), atol=1e-9)
        np.testing.assert_allclose(mirror.part_pose("cube"), cell.part_pose("cube"), atol=1e-9)
        a = cell.render("overhead")[1] == cell.body_id("cube")
        b = mirror.render("overhead")[1] == mirror.body_id("cube")
        assert a.sum() > 100 and (a ^ b).sum() < 0.05 * a.sum()
    finally:
        mirror.close()


def test_params_are_validated():
    with pytest.raises(ValueError, match="renderer"):
        CellParams(renderer="vulkan")
    with pytest.raises(ValueError, match="physics_hz"):
        CellParams(physics_hz=5)
    with pytest.raises(ValueError, match="solver_iterations"):
        CellParams(solver_iterations=0)
    with pytest.raises(ValueError, match="arm_home"):
        CellParams(arm_home=[0.0] * 6)
    with pytest.raises(ValueError, match="camera_rate_hz"):
        CellParams(camera_rate_hz=float("nan"))


@pytest.mark.parametrize("extents, height, holds", [([0.03, 0.03, 0.12], 0.10, False), ([0.03, 0.12, 0.03], 0.02, True)])
def test_fig_4_9_a_gripper_push_moves_a_sliding_jig_only_when_the_part_holds(extents, height, holds):
    """Dissertation 4.6.4: push the fixed part 70 mm; success = the (free) jig moved >= 63 mm with it."""
    cell = Cell(CellParams(renderer="tiny", jig_fixed=False))
    try:
        top = cell.jig_top_pose()
        cell.spawn_part("p", _bar(extents), _up(top, 0.001), mass=0.2)
        cell.step(120)
        cell.set_vacuum(True)
        j0 = cell.jig_top_pose()[:3, 3]
        start = top[:3, 3] + [-extents[0] / 2 - 0.02, 0, height]
        cell.gripper_push("right", start, start + [0.09, 0, 0], speed=0.1)  # 20 mm to contact + 70 mm
        cell.step(60)
        jig_moved = np.linalg.norm(cell.jig_top_pose()[:3, 3] - j0)
        if holds:
            assert cell.held_parts() == ["p"] and jig_moved >= 0.063
        else:
            assert cell.dislodged_parts() == {"p": "tip"} and jig_moved < 0.063
    finally:
        cell.close()


def test_peak_contact_force_of_a_part_at_rest_is_its_weight_and_an_impact_is_more(cell):
    """The watched force sums the normal forces on the part from other bodies: at rest on the stage it
    carries exactly its weight (the solver's residual is a small fraction of it), and a drop adds impact."""
    m = 0.2
    T = _up(cell.stage_top_pose(), 0.0005)
    cell.spawn_part("box", _bar([0.04, 0.04, 0.02]), T, mass=m)
    cell.step(240)  # settled
    cell.watch_contacts("box")
    cell.step(120)
    w = m * 9.81
    # at rest the contact impulses cancel gravity every step; what is left is the solver's position
    # correction of the contact slop (a few 1e-3 of the weight), far below 5 %
    assert cell.peak_contact_force("box") == pytest.approx(w, rel=0.05)
    cell.set_part_pose("box", _up(T, 0.03))  # let it fall 3 cm
    cell.watch_contacts("box")
    cell.step(240)
    assert cell.peak_contact_force("box", stop=True) > 1.5 * w
    with pytest.raises(ValueError, match="not watched"):
        cell.peak_contact_force("box")


def test_limits_are_enforced_at_the_entry_points(cell):
    """Joint targets outside the URDF limits, a stage command beyond its range, a 46 m or a flat part, and a
    plan_move 10 m away are refused with the reason; nothing is commanded."""
    from sim.cell import STAGE_LIMIT_RAD
    from sim.commands import CommandServer

    arm = cell.arms["left"]
    names = arm.joint_names
    q_before = cell.arm_positions("left")
    for bad in (100.0, 1e30, float(arm.upper[5]) + 0.07):  # 0.07 rad past joint6's URDF limit (3.8223)
        with pytest.raises(ValueError, match=r"joint 'left_panda_joint6' target .* outside its URDF limits"):
            cell.follow_trajectory("left", [names[5]], [[bad]], [1.0])
    with pytest.raises(ValueError, match=r"left_panda_joint1.*outside its URDF limits"):
        cell.set_arm_positions("left", [-100.0] + list(q_before[1:]))
    with pytest.raises(ValueError, match="finger_joint1' target 0.5 m"):
        cell.follow_trajectory("left", arm.finger_names[:1], [[0.5]], [1.0])
    assert not cell.trajectory_active("left")
    np.testing.assert_allclose(cell.arm_positions("left"), q_before, atol=1e-9)
    cell.follow_trajectory("left", [names[5]], [[float(arm.upper[5])]], [0.5])  # at the limit: taken
    for bad in (1e308, -1e308, STAGE_LIMIT_RAD + 0.1):
        with pytest.raises(ValueError, match="beyond the turntable's range"):
            cell.set_stage_angle(bad)
    assert cell.stage_target == 0.0
    with pytest.raises(ValueError, match=r"part 'huge' is 46 m across.*is the mesh in mm"):
        cell.spawn_part("huge", _bar([46.0, 1.0, 1.0]), np.eye(4))
    flat = trimesh.Trimesh([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0.02, 0.02, 0]], [[0, 1, 2], [1, 3, 2]],
                           process=False)
    with pytest.raises(ValueError, match="part 'flat' has zero volume"):
        cell.spawn_part("flat", flat, np.eye(4))
    assert cell.part_ids() == []
    server = CommandServer(cell)
    T = cell.ee_pose("left")
    T[:3, 3] = [10.0, 0.0, 0.5]
    with pytest.raises(ValueError, match=r"10 m from the left arm's base, beyond its reach.*unreachable"):
        server.handle({"op": "plan_move", "arm": "left", "pose": T.tolist()})
    T[:3, 3] = [0.0, 0.0, 1.4]  # inside the crude bound, out of the arm's reach: the IK's miss says so
    with pytest.raises(ValueError, match=r"unreachable for the left arm: the best joint solution ends \d+ mm"):
        server.handle({"op": "plan_move", "arm": "left", "pose": T.tolist()})
    T[:3, 3] = [0.45, 0.25, 0.25]
    out = server.handle({"op": "plan_move", "arm": "left", "pose": T.tolist()})
    assert len(out["positions"]) == 1


def test_reading_a_peak_with_stop_ends_the_watch_through_the_command_server(cell):
    from sim.commands import CommandServer

    srv = CommandServer(cell)
    cell.spawn_part("box", _bar([0.04, 0.04, 0.02]), _up(cell.stage_top_pose(), 0.0005), mass=0.1)
    srv.handle({"op": "watch_contacts", "part": "box"})
    cell.step(60)
    assert srv.handle({"op": "peak_contact", "part": "box", "stop": True})["force_n"] > 0
    with pytest.raises(ValueError, match="not watched"):
        srv.handle({"op": "peak_contact", "part": "box"})


@pytest.mark.parametrize("diameter, length", [(0.004, 0.046), (0.008, 0.040)])
def test_a_friction_grasp_lifts_a_thin_steel_pin_and_reads_its_diameter(diameter, length):
    # case_study_1's 4 mm cross pin and the bolt's 8 mm shank, standing in a tray holder (a fixed constraint,
    # as sim.assembly's), squeezed 12 mm below the top at 40 N. Steel (7850 kg/m^3): 4.5 g and 15.8 g. The
    # fingers' box pads have no collision margin, so the width reads the diameter less the contact's
    # penetration (3.64 and 7.99 mm measured); within 1 mm. Before the fix one finger sank through the pin
    # and the fingers closed to 0.1 mm.
    import pybullet as p

    c = Cell(CellParams(renderer="tiny", grasp_model="friction", part_collision="pieces"))
    try:
        pin = trimesh.creation.cylinder(radius=diameter / 2, height=length, sections=32)
        mass = 7850.0 * np.pi * (diameter / 2) ** 2 * length
        slot = c.tray_slot_pose(0)
        T = _up(slot, 0.02 + length / 2)
        c.spawn_part("pin", pin, T, mass=mass)
        pos, quat = c.client.getBasePositionAndOrientation(c.body_id("pin"))
        holder = c.client.createConstraint(c.body_id("pin"), -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                                           childFrameOrientation=quat)
        constraints = c.client.getNumConstraints()
        grasp = np.diag([1.0, -1.0, -1.0, 1.0])  # straight down, closing along world y
        grasp[:3, 3] = T[:3, 3] + [0.0, 0.0, length / 2 - 0.012]
        assert c.move_arm_to("right", _up(grasp, 0.06))
        assert c.move_arm_linear("right", grasp, speed=0.05, tol=0.002)
        c.set_gripper("right", True)
        c.step(120)
        c.client.removeConstraint(holder)
        z0 = c.part_pose("pin")[2, 3]
        c.move_arm_linear("right", _up(grasp, 0.06), speed=0.05)
        c.step(120)
        width = c.gripper_width("right")
        assert c.client.getNumConstraints() == constraints - 1  # only the holder is gone: nothing joins hand and pin
        assert c.grasped_part("right") == "pin"
        assert c.part_pose("pin")[2, 3] - z0 == pytest.approx(0.06, abs=0.003)  # lifted with the hand
        assert diameter - 0.001 < width < diameter + 0.001, width
    finally:
        c.close()


def test_a_light_part_squeezed_on_a_low_strip_keeps_the_pads_out_with_more_solver_iterations():
    # motor_plate_bolts' bolts: two M3 bolts (5.5 mm heads 3 mm tall, 3 mm shanks 11 mm long) 24 mm apart, one
    # 2.35 g steel part, held in a tray holder and squeezed at 40 N across both heads (29.5 mm) with 1.5 mm of
    # the heads between the pads, 240 Hz. A 2.35 g part between two 0.1 kg fingers is a stiff problem for the
    # iterative contact solver: at pybullet's 50 iterations the pads sank 1.7 mm into the heads, slid over them
    # and closed to 0 (measured); the cell's solver_iterations lets it converge (1000: 29.4 mm)
    import pybullet as p

    heads = [trimesh.creation.cylinder(radius=0.00275, height=0.003, sections=32) for _ in range(2)]
    shanks = [trimesh.creation.cylinder(radius=0.0015, height=0.011, sections=32) for _ in range(2)]
    for k, x in enumerate((-0.012, 0.012)):
        heads[k].apply_translation([x, 0.0, 0.0015])
        shanks[k].apply_translation([x, 0.0, -0.0055])
    bolts = trimesh.util.concatenate(heads + shanks)
    c = Cell(CellParams(renderer="tiny", grasp_model="friction", part_collision="pieces", solver_iterations=1000))
    try:
        T = _up(c.tray_slot_pose(0), 0.02 + 0.011)
        c.spawn_part("bolts", bolts, T, mass=0.00235)
        pos, quat = c.client.getBasePositionAndOrientation(c.body_id("bolts"))
        c.client.createConstraint(c.body_id("bolts"), -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                                  childFrameOrientation=quat)
        grasp = np.diag([1.0, -1.0, -1.0, 1.0])
        grasp[:3, :3] = grasp[:3, :3] @ trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])[:3, :3]
        from arcell.cell.executor import FINGERTIP_BELOW
        grasp[:3, 3] = T[:3, 3] + [0.0, 0.0, 0.003 - 0.0015 + FINGERTIP_BELOW]  # the tips 1.5 mm below the tops
        assert abs(grasp[:3, 1] @ [1.0, 0.0, 0.0]) > 0.999  # closing along the bolts' line
        assert c.move_arm_to("right", _up(grasp, 0.06))
        assert c.move_arm_linear("right", grasp, speed=0.05, tol=0.002)
        c.set_gripper("right", True)
        c.step(240)
        assert 0.0295 - 0.001 < c.gripper_width("right") < 0.0295 + 0.001, c.gripper_width("right")
        assert c.grasped_part("right") == "bolts"
    finally:
        c.close()
