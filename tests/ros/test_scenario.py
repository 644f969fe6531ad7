"""The whole cell end to end through the supervisor: case_study_1 (5 parts) with a surprise swap and --chaos.

Real nodes in real processes: `arcell up --scenario case_study_1 --chaos`. Checks the run report:
every step reported with its pose error (a step out of tolerance is marked failed, never hidden),
the surprise part (p4, a longer pin) triggered a replan through the planner's SetParameters and
the remaining steps ran on the new plan, the detector and the planner were killed and restored,
the bag is readable, the per-step frames and the Pareto plot exist, the collection phase covered the
distinct parts and drew its radar charts, and every pick came from the detector node's detections (no
nominal-pose fallback).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest
import yaml

from tests.ros.graph import REPO

# the run under a loaded 2-core machine: 557 s at load 10-12 before the surprise part was learned in it (about
# 2 min more now); the run's own subprocess timeout is 1200 s
pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(1500)]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scenario")
    params = tmp / "params"
    shutil.copytree(REPO / "params", params)
    sc = yaml.safe_load((params / "scenario.yaml").read_text())
    # the detector trained on simulator renders: at this short budget the collection-trained one missed 1 and 2 of
    # the 5 presentations in two runs here (README, the vision loop), and this test needs every step to pass
    # the surprise part's fine-tune at a short budget too (at least its 60 steps): the test checks the path
    sc["scenario"]["ros__parameters"].update(detector_budget_s=30.0, detector_training="simulator", surprise_budget_s=30.0,
                                             detector_cache=str(tmp / "cache"),
                                             collect_cache=str(tmp / "collections"))
    (params / "scenario.yaml").write_text(yaml.safe_dump(sc))
    run_dir = tmp / "run"
    proc = subprocess.run([sys.executable, "-m", "arcell.cli.main", "up", "--scenario", "case_study_1", "--chaos",
                           "--run-dir", str(run_dir), "--params-dir", str(params)],
                          cwd=REPO, env=os.environ.copy(), capture_output=True, text=True, timeout=1200)
    report = json.loads((run_dir / "report.json").read_text()) if (run_dir / "report.json").exists() else None
    return proc, run_dir, report


def _why(report) -> str:
    """The report's failed steps and notes, for an assertion message."""
    if not report:
        return "no report\n"
    bad = [{k: s.get(k) for k in ("index", "part", "success", "position_error_mm", "angle_error_deg", "note")}
           for s in report["steps"] if not s["success"]]
    return f"failed steps: {bad}\nnotes: {report['notes']}\nsurprise: {report['surprise']}\n"


def test_run_completes_with_a_report(run):
    proc, run_dir, report = run
    assert report is not None, proc.stdout[-3000:] + proc.stderr[-3000:]
    # 0 only: 3 (EXIT_STEPS_FAILED) is a step out of tolerance, 4 an aborted run
    assert proc.returncode == 0, _why(report) + proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (run_dir / "report.html").stat().st_size > 1000
    assert not any(n.startswith("run aborted") for n in report["notes"]), report["notes"]
    assert {"record", "collect", "plan", "perception", "execute", "surprise_replan", "verify", "total"} \
        <= set(report["phases"])


def test_collection_phase_covers_the_distinct_parts(run):
    _, run_dir, report = run
    cov = report["coverage"]
    assert not cov.get("error"), cov
    assert [p["part"] for p in cov["parts"]] == ["p1", "p2", "p4", "p5"]  # p3 has p2's mesh
    assert cov["cached"] is False and cov["images"] == sum(p["kept"] for p in cov["parts"]) > 0
    assert all(0 < p["coverage"] <= 1 for p in cov["parts"])
    assert cov["charts"] and all((run_dir / c).is_file() for c in cov["charts"])
    assert "Collection coverage" in (run_dir / "report.html").read_text()


def test_every_part_is_assembled_within_the_cell_tolerance(run):
    # README, results of the whole cell: the cell's bar is 2 mm / 2 deg per part at the end of the run (the
    # executor's tolerance, ExecParams; case_study_1 measured 5/5 within 0.11 mm / 0.12 deg)
    from arcell.cell.executor import ExecParams

    tol_mm, tol_deg = ExecParams().tolerance_mm, ExecParams().tolerance_deg
    assert (tol_mm, tol_deg) == (2.0, 2.0)
    _, run_dir, report = run
    steps = report["steps"]
    assert sorted(s["part"] for s in steps) == ["p1", "p2", "p3", "p4", "p5"]
    assert [s["index"] for s in steps] == list(range(5))
    for s in steps:
        assert s["success"], _why(report)
        # position/angle_error: where the part is at the end of the run; step_*: right after its own step
        for key, tol in (("position_error_mm", tol_mm), ("angle_error_deg", tol_deg),
                         ("step_position_error_mm", tol_mm), ("step_angle_error_deg", tol_deg)):
            assert s[key] is not None and 0 <= s[key] <= tol, (key, s)
        assert s["frame"] and (run_dir / s["frame"]).is_file()
    final = report["detection"]["final_errors"]
    assert sorted(final) == sorted(s["part"] for s in steps)
    assert all(e <= tol_mm and a <= tol_deg for e, a in final.values()), final
    assert report["success"] is True
    assert report["summary"]["steps"] == report["summary"]["succeeded"] == 5 and report["summary"]["failed"] == 0
    assert report["summary"]["max_position_error_mm"] <= tol_mm and report["summary"]["max_angle_error_deg"] <= tol_deg


