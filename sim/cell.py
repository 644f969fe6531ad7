"""The simulated cell: dual-arm Panda robot, rotating stage, vacuum soft jig, part tray, two cameras.

One ``bullet_client.BulletClient(p.DIRECT)`` per Cell (never the global pybullet state), so several cells
live in one process. World frame: table top at z = 0, x away from the robot, z up. Poses are (4, 4)
float64 homogeneous matrices. The jig's holding model is documented in sim/jig.py.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import pkgutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet as p
import pybullet_data
import trimesh
from pybullet_utils import bullet_client

from arcell.frames import as_pose, rotation_angle, translation
from sim import jig as jigmodel
from sim.cameras import CameraModel, look_at, view_matrix
from sim.names import ARMS, CAMERAS, HAND_EYE_ARM, STAGE_JOINT
from sim.params import CellParams
from sim.robot import FINGER_OPEN, Arm, load_arm

log = logging.getLogger(__name__)

_GRASP_CHECK_EVERY = 4  # physics steps between finger-contact checks
_MIN_GRASP_GAP = 0.003  # m between the fingers for a part to count as held between them ('constraint' grasps)
_MIN_FRICTION_GAP = 0.001  # m, the same for 'friction' grasps (their box pads: a 4 mm steel pin reads 3.5 mm)
# The friction hand's finger coupling once both fingers press (N per m of difference in their openings, N s/m):
# stiff enough that a cap pushed at the closing speed stays within 1 mm of the hand's centre line, soft enough
# for an explicit step at 240 Hz with 0.1 kg fingers (k dt^2 / m = 0.5, c dt / m = 0.6).
_FINGER_COUPLING_K, _FINGER_COUPLING_C = 3000.0, 15.0
_BED_JAMMED_STIFFNESS = 2.0e5
_BED_JAMMED_DAMPING = 2.0e3
_JIG_BASE_THICKNESS = 0.015
_JIG_BEADS_MASS = 0.45  # dissertation 4.4: 450 g of glass beads
STAGE_TURNS = 16  # the turntable has no end stop: commands are taken within this many turns each way
STAGE_LIMIT_RAD = 2 * math.pi * STAGE_TURNS
MAX_PART_SIZE = 2.0  # m across its bounding box (fixed scenery such as a backdrop wall is ~1 m): more is a units mistake
MIN_PART_VOLUME = 1e-9  # m^3 (1 mm^3) of its convex hull: less is a flat or empty mesh
JOINT_LIMIT_SLACK = 1e-6  # rad (m for fingers) beyond a URDF limit still taken (rounding of clipped IK)


@dataclass(frozen=True)
class JointStateSample:
    """names (n,), positions (n,) rad or m, velocities (n,)."""

    names: tuple[str, ...]
    positions: np.ndarray
    velocities: np.ndarray


@dataclass
class _Part:
    id: str
    body: int
    mesh: trimesh.Trimesh  # part-local frame, scaled
    com: np.ndarray  # (3,) centre of mass in the part frame
    mass: float
    fixed: bool
    spec: dict  # what a render mirror needs to rebuild its visual


@dataclass
class _Hold:
    part: str
    constraint: int
    footprint: jigmodel.Footprint
    window: list = field(default_factory=list)  # per step: (forces (n,3), points (n,3)) jig frame


@dataclass
class _Push:
    part: str
    force: np.ndarray
    point: np.ndarray | None  # in the part's COM frame; None: centre of mass
    until_s: float
    start: np.ndarray  # (3,) world start of the application point
    max_travel: float


@dataclass
class _Trajectory:
    indices: np.ndarray  # into the arm's 9 targets
    times: np.ndarray  # (k,) absolute sim time
    positions: np.ndarray  # (k, n)


def pose_from_pq(pos, quat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    T[:3, 3] = pos
    return T


def pq_from_pose(T: np.ndarray) -> tuple[list[float], list[float]]:
    from scipy.spatial.transform import Rotation

    return T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist()


def load_mesh(mesh: str | Path | trimesh.Trimesh, scale: float = 1.0) -> trimesh.Trimesh:
    """A mesh file or Trimesh -> a checked Trimesh copy (scaled); ValueError with the reason."""
    if isinstance(mesh, trimesh.Trimesh):
        m = mesh.copy()
    else:
        path = Path(mesh)
        if not path.is_file():
            raise ValueError(f"mesh file not found: {path}")
        try:
            m = trimesh.load(str(path), force="mesh")
        except Exception as exc:  # trimesh raises many types on corrupt files
            raise ValueError(f"cannot read mesh {path}: {exc}") from exc
        if not isinstance(m, trimesh.Trimesh):
            raise ValueError(f"mesh file {path} holds no triangle mesh")
    if len(m.faces) == 0 or len(m.vertices) < 4:
        raise ValueError("mesh has no faces")
    if not np.all(np.isfinite(m.vertices)):
        raise ValueError("mesh has NaN or inf vertices")
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be > 0, got {scale}")
    if scale != 1.0:
        m.apply_scale(scale)
    if np.ptp(m.vertices, axis=0).max() < 1e-4:
        raise ValueError("mesh is degenerate (smaller than 0.1 mm)")
    return m


class Cell:
    """The simulated cell. ``render_only=True`` builds the same scene without dynamics (a render mirror)."""

    def __init__(self, params: CellParams | None = None, client=None, render_only: bool = False):
        self.params = params or CellParams()
        self._own_client = client is None
        self.client = client or bullet_client.BulletClient(connection_mode=p.DIRECT)
        self.render_only = render_only
        self.rng = np.random.default_rng(self.params.seed)
        c = self.client
        self._renderer = p.ER_TINY_RENDERER
        if self.params.renderer == "egl":
            self._load_egl()
        c.setAdditionalSearchPath(pybullet_data.getDataPath())
        c.setGravity(0, 0, -9.81)
        c.setTimeStep(self.params.dt)
        c.setPhysicsEngineParameter(numSolverIterations=int(self.params.solver_iterations))
        self._steps = 0
        self._parts: dict[str, _Part] = {}
        self._holds: dict[str, _Hold] = {}
        self._watch: dict[str, float] = {}  # part id -> peak contact force (N) since watch_contacts
        self._pushes: list[_Push] = []
        self._anchors: dict[str, int] = {}  # part id -> its world constraint (anchor_part)
        self._vacuum = False
        self._dislodged: dict[str, str] = {}
        self._grasped: dict[str, tuple[str, int] | None] = {a: None for a in ARMS}
        self._gripper_closed = {a: False for a in ARMS}
        self._friction = self.params.grasp_model == "friction"
        self._squeezing: dict[str, set[int]] = {a: set() for a in ARMS}  # finger joints pressing on a body by force
        self._traj: dict[str, _Trajectory | None] = {a: None for a in ARMS}
        self._targets = {a: np.concatenate([np.asarray(self.params.arm_home, float), [FINGER_OPEN] * 2])
                         for a in ARMS}
        self._cameras = self._camera_models()
        self._build_scene()

    # ------------------------------------------------------------------ scene
    def _load_egl(self) -> None:
        egl = pkgutil.get_loader("eglRenderer")
        plugin = -1
        if egl is not None:
            plugin = self.client.loadPlugin(egl.get_filename(), "_eglRendererPlugin")
        if plugin < 0:
            log.warning("EGL renderer plugin did not load; falling back to TinyRenderer")
        else:
            self._renderer = p.ER_BULLET_HARDWARE_OPENGL

    def _camera_models(self) -> dict[str, CameraModel]:
        P = self.params
        return {
            cam: CameraModel(getattr(P, f"{cam}_width"), getattr(P, f"{cam}_height"), getattr(P, f"{cam}_fx"),
                             getattr(P, f"{cam}_fy"), getattr(P, f"{cam}_cx"), getattr(P, f"{cam}_cy"),
                             P.camera_near, P.camera_far)
            for cam in CAMERAS
        }

    def _box(self, half, xyz, rgba, mass=0.0):
        c = self.client
        col = c.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        vis = c.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba)
        return c.createMultiBody(mass, col, vis, list(xyz))

    def _build_scene(self) -> None:
        c, P = self.client, self.params
        self.table = c.loadURDF("plane.urdf", [0, 0, 0])
        c.changeVisualShape(self.table, -1, rgbaColor=[0.75, 0.72, 0.68, 1])
        # shared base (torso box) the two arms stand on
        base_h = 0.05
        self.base = self._box([0.15, P.arm_spacing / 2 + 0.12, base_h / 2], [-0.05, 0, base_h / 2], [0.3, 0.3, 0.35, 1])
        self.arms: dict[str, Arm] = {}
        for arm, sign in (("left", 1.0), ("right", -1.0)):
            self.arms[arm] = load_arm(c, arm, [0.0, sign * P.arm_spacing / 2, base_h], 0.0, P.robot_visual,
                                      P.finger_friction, P.finger_spinning_friction,
                                      pads=P.grasp_model == "friction")
        # rotating stage: fixed pedestal + a turntable link on a revolute z joint
        r, h, disc = P.stage_radius, P.stage_height, 0.01
        ped_col = c.createCollisionShape(p.GEOM_CYLINDER, radius=r * 0.9, height=h - disc)
        ped_vis = c.createVisualShape(p.GEOM_CYLINDER, radius=r * 0.9, length=h - disc, rgbaColor=[0.2, 0.2, 0.22, 1])
        top_col = c.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=disc)
        top_vis = c.createVisualShape(p.GEOM_CYLINDER, radius=r, length=disc, rgbaColor=[0.85, 0.85, 0.85, 1])
        self.stage = c.createMultiBody(
            0, ped_col, ped_vis, [P.stage_xy[0], P.stage_xy[1], (h - disc) / 2],
            linkMasses=[1.0], linkCollisionShapeIndices=[top_col], linkVisualShapeIndices=[top_vis],
            linkPositions=[[0, 0, (h - disc) / 2 + disc / 2]], linkOrientations=[[0, 0, 0, 1]],
            linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
            linkParentIndices=[0], linkJointTypes=[p.JOINT_REVOLUTE], linkJointAxis=[[0, 0, 1]])
        c.changeDynamics(self.stage, 0, lateralFriction=1.0, jointDamping=0.1)
        self._stage_target = 0.0
        # soft jig: a metal base plate and, on a fixed joint, the membrane bed (link 0, soft contact only
        # there). jig_fixed=false lets the whole jig slide on the table, as on the force plate of Fig 4.7.
        base_t = _JIG_BASE_THICKNESS
        bed_h = P.jig_height - base_t
        bcol = c.createCollisionShape(p.GEOM_CYLINDER, radius=P.jig_radius + 0.005, height=base_t)
        bvis = c.createVisualShape(p.GEOM_CYLINDER, radius=P.jig_radius + 0.005, length=base_t, rgbaColor=[0.3, 0.3, 0.32, 1])
        jcol = c.createCollisionShape(p.GEOM_CYLINDER, radius=P.jig_radius, height=bed_h)
        jvis = c.createVisualShape(p.GEOM_CYLINDER, radius=P.jig_radius, length=bed_h, rgbaColor=[0.55, 0.62, 0.7, 1])
        self.jig = c.createMultiBody(
            0.0 if P.jig_fixed else P.jig_mass - _JIG_BEADS_MASS, bcol, bvis, [P.jig_xy[0], P.jig_xy[1], base_t / 2],
            linkMasses=[_JIG_BEADS_MASS], linkCollisionShapeIndices=[jcol], linkVisualShapeIndices=[jvis],
            linkPositions=[[0, 0, base_t / 2 + bed_h / 2]], linkOrientations=[[0, 0, 0, 1]],
            linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
            linkParentIndices=[0], linkJointTypes=[p.JOINT_FIXED], linkJointAxis=[[0, 0, 1]])
        c.changeDynamics(self.jig, -1, lateralFriction=P.jig_table_friction)
        self._jig_bed_half = bed_h / 2
        self._set_bed(jammed=False)
        # part tray
        self._tray_top = 0.015
        tw = P.tray_pitch * (P.tray_rows + 0.5) / 2
        tl = P.tray_pitch * (P.tray_cols + 0.5) / 2
        self.tray = self._box([tw, tl, self._tray_top / 2], [P.tray_xy[0], P.tray_xy[1], self._tray_top / 2], [0.15, 0.3, 0.6, 1])
        for arm in ARMS:
            self.set_arm_positions(arm, P.arm_home)
            self._finger_targets(arm, FINGER_OPEN)
            if P.grasp_model == "friction":
                self._friction_fingers(arm)
        c.setJointMotorControl2(self.stage, 0, p.POSITION_CONTROL, targetPosition=0.0,
                                maxVelocity=P.stage_max_speed, force=20.0)

    def _friction_fingers(self, arm: str) -> None:
        """Fingers fit to hold a part by friction (with the box pads of sim.robot.FINGER_BOXES and the speed-limited
        closing of _motor and the force of _squeeze): finger_mass with an inertia to match (the URDF gives each
        finger 0.1 kg*m^2) and stiff pads (the URDF's 3e4 N/m squashes 1.3 mm under 40 N). With the URDF's values, the fingers driven to 0 at full
        force (they met a part at 0.5 m/s, 2 mm a physics step) and coupled by a gear constraint (solved with the
        contacts, it let them drift 1 mm apart and pushed a held pin sideways), one finger stopped on a 4 mm pin
        and the other sank through it (6 mm into it, the fingers closed to 0.1 mm). No gear now: both fingers
        close at the same speed, each under its own force limit, so they meet a part centred between them."""
        a, P = self.arms[arm], self.params
        for f in a.fingers:
            self.client.changeDynamics(a.body, f, mass=P.finger_mass, localInertiaDiagonal=[P.finger_mass * 1e-4] * 3,
                                       contactStiffness=P.finger_contact_stiffness,
                                       contactDamping=P.finger_contact_damping)

    def _squeeze(self, arm: str) -> None:
        """A closed friction hand, each physics step. The Franka hand's two fingers are driven by one motor: until
        both touch a body they close together at gripper_speed (position control, up to gripper_force), so a
        part touched by one finger first is pushed towards the hand's centre line, not away from it; once both
        touch, each presses with gripper_force (force control, the Franka hand's grasp force). A speed-driven
        finger stalled on a part presses only as hard as the contact's softness lets the solver push (16 N
        whatever gripper_force, measured on an 8 mm pin), hence the switch. Independent fingers (one pressing
        at force while the other still closed) pushed a 34 mm cap 9.6 mm off the hand's centre."""
        a, c, P = self.arms[arm], self.client, self.params
        touching = [any(cp[2] != a.body for cp in c.getContactPoints(bodyA=a.body, linkIndexA=j)) for j in a.fingers]
        both = all(touching)
        if both:  # the one motor's rack keeps the fingers symmetric: a stiff coupling on their difference
            (q0, v0), (q1, v1) = ((st[0], st[1]) for st in c.getJointStates(a.body, a.fingers))
            push = _FINGER_COUPLING_K * (q0 - q1) + _FINGER_COUPLING_C * (v0 - v1)
        for k, j in enumerate(a.fingers):
            if both:
                if j not in self._squeezing[arm]:
                    c.setJointMotorControl2(a.body, j, p.VELOCITY_CONTROL, targetVelocity=0.0, force=0.0)
                    self._squeezing[arm].add(j)
                c.setJointMotorControl2(a.body, j, p.TORQUE_CONTROL, force=-P.gripper_force + (-push if k == 0 else push))
            elif j in self._squeezing[arm]:
                self._squeezing[arm].discard(j)
                c.setJointMotorControl2(a.body, j, p.POSITION_CONTROL, targetPosition=0.0,
                                        maxVelocity=P.gripper_speed, force=P.gripper_force)

    def _set_bed(self, jammed: bool) -> None:
        P = self.params
        k, d = (_BED_JAMMED_STIFFNESS, _BED_JAMMED_DAMPING) if jammed else (P.jig_bed_stiffness, P.jig_bed_damping)
        self.client.changeDynamics(self.jig, 0, contactStiffness=k, contactDamping=d, lateralFriction=P.jig_friction,
                                   spinningFriction=0.002, rollingFriction=0.0005)

    def body_names(self) -> dict[int, str]:
        """Body id -> name for every body (mask values)."""
        out = {self.table: "table", self.base: "base", self.stage: "stage", self.jig: "jig", self.tray: "tray"}
        for arm, a in self.arms.items():
            out[a.body] = f"{arm}_arm"
        for pid, part in self._parts.items():
            out[part.body] = pid
        return out

    # ------------------------------------------------------------------ time
    @property
    def time_s(self) -> float:
        return self._steps * self.params.dt

    @property
    def steps(self) -> int:
        return self._steps

    def step(self, n: int = 1) -> None:
        """Advance the physics n steps of 1/physics_hz seconds."""
        if self.render_only:
            raise RuntimeError("a render-only cell does not step")
        c = self.client
        for _ in range(int(n)):
            t = self.time_s
            for arm in ARMS:
                self._apply_trajectory(arm, t)
            self._apply_pushes(t)
            if self._friction:
                for arm in ARMS:
                    if self._gripper_closed[arm]:
                        self._squeeze(arm)
            c.stepSimulation()
            self._steps += 1
            if self._holds:
                self._check_holds()
            if self._watch:
                self._sample_contacts()
            if self._steps % _GRASP_CHECK_EVERY == 0:
                for arm in ARMS:
                    if self._gripper_closed[arm] and self._grasped[arm] is None:
                        self._try_grasp(arm)

    # ------------------------------------------------------------------ contact forces
    def watch_contacts(self, part_id: str) -> None:
        """Start (or restart) recording the peak contact force on ``part_id``: the largest sum, over one
        physics step, of the normal forces of its contacts with other bodies (parts, jig, tray; not the arms)."""
        self._get(part_id)
        self._watch[part_id] = 0.0

    def peak_contact_force(self, part_id: str, stop: bool = False) -> float:
        """Peak contact force in N on a watched part since :meth:`watch_contacts` (ValueError if not watched)."""
        if part_id not in self._watch:
            raise ValueError(f"contact forces of part {part_id!r} are not watched (call watch_contacts first)")
        return float(self._watch.pop(part_id) if stop else self._watch[part_id])

    def _sample_contacts(self) -> None:
        c = self.client
        arms = {a.body for a in self.arms.values()}
        for pid in list(self._watch):
            part = self._parts.get(pid)
            if part is None:  # removed meanwhile
                self._watch.pop(pid, None)
                continue
            # contacts with parts, the jig, the tray and the table: the fingers' squeeze is not a contact force
            f = sum(cp[9] for cp in c.getContactPoints(bodyA=part.body) if cp[2] not in arms)
            if f > self._watch[pid]:
                self._watch[pid] = f

    # ------------------------------------------------------------------ joints
    def joint_state(self) -> JointStateSample:
        """Both arms (7 joints + 2 fingers each, left first) and the stage yaw."""
        c = self.client
        names: list[str] = []
        pos: list[float] = []
        vel: list[float] = []
        for arm in ARMS:
            a = self.arms[arm]
            for nm, j in zip(a.joint_names + a.finger_names, a.joints + a.fingers):
                s = c.getJointState(a.body, j)
                names.append(nm)
                pos.append(s[0])
                vel.append(s[1])
        s = c.getJointState(self.stage, 0)
        names.append(STAGE_JOINT)
        pos.append(s[0])
        vel.append(s[1])
        return JointStateSample(tuple(names), np.array(pos), np.array(vel))

    def _arm(self, arm: str) -> Arm:
        if arm not in self.arms:
            raise ValueError(f"unknown arm {arm!r}; one of {list(self.arms)}")
        return self.arms[arm]

    def arm_positions(self, arm: str) -> np.ndarray:
        """(7,) current joint positions of one arm."""
        a = self._arm(arm)
        return np.array([s[0] for s in self.client.getJointStates(a.body, a.joints)])

    def _motor(self, arm: str, targets: np.ndarray) -> None:
        a = self.arms[arm]
        P = self.params
        self._targets[arm] = np.asarray(targets, dtype=np.float64).copy()
        if P.grasp_model != "friction":
            forces = [P.arm_max_force] * 7 + [P.gripper_force] * 2
            self.client.setJointMotorControlArray(a.body, a.joints + a.fingers, p.POSITION_CONTROL,
                                                  targetPositions=self._targets[arm].tolist(), forces=forces)
            return
        self.client.setJointMotorControlArray(a.body, a.joints, p.POSITION_CONTROL,
                                              targetPositions=self._targets[arm][:7].tolist(), forces=[P.arm_max_force] * 7)
        # a friction grasp: the fingers go to their targets at gripper_speed at most, under gripper_force; a
        # closed finger touching something presses on it with gripper_force (_squeeze)
        for j, q in zip(a.fingers, self._targets[arm][7:]):
            if j not in self._squeezing[arm]:
                self.client.setJointMotorControl2(a.body, j, p.POSITION_CONTROL, targetPosition=float(q),
                                                  maxVelocity=P.gripper_speed, force=P.gripper_force)

    def _finger_targets(self, arm: str, width_each: float) -> None:
        t = self._targets[arm].copy()
        t[7:] = width_each
        self._motor(arm, t)

    def set_arm_positions(self, arm: str, q) -> None:
        """Teleport one arm to q (7,) and hold it there (cancels a running trajectory)."""
        a = self._arm(arm)
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"arm positions must be 7 finite numbers, got shape {q.shape}")
        check_joint_limits(a, a.joint_names, q[None, :])
        for j, v in zip(a.joints, q):
            self.client.resetJointState(a.body, j, float(v), 0.0)
        self._traj[arm] = None
        t = self._targets[arm].copy()
        t[:7] = q
        if not self.render_only:
            self._motor(arm, t)
        else:
            self._targets[arm] = t

    def follow_trajectory(self, arm: str, names, positions, times) -> None:
        """Track joint waypoints positions (k, n) at times (k,) s from now, linear interpolation.

        names may be any subset of the arm's 7 joints and 2 finger joints; the others hold.
        ValueError with the reason on unknown/duplicate names, wrong shapes, NaN, decreasing times.
        """
        a = self._arm(arm)
        names = [str(n) for n in names]
        allowed = a.joint_names + a.finger_names
        if not names:
            raise ValueError("trajectory has no joint names")
        unknown = [n for n in names if n not in allowed]
        if unknown:
            raise ValueError(f"unknown joint names for arm {arm!r}: {unknown}")
        if len(set(names)) != len(names):
            raise ValueError("trajectory has duplicate joint names")
        q = np.asarray(positions, dtype=np.float64)
        if q.ndim == 1:
            q = q[None, :]
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        if q.ndim != 2 or q.shape[1] != len(names):
            raise ValueError(f"positions must be (k, {len(names)}), got {q.shape}")
        if q.shape[0] == 0 or t.shape != (q.shape[0],):
            raise ValueError(f"need one time per waypoint: {q.shape[0]} waypoints, {t.size} times")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
            raise ValueError("trajectory has NaN or inf")
        if np.any(t < 0) or np.any(np.diff(t) < 0):
            raise ValueError("trajectory times must be >= 0 and non-decreasing")
        check_joint_limits(a, names, q)
        idx = np.array([allowed.index(n) for n in names])
        now = self.time_s
        current = self._current9(arm)[idx]
        if t[0] > 0:
            q = np.vstack([current, q])
            t = np.concatenate([[0.0], t])
        self._traj[arm] = _Trajectory(idx, now + t, q)

    def trajectory_active(self, arm: str) -> bool:
        return self._traj[self._arm(arm).name] is not None

    def _current9(self, arm: str) -> np.ndarray:
        a = self.arms[arm]
        return np.array([s[0] for s in self.client.getJointStates(a.body, a.joints + a.fingers)])

    def _apply_trajectory(self, arm: str, t: float) -> None:
        tr = self._traj[arm]
        if tr is None:
            return
        targets = self._targets[arm].copy()
        if t >= tr.times[-1]:
            targets[tr.indices] = tr.positions[-1]
            self._traj[arm] = None
        else:
            for col, i in enumerate(tr.indices):
                targets[i] = np.interp(t, tr.times, tr.positions[:, col])
        self._motor(arm, targets)

    # ------------------------------------------------------------------ kinematics
    def ee_pose(self, arm: str) -> np.ndarray:
        """(4, 4) world pose of the grasp target frame (between the fingertips; z = approach)."""
        a = self._arm(arm)
        s = self.client.getLinkState(a.body, a.ee_link, computeForwardKinematics=True)
        return pose_from_pq(s[4], s[5])

    def hand_pose(self, arm: str) -> np.ndarray:
        a = self._arm(arm)
        s = self.client.getLinkState(a.body, a.hand_link, computeForwardKinematics=True)
        return pose_from_pq(s[4], s[5])

    def arm_ik(self, arm: str, T_world_ee, q_seed=None) -> np.ndarray:
        """(7,) joint positions placing the grasp target at T_world_ee (4, 4); best effort if unreachable.

        The solver starts from ``q_seed`` (default: the arm's current joints), which keeps consecutive
        waypoints of a path on one branch; if that start does not reach the pose (position and
        orientation), the current joints and the home pose are tried too and the closest solution wins.
        """
        a = self._arm(arm)
        T = as_pose(T_world_ee, "T_world_ee")
        pos, quat = pq_from_pose(T)
        c = self.client
        saved = [c.getJointState(a.body, j)[:2] for j in a.joints]
        ll = a.lower.tolist() + [0.0, 0.0]
        ul = a.upper.tolist() + [0.04, 0.04]
        jr = (np.array(ul) - np.array(ll)).tolist()
        current = np.asarray([s[0] for s in saved])
        home = np.asarray(self.params.arm_home, dtype=np.float64)
        seed = np.asarray(q_seed, dtype=np.float64) if q_seed is not None else current
        rest = (seed if q_seed is not None else home).tolist() + [FINGER_OPEN] * 2
        starts = [seed] + [q for q in (current, home) if not np.allclose(q, seed, atol=1e-6)]
        best, best_err = seed, math.inf
        try:
            for start in starts:
                for j, v in zip(a.joints, start):
                    c.resetJointState(a.body, j, float(v))
                for it in range(6):
                    if it == 0:  # null-space IK towards the seed picks the branch; plain IK then refines
                        sol = c.calculateInverseKinematics(a.body, a.ee_link, pos, quat, lowerLimits=ll,
                                                           upperLimits=ul, jointRanges=jr, restPoses=rest,
                                                           maxNumIterations=200, residualThreshold=1e-6)
                    else:
                        sol = c.calculateInverseKinematics(a.body, a.ee_link, pos, quat, maxNumIterations=200,
                                                           residualThreshold=1e-6)
                    q = np.clip(np.asarray(sol[:7]), a.lower, a.upper)
                    for j, v in zip(a.joints, q):
                        c.resetJointState(a.body, j, float(v))
                    if np.linalg.norm(self.ee_pose(arm)[:3, 3] - T[:3, 3]) < 1e-4:
                        break
                E = self.ee_pose(arm)
                # 1 mm of position weighs as much as about 1 degree of orientation
                err = float(np.linalg.norm(E[:3, 3] - T[:3, 3]) + 0.06 * rotation_angle(E[:3, :3].T @ T[:3, :3]))
                if err < best_err:
                    best, best_err = q, err
                if err < 1e-3:
                    break
        finally:
            for j, (pos_j, vel_j) in zip(a.joints, saved):
                c.resetJointState(a.body, j, pos_j, vel_j)
        return best

    def fk(self, arm: str, q) -> np.ndarray:
        """(4, 4) grasp-target pose for joint positions q (7,), without disturbing the state."""
        a = self._arm(arm)
        c = self.client
        saved = [c.getJointState(a.body, j)[:2] for j in a.joints]
        try:
            for j, v in zip(a.joints, np.asarray(q, dtype=np.float64)):
                c.resetJointState(a.body, j, float(v))
            return self.ee_pose(arm)
        finally:
            for j, (pos_j, vel_j) in zip(a.joints, saved):
                c.resetJointState(a.body, j, pos_j, vel_j)

    def plan_path(self, arm: str, T_world_ee, linear: bool = False, speed: float = 0.05,
                  step_m: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
        """Joint path to T_world_ee (4, 4) from the arm's current joints: (k, 7) positions, (k,) times from now.

        Joint-space: one waypoint at the IK solution, timed by the arm's maximum joint speed.
        linear: IK every ``step_m`` along the straight line of the grasp target (constant orientation),
        each seeded by the previous waypoint, at ``speed`` m/s.
        """
        T = as_pose(T_world_ee, "T_world_ee")
        q0 = self.arm_positions(arm)
        if not linear:
            q = self.arm_ik(arm, T, q_seed=q0)
            return q[None, :], np.array([float(np.max(np.abs(q - q0))) / self.params.arm_max_speed + 0.05])
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError("speed must be a finite number > 0")
        T0 = self.ee_pose(arm)
        length = float(np.linalg.norm(T[:3, 3] - T0[:3, 3]))
        n = max(2, int(math.ceil(length / step_m)) + 1)
        rows, q = [], q0
        for s in np.linspace(0, 1, n)[1:]:
            Ti = T.copy()
            Ti[:3, 3] = (1 - s) * T0[:3, 3] + s * T[:3, 3]
            q = self.arm_ik(arm, Ti, q_seed=q)
            rows.append(q)
        return np.array(rows), np.linspace(0, max(length / speed, 0.05), n)[1:]

    def _move_along(self, arm: str, T_world_ee, linear: bool, speed: float, steps: int | None, tol: float) -> bool:
        q, times = self.plan_path(arm, T_world_ee, linear=linear, speed=speed)
        self.follow_trajectory(arm, self.arms[arm].joint_names, q, times)
        return self._settle(arm, as_pose(T_world_ee, "T_world_ee"), float(times[-1]), steps, tol)

    def move_arm_to(self, arm: str, T_world_ee, steps: int | None = None, tol: float = 0.005) -> bool:
        """IK to T_world_ee (4, 4), move there at arm_max_speed and step until reached; True when within tol m."""
        return self._move_along(arm, T_world_ee, False, 1.0, steps, tol)

    def move_arm_linear(self, arm: str, T_world_ee, speed: float = 0.05, steps: int | None = None,
                        tol: float = 0.005) -> bool:
        """Move the grasp target along a straight line (constant orientation of the target) at speed m/s
        (ValueError from plan_path unless speed is finite and > 0)."""
        return self._move_along(arm, T_world_ee, True, speed, steps, tol)

    def servo_ee(self, arm: str, T_world_ee) -> np.ndarray:
        """Set the arm's joint targets to the IK of T_world_ee (4, 4), seeded by the current targets, for
        a streaming (servo) controller that calls this every few steps; cancels a running trajectory.
        Returns the (7,) targets. The joints' position motors, limited by arm_max_force, do the rest."""
        a = self._arm(arm)
        T = as_pose(T_world_ee, "T_world_ee")
        q = self.arm_ik(a.name, T, q_seed=self._targets[a.name][:7])
        self._traj[a.name] = None
        t = self._targets[a.name].copy()
        t[:7] = q
        self._motor(a.name, t)
        return q

    def anchor_part(self, part_id: str) -> None:
        """Fix a dynamic part to the world where it is now (a block bolted to the table). Unlike a part
        spawned fixed, it keeps its dynamic collision shape (``part_collision='pieces'`` keeps its holes)."""
        part = self._get(part_id)
        pos, quat = self.client.getBasePositionAndOrientation(part.body)
        cid = self.client.createConstraint(part.body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                                           childFrameOrientation=quat)
        self.client.changeConstraint(cid, maxForce=1.0e5)
        self._anchors[part_id] = cid

    def gripper_push(self, arm: str, start, end, speed: float = 0.1, approach_height: float = 0.08) -> bool:
        """Push with the closed fingertips along the straight line start (3,) -> end (3,), world metres.

        The gripper closes, comes down vertically onto ``start`` from ``approach_height`` above, pushes
        to ``end`` at ``speed`` m/s and stays there (the arm's motors are force-limited by arm_max_force).
        This is the external-force experiment of dissertation 4.6.4 (a 70 mm straight push). True if
        the fingertips reached ``end``.
        """
        start = np.asarray(start, dtype=np.float64)
        end = np.asarray(end, dtype=np.float64)
        if start.shape != (3,) or end.shape != (3,) or not (np.all(np.isfinite(start)) and np.all(np.isfinite(end))):
            raise ValueError("start and end must be 3 finite numbers each")
        self.set_gripper(arm, True)
        T = np.diag([1.0, -1.0, -1.0, 1.0])  # approach straight down
        T[:3, 3] = start + [0.0, 0.0, approach_height]
        self.move_arm_to(arm, T)
        T[:3, 3] = start
        self.move_arm_linear(arm, T, speed=max(speed, 0.1))
        T[:3, 3] = end
        return self.move_arm_linear(arm, T, speed=speed, tol=0.01)

    def _settle(self, arm, T, duration, steps, tol) -> bool:
        hz = self.params.physics_hz
        limit = steps if steps is not None else int((duration + 1.0) * hz)
        a = self.arms[arm]
        n = 0
        while n < limit:
            self.step(8)
            n += 8
            if self._traj[arm] is None:
                err = np.linalg.norm(self.ee_pose(arm)[:3, 3] - T[:3, 3])
                speed = max(abs(s[1]) for s in self.client.getJointStates(a.body, a.joints))
                if err < tol and speed < 0.01:
                    return True
        return bool(np.linalg.norm(self.ee_pose(arm)[:3, 3] - T[:3, 3]) < tol)

    # ------------------------------------------------------------------ wrist force/torque sensor
    def wrench(self, arm: str) -> np.ndarray:
        """(6,) [fx, fy, fz, tx, ty, tz] N, N*m: the wrench the surroundings apply to the hand and its
        fingers, in the panda_hand frame, torque about the hand origin: a wrist F/T sensor with the
        hand's own weight compensated.

        Summed from the contact forces (normal + both friction directions) on the hand and finger links
        from every other body, the held part included: so, as on a real sensor, a held part's weight and
        what touches it reach the reading through the fingers, and the fingers' squeeze cancels out. The
        hand joint's reaction (``enableJointForceTorqueSensor``) was probed first and not used: at rest
        it read 10.15 N for the 9.91 N hand, and its torque was not about the hand origin.
        Inertial forces of the hand are not in it (it is a contact sum): small at insertion speeds.
        """
        a = self._arm(arm)
        H = self.hand_pose(arm)
        R_inv, o = H[:3, :3].T, H[:3, 3]
        f = np.zeros(3)
        t = np.zeros(3)
        links = {a.hand_link, *a.finger_links}
        for cp in self.client.getContactPoints(bodyA=a.body):
            if cp[3] not in links or cp[2] == a.body:
                continue
            fc = cp[9] * np.asarray(cp[7]) + cp[10] * np.asarray(cp[11]) + cp[12] * np.asarray(cp[13])
            f += fc
            t += np.cross(np.asarray(cp[5]) - o, fc)
        return np.concatenate([R_inv @ f, R_inv @ t])

    def wrench_world(self, arm: str) -> np.ndarray:
        """(6,) the :meth:`wrench` with force and torque turned into world axes (torque still about the hand origin)."""
        w = self.wrench(arm)
        R = self.hand_pose(arm)[:3, :3]
        return np.concatenate([R @ w[:3], R @ w[3:]])

    # ------------------------------------------------------------------ gripper
    def set_gripper(self, arm: str, closed: bool) -> None:
        """Close (a part between the fingers gets attached when both touch it) or open (releases it)."""
        self._arm(arm)
        self._gripper_closed[arm] = bool(closed)
        self._squeezing[arm].clear()
        if closed:
            self._finger_targets(arm, 0.0)
        else:
            self._release(arm)
            self._finger_targets(arm, FINGER_OPEN)

    def gripper_closed(self, arm: str) -> bool:
        return self._gripper_closed[self._arm(arm).name]

    def gripper_width(self, arm: str) -> float:
        """Distance between the finger pads in m (the sum of the two finger joints): what the hand measures."""
        a = self._arm(arm)
        return float(sum(s[0] for s in self.client.getJointStates(a.body, a.fingers)))

    def grasped_part(self, arm: str) -> str | None:
        """The part held in the hand. 'constraint' grasps: the part fixed to the hand; 'friction': the part
        squeezed between both fingers now (read from the contacts: the simulator's truth, for scoring)."""
        arm = self._arm(arm).name
        if self.params.grasp_model == "friction":
            return self._between_fingers(arm) if self._gripper_closed[arm] else None
        g = self._grasped[arm]
        return g[0] if g else None

    def _between_fingers(self, arm: str) -> str | None:
        """The dynamic part both finger pads touch, with the fingers not closed on each other."""
        a = self.arms[arm]
        c = self.client
        touching = []
        for link in a.finger_links:
            bodies = {cp[2] for cp in c.getContactPoints(bodyA=a.body, linkIndexA=link)}
            touching.append(bodies)
        common = touching[0] & touching[1]
        gap = _MIN_FRICTION_GAP if self.params.grasp_model == "friction" else _MIN_GRASP_GAP
        if not common or self.gripper_width(arm) < gap:
            return None  # closed on nothing: touching a part with the fingertips is a push, not a grasp
        for pid, part in self._parts.items():
            if part.body in common and not part.fixed:
                return pid
        return None

    def _try_grasp(self, arm: str) -> None:
        if self.params.grasp_model == "friction":
            return  # friction alone holds the part: nothing is attached
        a = self.arms[arm]
        c = self.client
        pid = self._between_fingers(arm)
        if pid is None:
            return
        part = self._parts[pid]
        hand = c.getLinkState(a.body, a.hand_link)
        T_w_hand = pose_from_pq(hand[0], hand[1])  # link inertial frame: constraint frames are relative to it
        T_rel = np.linalg.inv(T_w_hand) @ self._com_pose(part)
        pos, quat = pq_from_pose(T_rel)
        cid = c.createConstraint(a.body, a.hand_link, part.body, -1, p.JOINT_FIXED, [0, 0, 0], pos, [0, 0, 0],
                                 parentFrameOrientation=quat)
        c.changeConstraint(cid, maxForce=500.0)
        self._grasped[arm] = (pid, cid)
        log.debug("%s gripper grasped %s", arm, pid)

    def _release(self, arm: str) -> None:
        g = self._grasped[arm]
        if g is not None:
            self.client.removeConstraint(g[1])
            self._grasped[arm] = None

    # ------------------------------------------------------------------ stage
    def set_stage_angle(self, rad: float) -> None:
        """Command the turntable yaw (rad); it turns there at most stage_max_speed."""
        rad = float(rad)
        if not math.isfinite(rad):
            raise ValueError(f"stage angle must be finite, got {rad}")
        if abs(rad) > STAGE_LIMIT_RAD:
            raise ValueError(f"stage angle {rad:.4g} rad is beyond the turntable's range "
                             f"[-{STAGE_LIMIT_RAD:.4g}, {STAGE_LIMIT_RAD:.4g}] rad ({STAGE_TURNS} turns each way)")
        self._stage_target = rad
        if not self.render_only:
            self.client.setJointMotorControl2(self.stage, 0, p.POSITION_CONTROL, targetPosition=rad,
                                              maxVelocity=self.params.stage_max_speed, force=20.0)

    def stage_angle(self) -> float:
        return float(self.client.getJointState(self.stage, 0)[0])

    @property
    def stage_target(self) -> float:
        return self._stage_target

    def stage_top_pose(self) -> np.ndarray:
        """(4, 4) frame on the turntable's top surface centre; turns with the stage."""
        s = self.client.getLinkState(self.stage, 0, computeForwardKinematics=True)
        T = pose_from_pq(s[4], s[5])
        return T @ translation([0, 0, 0.005])

    def jig_top_pose(self) -> np.ndarray:
        """(4, 4) frame at the centre of the jig bed surface (z up); moves with a sliding jig."""
        s = self.client.getLinkState(self.jig, 0, computeForwardKinematics=True)
        return pose_from_pq(s[4], s[5]) @ translation([0, 0, self._jig_bed_half])

    def tray_slot_pose(self, i: int) -> np.ndarray:
        """(4, 4) frame on the tray surface at slot i (row-major)."""
        P = self.params
        n = P.tray_rows * P.tray_cols
        if not 0 <= int(i) < n:
            raise ValueError(f"tray slot {i} out of range [0, {n})")
        row, col = divmod(int(i), P.tray_cols)
        x = P.tray_xy[0] + (row - (P.tray_rows - 1) / 2) * P.tray_pitch
        y = P.tray_xy[1] + (col - (P.tray_cols - 1) / 2) * P.tray_pitch
        return translation([x, y, self._tray_top])

    # ------------------------------------------------------------------ parts
    def spawn_part(self, part_id: str, mesh, pose, mass: float | None = None, fixed: bool = False,
                   rgba=None, texture: str | None = None, scale: float = 1.0) -> int:
        """Add a part (mesh in its local frame, metres) at pose (4, 4); returns its body id.

        Dynamic parts collide with their convex hull, or with convex pieces that keep holes open when
        ``params.part_collision`` is 'pieces' (sim.collision); fixed parts with the exact triangle mesh.
        mass=None: part_density x volume. ValueError (with the reason) on a bad id, mesh, pose or texture.
        """
        if not isinstance(part_id, str) or not part_id:
            raise ValueError("part id must be a non-empty string")
        if part_id in self._parts:
            raise ValueError(f"part {part_id!r} exists already")
        T = as_pose(pose, "part pose")
        m = load_mesh(mesh, scale)
        check_part_size(part_id, m, dynamic=not fixed)
        rgba = [0.8, 0.5, 0.2, 1.0] if rgba is None else [float(v) for v in rgba]
        if len(rgba) != 4 or not all(0 <= v <= 1 for v in rgba):
            raise ValueError(f"rgba must be 4 numbers in [0, 1], got {rgba}")
        if texture is not None and not Path(texture).is_file():
            raise ValueError(f"texture file not found: {texture}")
        volume, com = _volume_and_com(m)
        if mass is None:
            mass = max(1e-3, volume * self.params.part_density)
        if not (math.isfinite(float(mass)) and mass > 0):
            raise ValueError(f"mass must be > 0, got {mass}")
        mesh_file = None if isinstance(mesh, trimesh.Trimesh) else str(mesh)
        if texture is not None and mesh_file and mesh_file.lower().endswith(".obj"):
            visual_file, visual_scale = str(Path(mesh_file).resolve()), scale  # keeps the file's UVs
        else:
            visual_file, visual_scale = _obj_cache(m), 1.0
        spec = {"id": part_id, "vertices": np.asarray(m.vertices), "faces": np.asarray(m.faces), "rgba": rgba,
                "texture": texture, "visual_file": visual_file, "visual_scale": visual_scale, "com": com,
                "fixed": bool(fixed)}
        body = self._create_part_body(spec, T, 0.0 if fixed else float(mass), collide=not self.render_only)
        self._parts[part_id] = _Part(part_id, body, m, com, float(mass), bool(fixed), spec)
        return body

    def _create_part_body(self, spec: dict, T: np.ndarray, mass: float, collide: bool) -> int:
        c = self.client
        verts = np.asarray(spec["vertices"], dtype=np.float64)
        faces = np.asarray(spec["faces"], dtype=np.int64)
        com = np.asarray(spec["com"], dtype=np.float64)
        col = -1
        if collide:
            if spec["fixed"]:
                col = c.createCollisionShape(p.GEOM_MESH, vertices=verts.tolist(), indices=faces.ravel().tolist(),
                                             flags=p.GEOM_FORCE_CONCAVE_TRIMESH)
            elif self.params.part_collision == "pieces":
                from sim.collision import DEFAULT_CACHE, DecompositionParams, decompose, pieces_obj

                cache = self.params.collision_cache or DEFAULT_CACHE
                dec = decompose(trimesh.Trimesh(verts, faces, process=False),
                                DecompositionParams(tol=self.params.part_collision_tol), cache_dir=cache)
                spec["collision"] = dec.fidelity.to_dict()
                col = c.createCollisionShape(p.GEOM_MESH, fileName=pieces_obj(dec, cache))
            else:
                hull = trimesh.Trimesh(verts, faces).convex_hull
                col = c.createCollisionShape(p.GEOM_MESH, vertices=np.asarray(hull.vertices).tolist())
            if col < 0:
                raise ValueError("pybullet could not build a collision shape for the mesh")
        # a visual from an OBJ file: the EGL plugin cannot draw meshes given as vertex lists
        vis = c.createVisualShape(p.GEOM_MESH, fileName=spec["visual_file"], meshScale=[spec["visual_scale"]] * 3,
                                  rgbaColor=[1, 1, 1, 1] if spec.get("texture") else spec["rgba"])
        if vis < 0:
            raise ValueError("pybullet could not build a visual shape for the mesh")
        T_com = T @ translation(com)
        pos, quat = pq_from_pose(T_com)
        body = c.createMultiBody(baseMass=mass, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                 basePosition=pos, baseOrientation=quat, baseInertialFramePosition=com.tolist())
        if spec.get("texture"):
            tex = c.loadTexture(str(spec["texture"]))
            if tex < 0:
                c.removeBody(body)
                raise ValueError(f"cannot load texture {spec['texture']}")
            c.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1])
        if collide:
            c.changeDynamics(body, -1, lateralFriction=self.params.part_friction, spinningFriction=0.001,
                             rollingFriction=0.0001, linearDamping=0.04, angularDamping=0.04)
            if "collision" in spec:
                c.changeDynamics(body, -1, collisionMargin=self.params.part_collision_margin)
        # pybullet's base frame is the inertial frame: put the link frame where the caller asked
        self._reset_com(body, T_com)
        return body

    def _reset_com(self, body: int, T_com: np.ndarray) -> None:
        pos, quat = pq_from_pose(T_com)
        self.client.resetBasePositionAndOrientation(body, pos, quat)

    def _com_pose(self, part: _Part) -> np.ndarray:
        pos, quat = self.client.getBasePositionAndOrientation(part.body)
        return pose_from_pq(pos, quat)

    def _get(self, part_id: str) -> _Part:
        if part_id not in self._parts:
            raise ValueError(f"unknown part {part_id!r}")
        return self._parts[part_id]

    def remove_part(self, part_id: str) -> None:
        part = self._get(part_id)
        for arm in ARMS:
            if self._grasped[arm] and self._grasped[arm][0] == part_id:
                self._release(arm)
        self._unhold(part_id)
        if part_id in self._anchors:
            self.client.removeConstraint(self._anchors.pop(part_id))
        self._pushes = [ps for ps in self._pushes if ps.part != part_id]
        self.client.removeBody(part.body)
        del self._parts[part_id]

    def part_ids(self) -> list[str]:
        return list(self._parts)

    def part_pose(self, part_id: str) -> np.ndarray:
        """(4, 4) world pose of the part's local (mesh) frame."""
        part = self._get(part_id)
        return self._com_pose(part) @ translation(-part.com)

    def set_part_pose(self, part_id: str, pose) -> None:
        """Teleport a part (zero velocity)."""
        part = self._get(part_id)
        self._reset_com(part.body, as_pose(pose) @ translation(part.com))
        self.client.resetBaseVelocity(part.body, [0, 0, 0], [0, 0, 0])

    def touching(self, part_id: str) -> list[str]:
        """The other parts in contact with the part now, sorted (the simulator's contact query: what an
        insertion that stopped short ran into; the arms, the jig and the tray are not parts)."""
        body = self._get(part_id).body
        bodies = {cp[2] for cp in self.client.getContactPoints(bodyA=body)}
        return sorted(pid for pid, part in self._parts.items() if part.body in bodies and pid != part_id)

    def part_velocity(self, part_id: str) -> tuple[np.ndarray, np.ndarray]:
        lin, ang = self.client.getBaseVelocity(self._get(part_id).body)
        return np.asarray(lin), np.asarray(ang)

    def part_mesh(self, part_id: str) -> trimesh.Trimesh:
        return self._get(part_id).mesh

    def part_collision(self, part_id: str):
        """How the part collides: sim.collision.Fidelity as a dict ('pieces'), or None (hull, or a fixed mesh)."""
        return self._get(part_id).spec.get("collision")

    def part_mass(self, part_id: str) -> float:
        return self._get(part_id).mass

    def body_id(self, part_id: str) -> int:
        return self._get(part_id).body

    def push(self, part_id: str, force, point=None, duration: float = 0.5, max_travel: float = 0.07) -> None:
        """Apply a probe force (3,) N in world axes at a world point (3,) (None: the CoG) for duration s.

        The point is fixed on the part (it moves with it); the probe stops once that point has travelled
        max_travel m (the 70 mm push stroke of dissertation 4.6.4). Counts as external load for the jig model.
        Step the cell to let it act.
        """
        part = self._get(part_id)
        f = np.asarray(force, dtype=np.float64)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError("force must be 3 finite numbers")
        if not (math.isfinite(duration) and duration >= 0 and max_travel > 0):
            raise ValueError("duration must be >= 0 and max_travel > 0")
        local = None
        T = self._com_pose(part)
        start = T[:3, 3]
        if point is not None:
            pt = np.asarray(point, dtype=np.float64)
            if pt.shape != (3,) or not np.all(np.isfinite(pt)):
                raise ValueError("point must be 3 finite numbers")
            local = (np.linalg.inv(T) @ np.append(pt, 1.0))[:3]
            start = pt
        self._pushes.append(_Push(part_id, f, local, self.time_s + float(duration), start.copy(), float(max_travel)))

    def _push_point(self, ps: _Push) -> np.ndarray:
        T = self._com_pose(self._parts[ps.part])
        return T[:3, 3] if ps.point is None else (T @ np.append(ps.point, 1.0))[:3]

    def _apply_pushes(self, t: float) -> None:
        if not self._pushes:
            return
        keep = []
        for ps in self._pushes:
            if ps.until_s <= t or ps.part not in self._parts:
                continue
            pt = self._push_point(ps)
            if np.linalg.norm(pt - ps.start) > ps.max_travel:
                continue
            keep.append(ps)
            self.client.applyExternalForce(self._parts[ps.part].body, -1, ps.force.tolist(), pt.tolist(), p.WORLD_FRAME)
        self._pushes = keep

    # ------------------------------------------------------------------ vacuum jig
    @property
    def vacuum(self) -> bool:
        return self._vacuum

    def set_vacuum(self, on: bool) -> None:
        """Evacuate (True: jam the bed, hold every part touching it) or vent (False: compliant, release all)."""
        on = bool(on)
        if on == self._vacuum:
            return
        self._vacuum = on
        self._dislodged.clear()
        if not on:
            for pid in list(self._holds):
                self._unhold(pid)
            self._set_bed(jammed=False)
            return
        c = self.client
        touching = {cp[2] for cp in c.getContactPoints(bodyA=self.jig, linkIndexA=0)}
        for pid, part in self._parts.items():
            if part.body in touching and not part.fixed:
                self._hold(pid)
        self._set_bed(jammed=True)

    def held_parts(self) -> list[str]:
        """Parts the jammed jig holds now."""
        return list(self._holds)

    def dislodged_parts(self) -> dict[str, str]:
        """Parts that broke out of the jammed jig since the vacuum went on -> 'tip' or 'slide'."""
        return dict(self._dislodged)

    def footprint(self, part_id: str) -> jigmodel.Footprint:
        """The part's footprint on the jig as it sits now (jig frame)."""
        part = self._get(part_id)
        T_jig = self.jig_top_pose()
        T = np.linalg.inv(T_jig) @ self.part_pose(part_id)
        mesh = part.mesh.copy()
        mesh.apply_transform(T)
        cog = (T @ np.append(part.com, 1.0))[:3]
        return jigmodel.footprint(mesh, self.params.jig_conform_depth, cog)

    def _hold(self, pid: str) -> None:
        c = self.client
        part = self._parts[pid]
        fp = self.footprint(pid)
        bed = c.getLinkState(self.jig, 0, computeForwardKinematics=True)  # COM frame: constraint frames use it
        T_rel = np.linalg.inv(pose_from_pq(bed[0], bed[1])) @ self._com_pose(part)
        pos, quat = pq_from_pose(T_rel)
        cid = c.createConstraint(self.jig, 0, part.body, -1, p.JOINT_FIXED, [0, 0, 0], pos, [0, 0, 0],
                                 parentFrameOrientation=quat)
        c.changeConstraint(cid, maxForce=1.0e4)
        # the jammed membrane and the part move as one: their contact would only fight the constraint
        c.setCollisionFilterPair(self.jig, part.body, 0, -1, 0)
        self._holds[pid] = _Hold(pid, cid, fp)

    def _unhold(self, pid: str) -> None:
        h = self._holds.pop(pid, None)
        if h is None:
            return
        self.client.removeConstraint(h.constraint)
        if pid in self._parts:
            self.client.setCollisionFilterPair(self.jig, self._parts[pid].body, 0, -1, 1)

    def _check_holds(self) -> None:
        c = self.client
        P = self.params
        limits = jigmodel.HoldLimits.from_params(P)
        T_jig_inv = np.linalg.inv(self.jig_top_pose())
        R, tvec = T_jig_inv[:3, :3], T_jig_inv[:3, 3]  # a sliding jig: judge in its moving frame
        grasped = {g[0] for g in self._grasped.values() if g}
        if self._holds and self.params.grasp_model == "friction":  # a part the fingers touch, as a fixed grasp: the
            # squeeze, and its last contacts while the fingers open, are no load on the jig (judged per contact, the
            # opening fingers lost a motor the bed was evacuated under, and it sprang 2 mm out of the bed)
            bodies = {cp[2] for a in ARMS for link in self.arms[a].finger_links
                      for cp in c.getContactPoints(bodyA=self.arms[a].body, linkIndexA=link)}
            grasped |= {pid for pid, part in self._parts.items() if part.body in bodies}
        t = self.time_s
        for pid in list(self._holds):
            h = self._holds[pid]
            part = self._parts[pid]
            forces, points = [], []
            for cp in c.getContactPoints(bodyA=part.body):
                if cp[2] == self.jig:
                    continue
                f = cp[9] * np.asarray(cp[7]) + cp[10] * np.asarray(cp[11]) + cp[12] * np.asarray(cp[13])
                forces.append(f)
                points.append(cp[5])
            for ps in self._pushes:  # the probes applied in the step just taken
                if ps.part == pid and ps.until_s > t - P.dt:
                    forces.append(ps.force)
                    points.append(self._push_point(ps))
            if forces:
                F = np.asarray(forces) @ R.T
                X = np.asarray(points) @ R.T + tvec
            else:
                F = X = np.zeros((0, 3))
            h.window.append((F, X))
            if len(h.window) > P.jig_filter_steps:
                h.window.pop(0)
            if pid in grasped:  # the grasp's forces are no load on the jig: judged from when the hand lets go
                h.window.clear()
                continue
            if len(h.window) < P.jig_filter_steps:
                continue
            Fs = np.concatenate([w[0] for w in h.window]) / len(h.window)
            if len(Fs) == 0 or np.abs(Fs.sum(axis=0)).max() < 1e-3 and np.abs(Fs).max() < 1e-3:
                continue
            Xs = np.concatenate([w[1] for w in h.window])
            v = jigmodel.judge(h.footprint, part.mass, Fs, Xs, limits)
            if not v.held:
                log.info("jig lost %s: %s (load ratio %.2f)", pid, v.mode, v.ratio)
                self._dislodged[pid] = v.mode
                self._unhold(pid)

    # ------------------------------------------------------------------ cameras
    def intrinsics(self, camera: str) -> tuple[int, int, float, float, float, float]:
        """(width, height, fx, fy, cx, cy) of a camera."""
        m = self._camera(camera)
        return (m.width, m.height, m.fx, m.fy, m.cx, m.cy)

    def camera_model(self, camera: str) -> CameraModel:
        return self._camera(camera)

    def _camera(self, camera: str) -> CameraModel:
        if camera not in self._cameras:
            raise ValueError(f"unknown camera {camera!r}; one of {list(self._cameras)}")
        return self._cameras[camera]

    def camera_pose(self, camera: str) -> np.ndarray:
        """(4, 4) world_T_optical (z forward, x right, y down)."""
        self._camera(camera)
        P = self.params
        if camera == "hand_eye":
            return self.hand_pose(HAND_EYE_ARM) @ translation(P.hand_eye_offset)
        up = np.array([1.0, 0.0, 0.0])
        d = np.asarray(P.overhead_target) - np.asarray(P.overhead_eye)
        if abs(np.dot(d / np.linalg.norm(d), up)) > 0.99:
            up = np.array([0.0, 1.0, 0.0])
        return look_at(P.overhead_eye, P.overhead_target, up)

    def render(self, camera: str, mask: bool = True, width: int | None = None
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """rgb (h, w, 3) uint8, mask (h, w) int32 body ids (-1 background; None if mask=False),
        depth (h, w) float32 metres along the optical axis.

        width: render the same view scaled to this many px across (the height to scale; a cheaper
        preview: the projection is the camera's, so pixel (u, v) maps to (u, v) * camera width / width)."""
        m = self._camera(camera)
        flags = 0 if mask else p.ER_NO_SEGMENTATION_MASK
        rw, rh = m.width, m.height
        if width is not None and 0 < width < m.width:
            rw, rh = int(width), max(1, int(round(m.height * width / m.width)))
        w, h, rgba, zbuf, seg = self.client.getCameraImage(
            rw, rh, view_matrix(self.camera_pose(camera)), m.projection_matrix(),
            shadow=int(self.params.shadows), renderer=self._renderer, flags=flags)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3].copy()
        depth = m.linear_depth(np.asarray(zbuf).reshape(h, w))
        seg_out = np.asarray(seg, dtype=np.int32).reshape(h, w) if mask else None
        return rgb, seg_out, depth

    # ------------------------------------------------------------------ saved scene (sim/state.py)
    def anchored_parts(self) -> list[str]:
        """Parts fixed to the world by :meth:`anchor_part`."""
        return list(self._anchors)

    def restore_vacuum(self, held) -> None:
        """Evacuate the jig holding exactly the parts ``held`` where they are now: a saved scene being
        restored, whose parts were chosen by contacts no physics step has computed yet."""
        held = [str(pid) for pid in held]
        for pid in held:
            self._get(pid)
        self.set_vacuum(False)
        self._vacuum = True
        for pid in held:
            if not self._parts[pid].fixed:
                self._hold(pid)
        self._set_bed(jammed=True)

    def resume_at(self, steps: int) -> None:
        """Continue the sim clock from ``steps`` physics steps (a restarted cell: its stamps keep increasing)."""
        steps = int(steps)
        if steps < 0:
            raise ValueError(f"steps must be >= 0, got {steps}")
        self._steps = steps

    # ------------------------------------------------------------------ mirroring / reset
    def kinematic_state(self) -> dict:
        """Everything a render mirror needs per frame: arm joints (9,), stage yaw, part COM poses."""
        c = self.client
        arms = {arm: self._current9(arm) for arm in ARMS}
        parts = {pid: c.getBasePositionAndOrientation(part.body) for pid, part in self._parts.items()}
        return {"arms": arms, "stage": self.stage_angle(), "parts": parts}

    def part_specs(self) -> dict[str, dict]:
        return {pid: part.spec for pid, part in self._parts.items()}

    def apply_kinematic_state(self, state: dict, specs: dict[str, dict] | None = None) -> None:
        """Mirror another cell: set joints and part poses (spawning/removing visual parts from specs)."""
        c = self.client
        if specs is not None:
            for pid in [x for x in self._parts if x not in specs]:
                c.removeBody(self._parts.pop(pid).body)
            for pid, spec in specs.items():
                if pid not in self._parts:
                    body = self._create_part_body(spec, np.eye(4), 0.0, collide=False)
                    self._parts[pid] = _Part(pid, body, trimesh.Trimesh(spec["vertices"], spec["faces"], process=False),
                                             np.asarray(spec["com"]), 0.0, True, spec)
        for arm, q in state["arms"].items():
            a = self.arms[arm]
            for j, v in zip(a.joints + a.fingers, q):
                c.resetJointState(a.body, j, float(v))
        c.resetJointState(self.stage, 0, float(state["stage"]))
        for pid, (pos, quat) in state["parts"].items():
            if pid in self._parts:
                c.resetBasePositionAndOrientation(self._parts[pid].body, pos, quat)

    def reset(self) -> None:
        """Remove all parts, vent the jig, open grippers, arms home, stage to 0 (sim time runs on)."""
        self.set_vacuum(False)
        for pid in list(self._parts):
            self.remove_part(pid)
        self._pushes.clear()
        for arm in ARMS:
            self._release(arm)
            self._gripper_closed[arm] = False
            self._squeezing[arm].clear()
            self.set_arm_positions(arm, self.params.arm_home)
            self._finger_targets(arm, FINGER_OPEN)
        self.client.resetJointState(self.stage, 0, 0.0, 0.0)
        self.set_stage_angle(0.0)

    def close(self) -> None:
        """Disconnect the physics client (when this cell created it)."""
        if not self._own_client:
            return
        try:
            self.client.disconnect()
        except Exception:  # already gone
            pass


