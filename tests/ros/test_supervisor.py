"""The supervisor with real nodes over Fast DDS: readiness from the graph, SIGKILL recovery, `arcell up` exits.

The cell tests bring the simulator up through the supervisor; the tiny-node tests check the same machinery in a second.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from arcell.params import PARAMS_DIR, read_params_file
from arcell.supervision import NodeSpec, Readiness, RestartPolicy, load_config, specs_from_config
from tests.ros.graph import REPO, call, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.timeout(240)]

TINY = "tests.ros.tiny_node"
FAST = RestartPolicy(max_restarts=3, backoff_initial_s=0.2, backoff_max_s=1.0)


def tiny_spec(params_file: Path, restart: RestartPolicy = FAST) -> NodeSpec:
    return NodeSpec(name="tiny", module=TINY, params_file=str(params_file),
                    readiness=Readiness(topics=("/tiny/heartbeat",), services=("/tiny/toggle",), ping=True,
                                        timeout_s=30.0), restart=restart, grace_s=5.0)


def write_tiny_params(path: Path, rate_hz) -> Path:
    path.write_text(yaml.safe_dump({"tiny": {"ros__parameters": {"rate_hz": rate_hz}}}))
    return path


def write_config(path: Path, nodes: list[str], node: dict, **top) -> Path:
    body = {"nodes": nodes, "ready_timeout_s": 120.0, "grace_s": 10.0, "backoff_initial_s": 0.2,
            "node": node, **top}
    path.write_text(yaml.safe_dump({"supervisor": {"ros__parameters": body}}))
    return path


def arcell_up(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "arcell.cli.main", "up", *args], cwd=REPO, env=os.environ.copy(),
                          capture_output=True, text=True, timeout=timeout)


class Counter:
    """Messages of one topic with their arrival times, thread-safe."""

    def __init__(self):
        self.lock = threading.Lock()
        self.msgs: list[tuple[float, object]] = []

    def __call__(self, msg):
        with self.lock:
            self.msgs.append((time.monotonic(), msg))

    def since(self, t0: float) -> list:
        with self.lock:
            return [m for t, m in self.msgs if t >= t0]

    def last(self):
        with self.lock:
            return self.msgs[-1][1] if self.msgs else None


# ---------------------------------------------------------------- tiny node: fast checks of the machinery
def test_tiny_node_is_ready_from_the_graph_and_restored_after_sigkill(ros_node, tmp_path):
    from std_msgs.msg import Float64
    from std_srvs.srv import SetBool

    from arcell_nodes.supervisor import CellSupervisor

    seen = Counter()
    ros_node.create_subscription(Float64, "/tiny/heartbeat", seen, 10)
    client = ros_node.create_client(SetBool, "/tiny/toggle")
    sup = CellSupervisor([tiny_spec(write_tiny_params(tmp_path / "tiny.yaml", 20.0))], tmp_path / "run")
    try:
        assert sup.start()
        assert wait_for(lambda: len(seen.since(0)) >= 5, 15, ros_node)
        assert call(ros_node, client, SetBool.Request(data=True)).success
        old = sup.pid("tiny")
        assert seen.last().data == old
        sup.kill("tiny", signal.SIGKILL, cause="test")
        assert sup.wait_ready("tiny", 30)
        new = sup.pid("tiny")
        assert new != old
        assert wait_for(lambda: seen.last().data == new, 15, ros_node)
        assert call(ros_node, client, SetBool.Request(data=False)).success
    finally:
        sup.stop()
    (fault,) = sup.events.faults()
    assert fault["node"] == "tiny" and fault["signal"] == "SIGKILL" and fault["recovery_s"] > 0
    assert sup.status()["tiny"]["starts"] == 2
    stopped = [e for e in sup.events.of("stopped")]
    assert [(e.detail["returncode"], e.detail["how"]) for e in stopped] == [(0, "sigint")]


def test_hung_node_is_detected_by_heartbeat_and_restarted(ros_node, tmp_path):
    from std_srvs.srv import Trigger

    from arcell_nodes.supervisor import CellSupervisor

    tiny = dataclasses.replace(tiny_spec(write_tiny_params(tmp_path / "tiny.yaml", 20.0)), liveness_timeout_s=2.5)
    sup = CellSupervisor([tiny], tmp_path / "run")
    try:
        assert sup.start()
        old = sup.pid("tiny")
        hang = ros_node.create_client(Trigger, "/tiny/hang")
        assert hang.wait_for_service(timeout_sec=10)
        hang.call_async(Trigger.Request())  # never answered
        crash = sup.events.wait_for(lambda e: e.kind == "crash", 20)
        assert crash is not None and "hung" in crash.detail["reason"]
        assert sup.wait_ready("tiny", 30) and sup.pid("tiny") != old
    finally:
        sup.stop()
    assert "hanging on purpose" in sup.log_path("tiny").read_text()


def test_arcell_up_duration_exits_zero_and_a_wrong_param_type_names_the_node(tmp_path):
    good = write_tiny_params(tmp_path / "good.yaml", 20.0)
    bad = write_tiny_params(tmp_path / "bad.yaml", "fast")
    over = {"module": TINY, "topics": ["/tiny/heartbeat"], "services": ["/tiny/toggle"]}
    cfg_good = write_config(tmp_path / "good_sup.yaml", ["tiny"], {"tiny": {**over, "params_file": str(good)}})
    cfg_bad = write_config(tmp_path / "bad_sup.yaml", ["tiny"], {"tiny": {**over, "params_file": str(bad)}})

    run = tmp_path / "run_ok"
    r = arcell_up("--config", str(cfg_good), "--duration", "1.5", "--run-dir", str(run))
    assert r.returncode == 0, r.stderr
    assert "stopped cleanly" in r.stdout
    summary = json.loads((run / "summary.json").read_text())
    assert summary["failure"] is None and summary["nodes"]["tiny"]["last_rc"] == 0
    assert "tiny node up" in (run / "logs" / "tiny.log").read_text()

    r = arcell_up("--config", str(cfg_bad), "--duration", "1.5", "--run-dir", str(tmp_path / "run_bad"))
    assert r.returncode == 1
    assert "node 'tiny' could not start" in r.stderr and "rate_hz" in r.stderr


def test_a_second_live_node_of_the_same_name_is_refused(tmp_path):
    from arcell.supervision import StartError
    from arcell_nodes.supervisor import CellSupervisor

    params = write_tiny_params(tmp_path / "tiny.yaml", 20.0)
    first = CellSupervisor([tiny_spec(params)], tmp_path / "run1")
    second = None
    try:
        assert first.start()
        # the second cell comes up after the first, as a second `arcell up` would: its probe's discovery
        # window (DISCOVERY_MAX_S from its creation) starts now, not before the first cell's start
        second = CellSupervisor([tiny_spec(params)], tmp_path / "run2")
        with pytest.raises(StartError, match="already running") as err:
            second.start()
        assert err.value.node == "tiny" and second.status()["tiny"]["starts"] == 0
        assert first.state("tiny") == "ready"
    finally:
        if second is not None:
            second.stop()
        first.stop()


def test_arcell_up_names_nodes_that_do_not_exist(tmp_path):
    r = arcell_up("--nodes", "no_such_node", "--duration", "1", "--run-dir", str(tmp_path / "run"))
    assert r.returncode == 1
    assert "no_such_node" in r.stderr


def test_sigterm_to_arcell_up_shuts_the_cell_down_cleanly(tmp_path):
    params = write_tiny_params(tmp_path / "tiny.yaml", 20.0)
    cfg = write_config(tmp_path / "sup.yaml", ["tiny"], {"tiny": {"module": TINY, "params_file": str(params),
                                                                  "topics": ["/tiny/heartbeat"]}})
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "arcell.cli.main", "up", "--config", str(cfg),
                             "--run-dir", str(run)], cwd=REPO, env=os.environ.copy(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (run / "events.jsonl").exists():
            time.sleep(0.1)
        while time.monotonic() < deadline and '"ready"' not in (run / "events.jsonl").read_text():
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in events][-2:] == ["stop", "stopped"]
    assert events[-1]["detail"] == {"returncode": 0, "how": "sigint"}


# ---------------------------------------------------------------- the cell simulator through the supervisor
def _sim_params() -> dict:
    return read_params_file(PARAMS_DIR / "cell_sim.yaml", "cell_sim")


def _rate(stamps: list[float]) -> float:
    return (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0


WINDOW_S = 4.0  # wall seconds of streaming the rates are measured over


def _stamp_s(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _rate_counters(msg) -> dict[str, int] | None:
    """cell_sim's '<camera>_frames' (published) and '<camera>_dropped' counters of one /diagnostics message."""
    for st in msg.status:
        if st.name == "cell_sim: rate":
            return {kv.key: int(kv.value) for kv in st.values if kv.key.endswith(("_frames", "_dropped"))}
    return None


