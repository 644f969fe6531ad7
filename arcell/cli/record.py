"""`arcell record [--objects ...] [--frames N] -o BAG`: a collection session, headless, through the real nodes.

Starts cell_sim, annotator and recorder (under the supervisor when it is available), starts
the recorder, then for each scene of the session plan (§2.3.1: the table's 24 positions x 8
orientations) places the objects on their marker pedestals through the simulator's spawn
service, waits for the annotator's annotations of a fresh frame and keeps the frame when any
object's viewpoint is new (appendix A.2). Progress goes out as diagnostic_msgs/DiagnosticArray
on /recording/progress (recorded in the bag) and as a progress bar; the coverage radar charts
(Fig 2.7) are written beside the bag. Finally the recorder is stopped and the counts reported.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HELP = "record a collection session headless as a rosbag2 folder"
NODES = ("cell_sim", "annotator", "recorder")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", type=Path, required=True, help="bag folder to create")
    p.add_argument("--objects", nargs="+", default=None,
                   help="object labels from params/objects.yaml (default: all); commas also separate")
    p.add_argument("--frames", type=int, default=None,
                   help="scenes to capture (default: every position x orientation, 192)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("--camera", default="overhead", help="camera the annotator labels")
    p.add_argument("--frame-timeout", type=float, default=30.0,
                   help="seconds to wait for the annotations of one scene")
    p.add_argument("--settle-frames", type=int, default=1,
                   help="annotation messages dropped after each placement (frames rendered before it)")
    p.add_argument("--run-dir", type=Path, default=None, help="node logs (default: <output>.logs)")
    p.add_argument("--start-timeout", type=float, default=120.0, help="seconds the nodes may take to come up")


def _labels(args, db) -> list[str]:
    if not args.objects:
        return list(db.labels)
    labels = [s for a in args.objects for s in a.split(",") if s]
    unknown = [lb for lb in labels if lb not in db]
    if unknown:
        raise ValueError(f"unknown object(s) {unknown}; known: {', '.join(db.labels)}")
    return labels


def _bar(done: int, total: int, width: int = 30) -> str:
    n = int(width * done / max(total, 1))
    return "[" + "#" * n + "." * (width - n) + "]"


class _Nodes:
    """cell_sim + annotator + recorder as processes: the supervisor when present, else subprocesses."""

    def __init__(self, run_dir: Path, ros_args: dict[str, list[str]], nodes: tuple[str, ...] = NODES):
        self.run_dir = run_dir
        self.ros_args = ros_args
        self.nodes = tuple(nodes)
        self.sup = None
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, timeout: float) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        try:
            from arcell.supervision import spec as sspec
            from arcell_nodes.supervisor import CellSupervisor
        except ImportError:
            CellSupervisor = None
        if CellSupervisor is not None:
            cfg = sspec.load_config()
            specs = [sspec.replace(s, ros_args=tuple(s.ros_args) + tuple(self.ros_args.get(s.name, ())),
                                   readiness=_with_timeout(s.readiness, timeout))
                     for s in sspec.specs_from_config(cfg, only=list(self.nodes))]
            specs = sspec.with_cell_state(specs, self.run_dir)  # a restarted cell_sim keeps its scene
            specs = sspec.with_recorder_standby(specs, self.run_dir)  # standby: true in params/recorder.yaml
            self.sup = CellSupervisor(specs, self.run_dir)
            if not self.sup.start():
                raise RuntimeError(f"nodes did not come up: {self.sup.failure} (logs in {self.run_dir / 'logs'})")
            return
        repo = Path(__file__).resolve().parents[2]
        for name in self.nodes:
            cmd = [sys.executable, "-m", f"arcell_nodes.{name}", "--ros-args",
                   "--params-file", str(repo / "params" / f"{name}.yaml"), *self.ros_args.get(name, ())]
            log = open(self.run_dir / f"{name}.log", "w")
            self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=repo,
                                                env=os.environ.copy(), start_new_session=True)

    def dead(self) -> list[str]:
        if self.sup is not None:
            return [self.sup.failure] if self.sup.failure else []
        return [f"{n} exited {p.returncode}" for n, p in self.procs.items() if p.poll() is not None]

    def stop(self) -> None:
        if self.sup is not None:
            self.sup.stop()
            return
        import signal

        for p in reversed(list(self.procs.values())):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


def overhead_in_table() -> list[float]:
    """The overhead camera's optical frame in the table (= world) frame, 16 numbers row-major.

    Mirrors sim.cell.Cell.camera_pose for the fixed overhead camera, from params/cell_sim.yaml, so
    the annotator can give table positions and table azimuths without building a cell here.
    """
    import numpy as np

    from arcell import params
    from sim.cameras import look_at
    from sim.params import CellParams

    P = params.load(CellParams, "cell_sim")
    up = np.array([1.0, 0.0, 0.0])
    d = np.asarray(P.overhead_target, float) - np.asarray(P.overhead_eye, float)
    if abs(np.dot(d / np.linalg.norm(d), up)) > 0.99:
        up = np.array([0.0, 1.0, 0.0])
    return [float(v) for v in look_at(P.overhead_eye, P.overhead_target, up).ravel()]


def _with_timeout(readiness, timeout: float):
    import dataclasses

    return dataclasses.replace(readiness, timeout_s=max(readiness.timeout_s, timeout))


def run(args) -> int:
    from arcell.perception.coverage import Coverage, TableGrid
    from arcell.perception.objects import load_db
    from arcell.recording.session import min_gap_cells, plan_session

    out = args.output
    if out.exists():
        print(f"arcell record: {out} exists already", file=sys.stderr)
        return 2
    if args.frames is not None and args.frames < 1:
        print("arcell record: --frames must be >= 1", file=sys.stderr)
        return 2
    try:
        db = load_db()
        labels = _labels(args, db)
        grid = TableGrid()
        gap = min_gap_cells(grid, max(db.get(lb).pedestal.radius for lb in labels))
        plan = plan_session(labels, grid, scenes=args.frames, gap_cells=gap)
    except ValueError as exc:
        print(f"arcell record: {exc}", file=sys.stderr)
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    run_dir = args.run_dir or out.with_name(out.name + ".logs")
    ros_args = {
        "recorder": ["-p", f"output:={out.resolve()}", "-p", f"storage:={args.storage}"],
        "annotator": ["-p", f"camera:={args.camera}"],
    }
    if args.camera == "overhead":
        T = ",".join(repr(float(v)) for v in overhead_in_table())  # all doubles: ROS wants one type
        ros_args["annotator"] += ["-p", f"camera_in_table:=[{T}]"]
    else:
        print(f"note: the {args.camera} camera moves; annotations carry no table positions", file=sys.stderr)

    import signal

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    from arcell.cli._collection import CollectionSession
    from arcell_msgs_py import names

    nodes = _Nodes(run_dir, ros_args)
    coverage = Coverage(list(labels), grid=grid)
    # Ctrl-C / SIGTERM raise KeyboardInterrupt here instead of shutting rclpy down under us: the
    # context stays valid, so the recorder can still be told to stop and the bag be read back.
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)

    def on_term(signum, _frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous_term = signal.signal(signal.SIGTERM, on_term)
    session = None
    rc = 1
    try:
        print(f"starting {', '.join(NODES)} (logs in {run_dir}) ...", flush=True)
        nodes.start(args.start_timeout)
        session = CollectionSession(db, coverage, args.camera, nodes.dead)
        session.wait_ready(args.start_timeout)
        late = session.wait_recorded([names.image_topic(args.camera), names.camera_info_topic(args.camera),
                                      names.JOINT_STATES, names.ANNOTATIONS, names.GT_PART_POSES,
                                      names.COLLECTION_PROGRESS], args.start_timeout)
        if late:
            print(f"warning: the recorder does not subscribe {late} yet; their first messages may be missing",
                  file=sys.stderr, flush=True)
        ok, msg = session.recorder("start")
        if not ok:
            raise RuntimeError(f"recorder did not start: {msg}")
        t0 = time.monotonic()
        for i, scene in enumerate(plan):
            result = session.capture(scene, args.frame_timeout, args.settle_frames)
            session.publish_progress(i + 1, len(plan), result)
            c = session.counts
            print(f"\r{_bar(i + 1, len(plan))} {i + 1}/{len(plan)} scenes  kept {c['kept_frames']} frame(s)  "
                  f"coverage {100 * coverage.progress():.1f} %  ({time.monotonic() - t0:.0f} s)",
                  end="", flush=True)
        print()
        session.clear()
        if not session.wait_progress_recorded(10.0):
            print(f"warning: the recorder reports {session.recorded_progress} of {session.progress_published} "
                  "progress message(s) in the bag; stopping anyway", file=sys.stderr, flush=True)
        ok, msg = session.recorder("stop")
        print(msg if ok else f"recorder stop failed: {msg}")
        rc = 0 if ok else 1
    except (RuntimeError, TimeoutError) as exc:
        print(f"\narcell record: {exc}", file=sys.stderr)
        if session is not None:
            session.recorder("stop")
    except (KeyboardInterrupt, ExternalShutdownException):
        print("\narcell record: interrupted; closing the bag", file=sys.stderr, flush=True)
        rc = 130
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the close short
        if session is not None:
            session.recorder("stop")
    finally:
        signal.signal(signal.SIGTERM, previous_term)
        try:
            if session is not None:
                session.destroy()
        finally:
            nodes.stop()  # SIGINT to the nodes: a recorder not stopped yet closes its bag on the way out
            rclpy.try_shutdown()
            signal.signal(signal.SIGINT, signal.default_int_handler)
    if out.exists():
        print(bag_report(out, len(plan), session.counts if session is not None else None))
    if session is not None:
        summary = {"bag": str(out), "scenes": len(plan), "objects": labels, **session.counts,
                   "coverage": coverage.to_dict()}
        (out.with_name(out.name + ".session.json")).write_text(json.dumps(summary, indent=1))
        if coverage.kept:
            coverage.radar_png(out.with_name(out.name + ".coverage.png"))
        c = session.counts
        print(f"session: scenes {c['scenes']} of {len(plan)}, annotated frames {c['annotated_frames']}, kept {c['kept_frames']}, "
              f"missed {c['missed_scenes']}, objects annotated {c['objects_annotated']} of "
              f"{c['objects_placed']} placed; coverage {100 * coverage.progress():.1f} %")
    return rc


def bag_report(out: Path, planned: int, counts=None) -> str:
    """What reached the bag, read back from it: messages per topic, recorder-restart gaps, and the
    scenes whose progress message is in it (the session's own counts can be higher)."""
    from rclpy.serialization import deserialize_message

    from arcell.recording.bag import bag_info, read_bag
    from arcell_msgs_py import names

    try:
        info = bag_info(out)
    except (OSError, ValueError) as exc:
        return f"bag {out}: cannot be read ({exc})"
    last: dict[str, str] = {}
    scenes: set[str] = set()
    if info.readable:
        from diagnostic_msgs.msg import DiagnosticArray

        for m in read_bag(out, topics=[names.COLLECTION_PROGRESS]):
            try:
                msg = deserialize_message(m.data, DiagnosticArray)
            except Exception:  # a damaged message: the others still count
                continue
            for st in msg.status:
                if st.name == "collection":
                    values = {kv.key: kv.value for kv in st.values}
                    scenes.add(values.get("scene", ""))
                    if int(values.get("scene", 0)) >= int(last.get("scene", 0)):
                        last = values
    lines = ["in the bag: " + info.describe()]
    if last:
        lines.append(f"in the bag: progress of {len(scenes)} scene(s), up to scene {last['scene']} of {planned}; "
                     f"kept frames {last['kept_frames']}, annotated frames {last['annotated_frames']} by then")
    elif info.readable:
        lines.append(f"in the bag: no progress message (no scene of {planned} reached it)")
    else:
        lines.append(f"the bag is not readable as it is: run `arcell bag repair {out}`")
    if counts is not None and last and int(last["scene"]) < counts["scenes"]:
        lines.append(f"warning: {counts['scenes'] - int(last['scene'])} scene(s) captured after the last one "
                     f"that reached the bag")
    return "\n".join(lines)
