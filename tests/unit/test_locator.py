"""The in-process locator (arcell.cell.locator.PocketLocator): the hand-eye look seeded by the tray pocket."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arcell.cell import assembly as asm
from arcell.cell.executor import DirectPort, ExecParams, Executor
from arcell.cell.locator import PocketLocator
from arcell.cell.report import StepRecord
from arcell.perception import hand_eye as he
from arcell.products.registry import builtin_product


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from sim.cell import Cell

    product = builtin_product("motor_plate_bolts")
    folder = tmp_path_factory.mktemp("meshes")
    meshes = {}
    for part in product.parts:
        meshes[part.id] = str(folder / f"{part.id}.obj")
        part.mesh.export(meshes[part.id])
    cell = Cell()
    port = DirectPort(cell)
    locate = PocketLocator(port, product, lift=ExecParams().lift)
    yield product, meshes, cell, port, locate
    locate.close()
    cell.close()


def _present(product, meshes, port, locate, part_id, slot, yaw_deg, offset_mm):
    """The part in its pocket as the executor presents it (the prior told to the locator), lying turned by
    yaw_deg and offset_mm (2,) from the pocket's pose (the holder's play: the truth, for scoring only)."""
    S = port.tray_slot(slot)
    locate.presentation_yaw(part_id, np.eye(3), S)
    T_true = asm.tray_presentation(product, part_id, np.eye(3), S, lift=ExecParams().lift,
                                   yaw=math.radians(yaw_deg), offset_xy=np.asarray(offset_mm) * 1e-3)
    port.spawn(part_id, meshes[part_id], T_true, hold=True)
    return T_true


def _errors(product, part_id, T, T_true, fold):
    v = product.part(part_id).mesh.vertices
    d = he.part_centre(v, T) - he.part_centre(v, T_true)
    return float(np.linalg.norm(d[:2]) * 1000), he.azimuth_error(T[:3, :3] @ T_true[:3, :3].T, fold)


@pytest.mark.parametrize("part_id, slot, yaw_deg, offset_mm", [("plate", 1, 6.0, (2.5, -3.0)),
                                                                ("bolts", 3, -7.0, (-3.0, 2.0))])
def test_a_located_pick_aims_at_the_part_not_at_its_pocket(setup, part_id, slot, yaw_deg, offset_mm):
    """The part lies a few mm and degrees off its pocket (the holder's play, up to ExecParams' 4 mm / 8.6 deg):
    the located pose is within 0.5 mm / 0.5 deg of the truth, the hand-eye silhouette match's resolution in
    test_hand_eye (a 0.35 mm pixel at the 0.2-0.3 m views, matched to a fraction of one; 0.5 deg turns the plate's
    30 mm half-width 0.26 mm), well inside what the pick can take: the build's 1 mm / 1 deg at the end, since the
    in-hand pose is the located one. The pocket itself is 3.9 mm and 6-7 deg off: the look did the work."""
    product, meshes, cell, port, locate = setup
    T_true = _present(product, meshes, port, locate, part_id, slot, yaw_deg, offset_mm)
    try:
        mesh = product.part(part_id).mesh
        fold = he.vertical_symmetry(mesh.vertices, mesh.faces, np.eye(3))
        pocket_mm, pocket_deg = _errors(product, part_id, locate.pocket[part_id], T_true, fold)
        assert pocket_mm > 3.0 and abs(pocket_deg) > 5.0
        xy, info = locate(part_id, slot, T_true)
        assert xy is not None, info
        mm, deg = _errors(product, part_id, info["T"], T_true, fold)
        assert mm < 0.5 and abs(deg) < 0.5, (mm, deg, info)
        assert np.allclose(xy, info["T"][:2, 3]) and info["azimuth"] == "hand_eye"
    finally:
        port.primitive("forget", part=part_id)
        port.remove(part_id)


def test_a_part_moved_out_of_its_pocket_is_not_found_there(setup):
    """The plate 30 mm from its pocket (beyond the look's 6 mm search): the look finds nothing at the pocket and
    says so (no pose at the pocket); the executor then does not pick (no nominal fallback) and records why."""
    product, meshes, cell, port, locate = setup
    S = port.tray_slot(2)
    locate.presentation_yaw("plate", np.eye(3), S)
    T_away = asm.tray_presentation(product, "plate", np.eye(3), S, lift=ExecParams().lift, offset_xy=(0.0, 0.03))
    port.spawn("plate", meshes["plate"], T_away, hold=True)
    try:
        xy, info = locate("plate", 2, T_away)
        assert xy is None and "did not find plate at its pocket" in info["why"], info
    finally:
        port.primitive("forget", part="plate")
        port.remove("plate")


def test_the_executor_picks_at_the_located_pose_and_records_the_look(setup):
    """The executor's believed pose for the pick is the located one: no ``tray_truth`` shortcut, the record says
    the pose came from the hand-eye look, and its scoring figures (truth) are within the look's 0.5 mm / 0.5 deg."""
    product, meshes, cell, port, locate = setup
    ex = Executor(port, product, meshes, ExecParams(insertion="skill", seed=3), locate=locate)
    rec = StepRecord(index=0, part="plate", direction="-z", arm="left")
    slot, T_tray = ex._present("plate", np.eye(3))
    try:
        T = ex._believed_pose("plate", slot, T_tray, rec)
    finally:
        port.primitive("forget", part="plate")
        port.remove("plate")
    assert T is not None, rec.note
    assert rec.shortcuts == [] and rec.method == "arm" and rec.detected
    assert rec.azimuth == "hand_eye" and "hand-eye look" in rec.hand_eye["source"]
    assert rec.pick_error_mm < 0.5 and abs(rec.azimuth_error_deg) < 0.5, (rec.pick_error_mm, rec.azimuth_error_deg)
