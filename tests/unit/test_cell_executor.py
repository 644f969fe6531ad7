"""The whole-cell executor's ROS-free parts: executable-order repair, the cell command server, a run in-process."""

from __future__ import annotations

import numpy as np
import pytest

from arcell.cell.executor import DirectPort, Executor
from arcell.cell.scenario import _execution_plan, _export
from arcell.cell.sequence import executable_order
from arcell.frames import DIRECTIONS, rot_z
from arcell.planning.relations import extract_relations
from arcell.products import load_product


@pytest.fixture(scope="module")
def cs1_relations():
    return extract_relations(load_product("case_study_1"))


def _check_executable(rel, order, dirs):
    ids = list(rel.ids)
    touch = np.asarray(rel.contact, bool) | (np.asarray(rel.C) > 0)
    for k in range(1, len(order)):
        i = ids.index(order[k])
        placed = [ids.index(p) for p in order[:k]]
        assert touch[i, placed].any(), f"{order[k]} touches nothing placed before it"
        assert all(rel.M[dirs[k]][i, j] for j in placed), f"{order[k]} collides along {dirs[k]}"


def test_repair_keeps_a_connected_feasible_order(cs1_relations):
    rel = cs1_relations
    # planned: a disconnected start (plate p2 then the pin p4, which touch nothing of each other)
    order = ["p2", "p4", "p3", "p5", "p1"]
    rep = executable_order(rel, order, ["-y"] * 5)
    assert rep.order[0] == "p2" and sorted(rep.order) == sorted(rel.ids)
    assert not rep.disconnected
    assert all(d in DIRECTIONS for d in rep.directions)
    _check_executable(rel, rep.order, rep.directions)
    assert rep.moved  # p4 had to wait


def test_repair_rejects_a_sequence_that_is_not_a_permutation(cs1_relations):
    with pytest.raises(ValueError):
        executable_order(cs1_relations, ["p1", "p2"], ["-y", "-y"])


def test_command_server_queries_primitives_and_bad_input(tmp_path):
    from sim.cell import Cell
    from sim.commands import CommandServer

    product, meshes = _export("motor_plate_bolts", tmp_path / "p")
    cell = Cell()
    try:
        srv = CommandServer(cell)
        T = cell.tray_slot_pose(0)
        T[2, 3] += 0.05
        pid = product.ids[0]
        srv.handle({"op": "spawn", "part": pid, "mesh": meshes[pid], "pose": T.tolist(), "hold": True})
        assert pid in srv.handle({"op": "part_ids"})["ids"]
        cell.step(48)
        assert np.allclose(srv.handle({"op": "part_pose", "part": pid})["pose"], T, atol=1e-3)  # held
        path = srv.handle({"op": "plan_move", "arm": "left", "pose": cell.ee_pose("left").tolist(),
                           "linear": True, "speed": 0.1})
        assert len(path["names"]) == 7 and path["duration"] > 0
        assert srv.handle({"op": "snapshot"})["png_b64"]
        for bad in ({"op": "nope"}, {"op": "part_pose", "part": "ghost"}, {"op": "ee_pose", "arm": "middle"},
                    {"op": "plan_move", "arm": "left", "pose": [[float("nan")] * 4] * 4},
                    {"op": "tray_slot", "index": 99}, {"op": "place_all", "poses": {}}):
            with pytest.raises(ValueError):
                srv.handle(bad)
        srv.part_removed(pid)
        cell.remove_part(pid)
        assert pid not in srv.handle({"op": "part_ids"})["ids"]
    finally:
        cell.close()


def _assemble_in_process(name: str, tmp_path):
    """Plan -> repair -> Algorithm 1 -> the arms on an in-process cell: (product, step records, final errors)."""
    from arcell.planning.planner import plan_product, plan_to_dict
    from sim.cell import Cell

    product, meshes = _export(name, tmp_path / "p")
    plan = plan_to_dict(plan_product(product))
    order, dirs, _, fixing = _execution_plan(product, plan, [])
    cell = Cell()
    try:
        ex = Executor(DirectPort(cell), product, meshes)
        recs = [ex.start(order[0], fixing["steps"][0])]
        for k in range(1, len(order)):
            recs.append(ex.step(k, order[k], dirs[k], fixing["steps"][k - 1]))
        final = ex.final_errors()
    finally:
        cell.close()
    assert sorted(final) == sorted(product.ids)
    return product, recs, final


