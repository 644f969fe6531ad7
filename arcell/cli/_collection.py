"""The ROS side of `arcell record`: place objects through the sim, read annotations, publish progress."""

from __future__ import annotations

import os
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from diagnostic_msgs.srv import AddDiagnostics
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String
from std_srvs.srv import Trigger

from arcell.cache import mesh_content_key
from arcell_msgs_py import names, schemas
from arcell_msgs_py.detections import detections_from_msg
from arcell_msgs_py.diagnostics import OK, WARN, Status, diagnostics_to_msg
from arcell_msgs_py.stamps import header, time_from_msg


def pedestal_spawn_requests(obj, dictionary: str, x: float, y: float, yaw_deg: float,
                            cache_dir: Path | None = None) -> list[dict]:
    """arcell.spawn_part/1 payloads that stand ``obj`` on its marker pedestal at table (x, y), azimuth yaw.

    Three fixed bodies through the simulator's ordinary spawn service: the white pedestal disc, its
    black marker cells (the 'geometry' pedestal style of sim.pedestal, which renders alike in
    TinyRenderer and EGL) and the object's approximate shape.
    """
    import trimesh

    from arcell.perception.markers import DEFAULT_CACHE, write_pedestal_geometry
    from sim.pedestal import table_pose

    cache = Path(cache_dir) if cache_dir is not None else Path(DEFAULT_CACHE)
    disc, cells = write_pedestal_geometry(obj.pedestal, dictionary, list(obj.marker_ids), cache)
    mesh = obj.trimesh()
    key = mesh_content_key(mesh)
    shape = cache / f"object_{key}.obj"
    if not shape.exists():
        tmp = shape.with_suffix(f".{os.getpid()}.tmp")
        trimesh.exchange.export.export_mesh(mesh, str(tmp), file_type="obj", include_texture=False)
        tmp.replace(shape)
    T_wo = table_pose(x, y, yaw_deg, obj.pedestal.thickness)
    T_wp = T_wo @ obj.pedestal_in_object()
    return [
        {"id": f"{obj.label}{PEDESTAL_SUFFIX}", "mesh": str(disc), "pose": T_wp.tolist(), "fixed": True,
         "rgba": [0.97, 0.97, 0.97, 1.0]},
        {"id": f"{obj.label}{MARKERS_SUFFIX}", "mesh": str(cells), "pose": T_wp.tolist(), "fixed": True,
         "rgba": [0.02, 0.02, 0.02, 1.0]},
        {"id": obj.label, "mesh": str(shape), "pose": T_wo.tolist(), "fixed": True, "rgba": list(obj.rgba)},
    ]


PEDESTAL_SUFFIX = "__pedestal"
MARKERS_SUFFIX = "__markers"


def _stamp_ns(data: dict) -> int:
    st = data.get("header", {}).get("stamp", {})
    return int(st.get("sec", 0)) * 1_000_000_000 + int(st.get("nanosec", 0))