def test_surprise_part_replans_the_rest(run):
    _, _, report = run
    sp = report["surprise"]
    assert "error" not in sp and "skipped" not in sp, sp
    variant = "case_study_1_long_pin"
    assert sp["variant"] == variant and sp["swapped_parts"] == ["p4"]
    assert sp["replan_s"] > 0
    # ~/replan answered success with the new plan's summary (arcell.planning.planner.summarise), i.e. the planner
    # planned the variant and published it; not "not answered (the parameter's watch replanned)"
    assert sp["replan_service"].startswith(f"{variant}: 5 parts, feasible"), sp["replan_service"]
    before, after = report["plans"]["initial"], report["plans"]["after_surprise"]
    assert before["product"] == "case_study_1" and after["product"] == variant and after["feasible"]
    assert after["timing_s"] and sp["planner_timing_s"] == after["timing_s"]  # the replan's own timing
    assert sorted(after["order"]) == ["p1", "p2", "p3", "p4", "p5"]
    # the steps before the surprise ran on the initial plan, every one after it on the new plan
    k = sp["after_step"]
    assert 1 <= k < 5 and sp["placed_kept"] == [s["part"] for s in report["steps"][:k]]
    assert [s["plan"] for s in report["steps"]] == ["initial"] * k + ["after_surprise"] * (5 - k)
    assert report["plans"]["executed_after_surprise"]["executed"][:k] == sp["placed_kept"]
    assert report["fixing_plans"]["after_surprise"]["steps"]


def test_surprise_part_learned_in_the_run(run):
    """The new part collected on the stage (its frames in the bag), the detector fine-tuned for it and served by
    the node before the part was detected and picked, with the times from its arrival."""
    _, _, report = run
    learn = report["surprise"].get("learning")
    assert learn and "error" not in learn, report["surprise"]
    assert learn["parts"] == ["p4"] and learn["collection"]["parts"][0]["kept"] > 0
    keys = ("arrival_s", "collected_s", "trained_s", "served_s", "detected_s", "picked_s")
    times = [learn[k] for k in keys]
    assert times == sorted(times), dict(zip(keys, times))
    assert learn["detected_with"] == "fine-tuned" and learn["training_source"] == "adapted:BS"
    assert learn["set"]["new_parts"] == ["p4"] and learn["set"]["new_cutouts"] > 0 and learn["precision"]
    counts = report["bag_messages"]
    assert counts.get("/collection/image_raw", 0) == learn["collection"]["published_frames"] > 0, counts
    assert counts.get("/collection/annotations", 0) == learn["collection"]["published_frames"]
    assert counts.get("/recording/progress", 0) > 0


def test_chaos_faults_recovered_and_bag_readable(run):
    _, _, report = run
    faults = {f["node"]: f for f in report["faults"]}
    assert {"detector", "sequence_planner"} <= set(faults), report["faults"]
    assert all(f["recovered"] and f["recovery_s"] > 0 for f in faults.values())
    counts = report["bag_messages"]
    assert counts.get("/cell/joint_states", 0) > 10 and counts.get("/planning/assembly_plan", 0) >= 1


def test_picks_come_from_the_detector_node(run):
    _, _, report = run
    det = report["detection"]
    assert det["via"].startswith("detector node"), det
    assert det["training_source"] == "simulator", det  # as this test's params ask
    picked = [s for s in report["steps"] if s["looks"]]
    assert picked and det["presentations"] == len(picked)
    assert det["detected_first_look"] + det["detected_second_look"] + det["undetected"] == det["presentations"]
    assert det["fallbacks"] == 0 and det["undetected"] == 0  # every step passed: nothing was picked unseen
    assert all(s["detected"] and s["detection_error_mm"] is not None for s in picked)
    # the azimuth is the locator's (the hand-eye look / vision / the holder's nominal one / irrelevant), never the
    # presented one
    assert all(s["azimuth"] in ("hand_eye", "vision", "nominal", "irrelevant") for s in picked), \
        [s["azimuth"] for s in picked]
    assert not any(k.startswith("tray_yaw_truth:") for s in picked for k in s["shortcuts"])
    az = det["azimuth"]
    assert az["presentations"] == len(picked) and az["truth"] == 0
    assert az["hand_eye"] + az["vision"] + az["nominal"] + az["irrelevant"] == len(picked)
    # every part that needs an azimuth was looked at by the hand-eye camera, unless its arm held the assembly
    need = [s for s in picked if s["azimuth_fold"] != 0]
    assert all(s["hand_eye"] for s in need), [s["part"] for s in need if not s["hand_eye"]]
    looked = [s for s in need if not s["hand_eye"].get("why", "").startswith("not looked")]
    assert len(det["hand_eye_looks"]) == len(looked), det["hand_eye_looks"]
    assert det["location_error_mm"]["max"] < 45.0  # within the search radius (tray.locate_presented)
    assert len(det["looks"]) == det["presentations"] + det["detected_second_look"]
