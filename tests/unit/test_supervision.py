"""Supervisor core with tiny python -c children: order, readiness, restart/backoff, bounds, shutdown, failures."""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import pytest

from arcell.supervision import (
    Chaos,
    NodeSpec,
    Readiness,
    RestartPolicy,
    StartError,
    Supervisor,
    load_config,
    specs_from_config,
)
from arcell.supervision import events as ev

pytestmark = pytest.mark.timeout(60)

# A child that logs READY, and on SIGINT appends its name to a file and exits 0.
SERVE = r"""
import signal, sys, time
name, out = sys.argv[1], sys.argv[2]
def bye(*_):
    with open(out, "a") as f:
        f.write(name + "\n")
    sys.exit(0)
signal.signal(signal.SIGINT, bye)
print("READY", name, flush=True)
while True:
    time.sleep(0.02)
"""

FAST = RestartPolicy(max_restarts=2, backoff_initial_s=0.1, backoff_factor=2.0, backoff_max_s=1.0,
                     stable_after_s=30.0)
READY_LOG = Readiness(log_pattern=r"READY", timeout_s=15.0)


def spec(name, script=SERVE, args=(), readiness=READY_LOG, restart=FAST, grace_s=2.0):
    return NodeSpec(name=name, cmd=(sys.executable, "-c", script, *args), readiness=readiness,
                    restart=restart, grace_s=grace_s)


def serving(name, out):
    return spec(name, SERVE, (name, str(out)))


def test_starts_in_order_each_after_the_previous_is_ready_and_stops_in_reverse(tmp_path):
    out = tmp_path / "stopped.txt"
    sup = Supervisor([serving(n, out) for n in ("a", "b", "c")], tmp_path / "run")
    assert sup.start()
    try:
        assert all(s["state"] == "ready" for s in sup.status().values())
        seq = [(e.kind, e.node) for e in sup.events if e.kind in (ev.SPAWN, ev.READY)]
        assert seq == [(ev.SPAWN, "a"), (ev.READY, "a"), (ev.SPAWN, "b"), (ev.READY, "b"),
                       (ev.SPAWN, "c"), (ev.READY, "c")]
    finally:
        rcs = sup.stop()
    assert out.read_text().split() == ["c", "b", "a"]
    assert rcs == {"a": 0, "b": 0, "c": 0}
    assert [e.detail["how"] for e in sup.events.of(ev.STOPPED)] == ["sigint"] * 3
    logs = (tmp_path / "run" / "logs" / "b.log").read_text()
    assert "start #1 of b" in logs and "READY b" in logs
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["failure"] is None and set(summary["nodes"]) == {"a", "b", "c"}
    assert len((tmp_path / "run" / "events.jsonl").read_text().splitlines()) == len(sup.events)
    assert sup.stop() == rcs  # idempotent


def test_sigkilled_node_is_restored_and_recovery_is_timed(tmp_path):
    out = tmp_path / "stopped.txt"
    with Supervisor([serving("a", out), serving("b", out)], tmp_path / "run") as sup:
        pid = sup.pid("b")
        sup.kill("b", signal.SIGKILL, cause="chaos")
        assert sup.state("b") == "backoff"
        assert sup.wait_ready("b", 15)
        assert sup.pid("b") != pid
        assert sup.state("a") == "ready"
    faults = sup.events.faults()
    assert len(faults) == 1
    f = faults[0]
    assert f["node"] == "b" and f["cause"] == "chaos" and f["signal"] == "SIGKILL"
    assert f["returncode"] == -signal.SIGKILL and f["restarts"] == 1
    assert f["recovery_s"] >= FAST.backoff_initial_s
    assert sup.status()["b"]["starts"] == 2
    # both still stopped cleanly, in reverse order, the restored b first
    assert out.read_text().split() == ["b", "a"]


