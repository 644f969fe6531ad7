"""Robotic multi-view collection on the rotating stage, closed loop vs fixed sweep, bad input (§2.4.1)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arcell.perception.collection import CollectionParams, Collector, measured_view
from arcell.perception.objects import load_db

SMALL = dict(elevations_deg=(30.0, 60.0), orientations=8, azimuth_bins=4, per_bin=1, workers=0)


@pytest.fixture(scope="module")
def db():
    return load_db()


def test_measured_view_of_a_camera_above():
    from sim.cameras import look_at

    T_wc = look_at((0.3, 0.0, 0.3), (0.0, 0.0, 0.0))
    el, az = measured_view(np.linalg.inv(T_wc))
    assert el == pytest.approx(45.0, abs=1e-6) and az == pytest.approx(0.0, abs=1e-6)


@pytest.mark.slow
def test_closed_loop_needs_fewer_frames_than_the_sweep(db):
    import dataclasses

    out = {}
    with Collector(db, CollectionParams(plan="sweep", **SMALL)) as col:
        for plan in ("sweep", "closed"):
            frames = []
            col.p = dataclasses.replace(col.p, plan=plan)  # one cell and its backgrounds for both plans
            rep = col.run(["PB-A"], frames.append)[0]
            out[plan] = rep
            assert rep.coverage == 1.0 and rep.frames_to_full is not None
            assert all(f.result.by_label().get("PB-A") for f in frames)  # every frame annotated
            assert {f.viewpoint for f in frames} == {0, 1}
            f = frames[0]
            assert f.result.masked.shape == (480, 640, 3) and f.board_distance == pytest.approx(0.4, abs=0.08)
    assert out["sweep"].frames == 16 and out["closed"].frames == out["closed"].frames_to_full == 8
    assert out["closed"].frames_to_full < out["sweep"].frames_to_full


@pytest.mark.slow
def test_markers_never_visible_and_a_stuck_stage_are_counted(db):
    import dataclasses

    from sim.params import CellParams

    p = CollectionParams(plan="closed", max_misses=3, **SMALL)
    with Collector(db, p, hidden_markers=("C-A",)) as col:
        reps = col.run(["C-A", "PB-A"])
    assert reps[0].annotated == 0 and "never seen" in reps[0].stopped and reps[0].frames == 3
    assert col.counts["objects_without_annotations"] == 1
    assert reps[1].coverage == 1.0  # the session went on
    slow = dataclasses.replace(CellParams(real_time=False), stage_max_speed=0.02)
    p = dataclasses.replace(p, stage_timeout_s=0.2, plan="sweep")
    with Collector(db, p, cell_params=slow) as col:
        rep = col.run(["PB-A"])[0]
    assert rep.counts["stage_not_reached"] >= 10 and col.counts["stage_not_reached"] == rep.counts["stage_not_reached"]
    assert 0 < rep.frames < 16  # only the angles it reached


@pytest.fixture(scope="module")
def collected(db, tmp_path_factory):
    from arcell.perception.adapted_sets import collect_dataset

    out = tmp_path_factory.mktemp("collected")
    summary = collect_dataset(out, ["PB-A", "C-B"], CollectionParams(plan="closed", **SMALL), db)
    return out, summary


def test_collected_dataset_is_coco(collected):
    from pycocotools.coco import COCO

    out, summary = collected
    coco = COCO(str(out / "annotations.json"))
    assert len(coco.dataset["images"]) == summary["writer"]["images"] == 16
    img = coco.dataset["images"][0]
    assert len(img["intrinsics"]) == 6 and img["board_distance"] > 0
    assert len(coco.dataset["info"]["chart_source"]) == 24
    assert {coco.cats[a["category_id"]]["name"] for a in coco.dataset["annotations"]} == {"PB-A", "C-B"}


def test_adapt_writes_every_method_and_lowers_bd(collected, tmp_path, db):
    from pycocotools.coco import COCO

    from arcell.perception.adaptation import METHODS
    from arcell.perception.adapted_sets import adapt_dataset
    from arcell.perception.workscene import WorkScene, WorkSceneParams

    out, _ = collected
    ws = WorkScene(WorkSceneParams(crops_per_object=2), cache_dir=tmp_path / "cache")
    try:
        target = ws.capture(db, ["PB-A", "C-B"], tmp_path / "target")
    finally:
        ws.close()
    assert target.background is not None and len(target.crops["PB-A"]) == 2 and target.chart.shape == (24, 3)
    rep = adapt_dataset(out, target, tmp_path / "adapted", db)
    for m in METHODS:
        coco = COCO(str(tmp_path / "adapted" / m / "annotations.json"))
        assert len(coco.dataset["images"]) == 16, m
    # scaled to the work camera's distance: boxes shrink
    o = json.loads((tmp_path / "adapted" / "Original" / "annotations.json").read_text())["annotations"][0]
    b = json.loads((tmp_path / "adapted" / "BS" / "annotations.json").read_text())["annotations"][0]
    assert b["bbox"][2] < 0.7 * o["bbox"][2]
    bd = rep["bd_mean"]
    assert bd["BS+HM+EQ"] < 0.8 * bd["Original"] and bd["BS+HM"] < bd["Original"]
    assert set(rep["bd"]) == {"PB-A", "C-B"} and (tmp_path / "adapted" / "tables.md").exists()


def test_empty_target_scene_keeps_original_and_counts(collected, tmp_path, db):
    from arcell.perception.adapted_sets import adapt_dataset
    from arcell.perception.workscene import load_target

    (tmp_path / "empty").mkdir()
    target = load_target(tmp_path / "empty")
    assert target.empty and target.notes
    rep = adapt_dataset(collected[0], target, tmp_path / "adapted", db)
    c = rep["counts"]
    assert c["Original: images"] == 16 and c["BS: skipped (no_background)"] == 16
    assert "BS: images" not in c and rep["bd"] == {}
