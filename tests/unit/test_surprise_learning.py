"""The surprise part learned in the run (issue 14 point 4), without ROS: the new part alone collected on the
rotating stage, the tray detector fine-tuned from its checkpoint in a child process, the detector node handed
the new checkpoint (SetParameters) before the new part is looked at, and the times from the part's arrival."""

from __future__ import annotations

import dataclasses
import json
import time
import types

import numpy as np
import pytest

from arcell.cell import collect_phase as cp
from arcell.cell import report as rpt
from arcell.cell import scenario
from arcell.cell.progress import Progress
from arcell.learning import tray, tray_adapt
from tests.unit.test_learning_tray import TINY


def _tiny():
    return dataclasses.replace(cp.short_params(), elevations_deg=(45.0,), orientations=8, azimuth_bins=4)


@pytest.fixture(scope="module")
def cell_sets(tmp_path_factory):
    """(case_study_1, its long-pin variant, the old collection (p1, p2), a tiny base detector trained on it)."""
    from arcell.products import load_product

    old_p, new_p = load_product("case_study_1"), load_product("case_study_1_long_pin")
    tmp = tmp_path_factory.mktemp("surprise")
    old = cp.collect_product(old_p, tmp / "coll", None, max_parts=2, max_frames=6, params=_tiny())
    base = tray_adapt.ensure_from_collection(old_p, old["dataset"], tmp / "det", method="BS",
                                             budget_s=TINY["budget_s"], config=tray.TrayConfig(**TINY))
    return old_p, new_p, old["dataset"], base, tmp


def test_collecting_only_the_new_part_gives_a_set_of_its_label(cell_sets, tmp_path):
    _old_p, new_p, _old, _base, _tmp = cell_sets
    frames = []
    s = cp.collect_product(new_p, tmp_path, None, max_frames=6, params=_tiny(), parts=["p4"], on_frame=frames.append)
    data = json.loads((tmp_path / s["dataset"].split("/")[-1] / "annotations.json").read_text())
    assert [c["name"] for c in data["categories"]] == ["case_study_1_long_pin/p4"]
    assert data["annotations"] and {a["category_id"] for a in data["annotations"]} == {data["categories"][0]["id"]}
    assert [p["part"] for p in s["parts"]] == ["p4"] and s["cached"] is False
    assert len(frames) == s["frames"] and all(f.label == "case_study_1_long_pin/p4" for f in frames)
    # a session of the same part is cached; reuse=False collects it again (the run learns it anew)
    assert cp.collect_product(new_p, tmp_path, None, max_frames=6, params=_tiny(), parts=["p4"])["cached"] is True
    again = cp.collect_product(new_p, tmp_path, None, max_frames=6, params=_tiny(), parts=["p4"], reuse=False)
    assert again["cached"] is False and again["dataset"] == s["dataset"]
    with pytest.raises(ValueError, match="no part"):
        cp.collect_product(new_p, tmp_path, None, params=_tiny(), parts=["nope"])


def test_finetune_starts_from_the_base_weights_and_leaves_the_old_part_out(cell_sets, tmp_path, monkeypatch):
    old_p, new_p, old, base, tmp = cell_sets
    new = cp.collect_product(new_p, tmp / "coll", None, max_frames=6, params=_tiny(), parts=["p4"])["dataset"]
    seen = {}
    fit = tray.fit_tray_net

    def spy(*a, **k):
        seen.update(k)
        return fit(*a, **k)

    monkeypatch.setattr(tray, "fit_tray_net", spy)
    out = tmp_path / "ft.pt"
    r = tray_adapt.finetune_from_collection(base, new_p, new, ["p4"], out, old_dataset=old, old_product=old_p,
                                            budget_s=3.0, precision="fp32")
    want = tray.load_tray(base).net.state_dict()
    assert set(seen["init"]) == set(want) and all(np.array_equal(seen["init"][k], want[k]) for k in want)
    assert seen["precision"] == "fp32" and r["bf16"] is False
    meta = tray.load_tray(out).meta
    assert meta["finetuned_from"] == str(base) and meta["training_source"] == "adapted:BS"
    assert meta["new_parts"] == ["p4"] and meta["precision"] == "fp32" and meta["steps"] >= tray_adapt.FINETUNE_MIN_STEPS
    n_old = len(tray_adapt.load_cutouts(old, old_p))
    assert meta["old_cutouts"] == n_old and meta["new_cutouts"] == len(tray_adapt.load_cutouts(new, new_p)) > 0
    # the old collection's version of a part that changed is not trained on: p1 as the 'new' part
    r1 = tray_adapt.finetune_from_collection(base, old_p, old, ["p1"], tmp_path / "ft1.pt", old_dataset=old,
                                             old_product=old_p, budget_s=3.0, precision="fp32")
    assert r1["old_cutouts"] + r1["new_cutouts"] == n_old and r1["new_parts"] == ["p1"]