def test_motor_plate_bolts_assembled_in_process_within_tolerance(tmp_path):
    """Plan -> repair -> Algorithm 1 -> the arms, in-process: every part within 2 mm / 2 deg at the end."""
    _, recs, final = _assemble_in_process("motor_plate_bolts", tmp_path)
    for part, (mm, deg) in final.items():
        assert mm <= 2.0 and deg <= 2.0, (part, mm, deg, [r.note for r in recs])
    assert all(r.success for r in recs), [(r.part, r.note) for r in recs]


@pytest.mark.slow
def test_belt_drive_long_shaft_assembled_in_process_within_tolerance(tmp_path):
    """33 parts with re-fixes, new bases, the belt, arm holds and the long shaft that would reach into
    the jig's bed in Algorithm 1's posture: every step passes, every part within 2 mm / 2 deg."""
    _, recs, final = _assemble_in_process("belt_drive_long_shaft", tmp_path)
    bad = {p: e for p, e in final.items() if e[0] > 2.0 or e[1] > 2.0}
    assert not bad, (bad, [(r.part, r.note) for r in recs if not r.success])
    assert all(r.success for r in recs), [(r.part, r.note) for r in recs if not r.success]
    shaft = next(r for r in recs if r.part == "output_shaft")
    assert shaft.arm_hold and "into the bed" in shaft.note


def test_an_unseen_part_is_looked_at_again_and_never_picked_at_a_nominal_pose(tmp_path):
    """The pick aims at what the locator found: a part missed on the first look gets a second look, and one
    missed on both is not picked (no nominal-pose fallback): its step fails and says why; nothing is labelled
    a detection that was not one."""
    from arcell.planning.planner import plan_product, plan_to_dict
    from sim.cell import Cell

    product, meshes = _export("motor_plate_bolts", tmp_path / "p")
    plan = plan_to_dict(plan_product(product))
    order, dirs, _, fixing = _execution_plan(product, plan, [])
    second, unseen = order[1], order[2]
    calls, hand_y = [], []

    turns = []

    def locate(part_id, slot, T_tray, look=0):  # a stand-in detector: sees `second` on its second look only
        calls.append((part_id, look))
        hand_y.append(float(cell.ee_pose("left")[1, 3]))
        if look == 1:  # the holder turned the part before the second look: the cell has it at that pose
            assert np.allclose(cell.part_pose(part_id), T_tray, atol=1e-4)
        if part_id in (unseen, order[0]) or (part_id == second and look == 0):
            return None, {}
        return T_tray[:2, 3] + [0.001, 0.0], {}  # 1 mm off the presented position

    locate.turned = lambda pid, a: turns.append(pid)  # it follows the holder's turn before a second look
    cell = Cell()
    try:
        ex = Executor(DirectPort(cell), product, meshes, locate=locate)
        # the arm left somewhere over the cell (a scripted step can leave it anywhere): the look pose is from home
        away = cell.ee_pose("left").copy()
        away[:3, 3] = [0.45, 0.1, 0.45]
        cell.move_arm_to("left", away)
        recs = [ex.start(order[0], fixing["steps"][0])]
        for k in range(1, len(order)):
            recs.append(ex.step(k, order[k], dirs[k], fixing["steps"][k - 1]))
    finally:
        cell.close()
    by = {r.part: r for r in recs}
    # every look with the assembly arm's hand aside (ExecParams.look_aside 0.2 m outward of its home y, 0.3 m):
    # at home it hides tray slots 1 and 2 from the overhead camera
    assert hand_y and all(abs(y) >= 0.3 + 0.15 for y in hand_y), hand_y
    base = by[order[0]]  # the base part (graspable), unseen too: not picked, its step failed, the jig took it
    assert base.looks == 2 and base.detected is False and not base.success, base
    assert "not detected on either look" in base.note and "the jig did not take" not in base.note
    assert calls.count((unseen, 0)) == calls.count((unseen, 1)) == 1  # two looks, one presentation
    assert turns.count(unseen) == 1 and turns.count(second) == calls.count((second, 1))
    assert calls.count((second, 0)) == calls.count((second, 1)) >= 1
    r = by[unseen]
    assert r.detected is False and r.looks == 2 and r.detection_error_mm is None and not r.success
    assert "not detected on either look: not picked" in r.note
    kinds = {k.split(":")[0] for k in r.shortcuts}
    assert "grasp_constraint" not in kinds and "tray_truth" not in kinds  # no grasp, no pick at the presented pose
    r = by[second]
    assert r.detected is True and r.looks == 2 and r.success, r.note
    assert r.detection_error_mm == pytest.approx(1.0, abs=1e-6)
    assert "tray_yaw_truth" in {k.split(":")[0] for k in r.shortcuts}


