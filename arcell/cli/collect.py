"""`arcell collect --objects ... -o BAG`: automatic multi-view collection on the rotating stage, recorded.

The collector (arcell.perception.collection) runs here: the physics cell, the hand-eye arm through
the viewpoint patterns, the stage turning the object, render workers on both cores and the marker
annotator on every frame. Each frame goes out on the cell's topics (hand-eye image_raw and
camera_info, joint states, /perception/annotations, /perception/masked_image) and the recorder
node (started as `arcell record` starts it: under the supervisor when present) records them with
the session's progress (/recording/progress) into a rosbag2 folder. ``--dataset DIR`` also writes
the kept frames as a COCO dataset; ``--no-bag`` collects without ROS.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HELP = "automatic multi-view collection on the rotating stage"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", type=Path, required=True, help="bag folder to create")
    p.add_argument("--objects", nargs="+", default=None, help="object labels (default: the six objects)")
    p.add_argument("--dataset", type=Path, default=None, help="also write the kept frames as COCO here")
    p.add_argument("--plan", choices=("closed", "sweep"), default="closed",
                   help="closed: next-best view until coverage is full; sweep: every viewpoint x orientation")
    p.add_argument("--orientations", type=int, default=120, help="stage angles per viewpoint (default 120)")
    p.add_argument("--per-bin", type=int, default=3, help="kept frames per (viewpoint, azimuth sector)")
    p.add_argument("--viewpoints", type=int, default=5, help="viewpoint patterns, elevations 15-75° (default 5)")
    p.add_argument("--sectors", type=int, default=8, help="azimuth sectors of the coverage bins (default 8)")
    p.add_argument("--max-misses", type=int, default=24,
                   help="frames in a row without the object's annotation before it is given up")
    p.add_argument("--workers", type=int, default=2, help="render processes (default 2: both cores)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("--no-bag", action="store_true", help="no ROS nodes, no bag (needs --dataset)")
    p.add_argument("--hide-markers", nargs="*", default=(), help=argparse.SUPPRESS)  # fault injection
    p.add_argument("--stage-speed", type=float, default=None, help=argparse.SUPPRESS)  # fault injection
    p.add_argument("--stage-timeout", type=float, default=4.0, help="sim seconds the stage may take per angle")
    p.add_argument("--run-dir", type=Path, default=None, help="node logs (default: <output>.logs)")
    p.add_argument("--start-timeout", type=float, default=120.0)


def _labels(args, db) -> list[str]:
    if not args.objects:
        return [o.label for o in db if o.part_id is None]
    labels = [s for a in args.objects for s in a.split(",") if s]
    unknown = [lb for lb in labels if lb not in db]
    if unknown:
        raise ValueError(f"unknown object(s) {unknown}; known: {', '.join(db.labels)}")
    return labels


class _Publisher:
    """Publishes collected frames on the cell's topics; starts / stops the recorder."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import CameraInfo, Image, JointState
        from std_msgs.msg import String
        from std_srvs.srv import Trigger

        from arcell_msgs_py import names

        self.rclpy = rclpy
        self.node = rclpy.create_node("collector")
        q = names.QOS_RECORD  # reliable with a deep writer history: a recorder stalled for seconds
        # (a loaded machine) gets the samples re-sent instead of the middleware reporting them lost
        self.image = self.node.create_publisher(Image, names.image_topic("hand_eye"), q)
        self.info = self.node.create_publisher(CameraInfo, names.camera_info_topic("hand_eye"), q)
        self.joints = self.node.create_publisher(JointState, names.JOINT_STATES, q)
        self.annotations = self.node.create_publisher(String, names.ANNOTATIONS, q)
        self.masked = self.node.create_publisher(Image, names.MASKED_IMAGE, q)
        self.progress = self.node.create_publisher(DiagnosticArray, names.COLLECTION_PROGRESS, 10)
        self.rec = {op: self.node.create_client(Trigger, names.private_service(names.RECORDER, op))
                    for op in ("start", "stop")}
        self.published = 0

    def spin_until(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            self.rclpy.spin_once(self.node, timeout_sec=0.05)
        return bool(pred())

    def recorder(self, op: str, timeout: float = 30.0) -> tuple[bool, str]:
        from std_srvs.srv import Trigger

        c = self.rec[op]
        if not self.spin_until(c.service_is_ready, timeout):
            return False, f"{c.srv_name} not available"
        fut = c.call_async(Trigger.Request())
        if not self.spin_until(fut.done, timeout):
            return False, f"{c.srv_name} did not answer"
        r = fut.result()
        return bool(r.success), r.message

    def wait_subscribed(self, timeout: float) -> bool:
        pubs = (self.image, self.info, self.joints, self.annotations)
        return self.spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs), timeout)

    def frame(self, f) -> None:
        from arcell_msgs_py import names
        from arcell_msgs_py.detections import detections_to_msg
        from arcell_msgs_py.images import Intrinsics, camera_info_to_msg, image_to_msg
        from arcell_msgs_py.joints import JointSample, joint_state_to_msg
        from arcell_msgs_py.stamps import header

        frame_id = names.camera_frame("hand_eye")
        h = header(frame_id, f.stamp_ns)
        w, hh, fx, fy, cx, cy = f.intrinsics
        self.image.publish(image_to_msg(f.rgb, "rgb8", h))
        self.info.publish(camera_info_to_msg(Intrinsics(int(w), int(hh), fx, fy, cx, cy), h))
        js = f.joint_state
        if js is not None:
            import numpy as np

            n = len(js.names)
            self.joints.publish(joint_state_to_msg(JointSample(tuple(js.names), np.asarray(js.positions),
                                                               np.asarray(js.velocities), np.zeros(n)),
                                                   header("", f.stamp_ns)))
        payload = f.result.payload(f.stamp_ns, frame_id, source="collector")
        self.annotations.publish(detections_to_msg(payload))
        self.masked.publish(image_to_msg(f.result.masked, "rgb8", h))
        self.published += 1
        self.rclpy.spin_once(self.node, timeout_sec=0)

    def publish_progress(self, rep, done: int, total: int, frames: int) -> None:
        from arcell_msgs_py.diagnostics import OK, WARN, Status, diagnostics_to_msg
        from arcell_msgs_py.stamps import header

        values = {k: str(v) for k, v in rep.as_dict().items() if k not in ("counts", "histogram")}
        values.update({f"count {k}": str(v) for k, v in rep.counts.items()})
        values.update({"objects_done": str(done), "objects": str(total), "frames": str(frames)})
        level = OK if rep.coverage >= 1.0 else WARN
        st = Status("collection", level, f"{rep.label}: {rep.stopped}, coverage {100 * rep.coverage:.0f} %",
                    hardware_id="arcell collect", values=values)
        self.progress.publish(diagnostics_to_msg([st], header("", self.node.get_clock().now().nanoseconds)))
        self.rclpy.spin_once(self.node, timeout_sec=0)

    def publish_live(self, values: dict[str, str], message: str) -> None:
        """The live coverage of the object being collected (arcell.perception.progress keys)."""
        from arcell_msgs_py.diagnostics import OK, Status, diagnostics_to_msg
        from arcell_msgs_py.stamps import header

        st = Status("collection", OK, message, hardware_id="arcell collect", values=values)
        self.progress.publish(diagnostics_to_msg([st], header("", self.node.get_clock().now().nanoseconds)))

    def destroy(self) -> None:
        self.node.destroy_node()


