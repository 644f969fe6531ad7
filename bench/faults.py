"""`arcell bench faults`: SIGKILL each node of the graph, the supervisor restarts it, seconds until it serves again.

`arcell bench faults [--nodes a,b] [--kill a] [--trials 5] [--scene N] [--json FILE] [--standby | --no-standby]`
The graph of params/supervisor.yaml comes up under the supervisor (as `arcell up` runs it). For each
node (or each of ``--kill``, the others only running beside them), ``--trials`` times (each timed as the first fault after a healthy run, which the supervisor
restarts without delay): SIGKILL, then seconds until the new instance serves: it answers
``/<node>/list_parameters`` (its executor serves requests) and every topic it alone publishes
delivers a message to a fresh subscription (measured here, from the kill, with our own rclpy
participant; not the supervisor's readiness). The median is reported. A healthy run includes the
node's spare (params/supervisor.yaml ``spare``): each kill waits until the supervisor has one ready.

With ``--scene N`` the bench first spawns N parts into cell_sim (N - 1 in tray holders, one on the
evacuated jig); after each cell_sim kill it checks that the new instance lists the same parts at the
same poses (``scene_kept``: the worst position difference, ground truth read for scoring only).

Each trial is traced: the nodes write their start phases (arcell_nodes._starttrace: forked, rclpy
imported, module imported, a spare's go, rclpy.init, construction, spinning, and cell_sim's own), the
supervisor's events give when it saw the death and started the next instance, and the probe notes
when its graph first holds the new instance (a /rosout writer gid not seen at the kill) and when it
first answered: printed per trial and as medians, in seconds after the kill, and in the JSON.

While the nodes are killed the recorder records a 50 Hz tick topic this bench publishes into one
bag; its own kills (the recorder's trials) measure the seconds of ticks lost per kill (target
<= 1 s), and after every kill of any node the bag is opened with the rosbags reader and each
MCAP file with the mcap reader (``readable``). The recorder runs with a hot standby where
params/recorder.yaml says ``standby: true`` (the default) or with ``--standby``, alone with
``--no-standby``: with a standby each recorder kill SIGKILLs whichever recorder holds the bag's
writer lock. Runs on its own ROS_DOMAIN_ID with localhost discovery unless ROS_DOMAIN_ID is set.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import random
import shutil
import signal
import statistics
import tempfile
import threading
import time
from pathlib import Path

TICK_TOPIC = "/bench_faults/tick"
TICK_HZ = 50.0
PING_RESEND_S = 0.2  # a request sent before the new server matched is lost: ask again
TOPIC_SEEN_S = 3.0  # how long a node's topics are watched, before the kills, to find the ones it publishes
STABLE_S = 0.25  # a node up this long counts as healthy here: less than the pause after each recovery
IGNORED_TOPICS = {"/rosout", "/parameter_events", "/diagnostics", TICK_TOPIC}


class _Probe:
    """Our own rclpy participant (its own context, spun in a thread): pings, fresh subscriptions, ticks."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String

        from arcell.supervision import dds
        from arcell_msgs_py import names

        self._rclpy = rclpy
        dds.announce_fast()  # the supervisor's probe in this process has set it already: the same profile
        self.ctx = rclpy.Context()
        rclpy.init(args=[], context=self.ctx)
        self.node = rclpy.create_node("bench_faults", context=self.ctx, start_parameter_services=False)
        self._ex = SingleThreadedExecutor(context=self.ctx)
        self._ex.add_node(self.node)
        self.ticks: list[float] = []  # monotonic publish time of tick i
        self.ticking = False
        self._String = String
        self._tick_pub = self.node.create_publisher(String, TICK_TOPIC, names.QOS_RECORD)
        self.node.create_timer(1.0 / TICK_HZ, self._tick)
        self._clients: dict[str, object] = {}
        self.spin_errors: list[str] = []
        self._thread = threading.Thread(target=self._spin, name="bench-faults", daemon=True)
        self._thread.start()

    def _spin(self):
        # spin_once in a loop, not spin(): one error in a callback (a subscription destroyed from the main
        # thread under the executor's wait, seen at load 20) must not stop every later ping and message
        while self._rclpy.ok(context=self.ctx):
            try:
                self._ex.spin_once(timeout_sec=0.1)
            except Exception as exc:
                if not self._rclpy.ok(context=self.ctx):
                    break  # context shut down at close()
                self.spin_errors.append(f"{type(exc).__name__}: {exc}")

    def _tick(self):
        if self.ticking:
            self._tick_pub.publish(self._String(data=str(len(self.ticks))))
            self.ticks.append(time.monotonic())

    def call(self, srv_type, name: str, request, timeout: float = 20.0):
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f"service {name} not available")
            fut = client.call_async(request)
            done = threading.Event()
            fut.add_done_callback(lambda _f: done.set())
            if not done.wait(timeout) or fut.result() is None:
                raise TimeoutError(f"service {name} did not answer")
            return fut.result()
        finally:
            self.node.destroy_client(client)

    def wait_for_nodes(self, nodes, timeout: float) -> None:
        """Until this participant's graph lists every one of ``nodes`` and one more second has passed
        (their endpoints follow the participants), or ``timeout``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            have = {n for n, _ns in self.node.get_node_names_and_namespaces()}
            if set(nodes) <= have:
                time.sleep(1.0)
                return
            time.sleep(0.05)

    def own_topics(self, node: str) -> list[tuple[str, object]]:
        """(topic, QoS) of the topics only ``node`` publishes that deliver a message within TOPIC_SEEN_S."""
        try:
            pubs = self.node.get_publisher_names_and_types_by_node(node, "/")
        except Exception:
            return []
        cands = []
        for topic, types in pubs:
            infos = self.node.get_publishers_info_by_topic(topic)
            if topic in IGNORED_TOPICS or not infos or any(i.node_name != node for i in infos):
                continue
            cands.append((topic, types[0], infos[0].qos_profile))
        seen = self._first_messages([(t, ty, q) for t, ty, q in cands], TOPIC_SEEN_S)
        return [(t, (ty, q)) for (t, ty, q), s in zip(cands, seen) if s is not None]

    def _first_messages(self, topics, timeout: float, t0: float | None = None, stop=None) -> list[float | None]:
        """Seconds from ``t0`` to the first message on each of ``topics`` (fresh subscriptions); None if none came."""
        from rclpy.qos import HistoryPolicy, QoSProfile

        from arcell_nodes.recorder import message_class

        t0 = time.monotonic() if t0 is None else t0
        first: list[float | None] = [None] * len(topics)
        subs = []
        for k, (topic, msgtype, qos) in enumerate(topics):
            # the graph reports the writer's reliability and durability; its history reads UNKNOWN
            q = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=qos.reliability,
                           durability=qos.durability)

            def cb(_msg, k=k):
                if first[k] is None:
                    first[k] = time.monotonic() - t0
            subs.append(self.node.create_subscription(message_class(msgtype), topic, cb, q, raw=True))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(f is None for f in first) and not (stop and stop()):
            time.sleep(0.01)
        for s in subs:
            self.node.destroy_subscription(s)
        return first

    def serving_again(self, node: str, topics, t_kill: float, timeout: float) -> dict:
        """Seconds from ``t_kill`` until ``node`` answers ~/list_parameters and each of ``topics`` delivers."""
        from rcl_interfaces.srv import ListParameters

        client = self._clients.get(node)
        if client is None:
            client = self._clients[node] = self.node.create_client(ListParameters, f"/{node}/list_parameters")
        answered: list[float] = []

        def on_done(fut):
            if fut.exception() is None and fut.result() is not None:
                answered.append(time.monotonic() - t_kill)

        result: dict = {}
        stale = self._rosout_gids(node)  # the dead instance's writer lingers in the graph (its lease)
        discovered: list[float] = []

        def watch_topics():
            result["topics"] = self._first_messages([(t, ty, q) for t, (ty, q) in topics], timeout, t_kill)

        watcher = threading.Thread(target=watch_topics, daemon=True)
        watcher.start()
        futs, sent = [], 0.0
        deadline = t_kill + timeout
        while not answered and time.monotonic() < deadline:
            if not discovered and self._rosout_gids(node) - stale:
                discovered.append(time.monotonic() - t_kill)
            if time.monotonic() - sent >= PING_RESEND_S:
                fut = client.call_async(ListParameters.Request(depth=1))
                fut.add_done_callback(on_done)
                futs.append(fut)
                sent = time.monotonic()
            time.sleep(0.01)
        watcher.join(max(0.0, deadline - time.monotonic()) + 1.0)
        for f in futs:
            f.cancel()
        ping = min(answered) if answered else None
        per_topic = dict(zip([t for t, _ in topics], result.get("topics", [None] * len(topics))))
        times = [ping, *per_topic.values()]
        return {"serving_again_s": None if any(t is None for t in times) else round(max(times), 3),
                "answered_s": None if ping is None else round(ping, 3),
                "discovered_s": round(discovered[0], 3) if discovered else None,
                "topics_s": {t: (None if s is None else round(s, 3)) for t, s in per_topic.items()}}

    def _rosout_gids(self, node: str) -> set[bytes]:
        """Endpoint gids of ``node``'s /rosout writers as this participant's graph has them."""
        try:
            return {bytes(i.endpoint_gid) for i in self.node.get_publishers_info_by_topic("/rosout")
                    if i.node_name == node}
        except Exception:
            return set()

    def close(self):
        try:
            self._ex.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            self._rclpy.try_shutdown(context=self.ctx)
            self._thread.join(2.0)


PHASES = ("seen_dead", "spawned", "forked", "main", "rclpy_imported", "module_imported", "go", "rclpy_init",
          "construct", "spin")  # then the probe's: discovered, answered, serving


def start_phases(trace: Path, events, node: str, t_kill: float) -> dict[str, float]:
    """Seconds from ``t_kill`` to each start phase of ``node``'s next instance: the supervisor's events
    (``seen_dead``: the crash seen, ``spawned``: a new process started or a spare given its go) and
    the marks that instance wrote to ``trace`` (arcell_nodes._starttrace: the fork, ``python -m
    arcell_nodes`` entered, rclpy imported and initialised, the node module imported, a spare's go,
    its construction begun and done), in time order (a spare's first marks come before the kill)."""
    from arcell.supervision import events as ev

    out: dict[str, float] = {}
    pid = None
    for e in events.snapshot():
        if e.node != node or e.mono < t_kill:
            continue
        if e.kind == ev.CRASH and "seen_dead" not in out:
            out["seen_dead"] = e.mono - t_kill
        elif e.kind == ev.SPAWN and pid is None:
            out["spawned"] = e.mono - t_kill
            pid = e.detail.get("pid")
    if pid is not None and trace.exists():
        for line in trace.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a line being written
            if rec.get("pid") == pid and rec.get("phase") not in out:
                out[rec["phase"]] = rec["mono"] - t_kill
    # the standard phases in order, then a node's own marks (cell_sim.cell_built, ...) in time order
    extra = sorted((k for k in out if k not in PHASES), key=out.get)
    return dict(sorted(((k, round(out[k], 3)) for k in [*PHASES, *extra] if k in out), key=lambda kv: kv[1]))


def from_spare(events, node: str, t_kill: float) -> bool | None:
    """Whether ``node``'s first start after ``t_kill`` was a spare's go (None: no start seen)."""
    from arcell.supervision import events as ev

    return next((bool(e.detail.get("spare")) for e in events.snapshot()
                 if e.node == node and e.kind == ev.SPAWN and e.mono >= t_kill), None)


def _cell_command(probe: _Probe, **req) -> dict:
    from diagnostic_msgs.srv import AddDiagnostics

    from arcell_msgs_py import names, schemas

    r = probe.call(AddDiagnostics, names.CELL_COMMAND,
                   AddDiagnostics.Request(load_namespace=schemas.dumps(schemas.CELL_COMMAND, req)))
    if not r.success:
        raise RuntimeError(r.message)
    return schemas.loads(schemas.CELL_COMMAND_RESULT, r.message)


def spawn_scene(probe: _Probe, folder: Path, n: int) -> None:
    """``n`` boxes in the tray's slots, each held by a tray holder, and one on the evacuated jig: a scene
    for the restarted cell_sim to restore (sim/state.py)."""
    import numpy as np
    import trimesh
    from std_srvs.srv import SetBool

    from arcell_msgs_py import names

    mesh = folder / "scene_box.stl"
    box = trimesh.creation.box([0.02, 0.03, 0.04])
    box.apply_translation([0, 0, 0.02])
    box.export(mesh)
    slots = int(_cell_command(probe, op="tray_slots")["n"])
    for i in range(n - 1):
        T = np.asarray(_cell_command(probe, op="tray_slot", index=i % slots)["pose"])
        T[2, 3] += 0.05 * (i // slots)
        _cell_command(probe, op="spawn", part=f"box{i}", mesh=str(mesh), pose=T.tolist(), hold=True)
    T = np.asarray(_cell_command(probe, op="jig_top")["pose"])
    T[2, 3] += 0.001
    _cell_command(probe, op="spawn", part="on_jig", mesh=str(mesh), pose=T.tolist())
    time.sleep(1.5)  # it settles into the vented bed
    probe.call(SetBool, names.JIG_VACUUM, SetBool.Request(data=True))
    time.sleep(0.5)  # a pose save after the last change


def scene_kept(probe: _Probe, before: dict) -> dict:
    """The restarted cell_sim's parts against ``before`` (id -> pose): same ids, the largest position
    difference (ground truth: for scoring only)."""
    import numpy as np

    after = _cell_command(probe, op="part_poses")["poses"]
    diff = max((float(np.linalg.norm(np.asarray(after[k])[:3, 3] - np.asarray(v)[:3, 3]))
                for k, v in before.items() if k in after), default=0.0)
    return {"same_parts": sorted(after) == sorted(before), "max_diff_mm": round(1e3 * diff, 3),
            "held": _cell_command(probe, op="held_parts")["parts"]}


def dds_of_start(events, node: str, t_kill: float) -> dict:
    """The Fast DDS participant id and the SHM ports of ``node``'s first instance after ``t_kill`` (its
    ``spawn`` and ``ready`` events): where a slow trial's new instance took a port a dead one had held."""
    from arcell.supervision import events as ev

    out: dict = {}
    for e in events.snapshot():
        if e.node != node or e.mono < t_kill:
            continue
        if e.kind == ev.SPAWN and "dds_id" not in out:
            out["dds_id"] = e.detail.get("dds_participant_id")
        elif e.kind == ev.READY and "shm_ports" not in out:
            out["shm_ports"] = e.detail.get("shm_ports")
    return out


def bag_readable(bag: Path) -> tuple[bool, str]:
    """Whether ``bag`` is readable as it stands: a copy of its folder (what a kill of the recorder right now
    would leave) opens in the rosbags reader, every MCAP file's summary and messages read with the mcap
    reader, and both count the same messages. The copy keeps a live recorder's later writes out."""
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    with tempfile.TemporaryDirectory(prefix="arcell_faults_bag_") as tmp:
        copy = Path(tmp) / bag.name
        shutil.copytree(bag, copy)
        try:
            with Reader(copy) as r:
                n = sum(1 for _ in r.messages())
        except Exception as exc:
            return False, f"rosbags: {type(exc).__name__}: {exc}"
        m = 0
        files = sorted(copy.glob("*.mcap"))
        for f in files:
            try:
                with open(f, "rb") as fh:
                    reader = make_reader(fh)
                    if reader.get_summary() is None:
                        return False, f"mcap: {f.name} has no summary"
                    m += sum(1 for _ in reader.iter_messages())
            except Exception as exc:
                return False, f"mcap: {f.name}: {type(exc).__name__}: {exc}"
        if files and m != n:
            return False, f"rosbags read {n} message(s), the mcap reader {m}"
        return True, f"{n} message(s) in {len(files)} file(s)"


def tick_seqs(bag: Path) -> set[int]:
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader
    from std_msgs.msg import String

    with Reader(bag) as r:
        return {int(deserialize_message(bytes(d), String).data)
                for c, _t, d in r.messages() if c.topic == TICK_TOPIC}


def lost_per_kill(ticks: list[float], recorded: set[int], kills: list[float], end: float) -> list[float]:
    """Seconds of ticks lost around each kill: the ticks published from 1.5 s before it (the unflushed tail)
    until the next kill's window (or ``end``) that the bag lacks, times the tick period."""
    out = []
    for k, t in enumerate(kills):
        lo, hi = t - 1.5, (kills[k + 1] - 1.5 if k + 1 < len(kills) else end)
        missing = sum(1 for i, ti in enumerate(ticks) if lo <= ti < hi and i not in recorded)
        out.append(round(missing / TICK_HZ, 3))
    return out


def _recorder_params(tmp: Path, bag: Path, standby: bool | None = None) -> Path:
    """params/recorder.yaml with the tick as its only topic, ``output`` set to ``bag`` (and ``standby``
    where not None)."""
    import yaml

    from arcell.params import PARAMS_DIR

    doc = yaml.safe_load((PARAMS_DIR / "recorder.yaml").read_text())
    doc["recorder"]["ros__parameters"].update(topics=[TICK_TOPIC], output=str(bag))
    if standby is not None:
        doc["recorder"]["ros__parameters"]["standby"] = bool(standby)
    pf = tmp / "recorder.yaml"
    pf.write_text(yaml.safe_dump(doc))
    return pf


def _median_phases(rows: list[dict]) -> dict[str, float]:
    """Per phase (start phases, then discovered / answered / serving), the median over the trials that have it."""
    vals: dict[str, list[float]] = {k: [] for k in PHASES}
    for r in rows:
        for k, v in r.get("phases_s", {}).items():
            vals.setdefault(k, []).append(v)
    vals.update({k: [] for k in ("discovered", "answered", "serving")})
    for r in rows:
        for k in ("discovered", "answered", "serving"):
            v = r.get(f"{k}_s" if k != "serving" else "serving_again_s")
            if v is not None:
                vals[k].append(v)
    return dict(sorted(((k, round(statistics.median(v), 3)) for k, v in vals.items() if v), key=lambda kv: kv[1]))


def main(argv: list[str]) -> int:
    logging.getLogger("arcell.supervision").setLevel(logging.ERROR)  # the faults here are on purpose
    ap = argparse.ArgumentParser(prog="arcell bench faults", description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", default="", help="comma-separated nodes of params/supervisor.yaml (default: all)")
    ap.add_argument("--kill", default="", help="comma-separated nodes to kill, of those run (default: every one)")
    ap.add_argument("--trials", type=int, default=5, help="SIGKILLs per node (default 5); the median is reported")
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds a killed node may take to serve again")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--scene", type=int, default=0, help="spawn this many parts into cell_sim first (the last on "
                                                         "the evacuated jig): each cell_sim kill then restores them")
    sb = ap.add_mutually_exclusive_group()
    sb.add_argument("--standby", action="store_const", const=True, dest="standby",
                    help="hot-standby recorder (standby: true, the default of params/recorder.yaml): each "
                         "recorder trial kills the one writing the bag")
    sb.add_argument("--no-standby", action="store_const", const=False, dest="standby",
                    help="the recorder alone (standby: false)")
    args = ap.parse_args(argv)
    if args.trials < 1:
        ap.error("--trials must be >= 1")
    if "ROS_DOMAIN_ID" not in os.environ:
        os.environ["ROS_DOMAIN_ID"] = str(random.Random().randint(150, 230))
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

    from std_srvs.srv import Trigger

    from arcell.recording.standby import lock_holder
    from arcell.supervision import load_config, specs_from_config, with_recorder_standby, with_run_state
    from arcell.supervision.spec import replace
    from arcell_nodes._starttrace import ENV as START_TRACE_ENV
    from arcell_nodes.supervisor import CellSupervisor

    cfg = load_config()
    only = [n for n in args.nodes.split(",") if n]
    unknown = [n for n in only if n not in cfg.nodes]
    if unknown:
        ap.error(f"unknown node(s) {unknown}; params/supervisor.yaml has {cfg.nodes}")
    tmp = Path(tempfile.mkdtemp(prefix="arcell_bench_faults_"))
    bag = tmp / "bag"
    specs = with_run_state(specs_from_config(cfg, only or None), tmp / "run")
    # every kill is timed as the first fault after a healthy run (which the supervisor restarts at once):
    # the trials are seconds apart, not stable_after_s (30 s), so that is shortened to STABLE_S here, with
    # a restart budget for all trials and no backoff growth should a kill still come early
    specs = [replace(s, restart=dataclasses.replace(s.restart, max_restarts=args.trials + 1, backoff_factor=1.0,
                                                    stable_after_s=STABLE_S),
                     **({"params_file": str(_recorder_params(tmp, bag, args.standby))} if s.name == "recorder" else {}))
             for s in specs]
    names = [s.name for s in specs]  # a standby recorder is killed as the recorder, when it writes
    victims = [n for n in args.kill.split(",") if n] or names
    if set(victims) - set(names):
        ap.error(f"--kill {sorted(set(victims) - set(names))}: not among the nodes run ({names})")
    specs = with_recorder_standby(specs, tmp / "run")
    recording = "recorder" in names
    print(f"nodes {', '.join(names)}; {args.trials} SIGKILL(s) each of {', '.join(victims)}; run folder {tmp / 'run'}",
          flush=True)

    trace = tmp / "start_trace.jsonl"
    os.environ[START_TRACE_ENV] = str(trace)  # the children's start phases (the supervisor passes env on)
    sup = CellSupervisor(specs, tmp / "run", poll_period_s=cfg.poll_period_s)
    probe = None
    nodes: dict[str, dict] = {}
    kills_of_recorder: list[float] = []
    checks: list[dict] = []
    try:
        t = time.monotonic()
        sup.start()
        print(f"graph up in {time.monotonic() - t:.1f} s", flush=True)
        probe = _Probe()
        probe.wait_for_nodes(names, 10.0)  # own_topics asks this participant's graph: it must have them
        if recording:
            probe.ticking = True
            time.sleep(1.0)  # the recorder discovers the tick topic
            answer = probe.call(Trigger, "/recorder/start", Trigger.Request())
            if not answer.success:
                print(f"recorder did not start: {answer.message}")
                return 1
            time.sleep(2.0)
        if args.scene > 0 and "cell_sim" in names:
            spawn_scene(probe, tmp, args.scene)
        for name in victims:
            topics = probe.own_topics(name)
            rows = []
            for trial in range(args.trials):
                victim = (lock_holder(bag) or name) if name == "recorder" else name
                # a healthy run includes the node's spare, where it has one (params/supervisor.yaml spare)
                spare_ready = sup.wait_spare(victim, args.timeout)
                scene = _cell_command(probe, op="part_poses")["poses"] if victim == "cell_sim" and args.scene else None
                t_kill = time.monotonic()
                sup.kill(victim, signal.SIGKILL, cause="bench faults")
                if name == "recorder":
                    kills_of_recorder.append(t_kill)
                if recording:
                    ok, why = bag_readable(bag)
                    checks.append({"after_kill_of": name, "trial": trial, "readable": ok, "detail": why})
                row = probe.serving_again(victim, topics, t_kill, args.timeout)
                row["phases_s"] = start_phases(trace, sup.events, victim, t_kill)
                row["spare"] = from_spare(sup.events, victim, t_kill)
                row["spare_ready_at_kill"] = spare_ready
                rows.append(row)
                print(f"  {victim} #{trial + 1}: serving again {row['serving_again_s']} s (answered "
                      f"{row['answered_s']} s; topics {row['topics_s']})", flush=True)
                print(f"    {'spare' if row['spare'] else 'new process'}: "
                      + ", ".join(f"{k} {v}" for k, v in row["phases_s"].items())
                      + f", discovered {row['discovered_s']}, answered {row['answered_s']}", flush=True)
                ready = row["serving_again_s"] is not None and sup.wait_ready(victim, args.timeout)
                row["dds"] = dds_of_start(sup.events, victim, t_kill)  # its SHM ports: in the ready event
                if scene is not None and ready:
                    row["scene"] = scene_kept(probe, scene)
                print(f"    dds {row['dds']}" + (f"; scene {row['scene']}" if "scene" in row else ""), flush=True)
                if not ready:
                    print(f"  {victim} did not serve again: {sup.status()[victim].get('reason', '')}")
                    break
                time.sleep(2.0 if name == "recorder" else 0.5)  # the recorder's new split holds ticks again
            served = [r["serving_again_s"] for r in rows if r["serving_again_s"] is not None]
            nodes[name] = {"serving_again_s": round(statistics.median(served), 3) if len(served) == len(rows) else None,
                           "trials": len(rows), "each_s": [r["serving_again_s"] for r in rows],
                           "answered_s": [r["answered_s"] for r in rows], "topics": [t for t, _ in topics],
                           "spare": [r.get("spare") for r in rows],
                           "phases_median_s": _median_phases(rows), "trials_detail": rows}
            if any("scene" in r for r in rows):
                nodes[name]["scene_kept"] = [r.get("scene") for r in rows]
        recorder_kill = None
        if recording:
            # the ticks end before the stop: those published while the stop is under way are no loss
            probe.ticking = False
            end = time.monotonic()
            time.sleep(1.0)  # the last ticks reach the recorder
            answer = probe.call(Trigger, "/recorder/stop", Trigger.Request())
            ok, why = bag_readable(bag)
            checks.append({"after_kill_of": "(stopped)", "readable": ok, "detail": why})
            lost = lost_per_kill(probe.ticks, tick_seqs(bag) if ok else set(), kills_of_recorder, end) \
                if kills_of_recorder else []
            recorder_kill = {"lost_s": max(lost) if lost else None, "lost_each_s": lost,
                             "readable": all(c["readable"] for c in checks), "checks": checks,
                             "stop": answer.message, "standby": "recorder_standby" in [s.name for s in specs]}
    finally:
        if probe is not None:
            probe.close()
        sup.stop()

    if probe is not None and probe.spin_errors:
        print(f"probe executor errors (survived): {len(probe.spin_errors)}, first: {probe.spin_errors[0]}")
    print("SIGKILL -> serving again (median):")
    for name, r in nodes.items():
        print(f"  {name:18s} {r['serving_again_s']} s over {r['trials']} trial(s) (probes: list_parameters"
              + "".join(f", {t}" for t in r["topics"]) + ")")
    for name, r in nodes.items():
        if "scene_kept" in r:
            kept = [k for k in r["scene_kept"] if k]
            print(f"  {name}: scene of {args.scene} part(s) kept in {sum(k['same_parts'] for k in kept)} of "
                  f"{len(r['scene_kept'])} restarts, worst position difference "
                  f"{max((k['max_diff_mm'] for k in kept), default=None)} mm")
    print("start phases, seconds after the kill (medians):")
    for name, r in nodes.items():
        print(f"  {name:18s} " + ", ".join(f"{k} {v}" for k, v in r["phases_median_s"].items()))
    if recorder_kill is not None:
        bad = [c for c in recorder_kill["checks"] if not c["readable"]]
        print(f"recorder kill: ticks lost per kill {recorder_kill['lost_each_s']} s (worst {recorder_kill['lost_s']} s; "
              f"target <= 1 s); bag readable after every kill: {recorder_kill['readable']}"
              + (f" (not: {bad})" if bad else ""))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"nodes": nodes, "recorder_kill": recorder_kill}, indent=1) + "\n")
    ok = all(r["serving_again_s"] is not None for r in nodes.values())
    return 0 if ok and (recorder_kill is None or recorder_kill["readable"]) else 1
