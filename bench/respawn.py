"""`arcell bench respawn`: the DDS part of a restart, alone. A long-lived rclpy client, a bare server
that is SIGKILLed and respawned; seconds from the respawn to the first answered service call.

Two processes and nothing else: this process is the long-lived participant (its client made once,
as the supervisor's and the bench's are), ``--server`` is a bare rclpy node serving one Trigger
service (it prints when its participant and its service exist). Each trial SIGKILLs the server and
spawns a new one ``--delay`` seconds later, then calls the service every ``--resend`` seconds until
the new process answers (the reply names its pid, so the dead one cannot count). The cold start
(nobody died before it) is trial 0. ``--fresh-client`` makes a new client for every trial;
``--clean-shm`` removes the dead process's Fast DDS shared-memory files before the respawn;
``--rotate-id`` gives each server a participant id no recent server had and ``--announce S`` its
SPDP announcement period, both as the supervisor does (arcell.supervision.dds; ``--rotate-id
--announce 0.5`` is what supervised nodes get). Other Fast DDS settings come from the environment,
for both processes. Runs on its own ROS_DOMAIN_ID with localhost discovery unless set (note that
rmw_fastrtps's LOCALHOST range always adds a shared-memory transport of its own: UDP only needs
``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` and an XML profile).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

SERVICE = "/respawn_probe/ping"


def owned_shm_files(pid: int) -> list[Path]:
    """The Fast DDS files under /dev/shm the live process ``pid`` owns: its data segment and listening
    ports (the files whose ``_el`` lock it holds), their locks and the ports' mutexes."""
    from arcell.supervision import dds

    found = set()
    for lock in dds.shm_lock_files(pid):
        base = lock.name.removesuffix("_el")
        found.update({lock, lock.parent / base, lock.parent / f"sem.{base}_mutex"})
    return sorted(found)