def test_the_old_sets_cutouts_are_cut_out_once(cell_sets, monkeypatch):
    old_p, _new_p, old, _base, _tmp = cell_sets
    want = tray_adapt.load_cutouts(old, old_p)
    first = tray_adapt.cached_cutouts(old, old_p)
    monkeypatch.setattr(tray_adapt, "load_cutouts", lambda *a, **k: pytest.fail("cut out again"))
    again = tray_adapt.cached_cutouts(old, old_p)
    assert len(first) == len(again) == len(want)
    for a, b in zip(want, again):
        assert a["part"] == b["part"] and a["fx"] == b["fx"] and a["z"] == b["z"]
        assert np.array_equal(a["rgb"], b["rgb"]) and np.array_equal(a["alpha"], b["alpha"])


def test_new_part_is_pasted_at_its_share(cell_sets):
    old_p, new_p, old, _base, tmp = cell_sets
    new = cp.collect_product(new_p, tmp / "coll", None, max_frames=6, params=_tiny(), parts=["p4"])["dataset"]
    cuts = tray_adapt.load_cutouts(old, old_p) + tray_adapt.load_cutouts(new, new_p)
    comp = tray_adapt.TrayCompositor(new_p, cuts, "BS", tray.TrayConfig(), part_weights={"p1": 0.25, "p2": 0.25,
                                                                                         "p4": 0.5})
    rng = np.random.default_rng(0)
    parts = [o["part"] for _ in range(150) for o in comp.sample(rng)["objects"]]
    share = parts.count("p4") / len(parts)
    # binomial: 0.5 +- 4 standard deviations of len(parts) >= 150 draws (a pasted part off the ROI is dropped)
    assert abs(share - 0.5) <= 4 * np.sqrt(0.25 / len(parts)), (share, len(parts))
    with pytest.raises(ValueError, match="weights"):
        tray_adapt.TrayCompositor(new_p, cuts, "BS", tray.TrayConfig(), part_weights={"p1": -1.0})


class _Link:
    """What the surprise learning asks of the graph: parameters, and the collection's publishers."""

    def __init__(self):
        self.params: list[tuple[str, dict]] = []
        self.frames, self.progress = [], []

    def set_params(self, node, timeout=None, **values):
        self.params.append((node, values))
        return []

    def publish_collection_frame(self, frame):
        self.frames.append(frame.label)

    def publish_collection_progress(self, values, message):
        self.progress.append(values)


def test_the_new_part_waits_for_the_served_finetune_and_the_times_are_in_order(cell_sets, tmp_path):
    old_p, new_p, old, base, tmp = cell_sets
    P = scenario.ScenarioParams(collect_cache=str(tmp / "coll"), detector_cache=str(tmp_path / "det"),
                                surprise_budget_s=4.0, surprise_max_frames=4, surprise_precision="fp32")
    report = rpt.RunReport(product=old_p.name, started="now")
    report.coverage = {"dataset": str(old)}
    report.surprise = {"variant": new_p.name, "swapped_parts": ["p4"]}
    progress = Progress(heartbeat_s=0)
    phase = scenario._Phases(report, progress)
    link = _Link()
    detector = types.SimpleNamespace(resolved=True, job=None, get=lambda: base)
    faults: list[dict] = []
    sup = types.SimpleNamespace(failure=None, events=types.SimpleNamespace(faults=lambda: list(faults)))
    t0 = time.monotonic()
    learning = scenario._learn_surprise(link, scenario.spec_for("case_study_1"), new_p, report, tmp_path, P, t0,
                                        detector, progress, sup, phase)
    info = report.surprise["learning"]
    assert learning is not None and info["collection"]["parts"][0]["part"] == "p4", info
    # every frame of the collection went out for the bag, with the live coverage
    assert link.frames and set(link.frames) == {"case_study_1_long_pin/p4"}
    assert info["collection"]["published_frames"] == len(link.frames) == info["collection"]["frames"]
    assert link.progress and link.progress[-1]["label"] == "case_study_1_long_pin/p4"
    learning.before_look("p1")  # an old part: not held for the fine-tune
    learning.before_look("p4")  # the new part: held until the detector node serves the fine-tune
    assert learning.served, info
    served = [v["checkpoint"] for n, v in link.params if n == "detector"]
    assert served == [info["checkpoint"]] and tray.load_tray(served[0]).meta["finetuned_from"] == str(base)
    # the cell idled while the pick waited, and went back to assembling
    pace = [v for n, v in link.params if n == "cell_sim"]
    assert pace[-2:] == [{"real_time": True, "camera_rate_hz": 0.0},
                         {"real_time": P.real_time, "camera_rate_hz": P.camera_rate_hz}]
    # a detector node restarted since (the supervisor starts it with the base checkpoint) is given it again
    faults.append({"node": "sequence_planner"})
    learning.before_look("p5")
    assert [v["checkpoint"] for n, v in link.params if n == "detector"] == served
    faults.append({"node": "detector"})
    learning.before_look("p5")
    assert [v["checkpoint"] for n, v in link.params if n == "detector"] == served * 2 and info["served_again"] == 1
    learning.looked("p4", True)
    learning.picked("p4")
    learning.finish()
    keys = ("arrival_s", "collected_s", "trained_s", "served_s", "detected_s", "picked_s")
    times = [info[k] for k in keys]
    assert times == sorted(times) and times[0] == 0.0, dict(zip(keys, times))
    assert info["training_source"] == "adapted:BS" and info["precision"] == "fp32" and info["budget_s"] == 4.0
    assert info["set"]["new_parts"] == ["p4"] and info["set"]["new_cutouts"] > 0 and info["detected_with"] == "fine-tuned"
    assert "surprise_learn" in report.phases


