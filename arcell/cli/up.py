"""`arcell up`: bring the cell's nodes up headless through the supervisor, serve, shut down cleanly.

Run folder (``--run-dir``, default ``runs/<UTC timestamp>``): ``logs/<node>.log``, ``supervisor.log``,
``events.jsonl`` (spawn / ready / fault / crash / restart / recovered / stop events), ``summary.json``,
``progress.jsonl`` (every console line as an event: phase start / end, progress, heartbeat; see
arcell.cell.progress) and ``logs/up.log`` (what this process's libraries print: pybullet's and the
EGL plugin's banners from C, library warnings; the console gets none of it).

Console: every line is ``HH:MM:SS [phase] message``; nothing is silent for 10 s (a heartbeat repeats
what the run is doing); bring-up says each node as it gets ready.

Scenario hook: ``--scenario NAME`` imports ``arcell.cell.scenario`` and calls its
``run(name, supervisor, args, link, port) -> int`` once every node is ready, with the graph link and
the cell port built here over ROS (``arcell_nodes.cell_link``) (optionally ``prepare(name, specs,
args) -> specs`` first, to change nodes or params). ``args.chaos`` and ``args.duration`` are the
scenario's to honour. Without a scenario, ``--chaos`` SIGKILLs the config's ``chaos_targets`` once each.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import threading
import time
from pathlib import Path

HELP = "bring the whole cell up headless through the supervisor"
SCENARIO_MODULE = "arcell.cell.scenario"
EXIT_START_FAILED = 1
EXIT_BAD_USAGE = 2
EXIT_INTERRUPTED = 130


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--nodes", help="comma-separated subset of the config's nodes (config order is kept)")
    p.add_argument("--run-dir", type=Path, help="run folder (default runs/<UTC timestamp>)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="bring up, serve S seconds, shut down cleanly (default: until SIGINT/SIGTERM)")
    p.add_argument("--scenario", metavar="NAME", help=f"run a whole-cell scenario ({SCENARIO_MODULE})")
    p.add_argument("--chaos", action="store_true", help="SIGKILL some nodes once each; report recovery times")
    p.add_argument("--physics", action="store_true",
                   help="with --scenario: the executor's physics path (friction grasps, collision pieces, the "
                        "compliant insertion skill; scenario param insertion: skill)")
    p.add_argument("--config", type=Path, help="supervisor config (default params/supervisor.yaml)")
    p.add_argument("--params-dir", type=Path, help="folder of <node>.yaml params files (default params/)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def _err(msg: str) -> None:
    from arcell.cli._console import stamp

    print(stamp("up", msg), file=sys.stderr, flush=True)


class _BringUp:
    """Says each node's spawn / ready / crash during bring-up (sup.start() blocks meanwhile)."""

    def __init__(self, sup, progress):
        self.sup, self.progress = sup, progress
        self.seen = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="bring-up", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._drain()

    def _watch(self):
        while not self._stop.wait(0.2):
            self._drain()

    def _drain(self):
        evs = self.sup.events.snapshot()
        n = len(self.sup.nodes)
        for e in evs[self.seen:]:
            k = self.sup.nodes.index(e.node) + 1 if e.node in self.sup.nodes else 0
            if e.kind == "spawn":
                self.progress.status(f"starting {e.node} ({k}/{n})")
            elif e.kind == "ready":
                self.progress.update(f"{e.node} ready ({k}/{n}) after {e.detail.get('startup_s', 0):.1f} s",
                                     node=e.node)
            elif e.kind in ("crash", "start_failed", "gave_up"):
                self.progress.note(f"{e.node}: {e.kind} {e.detail}", node=e.node)
        self.seen = len(evs)


def _print_dashboard_url(specs, say) -> None:
    spec = next((s for s in specs if s.name == "dashboard"), None)
    if spec is None:
        return
    from arcell.dashboard.params import served_url

    try:
        say(f"dashboard at {served_url(spec.params_file, spec.ros_args)}")
    except (OSError, ValueError) as exc:
        _err(f"dashboard params: {exc}")