def test_crash_loop_backs_off_exponentially_and_gives_up_naming_the_node(tmp_path):
    crashy = "import time; print('READY', flush=True); time.sleep(0.3); raise SystemExit(3)"
    sup = Supervisor([spec("crashy", crashy)], tmp_path / "run")
    assert sup.start()
    try:
        failure = sup.wait(timeout=20)
    finally:
        sup.stop()
    assert failure is not None and "'crashy'" in failure and "exit code 3" in failure
    delays = [e.detail["delay_s"] for e in sup.events.of(ev.RESTART)]
    assert delays == [0.1, 0.2]  # max_restarts=2, backoff 0.1 * 2**k
    assert len(sup.events.of(ev.CRASH)) == 3 and len(sup.events.of(ev.GAVE_UP)) == 1
    assert sup.status()["crashy"]["state"] == "failed"
    spawns = [e.mono for e in sup.events.of(ev.SPAWN)]
    crashes = [e.mono for e in sup.events.of(ev.CRASH)]
    for crash, respawn, delay in zip(crashes, spawns[1:], delays):
        assert respawn - crash >= delay - 0.01


def test_restart_budget_returns_after_a_stable_run(tmp_path):
    crashy = "import time; print('READY', flush=True); time.sleep(0.6); raise SystemExit(1)"
    policy = RestartPolicy(max_restarts=1, backoff_initial_s=0.05, backoff_max_s=0.05, stable_after_s=0.3)
    sup = Supervisor([spec("wobbly", crashy, restart=policy)], tmp_path / "run")
    assert sup.start()
    try:
        time.sleep(3.0)
        assert sup.failure is None  # each run outlived stable_after_s, so one restart at a time suffices
    finally:
        sup.stop()
    assert len(sup.events.of(ev.RECOVERED)) >= 2


def test_a_node_killed_after_a_healthy_run_restarts_at_once_and_a_crash_loop_still_backs_off(tmp_path):
    out = tmp_path / "stopped.txt"
    policy = RestartPolicy(max_restarts=3, backoff_initial_s=0.2, backoff_factor=2.0, backoff_max_s=1.0,
                           stable_after_s=0.3)
    with Supervisor([spec("a", SERVE, ("a", str(out)), restart=policy)], tmp_path / "run") as sup:
        time.sleep(0.5)  # ready longer than stable_after_s: healthy
        sup.kill("a", signal.SIGKILL, cause="test")
        assert sup.wait_ready("a", 15)
        sup.kill("a", signal.SIGKILL, cause="test")  # at once: a short run
        assert sup.wait_ready("a", 15)
    delays = [e.detail["delay_s"] for e in sup.events.of(ev.RESTART)]
    assert delays == [0.0, 0.2]  # the second fault came right after the first recovery: the loop backs off


def test_node_exiting_at_start_is_named_and_the_started_ones_are_stopped(tmp_path):
    out = tmp_path / "stopped.txt"
    bad = "import sys; print(\"ValueError: parameter 'rate_hz' must be a number, got 'fast'\"); sys.exit(1)"
    sup = Supervisor([serving("a", out), spec("b", bad), serving("c", out)], tmp_path / "run")
    with pytest.raises(StartError) as err:
        sup.start()
    assert err.value.node == "b"
    assert "exit code 1" in str(err.value) and "rate_hz" in str(err.value)
    assert out.read_text().split() == ["a"]
    assert sup.status()["c"]["starts"] == 0
    assert [e.node for e in sup.events.of(ev.START_FAILED)] == ["b"]
    assert sup.events.faults() == []


def test_start_retries_apply_only_when_configured(tmp_path):
    flaky = ("import os, sys, pathlib; p = pathlib.Path(sys.argv[1]);"
             "first = not p.exists(); p.touch();"
             "print('READY', flush=True) if not first else sys.exit(2);"
             "import time; time.sleep(30)")
    policy = RestartPolicy(start_retries=1, backoff_initial_s=0.05)
    sup = Supervisor([spec("flaky", flaky, (str(tmp_path / "flag"),), restart=policy)], tmp_path / "run")
    assert sup.start()
    sup.stop()
    assert sup.status()["flaky"]["starts"] == 2


