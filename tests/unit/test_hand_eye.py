"""The hand-eye look before a pick (arcell.perception.hand_eye) and the executor's use of it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from arcell.frames import rot_z
from arcell.perception import hand_eye as he


def _turn(a):
    return rot_z(a)[:3, :3]


def test_symmetry_about_the_vertical_from_the_mesh():
    """0: any turn (a cylinder standing up), k: the same every 360/k degrees (a box: 2, a square prism: 4,
    a hexagonal prism: 6), 1: none (an L bracket); a cylinder lying down is 2-fold about the vertical; a
    vertical a little off the part's axis (the assembly's tilt, under 3 degrees) counts as that axis."""
    cyl = trimesh.creation.cylinder(radius=0.01, height=0.02, sections=48)
    box = trimesh.creation.box([0.04, 0.02, 0.01])
    square = trimesh.creation.box([0.03, 0.03, 0.01])
    hexa = trimesh.creation.cylinder(radius=0.008, height=0.005, sections=6)
    bracket = trimesh.util.concatenate([trimesh.creation.box([0.05, 0.02, 0.004]),
                                        trimesh.creation.box([0.004, 0.02, 0.03]).apply_translation([0.023, 0, 0.015])])
    lying = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # the cylinder's axis (z) along world y
    tilt = trimesh.transformations.rotation_matrix(math.radians(1.0), [1, 0, 0])[:3, :3]
    cases = [(cyl, np.eye(3), 0), (cyl, tilt, 0), (box, np.eye(3), 2), (square, np.eye(3), 4),
             (hexa, np.eye(3), 6), (bracket, np.eye(3), 1), (cyl, lying, 2)]
    for mesh, R, want in cases:
        assert he.vertical_symmetry(mesh.vertices, mesh.faces, R) == want, (mesh.extents, want)


def test_azimuth_error_is_taken_modulo_the_symmetry():
    assert he.azimuth_error(_turn(math.radians(3.0)), 1) == pytest.approx(3.0)
    assert he.azimuth_error(_turn(math.radians(178.0)), 2) == pytest.approx(-2.0)
    assert he.azimuth_error(_turn(math.radians(61.0)), 6) == pytest.approx(1.0)
    assert he.azimuth_error(_turn(math.radians(40.0)), 0) is None


def test_silhouette_covers_the_projected_mesh():
    """The supersampled fill of a box seen straight down covers its projected rectangle: area within a pixel
    row of the outline (every triangle filled, none cancelling an overlapping one)."""
    from sim.cameras import look_at

    K = np.array([[600.0, 0, 160], [0, 600.0, 120], [0, 0, 1]])
    T_cam = look_at([0.0, 0.0, 0.3], [0.0, 0.0, 0.0], (1.0, 0, 0))
    box = trimesh.creation.box([0.04, 0.02, 0.01])
    sil = he.silhouette(K, T_cam, box.vertices, box.faces, np.eye(4), (0, 0, 320, 240))
    w, h = 0.04 * 600 / 0.295, 0.02 * 600 / 0.295  # the top face, 0.295 m from the camera
    assert abs(float(sil.sum()) - w * h) < 2 * (w + h)


@pytest.fixture(scope="module")
def cell():
    from sim.cell import Cell

    c = Cell()
    yield c
    c.close()


def _cell_look(cell, mesh, T_believed, fold, shaded=None):
    def camera():
        return cell.camera_model("hand_eye").K, cell.camera_pose("hand_eye")

    def image():
        return cell.render("hand_eye", mask=False)[0]

    def move_camera(T_cam_wanted, T_cam_now):
        T_ee_cam = np.linalg.inv(cell.ee_pose("right")) @ T_cam_now
        return cell.move_arm_to("right", T_cam_wanted @ np.linalg.inv(T_ee_cam))

    base = cell.fk("right", cell.params.arm_home)[:2, 3]
    return he.look(mesh.vertices, mesh.faces, T_believed, fold, camera, image, move_camera, base, shaded=shaded)


@pytest.mark.parametrize("part_id, slot, turn_deg", [("motor_plate", 2, 7.0), ("shaft_nut", 3, -6.0),
                                                     ("idler_washer", 5, 5.0)])
def test_the_hand_eye_look_finds_the_turn_the_holder_gave(cell, tmp_path, part_id, slot, turn_deg):
    """A part presented in a tray slot turned by an unknown few degrees from where it is believed (and 1 mm off):
    the camera arm reaches a view of it (slots 2 and 5 are the far ones), and the mesh matched to the hand-eye
    image gives the turn within 0.5 degrees (a quarter of the cell's 2-degree tolerance) and the position within
    0.5 mm. motor_plate: an L bracket (no symmetry); shaft_nut: a hex nut (6-fold); idler_washer on edge (2)."""
    from arcell.cell import assembly as asm
    from arcell.products.registry import builtin_product

    product = builtin_product("belt_drive")
    mesh = product.part(part_id).mesh
    R = np.eye(3) if part_id != "idler_washer" else np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    fold = he.vertical_symmetry(mesh.vertices, mesh.faces, R)
    assert fold == {"motor_plate": 1, "shaft_nut": 6, "idler_washer": 2}[part_id]
    T_true = asm.tray_presentation(product, part_id, R, cell.tray_slot_pose(slot), yaw=math.radians(turn_deg))
    path = tmp_path / f"{part_id}.obj"
    mesh.export(path)
    cell.spawn_part(part_id, str(path), T_true, fixed=True)
    try:
        T_believed = asm.tray_presentation(product, part_id, R, cell.tray_slot_pose(slot), offset_xy=(0.001, 0.0))
        T, info = _cell_look(cell, mesh, T_believed, fold)
    finally:
        cell.remove_part(part_id)
        cell.move_arm_to("right", cell.fk("right", cell.params.arm_home))
    assert T is not None, info
    assert abs(he.azimuth_error(T[:3, :3] @ T_true[:3, :3].T, fold)) < 0.5, info
    c = he.part_centre(mesh.vertices, T) - he.part_centre(mesh.vertices, T_true)
    assert np.linalg.norm(c[:2]) < 5e-4, info


def _present_and_look(cell, tmp_path, part_id, slot, yaw, shaded):
    from arcell.cell import assembly as asm
    from arcell.products.registry import builtin_product

    product = builtin_product("belt_drive")
    mesh = product.part(part_id).mesh
    fold = he.vertical_symmetry(mesh.vertices, mesh.faces, np.eye(3))
    T_true = asm.tray_presentation(product, part_id, np.eye(3), cell.tray_slot_pose(slot), yaw=yaw)
    path = tmp_path / f"{part_id}.obj"
    mesh.export(path)
    cell.spawn_part(part_id, str(path), T_true, fixed=True)
    try:
        T_believed = asm.tray_presentation(product, part_id, np.eye(3), cell.tray_slot_pose(slot))
        T, info = _cell_look(cell, mesh, T_believed, fold, shaded)
    finally:
        cell.remove_part(part_id)
        cell.move_arm_to("right", cell.fk("right", cell.params.arm_home))
    return fold, T_true, T, info


def test_a_round_outline_is_turned_by_its_shading(cell, tmp_path):
    """The motor standing up: its outline is round from every view, so the silhouette says nothing (and the look
    says so); with the mesh rendered shaded (the two screw holes in its face), the turn is found within 1
    degree, half the cell's tolerance: the holes, 12 mm out, move 0.2 mm (0.6 px at 0.22 m) per degree, and the
    gradient match resolves about half a pixel between the templates' TinyRenderer and the cell's renderer."""
    fold, T_true, T, info = _present_and_look(cell, tmp_path, "motor", 2, -0.12, None)
    assert fold == 2 and T is None and "silhouette does not show the turn" in info["why"], info
    shaded = he.ShadedTemplates()
    try:
        fold, T_true, T, info = _present_and_look(cell, tmp_path, "motor", 2, -0.12, shaded)
    finally:
        shaded.close()
    assert T is not None, info
    assert abs(he.azimuth_error(T[:3, :3] @ T_true[:3, :3].T, fold)) < 1.0, info


def test_a_part_whose_turn_no_view_shows_is_said_so(cell, tmp_path):
    """motor_pulley lying flat: round but for a set-screw hole in its hub, under the flange (1-fold). Neither
    its outline nor its shading changes with a turn from any view the camera arm reaches (three tried), so the
    look gives no pose (the pick keeps the overhead one) and says why."""
    shaded = he.ShadedTemplates()
    try:
        fold, _, T, info = _present_and_look(cell, tmp_path, "motor_pulley", 0, 0.1, shaded)
    finally:
        shaded.close()
    assert fold == 1 and T is None and "neither the silhouette nor the shading" in info["why"], info
    assert len(info["views"]) == 3


class _Port:
    """What the executor's hand-eye look asks of the cell: the camera arm's pose, moves, home."""

    def __init__(self):
        self.moves = []

    def ee_pose(self, arm):
        return np.eye(4)

    def move(self, arm, T, linear=False, speed=0.1):
        from arcell.cell.graph import LinkError

        self.moves.append((arm, np.asarray(T)))
        if np.asarray(T)[2, 3] > 1.0:  # as RosPort: the cell's planner refuses an unreachable target
            raise LinkError("cell command failed: plan_move target is unreachable for the right arm")
        return True

    def home_pose(self, arm):
        T = np.eye(4)
        T[:3, 3] = [0.3, -0.3, 0.4]
        return T

    def home(self, arm):
        self.moves.append((arm, "home"))
        return True


def test_the_executor_refines_with_the_hand_eye_look_and_says_when_it_cannot():
    """A part that needs an azimuth: the locator's hand_eye look is asked (the camera arm moved by the executor,
    then home), its pose taken (azimuth 'hand_eye') and scored modulo the part's symmetry; a part symmetric about
    the vertical is not looked at ('irrelevant'); while the camera arm holds the assembly nothing is looked at
    and the record says why."""
    from arcell.cell.executor import Executor
    from arcell.cell.report import StepRecord
    from arcell.products.registry import builtin_product

    product = builtin_product("belt_drive")
    T_true = np.eye(4)
    T_true[:3, 3] = [0.4, 0.4, 0.04]
    T_bel = T_true.copy()
    T_bel[:3, :3] = _turn(math.radians(5.0))

    class Locator:
        def __init__(self):
            self.asked = []

        def __call__(self, part_id, slot, T_tray, look=0):
            return None, {}

        def hand_eye(self, part_id, T_believed, fold, move_camera, toward_xy):
            self.asked.append((part_id, fold))
            far = np.eye(4)
            far[2, 3] = 2.0
            assert not move_camera(far, np.eye(4))  # unreachable: a view not reached, not the end of the run
            assert move_camera(np.eye(4), np.eye(4))
            T = T_believed.copy()
            T[:3, :3] = _turn(math.radians(180.5))  # motor_plate has no symmetry: 180.5 degrees off is wrong
            return T, {"iou": 0.9}

    port, loc = _Port(), Locator()
    ex = Executor(port, product, {p.id: "" for p in product.parts}, locate=loc)
    rec = StepRecord(0, "motor_plate", "-z", "left")
    T = ex._hand_eye_look("motor_plate", T_bel, rec)
    ex._score_azimuth("motor_plate", T, T_true, rec)
    assert loc.asked == [("motor_plate", 1)] and rec.azimuth == "hand_eye" and rec.azimuth_fold == 1
    assert rec.azimuth_error_deg == pytest.approx(-179.5) and port.moves[-1] == ("right", "home")
    rec = StepRecord(0, "shaft_nut", "-z", "left")  # a hex nut: 180.5 degrees off is 0.5 modulo 60
    ex._score_azimuth("shaft_nut", ex._hand_eye_look("shaft_nut", T_bel, rec), T_true, rec)
    assert rec.azimuth_fold == 6 and rec.azimuth_error_deg == pytest.approx(0.5)
    rec = StepRecord(0, "bearing_plate_washer_1", "-z", "left")  # flat washer: symmetric about the vertical
    T = ex._hand_eye_look("bearing_plate_washer_1", T_bel, rec)
    ex._score_azimuth("bearing_plate_washer_1", T, T_true, rec)
    assert rec.azimuth == "irrelevant" and rec.azimuth_error_deg is None and len(loc.asked) == 2
    ex.state.arm_hold = True
    for pid, said in (("motor_plate", "nominal"), ("shaft_nut", "irrelevant")):  # a hex nut is round by inertia
        rec = StepRecord(0, pid, "-z", "left")
        rec.azimuth = said
        T = ex._hand_eye_look(pid, T_bel, rec)
        ex._score_azimuth(pid, T, T_true, rec)
        assert len(loc.asked) == 2 and rec.azimuth == "nominal" and "holds the assembly" in rec.hand_eye["why"]
        assert rec.azimuth_error_deg == pytest.approx(5.0)


def test_random_layout_presents_anywhere_in_the_tray_at_any_azimuth():
    """tray_layout 'random': each part's footprint lies wholly in the tray (the slots' span widened by half a
    pitch) at a seeded position and azimuth; the locator is told only the area (presented_in_area), and the same
    seed presents the same poses."""
    from arcell.cell.executor import ExecParams, Executor
    from arcell.products.registry import builtin_product
    from tests.unit.test_cell_executor import _TrayPort

    product = builtin_product("belt_drive")

    class Locator:
        def __init__(self):
            self.areas = []

        def __call__(self, part_id, slot, T_tray, look=0):
            return None, {}

        def presented_in_area(self, part_id, R_world, lo, hi):
            self.areas.append((part_id, np.asarray(lo), np.asarray(hi)))

    def present(seed):
        port, loc = _TrayPort(), Locator()
        ex = Executor(port, product, {p.id: "" for p in product.parts}, ExecParams(tray_layout="random", seed=seed),
                      locate=loc)
        slots = np.array([port.tray_slot(i)[:2, 3] for i in range(6)])
        out = []
        for pid in ("motor_plate", "idler_washer", "shaft_nut") * 4:
            _, T = ex._present(pid, np.eye(3))
            v = product.part(pid).mesh.vertices @ T[:3, :3].T + T[:3, 3]
            assert np.all(v[:, :2].min(axis=0) >= slots.min(axis=0) - 0.045 - 1e-9)
            assert np.all(v[:, :2].max(axis=0) <= slots.max(axis=0) + 0.045 + 1e-9)
            c = (v.min(axis=0) + v.max(axis=0))[:2] / 2
            _, lo, hi = loc.areas[-1]
            assert np.all(c >= lo - 1e-9) and np.all(c <= hi + 1e-9)
            out.append(T)
        return out

    a, b = present(3), present(3)
    assert all(np.allclose(x, y) for x, y in zip(a, b))
    yaws = np.degrees([math.atan2(T[1, 0], T[0, 0]) for T in a])
    assert np.ptp(yaws) > 90.0  # any azimuth, not the pockets' few degrees of jitter
    assert len({tuple(np.round(T[:2, 3], 3)) for T in a}) == len(a)


class _HoldPort:
    """The CellPort calls of a presentation, a look, the camera arm's hold and a pick (tray_slots, spawn, ...),
    recorded in order."""

    def __init__(self):
        from tests.unit.test_cell_executor import _TrayPort

        self.tray = _TrayPort()
        self.calls = self.tray.calls

    def __getattr__(self, name):
        return getattr(self.tray, name)

    def jig_top(self):
        from arcell.cell import assembly as asm

        return asm.translation([0.5, -0.1, 0.1])

    def vacuum(self, on):
        return []

    def part_poses(self, ids):
        return {i: np.eye(4) for i in ids}

    def wait(self, s):
        pass

    def ee_pose(self, arm):
        return np.eye(4)

    def home(self, arm):
        return True

    def gripper(self, arm, closed):
        return self.closing if closed else None

    def primitive(self, op, **kw):
        self.calls.append((op, kw.get("part") or kw.get("grip")))


def test_parts_picked_while_the_camera_arm_holds_are_looked_at_before_the_hold():
    """The camera arm is about to hold the assembly (step 3 of a plan; the hold lasts until step 6's re-fix):
    before the hold's constraint, the parts of steps 3-5 that need an azimuth are presented and looked at by the
    hand-eye look (the flat washer, symmetric about the vertical, is not; nor step 6's, after the re-fix), each
    in its own holder; when its step picks it, the pick aims at that look's pose and its record has the look's
    figures (azimuth 'hand_eye', the step it was looked at in) instead of 'not looked: ... holds'."""
    from arcell.cell.executor import Executor
    from arcell.cell.report import StepRecord
    from arcell.products.registry import builtin_product

    product = builtin_product("belt_drive")
    port = _HoldPort()

    class Locator:
        def __init__(self):
            self.tray = {}

        def __call__(self, part_id, slot, T_tray, look=0):
            self.tray[part_id] = np.asarray(T_tray).copy()
            return np.asarray(T_tray)[:2, 3].copy(), {"R": np.asarray(T_tray)[:3, :3] @ _turn(0.1), "azimuth": "nominal"}

        def hand_eye(self, part_id, T_believed, fold, move_camera, toward_xy):
            port.calls.append(("hand_eye", part_id))
            return self.tray[part_id].copy(), {"iou": 0.9}

    loc = Locator()
    ex = Executor(port, product, {p.id: "" for p in product.parts}, locate=loc)
    up = np.eye(3).tolist()
    side = [[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]
    order = ["base_plate", "bearing_plate", "idler_spacer", "shaft_nut", "bearing_plate_washer_1", "motor_plate",
             "idler_washer"]
    fix = [{"rotation": up, "fixed_parts": ["base_plate"]}] * 5 + [{"rotation": side, "fixed_parts": ["base_plate"]}]
    ex.set_plan(order, ["-z"] * len(order), fix)
    ex.state.members, ex.state.rotation = ["base_plate", "bearing_plate"], np.eye(3)
    ex.state.T_world_product = port.jig_top()
    ex._index = 2
    rec = StepRecord(2, "idler_spacer", "-z", "left")
    ex._arm_lift(rec, 0.02, "a test")
    hold = next(i for i, c in enumerate(port.calls) if c[0] == "place_all")
    looked = [c[1] for c in port.calls[:hold] if c[0] == "hand_eye"]
    assert looked == ["idler_spacer", "shaft_nut", "motor_plate"], port.calls
    assert not any(c[0] == "hand_eye" for c in port.calls[hold:])
    slots = {s for s, _T, _g in ex._prelocated.values()}
    assert len(slots) == 3 and ex.state.arm_hold and "looked at idler_spacer, shaft_nut, motor_plate" in rec.note
    for k, pid in ((2, "idler_spacer"), (3, "shaft_nut"), (5, "motor_plate")):
        port.closing = pid
        rec = StepRecord(k, pid, "-z", "left")
        n = len(port.calls)
        assert ex._pick(pid, loc.tray[pid][:3, :3], rec)
        assert not any(c[0] in ("spawn", "hand_eye") for c in port.calls[n:])  # picked from where it waited
        assert rec.azimuth == "hand_eye" and rec.looks == 1 and rec.hand_eye["looked_ahead_in_step"] == 2, rec
        assert abs(rec.azimuth_error_deg) < 1e-6 and "before the right arm's hold" in rec.note
    assert not ex._prelocated and not ex._ahead


def test_a_shaded_match_at_the_end_of_the_searched_turns_is_no_answer():
    """The shading's best turn at the end of the span searched (the score still rising past it) is not a peak: no
    turn is given. The same match peaking inside the span gives that turn (within the 0.2 degree fine step)."""
    rng = np.random.default_rng(0)
    import cv2

    base = cv2.GaussianBlur(rng.uniform(0, 255, (60, 80)).astype(np.float32), (0, 0), 5.0)
    base = (base - base.min()) * 255 / np.ptp(base)
    crop = np.repeat(base[:, :, None], 3, axis=2).astype(np.uint8)
    cut = np.ones(crop.shape[:2], bool)

    class Shaded:
        def __init__(self, peak_deg):
            self.peak = peak_deg

        def render(self, verts, faces, T, K, T_cam, roi):  # the image slid by 0.3 px per degree from the peak
            a = math.degrees(math.atan2(T[1, 0], T[0, 0]))
            M = np.float32([[1, 0, 0.3 * (a - self.peak)], [0, 1, 0]])
            return cv2.warpAffine(base, M, (80, 60), borderMode=cv2.BORDER_REFLECT), np.ones((60, 80), bool)

    verts = np.zeros((1, 3))
    for peak, want in ((-25.0, None), (7.0, 7.0)):
        a, figures = he._shaded_turn(Shaded(peak), crop, cut, None, None, verts, None, np.eye(4), np.zeros(3),
                                     np.zeros(2), math.radians(20.0), None)
        if want is None:
            assert a is None and figures.get("edge"), figures
        else:
            assert a is not None and abs(math.degrees(a) - want) < 0.3, (a, figures)


def test_the_look_ahead_presents_in_the_posture_the_assembly_is_in():
    """The assembly a few degrees off its planned posture (on the join path its frame is read from the base's
    pose): a shaft standing up, symmetric about the vertical in the plan's posture, is 1-fold as the pick will
    present it (tilted 5 degrees), so the look ahead looks at it, in that orientation."""
    from arcell.cell.executor import Executor
    from arcell.cell.report import StepRecord
    from arcell.products.registry import builtin_product

    product = builtin_product("belt_drive")
    port = _HoldPort()
    looked = []

    class Locator:
        def __call__(self, part_id, slot, T_tray, look=0):
            return np.asarray(T_tray)[:2, 3].copy(), {"R": np.asarray(T_tray)[:3, :3], "azimuth": "nominal"}

        def hand_eye(self, part_id, T_believed, fold, move_camera, toward_xy):
            looked.append((part_id, fold, np.asarray(T_believed)[:3, :3].copy()))
            return None, {"why": "stand-in"}

    side = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    tilt = trimesh.transformations.rotation_matrix(math.radians(5.0), [1, 0, 0])
    ex = Executor(port, product, {p.id: "" for p in product.parts}, locate=Locator())
    ex.set_plan(["base_plate", "output_shaft"], ["-z", "-y"], [{"rotation": side.tolist(), "fixed_parts": ["base_plate"]}])
    ex.state.members, ex.state.rotation = ["base_plate"], side
    ex.state.T_world_product = tilt @ port.jig_top() @ np.block([[side, np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]])
    ex._index = 1
    ex._arm_lift(StepRecord(1, "output_shaft", "-z", "left"), 0.02, "a test")
    assert [(p, f) for p, f, _ in looked] == [("output_shaft", 1)], looked
    want = ex.state.T_world_product[:3, :3] @ product.part("output_shaft").pose[:3, :3]
    # its axis tilted as the assembly holds it (the holder's jitter turns it about the vertical only)
    assert abs(float(looked[0][2][2, 2]) - float(want[2, 2])) < 1e-9 and float(want[2, 2]) < math.cos(math.radians(4))
