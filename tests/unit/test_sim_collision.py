"""Collision pieces that keep holes open (sim.collision): a 10 mm pin drops into a 10.5 mm bore under
gravity and does not enter a 9.8 mm one, with both parts dynamic in the cell."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from arcell.frames import translation
from sim.cell import Cell
from sim.collision import DecompositionParams, decompose, pieces_obj
from sim.params import CellParams
from sim.probes import PLATE_T, bored_plate, pin


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("collision")


@pytest.mark.parametrize("bore_mm, enters", [(10.5, True), (10.2, True), (9.8, False)])
def test_a_pin_drops_into_a_bore_with_clearance_and_not_into_a_tighter_one(cache, bore_mm, enters):
    cell = Cell(CellParams(renderer="tiny", part_collision="pieces", collision_cache=str(cache)))
    try:
        at = np.array([0.8, 0.2, 0.0])  # on the bare table, clear of the jig, stage and tray
        cell.spawn_part("plate", bored_plate(bore_mm * 1e-3), translation(at), mass=0.1)
        cell.step(120)
        cell.spawn_part("pin", pin(), translation(at + [0, 0, PLATE_T + 0.005]), mass=0.02)
        cell.step(480)
        z = cell.part_pose("pin")[2, 3] - cell.part_pose("plate")[2, 3]  # pin bottom above plate bottom
        fid = cell.part_collision("plate")
    finally:
        cell.close()
    assert fid["method"].startswith("slabs") and fid["pieces"] > 1
    # within Bullet's contact slop (a fraction of a mm) of where it must be
    if enters:  # through the bore onto the table, level with the plate's bottom
        assert z == pytest.approx(0.0, abs=1e-3), z
    else:  # on the plate's top face
        assert z == pytest.approx(PLATE_T, abs=1e-3), z


def test_pieces_stay_within_tolerance_of_the_part_and_are_cached(cache):
    p = DecompositionParams(tol=5e-5)
    mesh = bored_plate(0.0105)
    dec = decompose(mesh, p, cache_dir=cache)
    f = dec.fidelity
    # sampled on the pieces: no point more than tol outside the part (a hair over it where a sample
    # lands on a chord end's rounding), no part surface missed, and the volume kept
    assert f.max_deviation_mm <= 1.02 * p.tol * 1000, f
    assert f.max_gap_mm <= 1e-3 and f.volume_ratio == pytest.approx(1.0, abs=0.01), f
    for v, faces in dec.pieces:
        piece = trimesh.Trimesh(v, faces)
        assert piece.is_convex and piece.volume > 0
    # the bore stays open: no piece covers a point of it farther than tol from its wall
    r = 0.00525 - p.tol * 1.5
    pts = np.array([[r * np.cos(a), r * np.sin(a), z] for a in np.linspace(0, 2 * np.pi, 90) for z in (0.002, 0.008)])
    assert not any(trimesh.Trimesh(v, faces).contains(pts).any() for v, faces in dec.pieces)
    again = decompose(mesh, p, cache_dir=cache)
    assert again.fidelity.cached and again.key == dec.key and len(again.pieces) == len(dec.pieces)
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(again.pieces, dec.pieces))
    assert pieces_obj(again, cache).endswith(".obj")


def test_a_convex_part_keeps_its_hull_and_bad_meshes_are_refused(cache):
    dec = decompose(trimesh.creation.box((0.02, 0.03, 0.01)), cache_dir=cache)
    assert dec.fidelity.method == "hull" and dec.fidelity.pieces == 1
    with pytest.raises(ValueError, match="watertight"):
        decompose(trimesh.Trimesh(np.eye(3), [[0, 1, 2]]), cache_dir=None)
    with pytest.raises(ValueError):
        DecompositionParams(tol=0)


@pytest.mark.slow
@pytest.mark.parametrize("tilt_deg, dx", [(4.0, 0.002), (-4.0, -0.003)])
def test_a_plate_released_on_the_block_rests_flat(cache, tilt_deg, dx):
    """case_study_1's lower plate p3 released 1.5 mm above the block p5 (held on the jig, bolt axis up), tilted
    4 deg either way about the block's z axis, so that it lands on one edge across the block's slabs (p5 is cut
    into slabs along x, some a few micrometres thin), comes to rest flat on the block's top: within 0.5 deg, its
    bottom within 0.5 mm of the top (Bullet's contact slop), whatever the pieces' internal faces. Slow: p5 is
    cut cold once (a minute at load 2, over 10 at load 18)."""
    from arcell.cell.regrasp import rotation_about
    from arcell.products import load_product

    product = load_product("case_study_1")
    up = np.eye(4)
    up[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # the product's y (the bolt's axis) up
    tip = np.eye(4)
    tip[:3, :3] = rotation_about([0.0, 0.0, 1.0], np.radians(tilt_deg))  # about the part frame's z: x tips up
    cell = Cell(CellParams(renderer="tiny", part_collision="pieces", collision_cache=str(cache)))
    try:
        jig = cell.jig_top_pose()
        p5, p3 = product.part("p5"), product.part("p3")
        cell.spawn_part("p5", p5.mesh, jig @ translation([0, 0, 0.0155]) @ up, mass=p5.resolved_mass)
        cell.step(240)
        cell.set_vacuum(True)
        cell.step(120)
        T5 = cell.part_pose("p5")
        cell.spawn_part("p3", p3.mesh, T5 @ translation([dx, 0.0175 + 0.0015, 0.0]) @ tip, mass=p3.resolved_mass)
        cell.step(960)
        T5, T3 = cell.part_pose("p5"), cell.part_pose("p3")
    finally:
        cell.close()
    rel = np.linalg.solve(T5, T3)  # p3 in p5's frame: flat is rel[:3, 1] == y, at y = 15 + 2.5 mm
    assert np.degrees(np.arccos(np.clip(rel[1, 1], -1.0, 1.0))) < 0.5
    assert rel[1, 3] == pytest.approx(0.0175, abs=5e-4)