def test_not_ready_in_time_names_the_node_and_the_missing_condition(tmp_path):
    silent = "import time; time.sleep(30)"
    sup = Supervisor([spec("mute", silent, readiness=Readiness(log_pattern="READY", timeout_s=0.8))],
                     tmp_path / "run")
    with pytest.raises(StartError) as err:
        sup.start()
    assert err.value.node == "mute" and "not ready within 0.8 s" in err.value.reason
    assert "READY" in err.value.reason


def test_missing_node_module_is_named_before_anything_starts(tmp_path):
    specs = [NodeSpec("cell_sim_nope", module="arcell_nodes.cell_sim_nope"),
             NodeSpec("also_missing", module="arcell_nodes.also_missing")]
    sup = Supervisor(specs, tmp_path / "run")
    with pytest.raises(StartError) as err:
        sup.start()
    assert "cell_sim_nope" in str(err.value) and "also_missing" in str(err.value)
    assert "not importable" in str(err.value)
    assert len(sup.events) == 0


def test_child_ignoring_sigint_is_terminated_after_the_grace_period(tmp_path):
    stubborn = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN);"
                "print('READY', flush=True); time.sleep(60)")
    sup = Supervisor([spec("stubborn", stubborn, grace_s=0.3)], tmp_path / "run")
    assert sup.start()
    rcs = sup.stop()
    assert rcs["stubborn"] == -signal.SIGTERM
    assert sup.events.of(ev.STOPPED)[0].detail["how"] == "sigterm"


def test_children_get_the_parents_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("ARCELL_TEST_MARKER", "xyz")
    script = "import os; print('READY', os.environ['ARCELL_TEST_MARKER'], os.environ.get('LD_LIBRARY_PATH', '-'), flush=True); import time; time.sleep(30)"
    sup = Supervisor([spec("envy", script)], tmp_path / "run")
    assert sup.start()
    sup.stop()
    assert "READY xyz" in sup.log_path("envy").read_text()


def test_restart_with_a_new_spec_is_not_a_fault(tmp_path):
    out = tmp_path / "stopped.txt"
    sup = Supervisor([serving("a", out)], tmp_path / "run")
    assert sup.start()
    try:
        assert sup.restart("a", serving("a", tmp_path / "other.txt"), timeout=15)
        assert sup.events.faults() == []
    finally:
        sup.stop()
    assert out.read_text().split() == ["a"]
    assert (tmp_path / "other.txt").read_text().split() == ["a"]


def test_chaos_kills_each_target_once_and_waits_for_recovery(tmp_path):
    out = tmp_path / "stopped.txt"
    with Supervisor([serving(n, out) for n in ("a", "b", "c")], tmp_path / "run") as sup:
        chaos = Chaos(sup, ["c", "a"], first_after_s=0.0, interval_s=0.1).start()
        assert chaos.done.wait(20)
        assert chaos.killed == ["c", "a"]
    faults = sup.events.faults()
    assert [f["node"] for f in faults] == ["c", "a"]
    assert all(f["recovery_s"] is not None for f in faults)


def test_kill_of_unknown_or_stopped_node_is_a_clear_error(tmp_path):
    sup = Supervisor([serving("a", tmp_path / "o.txt")], tmp_path / "run")
    with pytest.raises(KeyError, match="unknown node 'zz'"):
        sup.kill("zz")
    with pytest.raises(RuntimeError, match="not running"):
        sup.kill("a")


class SilentProbe:
    """A graph probe whose node never answers a heartbeat."""

    def begin(self, spec):
        pass

    def check(self, spec):
        return []

    def heartbeat(self, spec):
        return None


def test_a_node_that_stops_answering_heartbeats_is_killed_and_restarted(tmp_path):
    hung = NodeSpec("hung", cmd=(sys.executable, "-c", SERVE, "hung", str(tmp_path / "o.txt")),
                    readiness=READY_LOG, restart=FAST, liveness_timeout_s=0.3)
    with Supervisor([hung], tmp_path / "run", graph_probe=SilentProbe()) as sup:
        crash = sup.events.wait_for(lambda e: e.kind == ev.CRASH, 10)
        assert crash is not None and "hung" in crash.detail["reason"]
        assert sup.wait_ready("hung", 10)
    assert sup.status()["hung"]["starts"] >= 2