def _check_camera_rate(p: dict, images: dict, joints, diags, t1: float) -> None:
    """The cameras' rate, as far as the node's timing makes it exact.

    cell_sim renders a camera frame every round(physics_hz / camera_rate_hz) physics steps (24 at 240 Hz:
    0.1 s of sim time) and stamps it with that tick's sim time, so:
    1. in sim time the period is exact: every gap between two received frames is a whole number of camera
       periods (1 us: stamps are rounded to ns), one period unless ticks were dropped (real_time: that
       camera's render worker still busy; the node counts those in /diagnostics);
    2. every tick is accounted for: between two /diagnostics messages (stamped with sim time), published +
       dropped frames = the camera ticks in that sim interval, +-2 (a tick at either end; one frame in flight
       in the worker);
    3. on the wall clock frames arrive at (the received rate in sim time) x RTF; the RTF depends on the load
       (README: 0.5-0.8), so it is measured from the joint states' stamps over the same window (the same sim
       clock); tolerance: the first and the last frame's arrival each late by up to one render + one spin
       (README, egl workers under load: 158 ms/frame; the test spins every 50 ms), over the window.
    """
    physics_hz = float(p.get("physics_hz", 240))
    period = max(1, round(physics_hz / float(p.get("camera_rate_hz", 10.0)))) / physics_hz
    js = [(t, _stamp_s(m)) for t, m in joints.msgs if t >= t1]
    rtf = (js[-1][1] - js[0][1]) / (js[-1][0] - js[0][0])
    d = [(_stamp_s(m), c) for t, m in diags.msgs if t >= t1 and (c := _rate_counters(m)) is not None]
    assert len(d) >= 2, "fewer than two cell_sim rate diagnostics in the window"
    (sa, ca), (sb, cb) = d[0], d[-1]
    late_s = 0.158 + 0.05
    for cam, counter in images.items():
        got = [(t, _stamp_s(m)) for t, m in counter.msgs if t >= t1]
        assert len(got) >= 3, (cam, len(got))
        gaps = np.diff([s for _, s in got]) / period
        assert np.all(np.abs(gaps - np.round(gaps)) < 1e-6 / period) and np.all(np.round(gaps) >= 1), (cam, gaps)
        ticks = (sb - sa) / period
        counted = (cb[f"{cam}_frames"] - ca[f"{cam}_frames"]) + (cb[f"{cam}_dropped"] - ca[f"{cam}_dropped"])
        assert abs(counted - ticks) <= 2, (cam, counted, ticks)
        received = sum(1 for _, m in counter.msgs if sa < _stamp_s(m) <= sb)
        assert abs(received - (cb[f"{cam}_frames"] - ca[f"{cam}_frames"])) <= 2, (cam, received)
        wall_span, sim_span = got[-1][0] - got[0][0], got[-1][1] - got[0][1]
        r_wall, r_expected = (len(got) - 1) / wall_span, (len(got) - 1) / sim_span * rtf
        tol = 2 * late_s / wall_span
        print(f"{cam}: {len(got)} frames, gaps {sorted({int(k) for k in np.round(gaps)})} periods; ticks {ticks:.1f}, "
              f"published + dropped {counted}, received {received}; {r_wall:.2f} Hz wall, expected {r_expected:.2f} "
              f"(RTF {rtf:.2f}) +-{100 * tol:.0f} %")
        assert abs(r_wall - r_expected) <= tol * r_expected, (cam, r_wall, r_expected, rtf, tol)


