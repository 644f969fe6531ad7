"""Annotation accuracy against the simulator's ground truth (rendered pedestals, PyBullet)."""

from __future__ import annotations

import pytest

from arcell.perception.accuracy import evaluate
from arcell.perception.objects import load_db


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    # 12 frames: every object twice, random grid position, azimuth and hand-eye-like viewpoint
    return evaluate(load_db(), n_frames=12, seed=7, renderer="egl", cache_dir=tmp_path_factory.mktemp("assets"))


def test_multi_marker_meets_the_accuracy_targets(report):
    s = report.summary("multi", "full")
    assert s["detection_rate"] == 1.0
    assert s["iou_mean"] >= 0.90
    assert s["azimuth_error_mean_deg"] < 2.0  # dissertation Table 2.4: 2.9°
    assert s["position_error_mean_mm"] < 3.0  # dissertation Table 2.4: 55 mm
    assert s["azimuth_bin_accuracy"] == 1.0


def test_mask_leaves_no_marker_pixel(report):
    s = report.summary("multi", "full")
    assert s["marker_px_left_total"] == 0
    assert s["pedestal_px_left_max"] == 0
    assert s["markers_detected_after_mask"] == 0


def test_half_the_markers_occluded_still_annotates(report):
    s = report.summary("multi", "half_occluded")
    assert s["detection_rate"] == 1.0
    assert s["iou_mean"] >= 0.90
    assert s["azimuth_error_mean_deg"] < 2.0
    assert s["position_error_mean_mm"] < 3.0


def test_single_marker_variant_is_reported_beside(report):
    multi, single = report.summary("multi", "full"), report.summary("single", "full")
    assert single["objects"] == multi["objects"] and single["detection_rate"] > 0.5
    # its Eq 2.1/2.2 box is loose and its noise mask misses the undetected markers
    assert single["iou_mean"] < multi["iou_mean"]
    assert single["marker_px_left_total"] > 0


def test_annotates_a_pedestal_spawned_in_the_cell(tmp_path):
    """Through H1's Cell: spawn_part bodies, its overhead camera and its camera pose."""
    import math

    import numpy as np

    from arcell.perception.annotator import Annotator
    from arcell.perception.objects import load_db
    from sim.cell import Cell
    from sim.pedestal import remove_from_cell, spawn_in_cell, table_pose

    db = load_db()
    cell = Cell()
    try:
        obj = db.get("PB-B")
        T_wo = table_pose(0.45, 0.2, 100.0, obj.pedestal.thickness)
        spawn_in_cell(cell, obj, T_wo, db.dictionary, cache_dir=tmp_path)
        rgb, seg, _ = cell.render("overhead")
        ann = Annotator(db, cell.camera_model("overhead"), camera_in_table=cell.camera_pose("overhead"))
        res = ann.annotate(rgb)
        a = res.by_label()["PB-B"]
        assert abs((a.azimuth_deg - 100.0 + 180) % 360 - 180) < 2.0
        assert math.hypot(a.table_position_mm[0] - 450.0, a.table_position_mm[1] - 200.0) < 3.0
        remove_from_cell(cell, "PB-B")
        assert not any(pid.startswith("PB-B") for pid in cell.part_ids())
        assert np.asarray(res.masked).shape == rgb.shape
    finally:
        cell.close()