def test_graph_readiness_needs_a_probe(tmp_path):
    with pytest.raises(ValueError, match="graph_probe"):
        Supervisor([NodeSpec("a", readiness=Readiness(topics=("/x",)))], tmp_path)


def test_backoff_delays():
    p = RestartPolicy(backoff_initial_s=0.5, backoff_factor=2.0, backoff_max_s=3.0)
    assert [p.delay(k) for k in (1, 2, 3, 4, 5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    with pytest.raises(ValueError):
        RestartPolicy(backoff_factor=0.5)


def test_config_file_loads_and_builds_specs():
    cfg = load_config()
    specs = specs_from_config(cfg)
    assert [s.name for s in specs] == list(cfg.nodes)
    sim = specs_from_config(cfg, ["cell_sim"])[0]
    assert sim.readiness.topics and sim.readiness.services and sim.readiness.ping
    cmd = sim.command()
    assert cmd[1:5] == ["-m", "arcell_nodes", "cell_sim", "--ros-args"]  # joins the graph before its imports
    assert cmd[cmd.index("--params-file") + 1].endswith("params/cell_sim.yaml")
    assert cmd[-2:] == ["-r", "__node:=cell_sim"]
    # liveness is on for every node, with a per-node timeout
    live = {s.name: s.liveness_timeout_s for s in specs}
    assert all(t > 0 for t in live.values()), live
    assert live["sequence_planner"] < live["cell_sim"]


@pytest.mark.parametrize("bad", [
    {"max_restarts": "three"},
    {"nodes": []},
    {"node": {"cell_sim": {"topics": "/cell/joint_states"}}},
    {"node": {"cell_sim": {"restarts": 2}}},
    {"node": {"cell_sim": {"services": ["relative/name"]}}},
])
def test_bad_config_is_rejected(tmp_path, bad):
    import yaml

    body = {"nodes": ["cell_sim"], **bad}
    path = tmp_path / "supervisor.yaml"
    path.write_text(yaml.safe_dump({"supervisor": {"ros__parameters": body}}))
    with pytest.raises(ValueError):
        load_config(path)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux")
def test_nodes_do_not_outlive_a_killed_supervisor(tmp_path):
    import subprocess

    driver = f"""
import sys, time
sys.path.insert(0, {str(Path(__file__).resolve().parents[2])!r})
from arcell.supervision import NodeSpec, Readiness, Supervisor
sup = Supervisor([NodeSpec("a", cmd=(sys.executable, "-c", {SERVE!r}, "a", {str(tmp_path / 'o.txt')!r}),
                           readiness=Readiness(log_pattern="READY"))], {str(tmp_path / 'run')!r})
sup.start()
print(sup.pid("a"), flush=True)
time.sleep(60)
"""
    proc = subprocess.Popen([sys.executable, "-c", driver], stdout=subprocess.PIPE, text=True)
    try:
        child = int(proc.stdout.readline())
        assert _alive(child)
        proc.kill()
        proc.wait(5)
        deadline = time.monotonic() + 10
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child)
    finally:
        proc.kill()


# A child that logs READY with the Fast DDS profile file it was given (or '-').
PROFILED = r"""
import os, time
path = os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", "-")
print("READY", path, flush=True)
while True:
    time.sleep(0.02)
"""


def _profiles(log: str) -> list[str]:
    return [line.split()[1] for line in log.splitlines() if line.startswith("READY ")]


def test_each_start_gets_a_fresh_fast_dds_participant_id_and_fast_announcements(tmp_path, monkeypatch):
    from arcell.supervision import dds

    for var in dds.PROFILE_VARS + ("RMW_IMPLEMENTATION",):
        monkeypatch.delenv(var, raising=False)
    with Supervisor([spec("p", PROFILED), spec("q", PROFILED)], tmp_path / "run") as sup:
        for _ in range(2):
            sup.kill("p", signal.SIGKILL, cause="test")
            assert sup.wait_ready("p", 15)
    paths = _profiles(sup.log_path("p").read_text())
    assert len(paths) == 3 and all(Path(p).parent == tmp_path / "run" / "dds" for p in paths)
    texts = [Path(p).read_text() for p in paths]
    ids = [int(t.split("<participantID>")[1].split("<")[0]) for t in texts]
    q_id = int(Path(_profiles(sup.log_path("q").read_text())[0]).read_text().split("<participantID>")[1].split("<")[0])
    assert len(set(ids + [q_id])) == 4  # no id twice: not the live q's, not a killed p's
    assert all("<nanosec>500000000</nanosec>" in t for t in texts)
    assert all(f"<leaseDuration><sec>{dds.NODE_LEASE_S}</sec></leaseDuration>" in t for t in texts)
    spawns = [e.detail.get("dds_participant_id") for e in sup.events.of(ev.SPAWN) if e.node == "p"]
    assert spawns == ids


def test_a_users_fast_dds_profile_is_passed_through_untouched(tmp_path, monkeypatch):
    mine = tmp_path / "mine.xml"
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(mine))
    with Supervisor([spec("p", PROFILED)], tmp_path / "run") as sup:
        pass
    assert _profiles(sup.log_path("p").read_text()) == [str(mine)]
    assert not (tmp_path / "run" / "dds").exists()