def _presented_rate(ckpt, product, part_id: str, n: int, seed: int, threshold: float = 0.3,
                    max_dist: float = 0.01) -> tuple[float, float]:
    """(share of n held-out tray renders of the part, presented as the executor does: its assembly orientation,
    a random slot, +-0.15 rad, +-4 mm, in which a detection of score >= threshold lies within max_dist of
    its true centre; the mean score of the detection nearest it). Ground truth here is for scoring only."""
    model = tray.load_tray(ckpt)
    part = product.part(part_id)
    one = types.SimpleNamespace(parts=[part], name=product.name, part=lambda _i: part)
    classes, part_class = tray.part_classes(one, "part")
    scene = tray.TrayScene(one, classes, part_class, tray.TrayConfig(**model.meta["config"]), seed=seed)
    rng = np.random.default_rng(seed)
    hits, scores = 0, []
    try:
        R = np.asarray(part.pose, float)[:3, :3]
        for _ in range(n):
            T = scene.present(part, int(rng.integers(scene.n_slots)), R, float(rng.uniform(-0.15, 0.15)),
                              rng.uniform(-0.004, 0.004, 2))
            scene.cell.set_part_pose(part.id, T)
            rgb, _seg, _ = scene.cell.render("overhead")
            c = tray.centre_of(part.mesh.vertices, T)
            d = tray.nearest(tray.locate(model, rgb, scene.K, scene.T_cam, scene.region["z"], score_threshold=0.05),
                             c[:2], max_dist=max_dist)
            s = 0.0 if d is None else float(d["score"])
            scores.append(s)
            hits += s >= threshold
    finally:
        scene.close()
    return hits / n, float(np.mean(scores))


@pytest.mark.slow
def test_the_finetune_detects_the_new_part_better_than_the_old_detector(tmp_path):
    """A detector trained on two of case_study_1's parts (p1, p2), fine-tuned for p5 (a block it never saw)
    from a short collection of p5: on held-out tray renders of p5 it finds it more often at the same threshold.
    (Measured: 0.50 -> 0.85 of 20, mean score 0.36 -> 0.68, Xeon-AMX bf16, load 8.)"""
    from arcell.products import load_product

    product = load_product("case_study_1")
    old = cp.collect_product(product, tmp_path / "coll", None, max_frames=6, params=_tiny(), parts=["p1", "p2"])
    new = cp.collect_product(product, tmp_path / "coll", None, max_frames=12, parts=["p5"])
    cfg = tray.TrayConfig(input_size=96, width=8, batch=4, min_steps=100, budget_s=20.0)
    base = tray_adapt.ensure_from_collection(product, old["dataset"], tmp_path / "det", budget_s=20.0, config=cfg)
    ft = tray_adapt.ensure_finetuned(base, product, new["dataset"], ["p5"], tmp_path / "det", reuse=False,
                                     old_dataset=old["dataset"], old_product=product, budget_s=15.0)
    assert tray.load_tray(ft).meta["finetuned_from"] == str(base)
    before, s_before = _presented_rate(base, product, "p5", n=30, seed=11)
    after, s_after = _presented_rate(ft, product, "p5", n=30, seed=11)
    assert after > before and s_after > s_before, (before, after, s_before, s_after)
