"""The scenario's rclpy side: a CellPort over the running cell_sim node, and clients of the other nodes.

:class:`CellLink` owns one rclpy node (own context, spun in a background thread) and gives the
whole-cell scenario (``arcell.cell.scenario``) what it needs from the graph, all over standard
interfaces:

- :class:`RosPort` (the executor's CellPort): arm motion as ``trajectory_msgs/JointTrajectory``
  planned by the simulator's IK (``/cell/command`` plan_move), grippers and vacuum as
  ``std_srvs/SetBool``, spawn/remove as ``AddDiagnostics``, waits in sim time from ``/clock``; for the
  physics path the wrist wrench from ``/cell/<arm>/wrench`` and the finger opening from
  ``/cell/joint_states``, the compliant insertion run by the arm's controller in cell_sim
  (``skill_insert``, sim.controller: lock-step with its physics, not a DDS round trip per control tick),
  camera frames on request (``capture``) from the camera topics;
- the latched assembly and fixing plans, the planner's ``~/replan`` (Trigger) and its product
  parameter (SetParameters), any node's parameters, the latest overhead frame, the detector node's
  detections (the executor picks from them), the recorder's start/stop;
- the run's step states, published latched on /cell/steps (arcell.cell_steps/1) for live views.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from diagnostic_msgs.srv import AddDiagnostics
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

from arcell.cell.graph import LinkError
from arcell.supervision import dds
from arcell_msgs_py import detections, names, schemas
from arcell_msgs_py.fixing import FIXING_PLAN
from arcell_msgs_py.geometry import wrench_from_msg
from arcell_msgs_py.images import image_from_msg
from arcell_msgs_py.joints import Trajectory, trajectory_to_msg
from arcell_msgs_py.plan import plan_from_msg
from arcell_msgs_py.stamps import header
from arcell_msgs_py.steps import steps_to_msg


def _param(name: str, value) -> Parameter:
    if isinstance(value, bool):
        v = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    elif isinstance(value, int):
        v = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    elif isinstance(value, float):
        v = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    else:
        v = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(value))
    return Parameter(name=name, value=v)


class CellLink:
    """arcell.cell.graph.GraphLink over ROS: one rclpy node of its own (see module doc)."""

    def __init__(self, node_name: str = "cell_scenario", service_timeout_s: float = 30.0):
        self.timeout = service_timeout_s
        dds.announce_fast()  # a restarted node reaches us within ANNOUNCE_S (first participant of the process only)
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context)
        self.node = rclpy.create_node(node_name, context=self.context, start_parameter_services=False)
        self._lock = threading.Lock()
        self._sim_t = None
        self._clock_cv = threading.Condition()
        self.assembly_plans: list[dict] = []
        self.fixing_plans: list[dict] = []
        self._images: dict[str, Image] = {}  # camera -> latest frame, for the cameras watch_image() named
        self._detections: list[dict] = []  # the detector's latest payloads (watch_detections), oldest first
        self._det_cv = threading.Condition()
        self._det_sub = None
        self.bad_messages = 0
        n = self.node
        n.create_subscription(Clock, names.CLOCK, self._on_clock, 10)
        n.create_subscription(String, names.ASSEMBLY_PLAN, self._on_plan, names.QOS_LATCHED)
        n.create_subscription(String, names.FIXING_PLAN, self._on_fixing, names.QOS_LATCHED)
        self.cmd_client = n.create_client(AddDiagnostics, names.CELL_COMMAND)
        self.spawn_client = n.create_client(AddDiagnostics, names.SPAWN_PART)
        self.remove_client = n.create_client(AddDiagnostics, names.REMOVE_PART)
        self.vacuum_client = n.create_client(SetBool, names.JIG_VACUUM)
        self.gripper_clients = {a: n.create_client(SetBool, names.gripper_service(a)) for a in names.ARMS}
        self.traj_pubs = {a: n.create_publisher(JointTrajectory, names.arm_trajectory_topic(a), names.QOS_COMMAND)
                          for a in names.ARMS}
        self.steps_pub = n.create_publisher(String, names.CELL_STEPS, names.QOS_LATCHED)
        # the run's own collection session (the surprise part): created now, so the recorder has subscribed
        # them long before the first frame
        q = names.QOS_RECORD
        self.collection_pubs = {"image": n.create_publisher(Image, names.COLLECTION_IMAGE, q),
                                "info": n.create_publisher(CameraInfo, names.COLLECTION_CAMERA_INFO, q),
                                "annotations": n.create_publisher(String, names.COLLECTION_ANNOTATIONS, q),
                                "progress": n.create_publisher(DiagnosticArray, names.COLLECTION_PROGRESS, 10)}
        self._clients: dict[tuple[str, str], object] = {}
        # every callback here only stores a message: one thread answers service responses fastest
        # (a multi-threaded executor doubled the round trip of a /cell/command call under /clock traffic)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ plumbing
    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - the context was shut down
            pass

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=1.0)
        finally:
            self.node.destroy_node()
            rclpy.try_shutdown(context=self.context)

    def call(self, client, request, timeout: float | None = None):
        timeout = self.timeout if timeout is None else timeout
        if not client.wait_for_service(timeout_sec=timeout):
            raise LinkError(f"service {client.srv_name} is not available")
        done = threading.Event()
        fut = client.call_async(request)
        fut.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout):
            fut.cancel()
            raise LinkError(f"service {client.srv_name} did not answer in {timeout:.0f} s")
        if fut.exception() is not None:
            raise LinkError(f"service {client.srv_name} failed: {fut.exception()}")
        return fut.result()

    def client(self, srv_type, service: str):
        key = (srv_type.__name__, service)
        with self._lock:
            if key not in self._clients:
                self._clients[key] = self.node.create_client(srv_type, service)
            return self._clients[key]

    def trigger(self, service: str, timeout: float | None = None) -> tuple[bool, str]:
        res = self.call(self.client(Trigger, service), Trigger.Request(), timeout)
        return bool(res.success), res.message

    def set_params(self, node: str, timeout: float | None = None, **values) -> list[str]:
        """SetParameters on ``node``; returns the reasons of rejected ones (empty: all taken)."""
        req = SetParameters.Request(parameters=[_param(k, v) for k, v in values.items()])
        res = self.call(self.client(SetParameters, names.private_service(node, "set_parameters")), req, timeout)
        return [f"{k}: {r.reason}" for k, r in zip(values, res.results) if not r.successful]

    def publish_steps(self, payload: dict) -> None:
        """The run's step states on /cell/steps (latched); schemas.SchemaError on a bad payload."""
        self.steps_pub.publish(steps_to_msg(payload))

    def _stamp_ns(self) -> int:
        """The cell's sim time (the bag's other topics carry it), ns; 0 before the first /clock."""
        return int(round((self._sim_t or 0.0) * 1e9))

    def publish_collection_frame(self, frame) -> None:
        """A frame of the run's collection session: image, camera info and the annotator's labels, stamped
        with the cell's sim time (the collection renders in the scenario's own simulator)."""
        from arcell_msgs_py.detections import detections_to_msg
        from arcell_msgs_py.images import Intrinsics, camera_info_to_msg, image_to_msg

        h = header(names.COLLECTION_FRAME, self._stamp_ns())
        w, hh, fx, fy, cx, cy = frame.intrinsics
        self.collection_pubs["image"].publish(image_to_msg(frame.rgb, "rgb8", h))
        self.collection_pubs["info"].publish(camera_info_to_msg(Intrinsics(int(w), int(hh), fx, fy, cx, cy), h))
        payload = frame.result.payload(self._stamp_ns(), names.COLLECTION_FRAME, source="collector")
        self.collection_pubs["annotations"].publish(detections_to_msg(payload))

    def publish_collection_progress(self, values: dict[str, str], message: str) -> None:
        from arcell_msgs_py.diagnostics import OK, Status, diagnostics_to_msg

        st = Status("collection", OK, message, hardware_id="arcell up", values=values)
        self.collection_pubs["progress"].publish(diagnostics_to_msg([st], header("", self._stamp_ns())))

    # ------------------------------------------------------------------ subscriptions
    def _on_clock(self, msg: Clock) -> None:
        with self._clock_cv:
            self._sim_t = msg.clock.sec + msg.clock.nanosec * 1e-9
            self._clock_cv.notify_all()

    def _on_plan(self, msg: String) -> None:
        try:
            self.assembly_plans.append(plan_from_msg(msg))
        except ValueError:
            self.bad_messages += 1

    def _on_fixing(self, msg: String) -> None:
        try:
            self.fixing_plans.append(schemas.from_msg(FIXING_PLAN, msg))
        except ValueError:
            self.bad_messages += 1

    def watch_image(self, camera: str) -> None:
        """Keep the latest frame of ``camera`` (image_after() waits on it)."""

        def on_image(msg, cam=camera):
            self._images[cam] = msg

        self.node.create_subscription(Image, names.image_topic(camera), on_image, names.QOS_SENSOR)

    def image_after(self, camera: str, t_sim: float, timeout: float = 30.0):
        """The first frame of ``camera`` stamped at or after sim time ``t_sim`` (RGB array), or None."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            msg = self._images.get(camera)
            if msg is not None and msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 >= t_sim:
                try:
                    return image_from_msg(msg)
                except ValueError:
                    return None
            time.sleep(0.02)
        return None

    def watch_detections(self) -> None:
        """Keep the detector node's latest detections (detections_after() waits on them)."""
        if self._det_sub is None:
            self._det_sub = self.node.create_subscription(String, names.DETECTIONS, self._on_detections,
                                                          names.QOS_SENSOR)

    def _on_detections(self, msg: String) -> None:
        try:
            data = detections.detections_from_msg(msg)
        except ValueError:
            self.bad_messages += 1
            return
        with self._det_cv:
            self._detections = [*self._detections[-19:], data]
            self._det_cv.notify_all()

    def detections_after(self, t_sim: float, timeout: float = 30.0) -> dict | None:
        """The detector's payload of the first frame stamped at or after sim time ``t_sim``, or None."""

        def first():
            for d in self._detections:
                st = d["header"]["stamp"]
                if st["sec"] + st["nanosec"] * 1e-9 >= t_sim:
                    return d
            return None

        with self._det_cv:
            return self._det_cv.wait_for(first, timeout)

    # ------------------------------------------------------------------ sim time
    def sim_time(self, timeout: float = 30.0) -> float:
        with self._clock_cv:
            if self._sim_t is None:
                self._clock_cv.wait_for(lambda: self._sim_t is not None, timeout)
            if self._sim_t is None:
                raise LinkError(f"no {names.CLOCK} from the cell simulator")
            return self._sim_t

    def wait_sim(self, seconds: float, wall_timeout: float | None = None) -> None:
        t_end = self.sim_time() + seconds
        # a cell at 1/100 of real time is a loaded machine, not a paused cell (at load 37 the physics path's
        # flat-out cell ran under 1/60: 0.64 s of sim took over 43 s); the supervisor catches a hung node
        limit = wall_timeout if wall_timeout is not None else 60.0 + 100.0 * seconds
        with self._clock_cv:
            if not self._clock_cv.wait_for(lambda: self._sim_t >= t_end, limit):
                raise LinkError(f"sim time did not advance {seconds:.2f} s in {limit:.0f} s (is cell_sim paused?)")

    # ------------------------------------------------------------------ the cell's command service
    def cmd(self, op: str, timeout: float | None = None, **kw) -> dict:
        req = {"op": op, **{k: v for k, v in kw.items() if v is not None}}
        text = schemas.dumps(schemas.CELL_COMMAND, req)
        res = self.call(self.cmd_client, AddDiagnostics.Request(load_namespace=text), timeout)
        if not res.success:
            raise LinkError(res.message)
        return schemas.loads(schemas.CELL_COMMAND_RESULT, res.message)