def run(args) -> int:
    import dataclasses

    from arcell.perception.collection import CollectionParams, Collector
    from arcell.perception.objects import load_db

    out = args.output
    if out.exists():
        print(f"arcell collect: {out} exists already", file=sys.stderr)
        return 2
    if args.no_bag and args.dataset is None:
        print("arcell collect: --no-bag needs --dataset", file=sys.stderr)
        return 2
    try:
        db = load_db()
        labels = _labels(args, db)
        if args.viewpoints < 1:
            raise ValueError("--viewpoints must be >= 1")
        import numpy as np

        elevations = tuple(float(e) for e in np.linspace(15.0, 75.0, args.viewpoints)) if args.viewpoints > 1 \
            else (45.0,)
        params = CollectionParams(elevations_deg=elevations, orientations=args.orientations, per_bin=args.per_bin,
                                  azimuth_bins=args.sectors, max_misses=args.max_misses, workers=args.workers,
                                  plan=args.plan, stage_timeout_s=args.stage_timeout)
    except ValueError as exc:
        print(f"arcell collect: {exc}", file=sys.stderr)
        return 2
    from sim.params import CellParams

    cell_params = CellParams(renderer=params.renderer, real_time=False)
    if args.stage_speed is not None:
        cell_params = dataclasses.replace(cell_params, stage_max_speed=args.stage_speed)

    writer = None
    if args.dataset is not None:
        from arcell.perception.adapted_sets import CollectionWriter

        writer = CollectionWriter(args.dataset, labels)
    pub, nodes, rc, chart, counts = None, None, 1, None, {}
    reports = []
    t0 = time.perf_counter()
    frames = [0]
    t_nodes = 0.0
    try:
        if not args.no_bag:
            import rclpy

            from arcell.cli.record import _Nodes

            out.parent.mkdir(parents=True, exist_ok=True)
            run_dir = args.run_dir or out.with_name(out.name + ".logs")
            nodes = _Nodes(run_dir, {"recorder": ["-p", f"output:={out.resolve()}", "-p",
                                                  f"storage:={args.storage}"]}, nodes=("recorder",))
            rclpy.init()
            print(f"starting recorder (logs in {run_dir}) ...", flush=True)
            nodes.start(args.start_timeout)
            pub = _Publisher()
            ok, msg = pub.recorder("start", args.start_timeout)
            if not ok:
                raise RuntimeError(f"recorder did not start: {msg}")
            if not pub.wait_subscribed(30.0):
                print("warning: the recorder has not subscribed to every topic yet", file=sys.stderr)
        t_nodes = time.perf_counter() - t0
        with Collector(db, params, cell_params=cell_params, hidden_markers=tuple(args.hide_markers)) as col:
            chart = col.chart_colours() if writer is not None else None
            t0 = time.perf_counter()  # throughput: the collection loop itself
            live = {"label": None, "hist": None, "frames": 0, "annotated": 0, "kept": 0, "sent": 0.0}

            def show_live(f):
                """The current object's coverage bins on /recording/progress, a few times a second."""
                from arcell.perception.progress import live_values

                if live["label"] != f.label:
                    live.update(label=f.label, hist=np.zeros((len(params.elevations_deg), params.azimuth_bins), int),
                                frames=0, annotated=0, kept=0)
                live["frames"] += 1
                live["annotated"] += f.bin is not None
                if f.kept and f.bin is not None:
                    live["hist"][f.bin] += 1
                    live["kept"] += 1
                now = time.perf_counter()
                if now - live["sent"] >= 0.25:
                    live["sent"] = now
                    v = live_values(f.label, live["hist"], params.per_bin, params.elevations_deg, live["frames"],
                                    live["annotated"], live["kept"], frames[0] / max(now - t0, 1e-6),
                                    len(reports), len(labels))
                    pub.publish_live(v, f"{f.label}: {live['kept']} kept of {live['frames']} frames, "
                                        f"coverage {100 * float(v['coverage']):.0f} %")

            def on_frame(f):
                frames[0] += 1
                if writer is not None:
                    writer.add(f)
                if pub is not None:
                    pub.frame(f)
                    show_live(f)
                if frames[0] % 10 == 0:
                    el = time.perf_counter() - t0
                    print(f"\r{f.label}: {frames[0]} frames  {frames[0] / el:.1f} images/s", end="", flush=True)

            def on_object(rep):
                reports.append(rep)
                print(f"\r{rep.label}: {rep.frames} frames, kept {rep.kept}, coverage {100 * rep.coverage:.0f} %"
                      f" ({rep.stopped})" + " " * 20, flush=True)
                if pub is not None:
                    pub.publish_progress(rep, len(reports), len(labels), frames[0])

            col.run(labels, on_frame, on_object)
            counts = dict(col.counts)
        rc = 0
    except (RuntimeError, TimeoutError) as exc:
        interrupted = pub is not None and not pub.rclpy.ok()  # SIGINT/SIGTERM shut the context down
        print("\narcell collect: interrupted; closing the bag" if interrupted else f"\narcell collect: {exc}",
              file=sys.stderr)
        counts, rc = {}, 130 if interrupted else 1
    except KeyboardInterrupt:  # rclpy's SIGINT handler may also shut the context down (below)
        print("\narcell collect: interrupted; closing the bag", file=sys.stderr)
        counts, rc = {}, 130
    except Exception as exc:
        if type(exc).__name__ != "ExternalShutdownException":
            raise
        print("\narcell collect: shut down by a signal; closing the bag", file=sys.stderr)
        counts, rc = {}, 130
    finally:
        wall = time.perf_counter() - t0
        if pub is not None:
            try:
                pub.spin_until(lambda: False, 1.5)  # the last frames reach the recorder
                ok, msg = pub.recorder("stop")
            except Exception as exc:  # the context is gone after a signal: stopping the node closes the bag
                ok, msg = False, f"{type(exc).__name__}: {exc}"
            if ok or rc != 130:
                print(msg if ok else f"recorder stop failed: {msg}")
            if not ok and rc == 0:
                rc = 1
            try:
                pub.destroy()
            except Exception:  # context already shut down
                pass
        if nodes is not None:
            nodes.stop()
            import rclpy

            rclpy.try_shutdown()
    summary = {"bag": None if args.no_bag else str(out), "objects": [r.as_dict() for r in reports],
               "frames": frames[0], "published": pub.published if pub else 0, "wall_s": round(wall, 2),
               "images_per_s": round(frames[0] / wall, 2) if wall > 0 else None, "counts": counts,
               "node_start_s": round(t_nodes, 2)}
    if writer is not None:
        writer.close(chart_source=None if chart is None else chart.tolist(), collection=summary)
        summary["dataset"] = str(args.dataset)
        summary["dataset_counts"] = dict(writer.counts)
    side = out.with_name(out.name + ".collection.json")
    side.parent.mkdir(parents=True, exist_ok=True)
    side.write_text(json.dumps(summary, indent=1, default=str))
    bad = {k: v for k, v in counts.items() if k in ("stage_not_reached", "objects_without_annotations",
                                                     "render_errors", "objects_failed")}
    print(f"{frames[0]} frames in {wall:.1f} s ({summary['images_per_s']} images/s; nodes took {t_nodes:.0f} s"
          " to come up); "
          f"objects with full coverage {sum(r.coverage >= 1.0 for r in reports)} of {len(labels)}"
          + (f"; problems: {bad}" if bad else ""))
    return rc