CELL_NODES = ["cell_sim", "annotator"]  # the simulator and a node that consumes its images


@pytest.fixture(scope="class")
def cell(tmp_path_factory):
    """cell_sim + annotator brought up by the supervisor from params/supervisor.yaml (its readiness probes)."""
    from arcell_nodes.supervisor import CellSupervisor

    specs = specs_from_config(load_config(), CELL_NODES)
    assert [s.name for s in specs] == CELL_NODES
    sup = CellSupervisor(specs, tmp_path_factory.mktemp("cell") / "run")
    try:
        assert sup.start()
        yield sup
    finally:
        sup.stop()


class TestCellThroughTheSupervisor:
    """One cell (cell_sim + annotator) brought up by the supervisor for these tests (stopped before the CLI
    tests start theirs)."""

    def test_cell_streams_at_the_configured_rates_and_obeys_commands(self, cell, ros_node):
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import Float64, String
        from std_srvs.srv import SetBool
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        from arcell_msgs_py import detections, names
        from arcell_msgs_py.joints import joint_state_from_msg

        p = _sim_params()
        joints, images, annotations, diags = Counter(), {c: Counter() for c in names.CAMERAS}, Counter(), Counter()
        ros_node.create_subscription(JointState, names.JOINT_STATES, joints, names.QOS_SENSOR)
        ros_node.create_subscription(String, names.ANNOTATIONS, annotations, names.QOS_SENSOR)
        ros_node.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS, diags, 10)
        for cam in names.CAMERAS:
            ros_node.create_subscription(Image, names.image_topic(cam), images[cam], names.QOS_SENSOR)
        t0 = time.monotonic()
        assert wait_for(lambda: len(joints.since(t0)) > 0 and all(len(c.since(t0)) > 0 for c in images.values()),
                        60, ros_node)
        t1 = time.monotonic()
        wait_for(lambda: False, WINDOW_S, ros_node)
        js_rate = _rate([t for t, _ in joints.msgs if t >= t1])
        cam_rates = {c: _rate([t for t, _ in images[c].msgs if t >= t1]) for c in names.CAMERAS}
        print(f"joint_states {js_rate:.1f} Hz, cameras {cam_rates}")
        # joint states on a loaded 2-core machine: within a factor of the configured rate; the figures on an
        # idle machine are arcell bench sim's
        js_cfg = float(p.get("joint_state_rate_hz", 50.0))
        assert 0.3 * js_cfg <= js_rate <= 1.5 * js_cfg
        _check_camera_rate(p, images, joints, diags, t1)
        img = images["overhead"].last()
        assert img.width > 0 and img.height > 0 and len(img.data) == img.step * img.height
        # the annotator (the second node) turns the overhead stream into annotations
        assert wait_for(lambda: annotations.since(t1), 20, ros_node)
        ann = detections.detections_from_msg(annotations.last())
        assert ann["header"]["frame_id"] == names.camera_frame("overhead")

        def position(name: str) -> float:
            s = joint_state_from_msg(joints.last())
            return float(s.position[list(s.names).index(name)])

        arm = names.ARMS[0]
        jn = names.arm_joint_names(arm)
        j1 = position(jn[0])
        stage0 = position(names.STAGE_JOINT)
        traj = JointTrajectory(joint_names=jn)
        target = [position(j) for j in jn]
        target[0] = j1 + 0.4
        pt = JointTrajectoryPoint(positions=target)
        pt.time_from_start.sec = 1
        traj.points.append(pt)
        ros_node.create_publisher(JointTrajectory, names.arm_trajectory_topic(arm), names.QOS_COMMAND).publish(traj)
        ros_node.create_publisher(Float64, names.STAGE_COMMAND, names.QOS_COMMAND).publish(Float64(data=stage0 + 0.5))
        assert wait_for(lambda: abs(position(jn[0]) - (j1 + 0.4)) < 0.05, 30, ros_node), position(jn[0])
        assert wait_for(lambda: abs(math.remainder(position(names.STAGE_JOINT) - stage0 - 0.5, 2 * math.pi)) < 0.05,
                        30, ros_node)

        vac = ros_node.create_client(SetBool, names.JIG_VACUUM)
        assert call(ros_node, vac, SetBool.Request(data=True)).success
        assert call(ros_node, vac, SetBool.Request(data=False)).success


    def test_sigkilled_cell_sim_is_restored_and_the_graph_works_again(self, cell, ros_node):
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import String
        from std_srvs.srv import SetBool

        from arcell_msgs_py import names

        pid, annotator = cell.pid("cell_sim"), cell.pid("annotator")
        cell.kill("cell_sim", signal.SIGKILL, cause="test")
        t_kill = time.monotonic()
        assert cell.wait_ready("cell_sim", 120), cell.status()
        assert cell.pid("cell_sim") != pid
        joints, image, annotations = Counter(), Counter(), Counter()
        ros_node.create_subscription(JointState, names.JOINT_STATES, joints, names.QOS_SENSOR)
        ros_node.create_subscription(Image, names.image_topic("overhead"), image, names.QOS_SENSOR)
        ros_node.create_subscription(String, names.ANNOTATIONS, annotations, names.QOS_SENSOR)
        # the new simulator streams, and the annotator (never restarted) gets its images again
        assert wait_for(lambda: joints.since(t_kill) and image.since(t_kill) and annotations.since(t_kill),
                        60, ros_node)
        assert cell.pid("annotator") == annotator and cell.status()["annotator"]["starts"] == 1
        vac = ros_node.create_client(SetBool, names.JIG_VACUUM)
        assert call(ros_node, vac, SetBool.Request(data=True)).success
        fault = cell.events.faults()[-1]
        assert fault["node"] == "cell_sim" and fault["recovery_s"] is not None
        print(f"cell_sim recovered {fault['recovery_s']:.2f} s after SIGKILL")


def test_arcell_up_with_cell_sim_for_a_duration_and_with_a_wrong_param_type(tmp_path):
    run = tmp_path / "run"
    r = arcell_up("--nodes", "cell_sim", "--duration", "2", "--run-dir", str(run))
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in events] == ["spawn", "ready", "stop", "stopped"]
    assert events[-1]["detail"]["how"] == "sigint" and events[-1]["detail"]["returncode"] == 0

    # a params file with a wrong type: one number becomes a string
    values = _sim_params()
    key = next(k for k, v in values.items() if isinstance(v, float))
    bad_dir = tmp_path / "params"
    bad_dir.mkdir()
    (bad_dir / "cell_sim.yaml").write_text(
        yaml.safe_dump({"cell_sim": {"ros__parameters": {**values, key: "not-a-number"}}}))
    r = arcell_up("--nodes", "cell_sim", "--params-dir", str(bad_dir), "--duration", "2",
                  "--run-dir", str(tmp_path / "bad"))
    assert r.returncode == 1
    assert "node 'cell_sim' could not start" in r.stderr and key in r.stderr