def _volume_and_com(m: trimesh.Trimesh) -> tuple[float, np.ndarray]:
    """(volume m^3, centre of mass (3,)) of a part mesh: its own if watertight, else its convex hull's.

    A flat mesh (a marker's printed cells, a sheet) encloses nothing: volume 0 at its centroid. Its
    convex hull is flat too, and trimesh would divide by that zero volume (a RuntimeWarning).
    """
    v = np.asarray(m.vertices, np.float64)
    extent = float(np.ptp(v, axis=0).max()) if len(v) else 0.0
    flat = len(v) < 4 or np.linalg.svd(v - v.mean(axis=0), compute_uv=False)[-1] <= 1e-9 * max(extent, 1e-12) * len(v) ** 0.5
    if flat:
        return 0.0, np.asarray(m.centroid if len(m.faces) else v.mean(axis=0), np.float64)
    if m.is_watertight and abs(m.volume) > 1e-12:
        return abs(float(m.volume)), np.asarray(m.center_mass, np.float64)
    hull = m.convex_hull
    return abs(float(hull.volume)), np.asarray(hull.centroid, np.float64)


def _obj_cache(mesh: trimesh.Trimesh) -> str:
    """The mesh as an OBJ file in the temp dir, named by content (shared by cells and render workers)."""
    data = np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes() + np.ascontiguousarray(
        mesh.faces, dtype=np.int64).tobytes()
    path = Path(tempfile.gettempdir()) / f"arcell_mesh_{hashlib.sha1(data).hexdigest()[:16]}.obj"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(trimesh.exchange.obj.export_obj(mesh, include_texture=False, include_color=False))
        tmp.replace(path)
    return str(path)


