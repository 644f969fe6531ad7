"""Viewpoint novelty (appendix A.2), coverage histograms and the radar chart PNG (Fig 2.7)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arcell.perception.coverage import Coverage, TableGrid, ViewpointFilter


def _pose(x=0.0, y=0.0, z=0.6, yaw_deg=0.0, roll_deg=0.0) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xz", [roll_deg, yaw_deg], degrees=True).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def test_viewpoint_novelty_thresholds():
    f = ViewpointFilter()
    assert f.offer("A", _pose())
    assert not f.offer("A", _pose(x=0.024))  # 24 mm: not new
    assert f.offer("A", _pose(x=0.026))  # 26 mm along x: new
    assert not f.offer("A", _pose(y=0.01, yaw_deg=29.0))  # near the first, turned 29°
    assert f.offer("A", _pose(yaw_deg=31.0))  # turned 31° about z: new
    assert f.offer("A", _pose(roll_deg=-31.0))  # about x too
    assert f.offer("B", _pose())  # per object
    assert f.kept("A") == 4 and f.kept("B") == 1
    with pytest.raises(ValueError):
        f.offer("A", np.eye(3))


def test_grid_has_24_positions():
    g = TableGrid()
    assert g.n == 24 and g.centres_mm().shape == (24, 2)
    for i, (x, y) in enumerate(g.centres_mm()):
        assert g.index(x + 30, y - 30) == i
    assert g.index(-1000, 0) is None


def test_histograms_progress_and_radar_png(tmp_path):
    g = TableGrid()
    cov = Coverage(["PB-A"], grid=g, target_per_bin=1)
    centres = g.centres_mm()
    for cell in range(g.n):
        for b in range(8):
            d = {"results": [{"hypothesis": {"class_id": "PB-A", "score": 1.0}}],
                 "pose": _pose(x=centres[cell][0] / 1000, y=centres[cell][1] / 1000, yaw_deg=45.0 * b).tolist(),
                 "table_position_mm": [float(centres[cell][0]), float(centres[cell][1])], "azimuth_bin": b}
            assert cov.offer(d)
            assert not cov.offer(d)  # the same viewpoint again is dropped
    assert cov.progress() == pytest.approx(1.0)
    assert np.array_equal(cov.histogram("PB-A"), np.ones((24, 8), int))
    assert cov.azimuth_histogram("PB-A").tolist() == [24] * 8
    assert cov.kept == 192 and cov.offered == 384
    # a new label seen on the way joins the histograms
    cov.offer({"results": [{"hypothesis": {"class_id": "C-A", "score": 1.0}}], "pose": None,
               "table_position_mm": [9999.0, 0.0], "azimuth_bin": 3})
    assert cov.off_grid == 1 and cov.progress("C-A") == 0.0 and math.isclose(cov.progress(), 0.5)
    png = cov.radar_png(tmp_path / "radar.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cov.to_dict()["counts"]["PB-A"][0] == [1] * 8


def test_object_annotations_feed_coverage():
    from arcell.perception.annotator import ObjectAnnotation

    cov = Coverage([])
    a = ObjectAnnotation("C-B", [60], _pose(), None, (0, 0, 10, 10), 90.0, 2, (250.0, -420.0), 0.3, "multi")
    assert cov.offer_frame([a]) and not cov.offer_frame([a])
    assert cov.histogram("C-B")[0, 2] == 1
    assert cov.least_covered("C-B") == (0, 0)
