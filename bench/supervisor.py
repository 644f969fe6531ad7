"""`arcell bench supervisor`: bring-up time, SIGKILL-to-ready recovery time and shutdown time of supervised nodes.

Default node: a tiny rclpy node (tests/ros/tiny_node.py); ``--node cell_sim`` (or any node of
params/supervisor.yaml) measures a real one. Runs on its own ROS_DOMAIN_ID with localhost discovery
unless ROS_DOMAIN_ID is set.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import random
import signal
import statistics
import tempfile
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    logging.getLogger("arcell.supervision").setLevel(logging.ERROR)  # faults here are on purpose
    ap = argparse.ArgumentParser(prog="arcell bench supervisor")
    ap.add_argument("--node", default="tiny", help="'tiny' or a node of params/supervisor.yaml")
    ap.add_argument("--kills", type=int, default=3, help="SIGKILL / recovery rounds")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    if "ROS_DOMAIN_ID" not in os.environ:
        os.environ["ROS_DOMAIN_ID"] = str(random.Random().randint(150, 230))
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

    from arcell.supervision import NodeSpec, Readiness, RestartPolicy, load_config, specs_from_config
    from arcell_nodes.supervisor import CellSupervisor

    tmp = Path(tempfile.mkdtemp(prefix="arcell_bench_supervisor_"))
    print(f"run folder {tmp / 'run'}")
    if args.node == "tiny":
        pf = tmp / "tiny.yaml"
        pf.write_text("tiny:\n  ros__parameters:\n    rate_hz: 20.0\n")
        spec = NodeSpec("tiny", module="tests.ros.tiny_node", params_file=str(pf),
                        readiness=Readiness(topics=("/tiny/heartbeat",), services=("/tiny/toggle",), ping=True),
                        restart=RestartPolicy(backoff_initial_s=0.2, max_restarts=args.kills + 1))
    else:
        (spec,) = specs_from_config(load_config(), [args.node])

    t0 = time.monotonic()
    sup = CellSupervisor([spec], tmp / "run")
    recoveries = []
    try:
        sup.start()
        up_s = time.monotonic() - t0
        for _ in range(args.kills):
            sup.kill(spec.name, signal.SIGKILL, cause="bench")
            if not sup.wait_ready(spec.name, 180):
                print(f"{spec.name} did not recover: {sup.status()[spec.name]['reason']}")
                return 1
            recoveries.append(sup.events.faults()[-1]["recovery_s"])
            time.sleep(0.5)
    finally:
        t1 = time.monotonic()
        sup.stop()
        down_s = time.monotonic() - t1
    startup = [e.detail["startup_s"] for e in sup.events.of("ready")]
    backoff = spec.restart.backoff_initial_s
    figures = {
        "node": spec.name, "bring_up_s": round(up_s, 3), "first_ready_s": startup[0],
        "recovery_s": recoveries, "recovery_median_s": round(statistics.median(recoveries), 3) if recoveries else None,
        "restart_backoff_s": backoff, "shutdown_s": round(down_s, 3),
    }
    print(f"node {spec.name}: bring-up {up_s:.2f} s (ready {startup[0]:.2f} s after spawn)")
    if recoveries:
        print(f"SIGKILL -> ready again: {', '.join(f'{r:.2f}' for r in recoveries)} s "
              f"(median {figures['recovery_median_s']:.2f} s, incl. {backoff:g} s backoff)")
    print(f"shutdown (SIGINT, reverse order): {down_s:.2f} s")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0