class _TrayPort:
    """The few CellPort calls a presentation and a look make (six tray slots 90 mm apart), recorded."""

    def __init__(self):
        self.calls = []

    def tray_slots(self):
        return 6

    def tray_slot(self, i):
        from arcell.cell import assembly as asm

        return asm.translation([0.35, 0.31 + 0.09 * i, 0.02])

    def home_pose(self, arm):
        from arcell.cell import assembly as asm

        return asm.translation([0.3, 0.3, 0.4])

    def move(self, arm, T, linear=False, speed=0.1):
        return True

    def spawn(self, part_id, mesh_file, pose, hold=False, join=False, mass=None):
        self.calls.append(("spawn", np.asarray(pose), hold))

    def primitive(self, op, **kw):
        self.calls.append((op, kw.get("part")))

    def remove(self, part_id):
        self.calls.append(("remove", part_id))

    def watch_contacts(self, part_id):
        pass


def test_the_tray_holder_turns_a_part_by_the_locators_presentation_yaw():
    """A locator that knows its camera (presentation_yaw) has the holder turn the part about the vertical; the
    presented pose is the part's assembly orientation turned by that yaw plus the jitter, with its footprint
    centred on the slot as before. Without it, only the jitter."""
    from arcell.cell import assembly as asm
    from arcell.products.registry import builtin_product

    product = builtin_product("belt_drive")

    Port = _TrayPort
    class Locator:
        turns = []

        def __call__(self, part_id, slot, T_tray, look=0):
            return None, {}

        def presentation_yaw(self, part_id, R_world, slot_pose):
            self.turns.append((part_id, np.asarray(slot_pose)[:3, 3].copy()))
            return 1.0

    R = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    for locate, turn in ((Locator(), 1.0), (lambda *a, **k: (None, {}), 0.0)):
        port = Port()
        ex = Executor(port, product, {p.id: "" for p in product.parts}, locate=locate)
        slot, T = ex._present("motor_washer_1", R)
        rng = np.random.default_rng(ex.p.seed)  # the executor's jitter draws, repeated
        yaw = rng.uniform(-ex.p.tray_yaw_jitter, ex.p.tray_yaw_jitter)
        off = rng.uniform(-ex.p.tray_xy_jitter, ex.p.tray_xy_jitter, 2)
        want = asm.tray_presentation(product, "motor_washer_1", R, port.tray_slot(slot), lift=ex.p.lift,
                                     yaw=yaw + turn, offset_xy=off)
        assert np.allclose(T, want, atol=1e-12) and np.allclose(port.calls[-1][1], T)
    assert Locator.turns and np.allclose(Locator.turns[0][1], [0.35, 0.31, 0.02])


