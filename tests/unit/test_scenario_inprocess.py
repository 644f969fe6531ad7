"""The whole-cell scenario core (arcell.cell.scenario.run) on an in-process cell, without ROS.

``arcell up`` hands ``run`` a graph link and a RosPort over the nodes; here the test builds both
in-process: the planners' ROS-free cores answer for the nodes, and ``DirectPort`` drives a
``sim.Cell``. Nothing of the scenario's own logic is replaced: plan wait, Algorithm 1, execution,
the surprise part's replan through the planner's parameter and ~/replan, verify and the report.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import re
import types

import pytest
import yaml

from arcell.cell import scenario
from arcell.cell.executor import DirectPort
from arcell.cell.graph import LinkError
from arcell.cell.progress import Progress
from arcell.fixing.service import JigPlanner, request_from_assembly_plan
from arcell.params import PARAMS_DIR
from arcell.planning.planner import SequencePlanner, SequencePlannerParams


class InProcessGraph:
    """arcell.cell.graph.GraphLink over the planners' cores and an in-process cell (no recorder, no cameras)."""

    def __init__(self, product: str, cell):
        self.cell = cell
        self.port = DirectPort(cell)
        self.assembly_plans: list[dict] = []
        self.fixing_plans: list[dict] = []
        self.calls: list[str] = []
        self.steps: list[dict] = []  # what publish_steps was given, validated as the ROS link would
        self.planner = SequencePlanner(SequencePlannerParams(product=product))
        self.jig = JigPlanner()
        ok, msg = self._plan(warm_start=False)
        assert ok, msg

    def _plan(self, warm_start: bool) -> tuple[bool, str]:
        ok, msg = self.planner.plan(warm_start=warm_start)
        if ok:  # what the sequence planner node publishes, and the jig planner node's answer to it
            self.assembly_plans.append(json.loads(json.dumps(self.planner.data)))
            fix = self.jig.plan_request(request_from_assembly_plan(self.planner.data))
            self.fixing_plans.append(fix.to_dict())
        return ok, msg

    def trigger(self, service, timeout=None):
        self.calls.append(service)
        if service == "/sequence_planner/replan":
            return self._plan(warm_start=True)
        raise LinkError(f"service {service} is not available (in-process graph)")

    def set_params(self, node, timeout=None, **values):
        self.calls.append(f"set {node} {values}")
        if node == "cell_sim":  # the scenario's pace (idle / assembling): the in-process cell has no pace
            assert set(values) == {"real_time", "camera_rate_hz"}, values
            return []
        assert node == "sequence_planner" and set(values) == {"product"}
        self.planner.set_params(dataclasses.replace(self.planner.params, **values))
        return []

    def cmd(self, op, **kw):
        return self.port.server.handle({"op": op, **kw})

    def watch_image(self, camera):
        pass

    def image_after(self, camera, t_sim, timeout=30.0):
        raise LinkError("no camera frames in the in-process graph")

    def sim_time(self, timeout=30.0):
        return float(self.cmd("sim_time")["t"])

    def publish_steps(self, payload):
        from arcell_msgs_py import schemas
        from arcell_msgs_py.steps import CELL_STEPS

        self.steps.append(schemas.validate(CELL_STEPS, json.loads(json.dumps(payload))))

    def close(self):
        self.calls.append("close")


STAMPED = re.compile(r"^\d\d:\d\d:\d\d (\[[a-z_]+\] |(WARNING|ERROR|CRITICAL) (arcell|sim)[\w.]*: )")


def _console_logging(log_file, console):
    """arcell up's console logging (arcell.cli._console.setup_logging) onto ``console``; the handlers it added."""
    from arcell.cli._console import PROGRESS_LOGGER, setup_logging

    root, prog = logging.getLogger(), logging.getLogger(PROGRESS_LOGGER)
    before = set(root.handlers), set(prog.handlers)
    level = root.level
    setup_logging(log_file, console)
    root.setLevel(level)
    return [(root, h) for h in root.handlers if h not in before[0]] + [(prog, h) for h in prog.handlers
                                                                       if h not in before[1]]