def test_cell_sim_gets_a_state_file_in_the_run_folder_and_a_new_graph_starts_empty(tmp_path):
    from arcell.params import from_ros_args
    from arcell.supervision import with_cell_state, with_run_state
    from sim.params import CellParams

    run = tmp_path / "run"
    run.mkdir()
    stale = run / "cell_sim.state.json"
    stale.write_text("{}")  # left by an earlier `arcell up --run-dir run`
    specs = with_run_state(specs_from_config(load_config(), ["cell_sim", "recorder", "detector"]), run)
    assert not stale.exists()
    by = {s.name: s for s in specs}
    P = from_ros_args(CellParams, "cell_sim", by["cell_sim"].command())  # what the node (and its spare) reads
    assert P.state_file == str(stale.resolve())
    assert f"state_file:={run / 'recorder.state'}" in by["recorder"].ros_args
    assert by["detector"].ros_args == specs_from_config(load_config(), ["detector"])[0].ros_args
    # a graph without cell_sim leaves a state file alone
    stale.write_text("{}")
    with_cell_state(specs_from_config(load_config(), ["detector"]), run)
    assert stale.exists()


# A child that listens on a (pretend) Fast DDS SHM port: holds its lock file's flock, as a listener does.
PORT_LISTENER = r"""
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
print("READY", flush=True)
while True:
    time.sleep(0.02)
"""


def test_a_dead_childs_shm_ports_are_held_from_when_its_death_is_seen_not_from_its_next_spawn(tmp_path, monkeypatch):
    import os

    from arcell.supervision import dds

    for var in dds.PROFILE_VARS + ("RMW_IMPLEMENTATION",):
        monkeypatch.delenv(var, raising=False)
    port = dds.SHM / f"fastrtps_port{60000 + os.getpid() % 5000}_el"  # a name no real port has (7000 up)
    slow = RestartPolicy(max_restarts=2, backoff_initial_s=5.0, backoff_max_s=5.0, stable_after_s=30.0)
    try:
        with Supervisor([spec("p", PORT_LISTENER, (str(port),), restart=slow)], tmp_path / "run") as sup:
            assert sup.events.of(ev.READY)[-1].detail["shm_ports"] == [port.name[len("fastrtps_port"):-3]]
            sup.kill("p", signal.SIGKILL, cause="test")  # a short run: its restart waits 5 s
            assert sup._port_locks.held() == [port]  # before the next spawn
            assert sup.state("p") == "backoff"
    finally:
        port.unlink(missing_ok=True)