class CollectionSession:
    """One rclpy node driving a session; counts in ``counts``."""

    def __init__(self, db, coverage, camera: str, dead=lambda: []):
        self.db = db
        self.coverage = coverage
        self.camera = camera
        self.dead = dead
        self.node = rclpy.create_node("collection_session")
        self.spawn = self.node.create_client(AddDiagnostics, names.SPAWN_PART)
        self.remove = self.node.create_client(AddDiagnostics, names.REMOVE_PART)
        self.rec = {op: self.node.create_client(Trigger, names.private_service(names.RECORDER, op))
                    for op in ("start", "stop")}
        self.progress_pub = self.node.create_publisher(DiagnosticArray, names.COLLECTION_PROGRESS, 10)
        self._inbox: deque[dict] = deque(maxlen=50)
        self.progress_published = 0
        self._recorded: dict[str, int] = {}  # topic -> messages the recorder reports in its bag (all splits)
        self.node.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS, self._on_diagnostics, 10)
        self.node.create_subscription(String, names.ANNOTATIONS, self._on_annotations, names.QOS_SENSOR)
        self._clock: list[int] = []  # sim times (ns) received since the last placement
        self.node.create_subscription(Clock, names.CLOCK, lambda m: self._clock.append(time_from_msg(m.clock)),
                                      10)
        self.placed: list[str] = []
        self.counts: Counter[str] = Counter()

    # --- plumbing ---
    def _on_annotations(self, msg: String) -> None:
        try:
            data = detections_from_msg(msg)
        except Exception:  # a payload that does not validate: counted, not fatal
            self.counts["bad_annotation_messages"] += 1
            return
        frame = data.get("header", {}).get("frame_id", "")
        if frame and frame != names.camera_frame(self.camera):
            return
        self._inbox.append(data)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            if st.name != names.RECORDER:
                continue
            for kv in st.values:
                if kv.key.endswith(" in bag"):
                    try:
                        self._recorded[kv.key[:-len(" in bag")]] = int(kv.value)
                    except ValueError:
                        pass

    def _spin_until(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            dead = self.dead()
            if dead:
                raise RuntimeError(f"a node died: {'; '.join(dead)}")
            rclpy.spin_once(self.node, timeout_sec=0.05)
        return bool(predicate())

    def _call(self, client, request, timeout: float = 30.0):
        if not self._spin_until(client.service_is_ready, timeout):
            raise TimeoutError(f"service {client.srv_name} not available")
        future = client.call_async(request)
        if not self._spin_until(future.done, timeout):
            raise TimeoutError(f"service {client.srv_name} did not answer")
        return future.result()

    def wait_ready(self, timeout: float) -> None:
        for c in (self.spawn, self.remove, *self.rec.values()):
            if not self._spin_until(c.service_is_ready, timeout):
                raise TimeoutError(f"service {c.srv_name} not available after {timeout:.0f} s")

    def wait_recorded(self, topics, timeout: float) -> list[str]:
        """Wait until the recorder subscribes every topic of ``topics`` (it discovers them periodically);
        returns those it still does not (a bag started earlier would miss their first messages)."""
        def missing():
            return [t for t in topics
                    if not any(i.node_name == names.RECORDER for i in self.node.get_subscriptions_info_by_topic(t))]

        self._spin_until(lambda: not missing(), timeout)
        return missing()

    def wait_progress_recorded(self, timeout: float) -> bool:
        """Wait until the recorder's diagnostics count every progress message published in its bag:
        a stop sent at once can overtake the last one (its kept-frame stamp would be lost to
        `arcell dataset --session`). False when it does not within ``timeout``."""
        return self._spin_until(
            lambda: self._recorded.get(names.COLLECTION_PROGRESS, -1) >= self.progress_published, timeout)

    @property
    def recorded_progress(self) -> int:
        return self._recorded.get(names.COLLECTION_PROGRESS, 0)

    def recorder(self, op: str) -> tuple[bool, str]:
        try:
            r = self._call(self.rec[op], Trigger.Request())
        except (TimeoutError, RuntimeError) as exc:
            return False, str(exc)
        return bool(r.success), r.message

    # --- scenes ---
    def clear(self) -> None:
        for part_id in reversed(self.placed):
            req = AddDiagnostics.Request(load_namespace=schemas.dumps(schemas.REMOVE_PART, {"id": part_id}))
            r = self._call(self.remove, req)
            if not r.success:
                self.counts["remove_failures"] += 1
        self.placed = []

    def place(self, scene) -> None:
        self.clear()
        for p in scene:
            for payload in pedestal_spawn_requests(self.db.get(p.label), self.db.dictionary, p.x, p.y, p.yaw_deg):
                req = AddDiagnostics.Request(load_namespace=schemas.dumps(schemas.SPAWN_PART, payload))
                r = self._call(self.spawn, req)
                if not r.success:
                    raise RuntimeError(f"spawning {payload['id']} failed: {r.message}")
                self.placed.append(payload["id"])
            self.counts["objects_placed"] += 1

    def capture(self, scene, timeout: float, settle: int = 1) -> dict:
        """Place a scene, wait for the annotations of a frame rendered after it; offer them to coverage.

        "After" is decided on the sim clock: the frame's stamp must be later than a /clock message
        received after the last spawn answered (frames still in the render/annotate pipeline carry
        older stamps). Without /clock, the first ``settle`` annotation messages are dropped instead.
        """
        self.place(scene)
        self._clock.clear()
        self._inbox.clear()
        # The 2nd clock tick after the spawn answers: surely published after the spawn ran.
        have_clock = self._spin_until(lambda: len(self._clock) >= 2, 2.0)
        if have_clock:
            t_placed = self._clock[1]

            def fresh():
                return next((d for d in self._inbox if _stamp_ns(d) > t_placed), None)
        else:
            def fresh():
                return self._inbox[settle] if len(self._inbox) > settle else None
        got = self._spin_until(lambda: fresh() is not None, timeout)
        self.counts["scenes"] += 1
        if not got:
            self.counts["missed_scenes"] += 1
            return {"detections": [], "kept": False, "missed": True}
        data = fresh()
        dets = data.get("detections", [])
        wanted = {p.label for p in scene}
        dets = [d for d in dets if d["results"][0]["hypothesis"]["class_id"] in wanted]
        self.counts["annotated_frames"] += bool(dets)
        self.counts["objects_annotated"] += len(dets)
        kept = self.coverage.offer_frame(dets) if dets else False
        self.counts["kept_frames"] += bool(kept)
        return {"detections": dets, "kept": kept, "missed": False, "stamp": data["header"]["stamp"]}

    def publish_progress(self, done: int, total: int, last: dict) -> None:
        cov = self.coverage
        values = {"scene": str(done), "scenes": str(total), "kept_frames": str(self.counts["kept_frames"]),
                  "annotated_frames": str(self.counts["annotated_frames"]),
                  "missed_scenes": str(self.counts["missed_scenes"]), "coverage": f"{cov.progress():.4f}",
                  "last_kept": str(bool(last.get("kept")))}
        if "stamp" in last:
            values["last_stamp"] = f"{last['stamp']['sec']}.{last['stamp']['nanosec']:09d}"
        for label in cov.labels:
            values[f"{label} kept"] = str(int(np.sum(cov.histogram(label))))
            values[f"{label} coverage"] = f"{cov.progress(label):.4f}"
        level = WARN if self.counts["missed_scenes"] else OK
        status = Status("collection", level, f"{done}/{total} scenes, {100 * cov.progress():.1f} % covered",
                        hardware_id="arcell record", values=values)
        stamp = self.node.get_clock().now().nanoseconds
        self.progress_pub.publish(diagnostics_to_msg([status], header("", stamp)))
        self.progress_published += 1
        rclpy.spin_once(self.node, timeout_sec=0)

    def destroy(self) -> None:
        try:
            if self.placed and rclpy.ok():
                self.clear()
        except Exception:  # the sim may be gone already
            pass
        self.node.destroy_node()
