"""Cell simulator node: steps the PyBullet cell (sim/) and serves it over standard ROS 2 interfaces.

Publishes /clock, joint states (both arms + stage), per camera rgb8 Image + CameraInfo, a 32SC1
ground-truth body-id mask and a viewer stream (CompressedImage JPEG, scaled down, kept at view_rate_hz of
wall-clock time while watched, for dashboards), part poses (PoseArray, order in the latched arcell.part_ids/1 String) on
names.GT_PART_POSES (ground truth, for scoring only: no perception-free pose topic), the jig state and sim diagnostics. Takes JointTrajectory
per arm, a Float64 stage yaw, SetBool grippers and jig vacuum, spawn/remove part (AddDiagnostics with
arcell.spawn_part/1 / arcell.remove_part/1 JSON) and a Trigger reset. /cell/command (sim.commands) also starts the
arm controller's compliant insertion (sim.controller: run between this node's physics steps, lock-step) and takes a
``capture`` request (a frame of one camera rendered at the next step, published on its topic as any frame).

Physics runs in a timer paced to wall-clock time (or flat out with real_time=false). Cameras render in
one worker process each (sim/render_worker.py) from a snapshot taken at the camera tick, so physics keeps
its pace: in real-time mode a tick whose worker is still busy is dropped (counted in /diagnostics); with
real_time=false physics waits for the worker, so every tick is rendered. Bad input is answered with a
warning or success=False and the reason; the node keeps its state and keeps serving.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from diagnostic_msgs.srv import AddDiagnostics
from geometry_msgs.msg import PoseArray, WrenchStamped
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, JointState
from std_msgs.msg import Float64, String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

from arcell_msgs_py import diagnostics, names, schemas
from arcell_msgs_py.geometry import pose_to_msg, wrench_to_msg
from arcell_msgs_py.images import Intrinsics, camera_info_to_msg, image_to_msg
from arcell_msgs_py.joints import JointSample, joint_state_to_msg, trajectory_from_msg
from arcell_msgs_py.params import ParamBinding
from arcell_msgs_py.stamps import header, time_to_msg
from arcell_nodes._main import run_node
from arcell_nodes._starttrace import mark
from sim.cell import Cell
from sim.commands import CommandServer
from sim.params import CellParams
from sim.render_worker import Frame, RenderWorker, View, close_all, render_frame
from sim.state import SceneStateFile

PARAMS_CLASS = CellParams
_MAX_CATCHUP_S = 0.1  # real-time mode: never run more than this much sim time in one tick
_RESTART_FIELDS_NOTE = "takes effect when the node restarts"
_LIVE_FIELDS = {"real_time", "camera_rate_hz", "gt_mask_every", "joint_state_rate_hz", "wrench_rate_hz",
                "part_pose_rate_hz", "clock_rate_hz", "view_rate_hz", "view_max_rate_hz", "view_width",
                "view_jpeg_quality"}
_JPEG_FORMAT = "rgb8; jpeg compressed bgr8"  # image_transport's compressed format string


def _every(params: CellParams, rate: float) -> int:
    """Physics steps between publications at ``rate`` Hz of sim time (0: never)."""
    return 0 if rate <= 0 else max(1, int(round(params.physics_hz / rate)))


class CellSimNode(Node):
    def __init__(self):
        super().__init__(names.CELL_SIM)
        self.binding = ParamBinding(self, CellParams, on_change=self._on_params)
        P = self.binding.params
        # with render workers the physics process renders only as a fallback: skip the EGL plugin there
        mark("cell_sim.params")
        self.cell = Cell(dataclasses.replace(P, renderer="tiny") if P.render_workers else P)
        mark("cell_sim.cell_built")
        self.commands = CommandServer(self.cell)
        self._applied_params = P
        log = self.get_logger()
        self.scene_state, self.restored = self._restore_scene(P)
        self.workers: dict[str, RenderWorker] = take_prepared(P)  # a spare's, built for these params
        if P.render_workers:
            try:
                for cam in names.CAMERAS:  # start them in parallel, then wait
                    if cam not in self.workers:
                        self.workers[cam] = RenderWorker(P, [cam], wait=False)
                mark("cell_sim.workers_spawned")
                for w in self.workers.values():
                    w.wait_ready()
                mark("cell_sim.workers_ready")
            except Exception as exc:  # e.g. no /dev/shm: render inline instead
                log.warning(f"render workers unavailable ({exc}); rendering in the physics process")
                self._close_workers()
        self._specs_version = 0
        self._camera_ticks = 0
        self.dropped = {cam: 0 for cam in names.CAMERAS}
        self.published = {cam: 0 for cam in names.CAMERAS}
        self.viewed = {cam: 0 for cam in names.CAMERAS}  # viewer-stream frames, view-only renders among them
        self.view_only = {cam: 0 for cam in names.CAMERAS}
        self._last_view = {cam: 0.0 for cam in names.CAMERAS}  # monotonic time of the last viewer frame
        self._view_due = {cam: 0.0 for cam in names.CAMERAS}  # monotonic time the next camera frame's view is due
        self._topup = {cam: False for cam in names.CAMERAS}  # the worker's job in flight is view-only
        self._intr = {cam: Intrinsics(*self.cell.intrinsics(cam)) for cam in names.CAMERAS}

        self.pub_clock = self.create_publisher(Clock, names.CLOCK, 10)
        self.pub_joints = self.create_publisher(JointState, names.JOINT_STATES, names.QOS_SENSOR)
        self.pub_wrench = {a: self.create_publisher(WrenchStamped, names.wrench_topic(a), names.QOS_SENSOR)
                           for a in names.ARMS}
        self.pub_gt_poses = self.create_publisher(PoseArray, names.GT_PART_POSES, names.QOS_SENSOR)
        self.pub_ids = self.create_publisher(String, names.PART_IDS, names.QOS_LATCHED)
        self.pub_jig = self.create_publisher(DiagnosticArray, names.JIG_STATE, names.QOS_SENSOR)
        self.pub_diag = self.create_publisher(DiagnosticArray, names.SIM_DIAGNOSTICS, 10)
        self.pub_image = {c: self.create_publisher(Image, names.image_topic(c), names.QOS_SENSOR) for c in names.CAMERAS}
        self.pub_info = {c: self.create_publisher(CameraInfo, names.camera_info_topic(c), names.QOS_SENSOR)
                         for c in names.CAMERAS}
        self.pub_mask = {c: self.create_publisher(Image, names.gt_mask_topic(c), names.QOS_SENSOR) for c in names.CAMERAS}
        self.pub_view = {c: self.create_publisher(CompressedImage, names.view_topic(c), names.QOS_SENSOR)
                         for c in names.CAMERAS}

        Q = names.QOS_SERVICE  # a burst of calls is queued and answered, not dropped
        for arm in names.ARMS:
            self.create_subscription(JointTrajectory, names.arm_trajectory_topic(arm),
                                     lambda msg, arm=arm: self._on_trajectory(arm, msg), names.QOS_COMMAND)
            self.create_service(SetBool, names.gripper_service(arm),
                                lambda req, res, arm=arm: self._on_gripper(arm, req, res), qos_profile=Q)
        self.create_subscription(Float64, names.STAGE_COMMAND, self._on_stage, names.QOS_COMMAND)
        self.create_service(SetBool, names.JIG_VACUUM, self._on_vacuum, qos_profile=Q)
        self.create_service(AddDiagnostics, names.SPAWN_PART, self._on_spawn, qos_profile=Q)
        self.create_service(AddDiagnostics, names.REMOVE_PART, self._on_remove, qos_profile=Q)
        self.create_service(Trigger, names.RESET_CELL, self._on_reset, qos_profile=Q)
        self.create_service(AddDiagnostics, names.CELL_COMMAND, self._on_command, qos_profile=Q)
        self.rejected = 0  # topic commands dropped for a bad value (services answer success=False instead)
        self._capture: set[str] = set()  # cameras asked for a frame now (/cell/command capture: a software trigger)

        self._publish_part_ids()
        self._wall0 = time.monotonic()
        self._steps0 = self.cell.steps
        self._diag_wall = (self._wall0, self.cell.time_s)
        self._rtf = 0.0
        self.create_timer(0.005, self._tick)
        mode = f"{len(self.workers)} render worker(s)" if self.workers else "inline rendering"
        log.info(f"cell simulator up: {P.physics_hz} Hz physics, cameras at {P.camera_rate_hz} Hz "
                 f"({P.renderer}, {mode}), real_time={P.real_time}")

    # ------------------------------------------------------------------ params
    def _on_params(self, params: CellParams) -> None:
        old = self._applied_params
        self._applied_params = params
        changed = [f for f in params.__dataclass_fields__ if getattr(params, f) != getattr(old, f)]
        later = [f for f in changed if f not in _LIVE_FIELDS]
        if later:
            self.get_logger().warning(f"parameter(s) {later} {_RESTART_FIELDS_NOTE}")
        if "real_time" in changed:
            self._wall0, self._steps0 = time.monotonic(), self.cell.steps

    @property
    def params(self) -> CellParams:
        return self.binding.params

    # ------------------------------------------------------------------ scene state (sim/state.py)
    def _restore_scene(self, P: CellParams):
        """The state file's keeper and what it restored (before the node answers anything)."""
        if not P.state_file:
            return None, None
        keeper = SceneStateFile(P.state_file, P.state_rate_hz)
        report = keeper.restore(self.cell, self.commands)
        mark("cell_sim.scene_restored")
        if report is not None:
            (self.get_logger().error if report.error or report.failed else self.get_logger().warning)(report.summary())
        return keeper, report

    def _scene_status(self) -> diagnostics.Status:
        """The restore, labelled: a simulator restart put these parts back (diagnostic, never a step's success)."""
        k, r = self.scene_state, self.restored
        values = {"state_file": str(k.path), "saves": str(k.saves), "save_ms": f"{1e3 * k.last_save_s:.2f}",
                  "save_max_ms": f"{1e3 * k.max_save_s:.2f}", "bytes": str(k.last_bytes), "save_errors": str(k.errors),
                  "restored": str(r is not None and not r.error).lower()}
        if r is not None:
            values.update(restored_parts=",".join(r.parts), restored_held=",".join(r.held),
                          restored_fastened=",".join(r.fastened), not_restored=json.dumps(r.failed),
                          dropped="; ".join(r.dropped), restore_s=f"{r.restore_s:.3f}",
                          state_age_s="" if r.age_s is None else f"{r.age_s:.2f}", restore_error=r.error)
        level = diagnostics.WARN if r is not None and (r.error or r.failed or r.dropped) else diagnostics.OK
        msg = "not restored (no saved scene)" if r is None else r.summary()
        return diagnostics.Status("cell_sim: scene state", level, msg, "cell_sim", values)

    # ------------------------------------------------------------------ stepping
    def _tick(self) -> None:
        P, cell = self.params, self.cell
        if P.real_time:
            due = self._steps0 + int((time.monotonic() - self._wall0) * P.physics_hz)
            n = due - cell.steps
            cap = int(_MAX_CATCHUP_S * P.physics_hz)
            if n > cap:  # fell behind (slow machine): let sim time lag rather than spiral
                self._wall0, self._steps0 = time.monotonic(), cell.steps
                n = cap
        else:
            n = max(1, P.physics_hz // 20)
        for _ in range(max(0, n)):
            self._step_once()
        self._collect_frames(wait=False)
        self._view_tick()
        if self.scene_state is not None:
            self.scene_state.tick(cell, self.commands.assembly)
        now = time.monotonic()
        if now - self._diag_wall[0] >= 1.0:
            self._rtf = (cell.time_s - self._diag_wall[1]) / (now - self._diag_wall[0])
            self._diag_wall = (now, cell.time_s)
            self._publish_diagnostics()

    def _step_once(self) -> None:
        P, cell = self.params, self.cell
        k = cell.steps
        cam_every = _every(P, P.camera_rate_hz)
        if cam_every and k % cam_every == 0:
            self._camera_tick()
        elif self._capture:
            self._capture_frames()
        try:
            self.commands.controller.before_step()  # the arm's controller: its skill's tick, when due
            cell.step(1)
        except Exception as exc:  # a physics hiccup must not end the node
            self.get_logger().error(f"physics step failed: {exc}")
            return
        k = cell.steps
        for rate, fn in ((P.clock_rate_hz, self._publish_clock), (P.joint_state_rate_hz, self._publish_joints),
                         (P.wrench_rate_hz, self._publish_wrenches), (P.part_pose_rate_hz, self._publish_poses)):
            every = _every(P, rate)
            if every and k % every == 0:
                fn()

    def _stamp_ns(self, t_s: float | None = None) -> int:
        return int(round((self.cell.time_s if t_s is None else t_s) * 1e9))

    def _view(self, cam: str, only: bool = False) -> View | None:
        """The viewer stream's request for a frame of ``cam``: None while nobody subscribes it, or (for a
        camera frame) while the last viewer frame is younger than 1 / view_max_rate_hz."""
        P = self.params
        if self.pub_view[cam].get_subscription_count() == 0:
            return None
        now, period = time.monotonic(), 1.0 / P.view_max_rate_hz
        if not only and now < self._view_due[cam]:
            return None
        # the next one is due a period after this one was due, not after it was published: the stream
        # keeps view_max_rate_hz on average whatever the render latency and the camera's own cadence
        self._view_due[cam] = max(self._view_due[cam] + period, now - 0.5 * period)
        return View(P.view_width, P.view_jpeg_quality, only)

    def _view_tick(self) -> None:
        """Keep each watched viewer stream at >= view_rate_hz of wall-clock time: when a camera's own
        frames come slower, an idle worker renders a view-only frame (scaled down, no mask)."""
        rate = self.params.view_rate_hz
        if rate <= 0 or not self.workers:
            return
        now = time.monotonic()
        state = specs = None
        for cam, w in self.workers.items():
            if w.busy or now - self._last_view[cam] < 1.0 / rate:
                continue
            view = self._view(cam, only=True)
            if view is None:  # nobody watches: ask the graph again a period later, not every physics tick
                self._last_view[cam] = now
                continue
            if state is None:
                state, specs = self.cell.kinematic_state(), self.cell.part_specs()
            try:
                w.submit(self.cell.time_s, state, specs, self._specs_version, mask=False, view=view)
            except (OSError, BrokenPipeError, RuntimeError) as exc:
                self.get_logger().error(f"render worker {cam} failed ({exc}); rendering inline from now on")
                self._close_workers()
                return
            self._topup[cam] = True
            self._last_view[cam] = now  # the next top-up waits a period even if this one is slow

    def _capture_frames(self) -> None:
        """A frame of each camera asked for (op capture), rendered now and published on its topic as any frame:
        a camera in trigger mode, for a look between the camera rate's frames (no mask)."""
        cams, self._capture = sorted(self._capture), set()
        cell = self.cell
        if not self.workers:
            for cam in cams:
                self._publish_frame(render_frame(cell, cam, cell.time_s, False, False, None))
            return
        state, specs = cell.kinematic_state(), cell.part_specs()
        for cam in cams:
            w = self.workers.get(cam)
            if w is None:
                continue
            if w.busy:
                self._collect_one(cam, w, timeout=60.0)
            try:
                w.submit(cell.time_s, state, specs, self._specs_version, mask=False, view=None)
                self._topup[cam] = False
            except (OSError, BrokenPipeError, RuntimeError) as exc:
                self.get_logger().error(f"render worker {cam} failed ({exc}); rendering inline from now on")
                self._close_workers()
                return

    def _camera_tick(self) -> None:
        self._capture.clear()  # this tick renders every camera
        cell = self.cell
        every = self.params.gt_mask_every
        with_mask = every > 0 and self._camera_ticks % every == 0
        self._camera_ticks += 1
        if not self.workers:
            for cam in names.CAMERAS:
                self._publish_frame(render_frame(cell, cam, cell.time_s, with_mask, False, self._view(cam)))
            return
        state = specs = None
        for cam, w in self.workers.items():
            if w.busy:
                if self.params.real_time and not self._topup[cam]:
                    self._collect_frames(wait=False)
                    if w.busy:
                        self.dropped[cam] += 1
                        continue
                else:
                    self._collect_one(cam, w, timeout=60.0)
            if state is None:
                state, specs = cell.kinematic_state(), cell.part_specs()
            try:
                w.submit(cell.time_s, state, specs, self._specs_version, mask=with_mask, view=self._view(cam))
                if self._camera_ticks == 1:
                    mark(f"cell_sim.first_submit.{cam}")
                self._topup[cam] = False
            except (OSError, BrokenPipeError, RuntimeError) as exc:
                self.get_logger().error(f"render worker {cam} failed ({exc}); rendering inline from now on")
                self._close_workers()
                return

    def _collect_frames(self, wait: bool) -> None:
        for cam, w in list(self.workers.items()):
            self._collect_one(cam, w, timeout=60.0 if wait else 0.0)

    def _collect_one(self, cam: str, w: RenderWorker, timeout: float) -> None:
        try:
            frames = w.poll(timeout)
        except RuntimeError as exc:
            self.get_logger().warning(f"render {cam}: {exc}")
            return
        except (EOFError, OSError) as exc:
            self.get_logger().error(f"render worker {cam} died ({exc}); rendering inline from now on")
            self._close_workers()
            return
        for f in frames or []:
            self._publish_frame(f)

    def _publish_frame(self, f: Frame) -> None:
        h = header(names.camera_frame(f.camera), self._stamp_ns(f.stamp_s))
        if f.view_jpeg is not None:
            self.pub_view[f.camera].publish(CompressedImage(header=h, format=_JPEG_FORMAT, data=f.view_jpeg))
            self.viewed[f.camera] += 1
            self._last_view[f.camera] = time.monotonic()
        if f.rgb is None:  # a view-only frame: not a camera frame of the cell's camera rate
            self.view_only[f.camera] += 1
            return
        self.pub_image[f.camera].publish(image_to_msg(f.rgb, "rgb8", h))
        self.pub_info[f.camera].publish(camera_info_to_msg(self._intr[f.camera], h))
        if f.mask is not None:
            self.pub_mask[f.camera].publish(image_to_msg(f.mask, "32SC1", h))
        if self.published[f.camera] == 0:  # bench faults: when a restarted cell's frames start, on its side
            mark(f"cell_sim.first_frame.{f.camera}")
            self.get_logger().info(f"first {f.camera} frame published (rendered in {f.render_s:.2f} s)")
        self.published[f.camera] += 1

    def _publish_clock(self) -> None:
        self.pub_clock.publish(Clock(clock=time_to_msg(self._stamp_ns())))

    def _publish_joints(self) -> None:
        s = self.cell.joint_state()
        sample = JointSample(s.names, s.positions, s.velocities, np.zeros(len(s.names)))
        self.pub_joints.publish(joint_state_to_msg(sample, header(names.FRAME_WORLD, self._stamp_ns())))

    def _publish_wrenches(self) -> None:
        t = self._stamp_ns()
        for arm in names.ARMS:
            self.pub_wrench[arm].publish(wrench_to_msg(self.cell.wrench(arm), header(names.hand_frame(arm), t)))

    def _publish_poses(self) -> None:
        h = header(names.FRAME_WORLD, self._stamp_ns())
        msg = PoseArray(header=h, poses=[pose_to_msg(self.cell.part_pose(pid)) for pid in self.cell.part_ids()])
        self.pub_gt_poses.publish(msg)
        cell = self.cell
        st = diagnostics.Status(
            "cell_sim: jig", diagnostics.OK, "evacuated" if cell.vacuum else "vented", "soft_jig",
            {"vacuum": str(cell.vacuum).lower(), "held": ",".join(cell.held_parts()),
             "dislodged": ",".join(f"{k}:{v}" for k, v in cell.dislodged_parts().items())})
        self.pub_jig.publish(diagnostics.diagnostics_to_msg([st], h))

    def _publish_part_ids(self) -> None:
        self.pub_ids.publish(schemas.to_msg(schemas.PART_IDS, {"ids": self.cell.part_ids()}))
        self._specs_version += 1

    def _publish_diagnostics(self) -> None:
        P = self.params
        level = diagnostics.OK if (self._rtf >= 0.95 or not P.real_time) else diagnostics.WARN
        st = diagnostics.Status(
            "cell_sim: rate", level, f"real-time factor {self._rtf:.2f}", "cell_sim",
            {"rtf": f"{self._rtf:.3f}", "sim_time_s": f"{self.cell.time_s:.3f}",
             **{f"{c}_frames": str(self.published[c]) for c in names.CAMERAS},
             **{f"{c}_dropped": str(self.dropped[c]) for c in names.CAMERAS},
             **{f"{c}_view_frames": str(self.viewed[c]) for c in names.CAMERAS},
             **{f"{c}_view_only": str(self.view_only[c]) for c in names.CAMERAS}})
        extra = [self._scene_status()] if self.scene_state is not None else []
        self.pub_diag.publish(diagnostics.diagnostics_to_msg([st, *extra], header("", self._stamp_ns())))

    # ------------------------------------------------------------------ commands
    def _on_trajectory(self, arm: str, msg: JointTrajectory) -> None:
        a = self.cell.arms[arm]
        try:
            traj = trajectory_from_msg(msg, expected_names=a.joint_names + a.finger_names)
            self.cell.follow_trajectory(arm, traj.names, traj.positions, traj.times)
        except Exception as exc:  # noqa: BLE001 - bad input never ends the node
            self._reject(f"{arm} arm trajectory", exc)

    def _on_stage(self, msg: Float64) -> None:
        try:
            self.cell.set_stage_angle(msg.data)
        except Exception as exc:  # noqa: BLE001
            self._reject("stage command", exc)

    def _reject(self, what: str, exc: Exception) -> None:
        """A topic command with a bad value: dropped, with a warning and a diagnostic (topics have no reply)."""
        self.rejected += 1
        reason = f"ignoring {what}: {exc}"
        self.get_logger().warning(reason)
        st = diagnostics.Status("cell_sim: rejected command", diagnostics.WARN, reason, "cell_sim",
                                {"command": what, "rejected_total": str(self.rejected)})
        self.pub_diag.publish(diagnostics.diagnostics_to_msg([st], header("", self._stamp_ns())))

    def _on_gripper(self, arm: str, req, res):
        self.cell.set_gripper(arm, req.data)
        res.success, res.message = True, f"{arm} gripper {'closing' if req.data else 'open'}"
        return res

    def _on_vacuum(self, req, res):
        self.cell.set_vacuum(req.data)
        held = self.cell.held_parts()
        res.success = True
        res.message = f"jig evacuated, holding {held}" if req.data else "jig vented"
        return res

    def _on_spawn(self, req, res):
        try:
            d = schemas.loads(schemas.SPAWN_PART, req.load_namespace)
            mesh = Path(d["mesh"]).expanduser()
            self.cell.spawn_part(d["id"], str(mesh), d.get("pose", np.eye(4).tolist()), mass=d.get("mass"),
                                 fixed=d.get("fixed", False), rgba=d.get("rgba"), scale=d.get("scale", 1.0))
        except Exception as exc:  # noqa: BLE001 - SchemaError is a ValueError; anything else must not end the node
            res.success, res.message = False, f"cannot spawn part: {exc}"
            self.get_logger().warning(res.message)
            return res
        self._publish_part_ids()
        res.success, res.message = True, f"spawned {d['id']}"
        return res

    def _on_remove(self, req, res):
        try:
            d = schemas.loads(schemas.REMOVE_PART, req.load_namespace)
            self.cell.part_pose(d["id"])  # ValueError for an unknown id, before anything changes
            self.commands.part_removed(d["id"])
            self.cell.remove_part(d["id"])
        except ValueError as exc:
            res.success, res.message = False, f"cannot remove part: {exc}"
            self.get_logger().warning(res.message)
            return res
        self._publish_part_ids()
        res.success, res.message = True, f"removed {d['id']}"
        return res

    def _on_reset(self, req, res):
        self.cell.reset()
        self.commands.reset()
        self._publish_part_ids()
        res.success, res.message = True, "cell reset"
        return res

    def _on_command(self, req, res):
        try:
            d = schemas.loads(schemas.CELL_COMMAND, req.load_namespace)
            if d["op"] == "capture":  # the node's cameras, not the command server's: a frame at the next step
                if d.get("camera") not in names.CAMERAS:
                    raise ValueError(f"unknown camera {d.get('camera')!r} (have {list(names.CAMERAS)})")
                self._capture.add(d["camera"])
                out = {"t": float(self.cell.time_s)}
            else:
                out = self.commands.handle(d)
            res.message = schemas.dumps(schemas.CELL_COMMAND_RESULT, out)
        except ValueError as exc:  # SchemaError, bad op or arguments
            res.success, res.message = False, f"cell command failed: {exc}"
            self.get_logger().warning(res.message)
            return res
        except Exception as exc:  # noqa: BLE001 - a pybullet error must not end the node
            res.success, res.message = False, f"cell command failed: {type(exc).__name__}: {exc}"
            self.get_logger().error(res.message)
            return res
        if d["op"] in ("spawn", "forget"):
            self._publish_part_ids()
        res.success = True
        return res

    # ------------------------------------------------------------------ shutdown
    def _close_workers(self) -> None:
        close_all(self.workers.values())
        self.workers = {}

    def destroy_node(self):
        if self.scene_state is not None:  # a stop keeps the scene too, as it is now
            self.scene_state.tick(self.cell, self.commands.assembly, now=float("inf"))
        self._close_workers()
        self.cell.close()
        super().destroy_node()


_prepared: dict[str, RenderWorker] = {}  # render workers a spare started before its go (prepare)


def prepare(argv: list[str]) -> None:
    """Called by a spare (arcell_nodes.__main__) before it waits: start the render workers now, from the
    params its command line names, and render once in each (their start was 3-5 s of a 4-9 s restart
    at load 8-11, the node's own start 0.1-0.7 s). The node takes them if its real params are the same."""
    from arcell.params import from_ros_args

    try:
        P = from_ros_args(CellParams, names.CELL_SIM, argv)
    except (ValueError, OSError) as exc:
        print(f"cell_sim spare: no render workers ahead ({exc})", file=sys.stderr)
        return
    if not P.render_workers:
        return
    try:
        for cam in names.CAMERAS:
            _prepared[cam] = RenderWorker(P, [cam], wait=False, warm=True)
        for w in _prepared.values():
            w.wait_ready()
    except Exception as exc:  # the node starts its own
        print(f"cell_sim spare: render workers did not start ({exc})", file=sys.stderr)
        close_all(_prepared.values())
        _prepared.clear()


def take_prepared(params: CellParams) -> dict[str, RenderWorker]:
    """The workers prepare() started, where they render for ``params`` (else they are closed): {} if none."""
    got = {cam: w for cam, w in _prepared.items() if w.params == params and w.alive()}
    close_all(w for cam, w in _prepared.items() if cam not in got)
    _prepared.clear()
    return got


def main(args=None):
    return run_node(CellSimNode, names.CELL_SIM, args, start_errors=(Exception,), exit_code=1)


if __name__ == "__main__":
    sys.exit(main())