def service_qos():
    """The services' QoS: rclpy's default, or best effort with RESPAWN_QOS=best_effort (a diagnosis)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_services_default

    if os.environ.get("RESPAWN_QOS") == "best_effort":
        return QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    return qos_profile_services_default


def serve() -> int:
    t_start = time.monotonic()
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from std_srvs.srv import Trigger

    rclpy.init()
    t_init = time.monotonic()
    node = rclpy.create_node(f"respawn_server_{os.getpid()}", start_parameter_services=False)

    first: dict[str, float] = {}

    def note(event: str):
        if event not in first:
            first[event] = time.monotonic()
            print(json.dumps({event: first[event]}), flush=True)

    def on_ping(_req, resp):
        note("request")
        resp.success = True
        resp.message = str(os.getpid())
        return resp

    node.create_service(Trigger, SERVICE, on_ping, qos_profile=service_qos())
    t_srv = time.monotonic()
    print(json.dumps({"pid": os.getpid(), "start": t_start, "init": t_init, "service": t_srv}), flush=True)
    def watch():
        while rclpy.ok() and "client" not in first:
            if "respawn_client" in node.get_node_names():
                note("client")
            time.sleep(0.005)
    threading.Thread(target=watch, daemon=True).start()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench respawn")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--delay", type=float, default=0.0, help="seconds between the kill and the respawn")
    ap.add_argument("--resend", type=float, default=0.05, help="seconds between calls while unanswered")
    ap.add_argument("--timeout", type=float, default=30.0)
    ap.add_argument("--fresh-client", action="store_true", help="a new client for every trial")
    ap.add_argument("--clean-shm", action="store_true", help="remove the dead server's /dev/shm files first")
    ap.add_argument("--rotate-id", action="store_true",
                    help="each respawn gets a participant id no recent server had, as the supervisor hands out "
                         "(arcell.supervision.dds: an XML profile for the server only)")
    ap.add_argument("--hold-shm", action="store_true",
                    help="lock the dead server's shared-memory port files (flock on their _el) until the next kill")
    ap.add_argument("--ids", help="START:STOP[:STEP], the ids --rotate-id hands out (default: the supervisor's)")
    ap.add_argument("--announce", type=float, help="the server's SPDP announcement period, s (Fast DDS: 3)")
    ap.add_argument("--announce-client", action="store_true", help="--announce for this client (and the bystanders) too")
    ap.add_argument("--bystanders", type=int, default=0,
                    help="this many more bare rclpy processes in the graph all along (as the cell's other nodes)")
    ap.add_argument("--server", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.server:
        return serve()
    if "ROS_DOMAIN_ID" not in os.environ:
        os.environ["ROS_DOMAIN_ID"] = str(random.Random().randint(150, 230))
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    from arcell.supervision import dds

    tmp = Path(tempfile.mkdtemp(prefix="arcell_bench_respawn_"))
    if args.announce and args.announce_client:
        os.environ[dds.PROFILE_VARS[0]] = str(dds.write_profile(tmp, "client", None, args.announce))
    order = dds.IDS if args.ids is None else tuple(range(*map(int, args.ids.split(":"))))
    ids = dds.ParticipantIds(dds.domain_of(os.environ), order) if args.rotate_id else None
    fast = {k: v for k, v in os.environ.items() if k.startswith(("FASTDDS", "FASTRTPS", "RMW", "ROS_"))}
    print(f"env {fast}", flush=True)
    ctx = rclpy.Context()
    rclpy.init(args=[], context=ctx)
    node = rclpy.create_node("respawn_client", context=ctx, start_parameter_services=False)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()
    cmd = [sys.executable, str(Path(__file__).resolve()), "--server"]
    client = node.create_client(Trigger, SERVICE, qos_profile=service_qos())
    rows = []
    proc = None
    held: list[int] = []
    idle = ("import rclpy, sys; rclpy.init(); n = rclpy.create_node(sys.argv[1]); "
            "n.create_publisher(__import__('std_msgs.msg').msg.String, '/respawn_probe/chatter', 10); rclpy.spin(n)")
    # (os.environ carries the client's profile to them with --announce-client)
    bystanders = [subprocess.Popen([sys.executable, "-c", idle, f"bystander_{k}"]) for k in range(args.bystanders)]
    if bystanders:
        time.sleep(3.0)  # they are in the graph
    try:
        for trial in range(args.trials + 1):
            dead_pid = None
            if proc is not None:
                dead_pid = proc.pid
                dead_files = owned_shm_files(dead_pid)
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                time.sleep(args.delay)
                for fd in held:
                    os.close(fd)
                held = []
                if args.hold_shm:
                    for f in dead_files:
                        if f.name.startswith("fastrtps_port") and f.name.endswith("_el"):
                            fd = os.open(f, os.O_RDWR)
                            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                            held.append(fd)
                if args.clean_shm:
                    for f in dead_files:
                        f.unlink(missing_ok=True)
                if args.fresh_client:
                    node.destroy_client(client)
                    client = node.create_client(Trigger, SERVICE, qos_profile=service_qos())
            env = dict(os.environ)
            if args.rotate_id or args.announce:
                participant_id = ids.take(time.monotonic(), []) if ids is not None else None
                env[dds.PROFILE_VARS[0]] = str(dds.write_profile(
                    tmp, f"server{trial}", participant_id, args.announce or 3.0))
            t_spawn = time.monotonic()
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
            lines: list[str] = []
            threading.Thread(target=lambda p=proc, out=lines: out.extend(p.stdout), daemon=True).start()
            pid = str(proc.pid)
            answered: list[float] = []
            ready: list[float] = []
            seen: list[float] = []
            readers: list[tuple[float, int]] = []  # (time, request readers in the client's graph) on change
            server_name = f"respawn_server_{pid}"

            def on_done(fut, pid=pid, answered=answered):
                r = fut.result() if fut.exception() is None else None
                if r is not None and r.message == pid and not answered:
                    answered.append(time.monotonic())

            futs, sent, deadline = [], 0.0, t_spawn + args.timeout
            while not answered and time.monotonic() < deadline:
                if not seen and server_name in node.get_node_names():
                    seen.append(time.monotonic())
                n = len(node.get_subscriptions_info_by_topic("rq" + SERVICE + "Request", no_mangle=True))
                if not readers or readers[-1][1] != n:
                    readers.append((time.monotonic(), n))
                if not ready and client.service_is_ready():
                    ready.append(time.monotonic())
                if time.monotonic() - sent >= args.resend:
                    fut = client.call_async(Trigger.Request())
                    fut.add_done_callback(on_done)
                    futs.append(fut)
                    sent = time.monotonic()
                time.sleep(0.005)
            for f in futs:
                f.cancel()
            time.sleep(0.2)
            times = {}
            for line in list(lines):
                try:
                    times.update(json.loads(line))
                except ValueError:
                    pass
            row = {"trial": trial, "cold": dead_pid is None,
                   "answered_s": round(answered[0] - t_spawn, 3) if answered else None,
                   "ready_s": round(ready[0] - t_spawn, 3) if ready else None,
                   "seen_s": round(seen[0] - t_spawn, 3) if seen else None,
                   "service_s": round(times["service"] - t_spawn, 3) if times else None,
                   "requests": len(futs),
                   "request_readers": [(round(t - t_spawn, 3), n) for t, n in readers],
                   **{f"server_{k}_s": round(times[k] - t_spawn, 3) for k in ("request", "client") if k in times}}
            rows.append(row)
            print(json.dumps(row), flush=True)
        report(rows, args, fast)
    finally:
        for b in bystanders:
            b.kill()
            b.wait()
        if proc is not None:
            proc.kill()
            proc.wait()
        ex.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=ctx)
    return 0


def report(rows, args, fast) -> None:
    warm = [r["answered_s"] for r in rows if not r["cold"] and r["answered_s"] is not None]
    after = [r["answered_s"] - r["service_s"] for r in rows if not r["cold"] and r["answered_s"] is not None]
    summary = {"delay_s": args.delay, "fresh_client": args.fresh_client, "clean_shm": args.clean_shm,
               "rotate_id": args.rotate_id, "announce_s": args.announce, "announce_client": args.announce_client,
               "ids": args.ids, "hold_shm": args.hold_shm, "bystanders": args.bystanders,
               "env": fast, "cold_s": rows[0]["answered_s"],
               "respawn_median_s": round(statistics.median(warm), 3) if warm else None,
               "respawn_s": warm,
               "after_service_median_s": round(statistics.median(after), 3) if after else None,
               "load": os.getloadavg()[0]}
    print(json.dumps(summary), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
