"""Pedestal geometry, marker cells and generated meshes (no renderer)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from arcell.perception import markers
from arcell.perception.markers import Pedestal


def test_default_pedestal_is_the_dissertations_ring():
    ped = Pedestal()
    assert ped.n_markers == 12 and ped.marker_size == pytest.approx(0.031)
    corners = ped.all_corners()
    assert corners.shape == (12, 4, 3)
    assert np.allclose(corners[:, :, 2], 0.0)  # flat on the top face
    # every corner inside the disc, quiet zone of about one cell between neighbours
    assert np.max(np.hypot(corners[..., 0], corners[..., 1])) < ped.radius
    assert ped.marker_gap() >= ped.marker_size / 6
    assert ped.inner_radius > 0.06


def test_marker_pose_follows_opencv_corner_order():
    ped = Pedestal()
    for k in range(ped.n_markers):
        T = ped.marker_pose(k)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.linalg.det(T[:3, :3]) > 0
        c = ped.marker_corners(k)
        # TL -> TR along marker +x, TL -> BL along marker -y; normal up
        assert np.allclose((c[1] - c[0]) / ped.marker_size, T[:3, 0])
        assert np.allclose((c[0] - c[3]) / ped.marker_size, T[:3, 1])
        assert np.cross(c[1] - c[0], c[3] - c[0])[2] < 0  # TL,TR,BL is clockwise seen from above
        assert math.hypot(*T[:2, 3]) == pytest.approx(ped.ring_radius)


def test_overlapping_or_protruding_rings_are_rejected():
    with pytest.raises(ValueError):
        Pedestal(ring_radius=0.06, radius=0.09)  # neighbours overlap
    with pytest.raises(ValueError):
        Pedestal(radius=0.095)  # markers stick out
    with pytest.raises(ValueError):
        Pedestal(n_markers=0)


def test_marker_cells_match_opencv_and_decode():
    cells = markers.marker_cells("DICT_4X4_1000", 7)
    assert cells.shape == (6, 6) and cells[0].all() and cells[:, 0].all()
    img = np.where(np.kron(cells, np.ones((20, 20))) > 0, 0, 255).astype(np.uint8)
    img = cv2.copyMakeBorder(img, 30, 30, 30, 30, cv2.BORDER_CONSTANT, value=255)
    det = cv2.aruco.ArucoDetector(markers.dictionary("DICT_4X4_1000"))
    _, ids, _ = det.detectMarkers(img)
    assert ids is not None and ids.ravel().tolist() == [7]
    with pytest.raises(ValueError):
        markers.marker_cells("DICT_4X4_50", 50)
    with pytest.raises(ValueError):
        markers.dictionary("DICT_NOPE")


def test_generated_meshes_and_textures(tmp_path):
    import trimesh

    ped = Pedestal()
    ids = list(range(100, 112))
    disc, cells = markers.write_pedestal_geometry(ped, "DICT_4X4_1000", ids, tmp_path)
    d = trimesh.load(disc, force="mesh")
    assert d.bounds[0][2] == pytest.approx(-ped.thickness) and d.bounds[1][2] == pytest.approx(0.0)
    c = trimesh.load(cells, force="mesh")
    assert c.bounds[0][2] > 0  # lifted above the disc
    # black area = black cells of the 12 markers
    black = sum(markers.marker_cells("DICT_4X4_1000", i).sum() for i in ids) * (ped.marker_size / 6) ** 2
    assert c.area == pytest.approx(black, rel=1e-4)  # 6-decimal OBJ coordinates
    # the texture variant: one OBJ with explicit UVs and an atlas
    obj, png = markers.write_pedestal_assets(ped, "DICT_4X4_1000", ids, tmp_path)
    text = obj.read_text()
    assert text.count("\nvt ") >= 1 + 4 * 12
    atlas = cv2.imread(str(png))
    assert atlas is not None and atlas.shape[0] >= 192
    # cached: the same files again
    assert markers.write_pedestal_geometry(ped, "DICT_4X4_1000", ids, tmp_path) == (disc, cells)
    with pytest.raises(ValueError):
        markers.write_pedestal_geometry(ped, "DICT_4X4_1000", ids[:5], tmp_path)


def test_synthetic_top_view_detects_every_marker():
    ped = Pedestal()
    ids = list(range(12))
    top = markers.draw_pedestal_top(ped, "DICT_4X4_1000", ids, px_per_m=3000)
    det = cv2.aruco.ArucoDetector(markers.dictionary("DICT_4X4_1000"))
    _, found, _ = det.detectMarkers(top)
    assert found is not None and sorted(found.ravel().tolist()) == ids