def test_case_study_1_with_a_surprise_part_in_process(tmp_path):
    from sim.cell import Cell

    params = tmp_path / "params"
    params.mkdir()
    sc = yaml.safe_load((PARAMS_DIR / "scenario.yaml").read_text())
    sc["scenario"]["ros__parameters"].update(collect=False, use_detector=False)
    (params / "scenario.yaml").write_text(yaml.safe_dump(sc))
    args = types.SimpleNamespace(run_dir=tmp_path / "run", params_dir=params, chaos=False)
    sup = types.SimpleNamespace(nodes={}, failure=None, events=types.SimpleNamespace(faults=list))
    cell = Cell()
    console = io.StringIO()
    handlers = _console_logging(tmp_path / "run.log", console)
    args.progress = Progress(tmp_path / "run" / "progress.jsonl", heartbeat_s=0.5).start()
    try:
        graph = InProcessGraph("case_study_1", cell)
        rc = scenario.run("case_study_1", sup, args, link=graph, port=graph.port)
    finally:
        args.progress.close()
        for logger, h in handlers:
            logger.removeHandler(h)
        cell.close()
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    # the console: every line 'HH:MM:SS [phase] ...' (or a timestamped warning of our own), step k/n with an ETA
    (tmp_path / "console.txt").write_text(console.getvalue())  # for a failure's reader
    lines = console.getvalue().splitlines()
    assert lines and all(STAMPED.match(ln) for ln in lines), [ln for ln in lines if not STAMPED.match(ln)]
    assert any(re.search(r"\[execute\] step 2/5 .*ETA", ln) for ln in lines), lines
    assert any("[report]" in ln and "steps at their pose" in ln for ln in lines), lines
    events = [json.loads(ln) for ln in (tmp_path / "run" / "progress.jsonl").read_text().splitlines()]
    assert {"phase_start", "phase_end", "progress"} <= {e["kind"] for e in events}
    assert [e["step"] for e in events if e["kind"] == "progress" and e["phase"] == "execute"] == [1, 2, 3, 4, 5]
    assert "set cell_sim {'real_time': False, 'camera_rate_hz': 0.5}" in graph.calls  # assembling: flat out
    assert graph.calls.count("set cell_sim {'real_time': True, 'camera_rate_hz': 0.0}") == 2  # idle before and after
    steps = report["steps"]
    assert rc == scenario.EXIT_OK, (report["notes"], [(s["part"], s["note"]) for s in steps if not s["success"]])
    assert sorted(s["part"] for s in steps) == ["p1", "p2", "p3", "p4", "p5"]
    assert all(s["success"] and s["position_error_mm"] <= 2.0 and s["angle_error_deg"] <= 2.0 for s in steps), steps
    # the surprise part: the planner's product parameter, then its ~/replan, and a plan for the variant
    sp = report["surprise"]
    assert sp["variant"] == "case_study_1_long_pin" and sp["swapped_parts"] == ["p4"], sp
    assert "set sequence_planner {'product': 'case_study_1_long_pin'}" in graph.calls
    assert "/sequence_planner/replan" in graph.calls and graph.calls[-1] == "close"
    assert report["plans"]["after_surprise"]["product"] == "case_study_1_long_pin"
    assert [s["plan"] for s in steps if s["index"] >= sp["after_step"]] == \
        ["after_surprise"] * (len(steps) - sp["after_step"])
    assert any("recorder did not start" in n for n in report["notes"])  # no recorder here: said, not hidden
    # honest records: every shortcut the simulator took is named, and such a step is not arm-built
    summary = report["summary"]
    for s in steps:
        kinds = {k.split(":")[0] for k in s["shortcuts"]}
        assert (s["method"] == "arm") == (not kinds), s
        assert ("scripted placement" in s["note"]) <= ("placed" in kinds), s
        assert ("scripted primitive" in s["note"]) <= bool(kinds & {"rebase", "placed"}), s
    assert summary["arm_built"] == sum(s["success"] and s["method"] == "arm" for s in steps)
    assert summary["scripted"] == sum(s["method"] == "scripted" for s in steps)
    assert summary["shortcuts"].get("pose_truth") == len(steps)  # every target came from the simulated base pose
    inserted = [s for s in steps if s["index"] > 0 and "rebase" not in " ".join(s["shortcuts"])]
    assert inserted and all(any(k.startswith("join:") for k in s["shortcuts"]) for s in inserted)
    assert all(s["peak_contact_force_n"] is None or s["peak_contact_force_n"] >= 0 for s in steps)
    # the step states published as the run went (what /cell/steps carries for the dashboard)
    shown = graph.steps
    assert shown[0]["phase"] == "execute" and shown[0]["steps"][0]["state"] == "running"
    assert all(s["state"] == "pending" for s in shown[0]["steps"][1:])
    last = shown[-1]
    assert last["phase"] == "done" and len(last["steps"]) == len(steps)
    for s, r in zip(last["steps"], steps):
        assert s["part"] == r["part"] and s["state"] == ("ok" if r["success"] else "failed")
        assert s["method"] == r["method"] and s["shortcuts"] == r["shortcuts"]
        assert s["position_error_mm"] == pytest.approx(r["position_error_mm"], abs=1e-3)
    assert any(p["product"] == "case_study_1_long_pin" and p["plan"] == "after_surprise" for p in shown)
    running = [next(s["index"] for s in p["steps"] if s["state"] == "running") for p in shown
               if any(s["state"] == "running" for s in p["steps"])]
    assert running == sorted(running) and running[-1] == len(steps) - 1


@pytest.mark.parametrize("training", ["collection", "simulator"])
def test_prepare_points_the_detector_node_at_the_checkpoint_the_run_will_use(tmp_path, training, monkeypatch):
    """The detector node (and its restarts: the supervisor keeps its arguments) serves the file the
    training writes; the scenario resolves the same path (both start from ScenarioParams)."""
    from arcell.supervision.spec import load_config, specs_from_config

    params = tmp_path / "params"
    params.mkdir()
    sc = yaml.safe_load((PARAMS_DIR / "scenario.yaml").read_text())
    sc["scenario"]["ros__parameters"].update(detector_training=training, detector_cache=str(tmp_path / "det"),
                                             collect_cache=str(tmp_path / "coll"))
    (params / "scenario.yaml").write_text(yaml.safe_dump(sc))
    monkeypatch.setattr(scenario, "_start_detector", lambda *a, **k: (None, "not started in this test"))
    args = types.SimpleNamespace(run_dir=tmp_path / "run", params_dir=params)
    specs = scenario.prepare("case_study_1", specs_from_config(load_config()), args)
    det = next(s for s in specs if s.name == "detector").ros_args
    P = scenario.load_params(args)
    want = str(scenario._detector_path("case_study_1", P))
    assert f"checkpoint:={want}" in det and "camera:=overhead" in det, det
    assert want.startswith(str(tmp_path / "det")) and ("_BS_" in want) == (training == "collection")
    assert f"score_threshold:={P.second_look_score}" in det
