"""COCO export: pycocotools loads it, evaluates it against itself at AP 1, extras survive."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from arcell.recording.coco import CocoDataset


def _detection(label, x0, y0, x1, y1, az=90.0):
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.8]
    return {
        "results": [{"hypothesis": {"class_id": label, "score": 1.0}, "pose": {"pose": {}}}],
        "bbox": {"center": {"position": {"x": (x0 + x1) / 2, "y": (y0 + y1) / 2}, "theta": 0.0},
                 "size_x": x1 - x0, "size_y": y1 - y0},
        "id": label, "pose": T.tolist(), "table_pose": T.tolist(), "azimuth_deg": az, "azimuth_bin": 2,
        "table_position_mm": [450.0, -35.0], "marker_ids": [3, 4], "method": "multi",
    }


def _dataset():
    ds = CocoDataset(["bottle", "pouch"])
    a = ds.add_image("images/000001.png", 640, 480, stamp_ns=5)
    b = ds.add_image("images/000002.png", 640, 480)
    ds.add_detection(a, _detection("bottle", 100, 50, 180, 250))
    ds.add_detection(a, _detection("pouch", 300, 200, 420, 300))
    ds.add_detection(b, _detection("cup", 10, 10, 60, 40))  # a label not in the list: appended
    return ds


def test_pycocotools_loads_and_self_evaluates(tmp_path):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    path = _dataset().write(tmp_path / "annotations.json")
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(path))
        dets = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 1.0}
                for a in gt.dataset["annotations"]]
        ev = COCOeval(gt, gt.loadRes(dets), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    assert ev.stats[0] == pytest.approx(1.0)
    assert [c["name"] for c in gt.loadCats(gt.getCatIds())] == ["bottle", "pouch", "cup"]


def test_extra_fields_per_annotation(tmp_path):
    data = json.loads(_dataset().write(tmp_path / "a.json").read_text())
    ann = data["annotations"][0]
    assert ann["bbox"] == [100.0, 50.0, 80.0, 200.0] and ann["area"] == 16000.0 and ann["iscrowd"] == 0
    assert np.asarray(ann["pose"]).shape == (4, 4)
    assert ann["azimuth"] == 90.0 and ann["azimuth_bin"] == 2 and ann["position"] == [450.0, -35.0]
    assert ann["marker_ids"] == [3, 4] and data["images"][0]["stamp_ns"] == 5


def test_bad_annotations_rejected():
    ds = CocoDataset()
    i = ds.add_image("x.png", 10, 10)
    for bad in ((5, 5, 5, 9), (0, 0, float("nan"), 3)):
        with pytest.raises(ValueError):
            ds.add_annotation(i, "a", bad)
    with pytest.raises(ValueError):
        ds.add_annotation(99, "a", (0, 0, 1, 1))
    with pytest.raises(ValueError):
        ds.add_annotation(i, "a", (0, 0, 1, 1), pose=np.eye(3))
    with pytest.raises(ValueError):
        ds.add_image("y.png", 0, 10)