def _stamp_s(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


class RosPort:
    """arcell.cell.executor.CellPort over the cell_sim node (see module doc)."""

    SIGNAL_WAIT_S = 10.0  # wall seconds a wrench / joint-state reading may take to come
    SKILL_POLL_S = 0.1  # sim seconds between two polls of a running insertion

    def __init__(self, link: CellLink, physics_hz: float = 240.0):
        self.link = link
        self.hz = physics_hz
        self._n_slots = None
        self._signals: dict[str, object] = {}  # 'joints' / 'wrench:<arm>' -> the latest message
        self._signal_cv = threading.Condition()
        self._T_hand_ee: dict[str, np.ndarray] = {}
        self._cameras: set[str] = set()  # cameras whose frames the link keeps (image)
        n = link.node
        n.create_subscription(JointState, names.JOINT_STATES, lambda m: self._on_signal("joints", m), names.QOS_SENSOR)
        for arm in names.ARMS:
            n.create_subscription(WrenchStamped, names.wrench_topic(arm),
                                  lambda m, arm=arm: self._on_signal(f"wrench:{arm}", m), names.QOS_SENSOR)

    def _on_signal(self, key: str, msg) -> None:
        with self._signal_cv:
            self._signals[key] = msg
            self._signal_cv.notify_all()

    def _signal(self, key: str, what: str):
        """The first message of ``key`` stamped at or after the cell's clock now (a reading of now, not an old one)."""
        t = self.link.sim_time()
        with self._signal_cv:
            ok = self._signal_cv.wait_for(lambda: key in self._signals and _stamp_s(self._signals[key]) >= t - 1e-6,
                                          self.SIGNAL_WAIT_S)
            if not ok:
                raise LinkError(f"no {what} from the cell simulator stamped at or after sim time {t:.3f} s "
                                f"within {self.SIGNAL_WAIT_S:g} s")
            return self._signals[key]

    SPAWN_TIMEOUT_S = 300.0  # a mesh's first spawn with part_collision 'pieces' cuts its pieces in the service

    def spawn(self, part_id, mesh_file, pose, hold=False, join=False, mass=None):
        extra = {} if mass is None else {"mass": float(mass)}
        wait = max(self.link.timeout, self.SPAWN_TIMEOUT_S)
        if hold or join:
            self.link.cmd("spawn", timeout=wait, part=part_id, mesh=str(mesh_file),
                          pose=np.asarray(pose, dtype=float).tolist(), hold=bool(hold), join=bool(join), **extra)
            return
        text = schemas.dumps(schemas.SPAWN_PART, {"id": part_id, "mesh": str(mesh_file),
                                                  "pose": np.asarray(pose, dtype=float).tolist(), **extra})
        res = self.link.call(self.link.spawn_client, AddDiagnostics.Request(load_namespace=text), wait)
        if not res.success:
            raise LinkError(res.message)

    def remove(self, part_id):
        text = schemas.dumps(schemas.REMOVE_PART, {"id": part_id})
        res = self.link.call(self.link.remove_client, AddDiagnostics.Request(load_namespace=text))
        if not res.success:
            raise LinkError(res.message)

    def part_ids(self):
        return self.link.cmd("part_ids")["ids"]

    def part_pose(self, part_id):
        return np.asarray(self.link.cmd("part_pose", part=part_id)["pose"])

    def ee_pose(self, arm):
        return np.asarray(self.link.cmd("ee_pose", arm=arm)["pose"])

    def part_poses(self, part_ids):
        poses = self.link.cmd("part_poses")["poses"]
        return {p: np.asarray(poses[p]) for p in part_ids}

    def in_hand(self, arm, part_id):
        return np.asarray(self.link.cmd("in_hand", arm=arm, part=part_id)["pose"])

    def move(self, arm, T, linear=False, speed=0.1):
        T = np.asarray(T, dtype=float)
        try:
            path = self.link.cmd("plan_move", arm=arm, pose=T.tolist(), linear=bool(linear),
                                 speed=float(speed if linear else 1.0))
        except LinkError as exc:  # a target out of reach is a move that fails (as DirectPort's), not a lost cell
            if "unreachable" not in str(exc):
                raise
            return False
        traj = Trajectory(tuple(path["names"]), np.asarray(path["positions"]), np.asarray(path["times"]))
        self.link.traj_pubs[arm].publish(trajectory_to_msg(traj, header("", 0)))
        self.link.wait_sim(float(path["duration"]))
        tol = 0.002 if linear else 0.003
        st = {}
        for _ in range(int(1.0 * self.hz / 8)):  # then settle, as Cell._settle does
            st = self.link.cmd("arm_status", arm=arm, pose=T.tolist())
            if not st["active"] and st["error"] < tol and st["speed"] < 0.01:
                return True
            self.link.wait_sim(8.0 / self.hz)
        return bool(st.get("error", 1.0) < tol)

    def gripper(self, arm, closed):
        res = self.link.call(self.link.gripper_clients[arm], SetBool.Request(data=bool(closed)))
        if not res.success:
            raise LinkError(res.message)
        self.link.wait_sim(0.4)
        return self.link.cmd("grasped", arm=arm)["part"]

    def vacuum(self, on):
        res = self.link.call(self.link.vacuum_client, SetBool.Request(data=bool(on)))
        if not res.success:
            raise LinkError(res.message)
        self.link.wait_sim(0.1)
        return self.link.cmd("held_parts")["parts"]

    def primitive(self, op, **kw):
        if "pose" in kw:
            kw["pose"] = np.asarray(kw["pose"], dtype=float).tolist()
        if "poses" in kw:
            kw["poses"] = {k: np.asarray(v, dtype=float).tolist() for k, v in kw["poses"].items()}
        self.link.cmd(op, **kw)

    def jig_top(self):
        return np.asarray(self.link.cmd("jig_top")["pose"])

    def jig_radius(self):
        return float(self.link.cmd("jig_top")["radius"])

    def tray_slot(self, i):
        return np.asarray(self.link.cmd("tray_slot", index=int(i))["pose"])

    def tray_slots(self):
        if self._n_slots is None:
            self._n_slots = int(self.link.cmd("tray_slots")["n"])
        return self._n_slots

    def wait(self, seconds):
        self.link.wait_sim(max(seconds, 1.0 / self.hz))

    def watch_contacts(self, part_id):
        self.link.cmd("watch_contacts", part=part_id)

    def peak_contact(self, part_id, stop=False):
        return float(self.link.cmd("peak_contact", part=part_id, stop=bool(stop))["force_n"])

    def home(self, arm):
        return self.move(arm, self.home_pose(arm))

    def home_pose(self, arm):
        return np.asarray(self.link.cmd("home_pose", arm=arm)["pose"], dtype=float)

    # ------------------------------------------------------------------ the physics path (insertion 'skill')
    def _hand_ee(self, arm: str) -> np.ndarray:
        """(4, 4) the grasp frame in the hand's frame (rigid: read once per arm, both at one instant)."""
        if arm not in self._T_hand_ee:
            d = self.link.cmd("hand_pose", arm=arm)
            self._T_hand_ee[arm] = np.linalg.inv(np.asarray(d["pose"], float)) @ np.asarray(d["ee"], float)
        return self._T_hand_ee[arm]

    def wrench(self, arm):
        """(6,) the wrist wrench of /cell/<arm>/wrench (hand frame, torque about the hand) in world axes, torque
        about the grasp frame (as arcell.cell.skills.CellArm), turned by the hand's pose now."""
        if arm not in names.ARMS:
            raise ValueError(f"unknown arm {arm!r}")
        w = wrench_from_msg(self._signal(f"wrench:{arm}", f"{names.wrench_topic(arm)} wrench"))
        T_he = self._hand_ee(arm)
        R = self.ee_pose(arm)[:3, :3] @ T_he[:3, :3].T  # the hand's orientation
        f = R @ w[:3]
        return np.concatenate([f, R @ w[3:] - np.cross(R @ T_he[:3, 3], f)])

    def gripper_width(self, arm):
        """The finger opening, m: the sum of the arm's two finger joints in /cell/joint_states."""
        from sim.names import finger_joint_names

        msg = self._signal("joints", f"{names.JOINT_STATES} joint state")
        pos = dict(zip(msg.name, msg.position))
        try:
            return float(sum(pos[j] for j in finger_joint_names(arm)))
        except KeyError as exc:
            raise LinkError(f"{names.JOINT_STATES} has no finger joint {exc} of the {arm} arm") from None

    def servo(self, arm, T):
        self.link.cmd("servo", arm=arm, pose=np.asarray(T, dtype=float).tolist())

    def sim_time(self):
        return float(self.link.sim_time())

    def touching(self, part_id):
        return list(self.link.cmd("touching", part=part_id)["parts"])

    def grasp_model(self):
        return str(self.link.cmd("physics")["grasp_model"])

    def insert(self, arm, entry, axis, tip_offset, params, watched=None):
        """arcell.cell.skills.insert run by the arm's controller in cell_sim (sim.controller), lock-step with its
        physics; polled every SKILL_POLL_S of sim time. (InsertResult, the parts ``watched`` touched meanwhile)."""
        import dataclasses

        from sim.controller import result_from_dict

        self.link.cmd("skill_insert", arm=arm, entry=np.asarray(entry, float).tolist(),
                      axis=np.asarray(axis, float).tolist(), tip_offset=float(tip_offset),
                      skill_params=dataclasses.asdict(params), part=watched)
        limit = 60.0 + 20.0 * float(params.timeout)  # wall s: the skill ends by its own sim-time timeout
        t_end = time.monotonic() + limit
        while True:
            self.link.wait_sim(self.SKILL_POLL_S)
            st = self.link.cmd("skill_status")
            if st["state"] == "done":
                break
            if st["state"] != "running":
                raise LinkError("the cell's controller lost the insertion (was cell_sim restarted or reset?)")
            if time.monotonic() > t_end:
                self.link.cmd("skill_cancel")
                raise LinkError(f"the insertion did not end in {limit:.0f} s (cancelled)")
        if st["result"] is None:
            raise LinkError(f"the cell's controller ended the insertion without a result: {st['error']}")
        return result_from_dict(st["result"]), set(st["touched"])

    # the cameras (arcell.cell.locator): what a real cell's camera drivers and calibration give
    def camera(self, name):
        """(K (3, 3), T_cam (4, 4) world_T_optical) of camera ``name`` now (its calibration, the arm's FK); the
        link keeps its frames from now on (image)."""
        d = self.link.cmd("camera", camera=name)
        if name not in self._cameras:
            self.link.watch_image(name)
            self._cameras.add(name)
        fx, fy, cx, cy = d["K"]
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), np.asarray(d["pose"], float)

    def image(self, name, tries: int = 3, wait_s: float = 20.0):
        """(h, w, 3) uint8 RGB of camera ``name`` now: a frame cell_sim renders on request (op capture) at its
        next physics step, taken from the camera's topic (or a regular frame stamped after the request)."""
        if name not in self._cameras:
            self.camera(name)
        for _ in range(tries):  # a frame lost (a subscription still matching): ask again
            t = float(self.link.cmd("capture", camera=name)["t"])
            img = self.link.image_after(name, t, timeout=wait_s)
            if img is not None:
                return img
        raise LinkError(f"no {name} frame from the cell simulator after {tries} requests")