def run(args) -> int:
    from arcell.supervision import default_run_dir, load_config, missing_modules, specs_from_config

    if args.duration is not None and args.duration < 0:
        _err("--duration must be >= 0")
        return EXIT_BAD_USAGE
    try:
        cfg = load_config(args.config)
    except (OSError, ValueError) as exc:
        _err(f"bad supervisor config: {exc}")
        return EXIT_BAD_USAGE
    only = [n.strip() for n in args.nodes.split(",") if n.strip()] if args.nodes else None
    specs = specs_from_config(cfg, only, args.params_dir)

    scenario = None
    if args.scenario:
        try:
            scenario = importlib.import_module(SCENARIO_MODULE)
        except ModuleNotFoundError as exc:
            if exc.name != SCENARIO_MODULE:
                raise
            _err(f"--scenario {args.scenario}: scenario support ({SCENARIO_MODULE}) is not in place yet")
            return EXIT_BAD_USAGE
        if hasattr(scenario, "prepare"):
            specs = scenario.prepare(args.scenario, specs, args)

    absent = missing_modules(specs)
    if absent:
        _err(f"node(s) {', '.join(absent)} not importable "
             f"({', '.join(s.module_name for s in specs if s.name in absent)}): not written yet, or a typo?")
        return EXIT_START_FAILED
    missing_params = [s.name for s in specs if s.params_file and not s.cmd and not Path(s.params_file).is_file()]
    if missing_params:
        _err(f"params file missing for node(s) {', '.join(missing_params)} "
             f"({', '.join(str(s.params_file) for s in specs if s.name in missing_params)})")
        return EXIT_START_FAILED

    run_dir = (args.run_dir or default_run_dir()).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    from arcell.cell.progress import PROGRESS_FILE, Progress
    from arcell.cli._console import routed_output, setup_logging

    with routed_output(run_dir / "logs" / "up.log") as console:
        setup_logging(run_dir / "supervisor.log", console, args.verbose)
        with Progress(run_dir / PROGRESS_FILE, phase="up") as progress:
            args.progress = progress  # the scenario reports through the same progress
            return _up(args, cfg, specs, scenario, run_dir, progress)


def _up(args, cfg, specs, scenario, run_dir: Path, progress) -> int:
    from arcell.supervision import Chaos, StartError, with_recorder_standby, with_run_state

    say = progress.note
    specs = with_recorder_standby(with_run_state(specs, run_dir), run_dir)
    from arcell_nodes.supervisor import CellSupervisor

    try:
        sup = CellSupervisor(specs, run_dir, poll_period_s=cfg.poll_period_s)
    except ValueError as exc:
        _err(str(exc))
        return EXIT_BAD_USAGE

    def on_signal(signum, _frame):
        logging.getLogger(__name__).warning("got %s: shutting down", signal.Signals(signum).name)
        sup.request_stop()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    chaos = None
    rc = 0
    t0 = time.monotonic()
    say(f"bringing up {len(specs)} node(s): {', '.join(s.name for s in specs)}; run folder {run_dir}")
    try:
        try:
            with _BringUp(sup, progress):
                up = sup.start()
        except StartError as exc:
            _err(str(exc))
            return EXIT_START_FAILED
        if not up:
            _err("interrupted during bring-up")
            return EXIT_INTERRUPTED
        say(f"{len(specs)} node(s) ready in {time.monotonic() - t0:.1f} s: {', '.join(sup.nodes)}")
        _print_dashboard_url(specs, say)
        if scenario is not None:
            from arcell_nodes.cell_link import CellLink, RosPort

            link = CellLink()  # the scenario closes it
            rc = int(scenario.run(args.scenario, sup, args, link=link, port=RosPort(link)) or 0)
        else:
            if args.chaos:
                targets = [t for t in cfg.chaos_targets if t in sup.nodes]
                if not targets:
                    _err(f"--chaos: none of the chaos_targets {cfg.chaos_targets} is running")
                chaos = Chaos(sup, targets, cfg.chaos_first_after_s, cfg.chaos_interval_s).start()
            if args.duration is None:
                say("serving; Ctrl-C (SIGINT) or SIGTERM stops the cell")
            progress.status("serving")
            progress.heartbeat_s = 60.0  # a cell that only serves: a line a minute is enough
            sup.wait(timeout=args.duration)
    finally:
        if chaos is not None:
            chaos.cancel()
        progress.status("stopping the nodes")
        sup.stop()
        for s, h in previous.items():
            signal.signal(s, h)
    for f in sup.events.faults():
        rec = "not recovered" if f["recovery_s"] is None else f"recovered in {f['recovery_s']:.2f} s"
        say(f"fault {f['node']} ({f['cause']}, {f['signal'] or f['returncode']}): {rec}")
    if sup.failure:
        _err(sup.failure)
        return EXIT_START_FAILED
    rough = [f"{e.node} ({e.detail['how']}, {e.detail['returncode']})" for e in sup.events.of("stopped")
             if e.detail["how"] not in ("sigint", "exited") or e.detail["returncode"] not in (0, None)]
    if rough:
        _err(f"stopped, but not cleanly: {', '.join(rough)}; logs in {run_dir / 'logs'}")
    else:
        say(f"stopped cleanly; logs in {run_dir / 'logs'}")
    return rc
