"""The scenario's collection phase: distinct parts on the rotating stage, COCO set, radar charts, cache."""

from __future__ import annotations

import dataclasses
import json

import pytest

from arcell.cell import collect_phase as cp


@pytest.fixture(scope="module")
def product():
    from arcell.products import load_product

    return load_product("case_study_1")


def _tiny():
    return dataclasses.replace(cp.short_params(), elevations_deg=(45.0,), orientations=8, azimuth_bins=4)


def test_distinct_parts_dedupe_identical_meshes(product):
    firsts, same = cp.distinct_parts(product)
    assert firsts == ["p1", "p2", "p4", "p5"] and same["p2"] == ["p2", "p3"]


def test_collects_two_parts_then_hits_the_cache(product, tmp_path):
    from pycocotools.coco import COCO

    seen = []
    s = cp.collect_product(product, tmp_path / "cache", tmp_path / "run1", max_parts=2, max_frames=6,
                           params=_tiny(), progress=seen.append)
    assert not s["cached"] and [p["part"] for p in s["parts"]] == ["p1", "p2"] == [d["part"] for d in seen]
    assert [(d["k"], d["n"]) for d in seen] == [(1, 2), (2, 2)]  # 'part k/n' progress
    assert s["skipped"] == {"budget": [], "over_cap": ["p4", "p5"]} and s["duplicates"] == {"p2": ["p3"]}
    for p in s["parts"]:
        assert p["frames"] <= 6 and p["kept"] == 4 and p["coverage"] == 1.0, p  # 1 viewpoint x 4 sectors
        assert p["histogram"] == [[1, 1, 1, 1]]
    coco = COCO(str(tmp_path / "cache" / s["dataset"].split("/")[-1] / "annotations.json"))
    assert len(coco.dataset["images"]) == s["images"] == 8
    names = {c["name"] for c in coco.dataset["categories"]}
    assert {"case_study_1/p1", "case_study_1/p2"} <= names
    got = {coco.cats[a["category_id"]]["name"] for a in coco.dataset["annotations"]}
    assert got == {"case_study_1/p1", "case_study_1/p2"}
    assert s["charts"] == ["collection/coverage_1.png"]
    assert (tmp_path / "run1" / "collection" / "coverage_1.png").stat().st_size > 5000

    again = cp.collect_product(product, tmp_path / "cache", tmp_path / "run2", max_parts=2, max_frames=6,
                               params=_tiny())
    assert again["cached"] and again["dataset"] == s["dataset"] and again["parts"] == s["parts"]
    assert again["seconds"] < 2.0 and again["skipped"]["over_cap"] == ["p4", "p5"]
    assert (tmp_path / "run2" / "collection" / "coverage_1.png").is_file()
    # other settings: another cache folder
    assert cp.cache_key(product, ["p1", "p2"], _tiny(), 7) != cp.cache_key(product, ["p1", "p2"], _tiny(), 6)


def test_report_has_the_coverage_section(tmp_path):
    from arcell.cell import report as rpt

    (tmp_path / "collection").mkdir()
    cp.radar_charts(tmp_path / "collection", [{"part": "p1", "coverage": 0.5, "histogram": [[1, 0, 1, 0]]}],
                    (45.0,), 4, 1)
    r = rpt.RunReport(product="x", started="now")
    r.coverage = {"parts": [{"part": "p1", "same_mesh": ["p1", "p9"], "frames": 5, "kept": 2, "coverage": 0.5,
                             "stopped": "frame limit"}], "images": 2, "coverage": 0.5, "cached": True,
                  "seconds": 0.1, "collect_s": 9.0, "dataset": "cache/collections/x_1",
                  "charts": ["collection/coverage_1.png"], "skipped": {"over_cap": ["p7"]}}
    j, h = rpt.write(r, tmp_path)
    page = h.read_text()
    assert "Collection coverage" in page and "data:image/png;base64" in page and "p9" in page and "p7" in page
    assert json.loads(j.read_text())["coverage"]["parts"][0]["kept"] == 2


def test_a_failed_collection_is_a_note_not_an_abort(tmp_path):
    from arcell.cell import report as rpt
    from arcell.cell import scenario

    P = dataclasses.replace(scenario.ScenarioParams(), collect_max_parts=0, collect_cache=str(tmp_path))
    r = rpt.RunReport(product="case_study_1", started="now")
    scenario._collect("case_study_1", r, tmp_path, P, supervisor=None)
    assert "ValueError" in r.coverage["error"] and r.notes and r.notes[0].startswith("collection failed")


def test_a_session_cut_short_by_the_budget_is_not_reused(product, tmp_path):
    s = cp.collect_product(product, tmp_path / "cache", tmp_path / "run1", max_parts=2, max_frames=6,
                           params=_tiny(), budget_s=1e-3)
    assert s["skipped"]["budget"] == ["p1", "p2"], s["skipped"]  # the budget ran out before the first part
    again = cp.collect_product(product, tmp_path / "cache", tmp_path / "run2", max_parts=2, max_frames=6,
                               params=_tiny(), budget_s=1e-3)
    assert not again["cached"]  # collected again, not the partial set