# ---------------------------------------------------------------------- limits at the entry points
def check_joint_limits(arm: Arm, names, q: np.ndarray) -> None:
    """ValueError naming the first joint of ``names`` whose target in q (k, len(names)) is outside its URDF limits."""
    lower = dict(zip(arm.joint_names, arm.lower)) | {n: 0.0 for n in arm.finger_names}
    upper = dict(zip(arm.joint_names, arm.upper)) | {n: FINGER_OPEN for n in arm.finger_names}
    q = np.asarray(q, dtype=np.float64).reshape(-1, len(names))
    for col, name in enumerate(names):
        lo, hi = lower[name] - JOINT_LIMIT_SLACK, upper[name] + JOINT_LIMIT_SLACK
        bad = np.flatnonzero((q[:, col] < lo) | (q[:, col] > hi))
        if bad.size:
            v = float(q[bad[0], col])
            unit = "m" if name in arm.finger_names else "rad"
            raise ValueError(f"joint {name!r} target {v:.4g} {unit} (waypoint {int(bad[0])}) is outside its URDF limits "
                             f"[{lower[name]:.4f}, {upper[name]:.4f}] {unit}")


def check_part_size(part_id: str, m: trimesh.Trimesh, dynamic: bool = True) -> None:
    """ValueError for a part too large for the cell (a units mistake) or, if dynamic, with no volume (fixed
    parts may be flat: marker sheets, chart tiles)."""
    ext = np.ptp(np.asarray(m.vertices), axis=0)
    if ext.max() > MAX_PART_SIZE:
        raise ValueError(f"part {part_id!r} is {ext.max():.3g} m across, more than the cell takes ({MAX_PART_SIZE:g} m): "
                         f"is the mesh in mm? (scale: 0.001)")
    if not dynamic:
        return
    try:
        vol = abs(float(m.volume)) if m.is_watertight else abs(float(m.convex_hull.volume))
    except Exception:  # noqa: BLE001 - qhull fails on a flat point set: that is no volume
        vol = 0.0
    if not vol >= MIN_PART_VOLUME:
        raise ValueError(f"part {part_id!r} has zero volume ({vol:.3g} m^3; extents {np.round(ext * 1e3, 3).tolist()} mm): "
                         f"a moving part needs a volume for its mass and inertia (a flat sheet can be spawned fixed)")