def test_the_locator_takes_the_azimuth_from_vision_or_says_why_not():
    """scenario.locate_with_azimuth: a plate's turn from its silhouette's axis ('vision', within the 0.5-deg
    search step), a cylinder standing on its axis needs none ('irrelevant': the holder's orientation), and without
    the holder's orientation no R (the pick then takes the presented one: the tray_yaw_truth shortcut)."""
    import math

    import trimesh

    from arcell.cell.scenario import locate_with_azimuth
    from arcell.learning import tray
    from sim.cameras import look_at

    K = np.array([[554.0, 0, 320], [0, 554.0, 240], [0, 0, 1]])
    T_cam = look_at([0.5, 0.0, 1.3], [0.5, 0.0, 0.0], [1.0, 0, 0])
    plate = trimesh.creation.box([0.07, 0.035, 0.006])
    rod = trimesh.creation.cylinder(radius=0.006, height=0.03, sections=32)
    R_nom = np.eye(3)
    for mesh, turn, want in ((plate, 0.1, "vision"), (rod, 0.1, "irrelevant")):
        T = np.eye(4)
        T[:3, :3] = rot_z(turn)[:3, :3] @ R_nom
        T[:3, 3] = [0.40, 0.35, 0.04]
        kp = tray.silhouette_box_centre(K, T_cam, mesh.vertices, T)
        axis, _ = tray.predicted_axis(K, T_cam, mesh.vertices, T)
        dets = [{"keypoint": list(kp), "score": 0.9, "label": "part", "axis": axis}]
        xy, info = locate_with_azimuth(dets, K, T_cam, mesh, T, R_nom, score_threshold=0.3)
        assert info["azimuth"] == want and np.linalg.norm(xy - T[:2, 3]) < 1e-4, (want, info)
        E = info["R"] @ T[:3, :3].T
        err = math.degrees(math.atan2(E[1, 0], E[0, 0]))
        if want == "vision":
            assert abs(err) < 0.5
        else:
            assert np.allclose(info["R"], R_nom)  # the holder's: a turn about its own axis changes nothing
        xy0, info0 = locate_with_azimuth(dets, K, T_cam, mesh, T, None, score_threshold=0.3)
        assert xy0 is not None and "R" not in info0
        # searched from the slot's centre (30 mm off: within the 45 mm radius), not the presented position
        slot = tray.centre_of(mesh.vertices, T)[:2] + [0.03, 0.0]
        xy1, info1 = locate_with_azimuth(dets, K, T_cam, mesh, T, R_nom, score_threshold=0.3, search_xy=slot)
        assert np.linalg.norm(xy1 - xy) < 1e-9 and info1["azimuth"] == want
        far = slot + [0.03, 0.0]  # 60 mm off: beyond the search radius, nothing is taken
        assert locate_with_azimuth(dets, K, T_cam, mesh, T, R_nom, score_threshold=0.3, search_xy=far)[0] is None


def test_a_miss_is_looked_at_again_with_the_part_turned_in_its_holder():
    """After a first-look miss the holder turns the part a quarter turn about the vertical through its footprint
    centre (another side to the camera), tells the locator (``turned``), and the second look is of that pose;
    a locator that cannot follow a turn (no ``turned``) gets the part as it was."""
    from arcell.cell import assembly as asm
    from arcell.cell.report import StepRecord
    from arcell.products.registry import builtin_product

    product = builtin_product("belt_drive")
    verts = product.part("motor_plate").mesh.vertices

    def footprint(T):
        v = verts @ T[:3, :3].T + T[:3, 3]
        return (v.min(axis=0) + v.max(axis=0))[:2] / 2

    Port = _TrayPort
    class Locator:
        def __init__(self, follows: bool):
            self.seen, self.turns = [], []
            if follows:
                self.turned = lambda pid, a: self.turns.append((pid, a))

        def __call__(self, part_id, slot, T_tray, look=0):
            self.seen.append(np.asarray(T_tray).copy())
            return (None, {}) if look == 0 else (T_tray[:2, 3] + [0.001, 0.0], {})

    for follows in (True, False):
        port, loc = Port(), Locator(follows)
        ex = Executor(port, product, {p.id: "" for p in product.parts}, locate=loc)
        slot, T0 = ex._present("motor_plate", np.eye(3))
        rec = StepRecord(0, "motor_plate", "-z", "left")
        T = ex._believed_pose("motor_plate", slot, T0, rec)
        assert rec.looks == 2 and rec.detected and len(loc.seen) == 2 and np.allclose(loc.seen[0], T0)
        if follows:
            turn = ex.p.second_look_turn
            assert loc.turns == [("motor_plate", turn)]
            assert np.allclose(loc.seen[1][:3, :3], asm.rot_z(turn)[:3, :3] @ T0[:3, :3], atol=1e-12)
            assert np.allclose(footprint(loc.seen[1]), footprint(T0), atol=1e-12)  # turned in place
            spawned = [c for c in port.calls if c[0] == "spawn"]
            assert len(spawned) == 2 and np.allclose(spawned[-1][1], loc.seen[1]) and spawned[-1][2]
            assert ("remove", "motor_plate") in port.calls
        else:
            assert np.allclose(loc.seen[1], T0) and sum(c[0] == "spawn" for c in port.calls) == 1
        assert rec.detection_error_mm == pytest.approx(1.0, abs=1e-6)  # against the pose it was seen in
        assert np.allclose(T[:2, 3], loc.seen[1][:2, 3] + [0.001, 0.0])
