"""The whole cell end to end through the supervisor: case_study_1 (5 parts) with a surprise swap and --chaos.

Real nodes in real processes: `arcell up --scenario case_study_1 --chaos`. Checks the run report:
every step reported with its pose error (a step out of tolerance is marked failed, never hidden),
the surprise part (p4, a longer pin) triggered a replan through the planner's SetParameters and
the remaining steps ran on the new plan, the detector and the planner were killed and restored,
the bag is readable, the per-step frames and the Pareto plot exist, the collection phase covered the
distinct parts and drew its radar charts.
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

pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scenario")
    params = tmp / "params"
    shutil.copytree(REPO / "params", params)
    sc = yaml.safe_load((params / "scenario.yaml").read_text())
    sc["scenario"]["ros__parameters"].update(detector_budget_s=30.0, detector_cache=str(tmp / "cache"),
                                             collect_cache=str(tmp / "collections"))
    (params / "scenario.yaml").write_text(yaml.safe_dump(sc))
    run_dir = tmp / "run"
    proc = subprocess.run([sys.executable, "-m", "arcell.cli.main", "up", "--scenario", "case_study_1", "--chaos",
                           "--run-dir", str(run_dir), "--params-dir", str(params)],
                          cwd=REPO, env=os.environ.copy(), capture_output=True, text=True, timeout=1200)
    report = json.loads((run_dir / "report.json").read_text()) if (run_dir / "report.json").exists() else None
    return proc, run_dir, report


def test_run_completes_with_a_report(run):
    proc, run_dir, report = run
    assert report is not None, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.returncode in (0, 3), proc.stdout[-3000:] + proc.stderr[-3000:]  # 3: some step out of tolerance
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


def test_every_part_is_assembled_and_measured(run):
    _, run_dir, report = run
    steps = report["steps"]
    assert sorted(s["part"] for s in steps) == ["p1", "p2", "p3", "p4", "p5"]
    for s in steps:
        assert s["position_error_mm"] is not None and s["angle_error_deg"] is not None
        within = s["position_error_mm"] <= 2.0 and s["angle_error_deg"] <= 2.0
        assert s["success"] <= within, s  # out of tolerance is reported as failed
        assert s["position_error_mm"] < 10.0, s  # nothing fell apart
        assert s["frame"] and (run_dir / s["frame"]).is_file()
    assert report["success"] == all(s["success"] for s in steps)


def test_surprise_part_replans_the_rest(run):
    _, _, report = run
    sp = report["surprise"]
    assert sp["variant"] == "case_study_1_long_pin" and sp["swapped_parts"] == ["p4"]
    assert sp["replan_s"] > 0
    assert isinstance(sp["replan_service"], str) and sp["replan_service"]  # ~/replan's answer (or why none)
    assert report["plans"]["after_surprise"]["product"] == "case_study_1_long_pin"
    after = [s for s in report["steps"] if s["plan"] == "after_surprise"]
    assert after and all(s["index"] >= sp["after_step"] for s in after)
    assert report["fixing_plans"]["after_surprise"]["steps"]


def test_chaos_faults_recovered_and_bag_readable(run):
    _, _, report = run
    faults = {f["node"]: f for f in report["faults"]}
    assert {"detector", "sequence_planner"} <= set(faults), report["faults"]
    assert all(f["recovered"] and f["recovery_s"] > 0 for f in faults.values())
    counts = report["bag_messages"]
    assert counts.get("/cell/joint_states", 0) > 10 and counts.get("/planning/assembly_plan", 0) >= 1
