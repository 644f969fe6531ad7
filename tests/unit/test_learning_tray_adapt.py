"""The tray detector trained from the cell's collection (arcell.learning.tray_adapt): cut-outs from the
marker-annotated COCO set, tray frames composed at the overhead camera's scale, a tiny training run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arcell.cell import collect_phase as cp
from arcell.learning import tray, tray_adapt
from tests.unit.test_collect_phase import _tiny
from tests.unit.test_learning_tray import TINY


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """(case_study_1, the COCO folder of a tiny collection of its first two distinct parts)."""
    from arcell.products import load_product

    product = load_product("case_study_1")
    tmp = tmp_path_factory.mktemp("coll")
    params = _tiny()
    folder = cp.dataset_folder(product, tmp / "cache", max_parts=2, max_frames=6, params=params)
    s = cp.collect_product(product, tmp / "cache", None, max_parts=2, max_frames=6, params=params)
    assert s["dataset"] == str(folder)  # the scenario names the detector's file before the collection ran
    return product, folder


def test_cutouts_come_from_the_annotated_collection(collected):
    product, collection = collected
    cuts = tray_adapt.load_cutouts(collection, product)
    n_ann = len(json.loads((collection / "annotations.json").read_text())["annotations"])
    assert len(cuts) == n_ann == 8 and {c["part"] for c in cuts} == {"p1", "p2"}
    for c in cuts:
        assert c["rgb"].shape[:2] == c["alpha"].shape and c["alpha"].min() >= 0 and c["alpha"].max() <= 1
        assert c["alpha"].max() > 0.5 and 0.1 < c["z"] < 1.0 and c["fx"] > 0  # the marker pose's depth


def test_paste_scales_and_places_the_label_where_the_part_goes(collected):
    product, collection = collected
    cuts = tray_adapt.load_cutouts(collection, product)
    with pytest.raises(ValueError, match="work scene"):
        tray_adapt.TrayCompositor(product, cuts, "BS+HM+EQ", tray.TrayConfig())
    comp = tray_adapt.TrayCompositor(product, cuts, "BS", tray.TrayConfig())
    rng = np.random.default_rng(0)
    # a 20 x 10 px cut-out whose part fills the middle 10 x 6 (alpha 1), pasted at half size at (60, 40)
    alpha = np.zeros((10, 20), np.float32)
    alpha[2:8, 5:15] = 1.0
    c = {"rgb": np.full((10, 20, 3), 200, np.uint8), "alpha": alpha, "fx": 600.0, "z": 0.4, "part": "p1"}
    img = np.zeros((120, 120, 3), np.float32)
    box = comp._paste(img, c, 0.5, (60.0, 40.0), rng)
    # the part's half-size box, to the pixel area resampling leaves (a partly covered edge pixel)
    assert abs((box[2] - box[0]) - 5.0) <= 1.0 and abs((box[3] - box[1]) - 3.0) <= 1.0, box
    assert abs((box[0] + box[2]) / 2 - 60.0) <= 1.0 and abs((box[1] + box[3]) / 2 - 40.0) <= 1.0
    orig = tray_adapt.TrayCompositor.__new__(tray_adapt.TrayCompositor)
    orig.method, orig.config = "Original", comp.config
    box = orig._paste(np.zeros((120, 120, 3), np.float32), c, 0.5, (60.0, 40.0), rng)
    assert (box[2] - box[0], box[3] - box[1]) == (10.0, 5.0)  # the whole box, backdrop and all
    ox, oy, side = comp.roi
    for _ in range(10):
        s = comp.sample(rng)
        assert s["rgb"].shape == (side, side, 3) and s["rgb"].dtype == np.uint8
        for o in s["objects"]:
            x0, y0, x1, y1 = o["box"]
            assert 0 <= x0 < x1 <= side and 0 <= y0 < y1 <= side and o["part"] in ("p1", "p2")
            assert x0 <= o["keypoint"][0] <= x1 and y0 <= o["keypoint"][1] <= y1


def test_tiny_training_from_the_collection(collected, tmp_path, monkeypatch):
    product, collection = collected
    cfg = tray.TrayConfig(**TINY)
    path = tray_adapt.ensure_from_collection(product, collection, tmp_path, method="Mixed", budget_s=cfg.budget_s,
                                             config=cfg)
    model = tray.load_tray(path)
    assert model.meta["training_source"] == "adapted:Mixed" and model.meta["dataset"] == str(collection)
    assert model.meta["cutouts"] == 8 and model.meta["collected_parts"] == ["p1", "p2"] and model.meta["steps"] >= 2
    assert path == tray_adapt.cached_path(product, collection, tmp_path, "Mixed",
                                          tray.TrayConfig(**{**TINY, "budget_s": cfg.budget_s}))
    assert path != tray_adapt.cached_path(product, collection, tmp_path, "BS", cfg)
    monkeypatch.setattr(tray_adapt, "train_from_collection", lambda *a, **k: pytest.fail("trained again"))
    assert tray_adapt.ensure_from_collection(product, collection, tmp_path, method="Mixed", budget_s=cfg.budget_s,
                                             config=cfg) == path
    rgb, _, _, _ = tray.overhead_frame()
    assert isinstance(tray.TrayDetector.load(path).detect(rgb, score_threshold=0.0), list)
