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
