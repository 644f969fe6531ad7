"""Executes an assembly plan and its fixing plan with the cell's arms, step by step (ROS-free core).

The executor talks to the cell through a :class:`CellPort`: :class:`DirectPort` drives a
``sim.Cell`` in-process (tests, benchmarks); ``arcell_nodes.cell_port.RosPort`` drives the
running ``cell_sim`` node over its topics and services. Per step:

1. the part arrives in a kitting-tray holder in the orientation it will be assembled in;
   the detector locates it (``locate``, a :data:`Locate`), and the pick uses the detected
   position, seen with the assembly arm's hand moved aside (at home it hides two tray slots from the
   overhead camera). A part the first look misses is looked at once more in a new frame (the
   locator may accept a lower score then); missed again, it is not picked at all (no
   nominal-pose fallback): the step fails and says so;
2. the assembly arm picks it top-down, lifts it, measures the in-hand pose at the
   pre-insertion pose (the cell's part pose stands in for in-hand vision), and lowers it along
   the planned direction, which the fixing plan has turned to point down (jig -z);
3. the part joins the assembly and is fastened (sim.assembly explains why), the gripper opens
   and the arm retreats along the same line;
4. the pose error of the part in the product frame is measured from the simulator.

Scripted primitives, reported as such: loading a part that the gripper cannot hold (wider
than its opening, e.g. a base plate) straight onto its place, laying a deformable ring (belt)
around its pulleys, and re-fixing the sub-assembly in a new posture when the fixing plan
changes the part on the jig or the up axis. On the physics path (``ExecParams.insertion='skill'``) the
arms do the rebase and the re-fix where one hand grasping from above can (the posture turns about the
vertical only): :meth:`Executor._new_base_by_arms`, :meth:`Executor._refix_by_arms`, arcell.cell.regrasp.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from arcell.cell import assembly as asm
from arcell.cell import clearance
from arcell.cell.clearance import FINGER_HALF_WIDTH
from arcell.cell.report import StepRecord
from arcell.products.model import Product

log = logging.getLogger(__name__)


class CellPort(Protocol):
    """What the executor needs from the cell (real or simulated)."""

    def spawn(self, part_id: str, mesh_file: str, pose: np.ndarray, hold: bool = False, join: bool = False,
              mass: float | None = None) -> None: ...  # mass kg (None: the cell's part_density)
    def part_poses(self, part_ids) -> dict[str, np.ndarray]: ...
    def remove(self, part_id: str) -> None: ...
    def part_pose(self, part_id: str) -> np.ndarray: ...
    def ee_pose(self, arm: str) -> np.ndarray: ...
    def in_hand(self, arm: str, part_id: str) -> np.ndarray: ...
    def move(self, arm: str, T: np.ndarray, linear: bool = False, speed: float = 0.1) -> bool: ...
    def gripper(self, arm: str, closed: bool) -> str | None: ...
    def vacuum(self, on: bool) -> list[str]: ...
    def primitive(self, op: str, **kw) -> None: ...
    def jig_top(self) -> np.ndarray: ...
    def jig_radius(self) -> float: ...
    def tray_slot(self, i: int) -> np.ndarray: ...
    def tray_slots(self) -> int: ...
    def wait(self, seconds: float) -> None: ...
    def home(self, arm: str) -> bool: ...
    def home_pose(self, arm: str) -> np.ndarray: ...
    def watch_contacts(self, part_id: str) -> None: ...
    def peak_contact(self, part_id: str, stop: bool = False) -> float: ...
    # the physics insertion path (ExecParams.insertion 'skill'): what a real cell measures and one servo command
    def wrench(self, arm: str) -> np.ndarray: ...  # (6,) on the hand, world axes, torque about the grasp frame
    def gripper_width(self, arm: str) -> float: ...  # measured finger opening, m
    def servo(self, arm: str, T: np.ndarray) -> None: ...  # stream one grasp-frame target
    def sim_time(self) -> float: ...  # the cell's clock, s
    def touching(self, part_id: str) -> list[str]: ...  # the parts in contact with this one (contact query)
    def grasp_model(self) -> str: ...  # 'friction' or 'constraint' (the simulator's shortcut)


# What the simulator does in place of the robot, by kind. A step that used any of them is recorded as
# method='scripted' with the kinds it used (StepRecord.shortcuts), whatever its pose error.
SHORTCUTS: dict[str, str] = {
    "placed": "the simulator placed the part at its target (spawned there)",
    "grasp_constraint": "the grasp was a fixed hand-part constraint, not a friction grasp",
    "in_hand_truth": "the in-hand pose was read from the simulator, not measured",
    "pose_truth": "the assembly's pose was read from the simulator, not measured",
    "join": "collisions between the part and the assembly were off for the last part of the insertion",
    "fasten": "the part was locked to the assembly by a fixed constraint (not physically seated first)",
    "refix": "the sub-assembly was turned to its new posture by a teleport, not by the arms",
    "arm_hold": "a fixed constraint stood in for the second arm holding the assembly",
    "rebase": "the sub-assembly was put onto the new base by a teleport",
    "tray_truth": "the pick took the part's presented tray pose, not a detection (no detector)",
    "tray_yaw_truth": "the pick took the part's presented azimuth (the locator gave its position only)",
}


@dataclass(frozen=True)
class ExecParams:
    """Motion and tolerance settings of the executor (metres, seconds, m/s)."""

    approach: float = 0.08  # pre-insertion distance along the assembly direction
    lift: float = 0.02  # tray holder post height
    free_speed: float = 0.25
    insert_speed: float = 0.04
    grasp_depth: float = 0.012
    arm_hold_lift: float = 0.02  # how far the holding arm lifts an assembly the jig cannot hold
    settle_s: float = 0.25
    rest_s: float = 2.0  # longest wait for the assembly to come to rest before a step's error is judged
    tolerance_mm: float = 2.0
    tolerance_deg: float = 2.0
    correct_mm: float = 0.3  # at the seat: a larger in-hand slip gets one corrective move
    correct_deg: float = 0.3
    assembly_arm: str = "left"
    camera_arm: str = "right"
    tray_yaw_jitter: float = 0.15  # rad: parts arrive turned a little, the detector must see it
    tray_xy_jitter: float = 0.004
    look_aside: float = 0.2  # m: before a look the assembly arm's hand moves this far outward (at home it is on
    # the overhead camera's line of sight to two tray slots)
    hand_eye_look: bool = True  # refine the azimuth (and position) with the hand-eye camera before the grasp
    # 'pockets': each part in the next tray slot's holder, turned by the jitter; 'random': anywhere in the tray
    # area (seeded), at any azimuth about the vertical (one part on the tray at a time: none overlap)
    tray_layout: str = "pockets"
    second_look_turn: float = 1.5707963267948966  # rad: before the second look the holder turns the part this
    # much about the vertical (another side of it to the camera), when the locator can follow (``turned``)
    seed: int = 0
    # 'join': the last part of each insertion passes through the assembly (join) and is locked to it (fasten), with
    # the in-hand pose read from the simulator (all labelled); 'skill': friction grasp, the in-hand pose estimated
    # from the planned grasp and the measured gripper width, insertion by arcell.cell.skills.insert on the wrist
    # wrench, nothing joined or fastened; the cell should collide parts through convex pieces (part_collision)
    insertion: str = "join"
    seat_tol_mm: float = 2.0  # skill: the hand stopping further from its planned seat (short of it or past it) is no seat
    finger_clearance: float = 0.0015  # skill: at the seat the fingertips stay this far above the mates beside the part
    min_entry_depth: float = 0.002  # skill: a part that sits on its mates (no bore) meets them this far below the entry
    insert_timeout_s: float = 30.0  # skill: sim seconds for one insertion
    refix_tilt: bool = False  # skill: a re-fix that tilts the sub-assembly a quarter turn is done by one hand (the
    # hand turns onto its side); off: measured, the part turns and slides in the friction grasp on the way

    def __post_init__(self):
        if self.insertion not in ("join", "skill"):
            raise ValueError(f"insertion must be 'join' or 'skill', got {self.insertion!r}")
        if self.tray_layout not in ("pockets", "random"):
            raise ValueError(f"tray_layout must be 'pockets' or 'random', got {self.tray_layout!r}")
        for name in ("seat_tol_mm", "finger_clearance", "min_entry_depth", "insert_timeout_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v}")


FINGERTIP_BELOW = 0.0074  # m: the fingertips reach this far past the grasp frame along its z: the friction grasp's
# box pads (sim.robot.FINGER_BOXES: their lower face 54 mm down the finger, 58.4 mm below the hand, the grasp frame
# 105 mm; the URDF's finger meshes, with their 1 mm margin and round ends, reached 11.2 mm)
MIN_GRASP_DEPTH = 0.003  # m of the part between the pads above the fingertips, at the least (flat box pads). Not
# the friction's need (40 N x 1.2 x 2 pads hold 96 N, far above a small part's weight and the skill's 12 N) but the
# turn: a strip of the part between the flat pads is a line contact on a round section, with little to resist a turn
# about the squeeze axis. motor_plate_bolts' bolts held across their two 3 mm heads (the motor's shaft between them)
# on 1.5 mm, and on the whole 3 mm, turned 1.7 deg in the fingers on the way to the seat and 70-86 deg under the push
# (solver_iterations 1000, 40 and 70 N, at 1.5-4 N of search and seat force too)
PAD_ABOVE = 0.018 - FINGERTIP_BELOW  # m: the 18 mm pads reach this far above the grasp frame
MAX_GRASP_DEPTH = 0.040  # m below the part's top, at most: the hand's palm, about 46 mm above the grasp frame, stays
# clear of it (a motor grasped by its body under a 20 mm shaft: 30.6 mm)


REBASE_SEAT_FORCE = 8.0  # N: the sub-assembly pushed onto its new base, the skill's insertion force. With the box
# pads and coupled fingers, 5 N left peg_cap's cap stalled 1 mm down its peg (the base 1.6 deg tilted on the bed,
# the cap 1.1 deg in the hand, against the 2.4 deg its 0.5 mm clearance allows) and 12 N pressed motor_plate_bolts'
# plate into the motor until the jig lost it (200 N peak); 8 N seats the cap and keeps the motor (17 N peak)


BED_SINK = 0.0005  # m: a base part put on the bed by the arm is pressed this far into it (Executor._sink)
REBASE_ASIDE = 0.25  # m: the camera arm carries the sub-assembly this far aside from the jig while the other arm puts
# the new base down. At regrasp's 0.16 m the two hands met over the jig (Panda hands about 0.2 m along their
# closing axis): motor_plate_bolts' motor, carried in by the left hand, stopped 13 mm short and was set down 9 mm
# off and tilted 6 deg


LOOK_AHEAD_RISE = 0.15  # m: before the looks ahead of a hold the assembly arm's hand rises this far, then goes home

MAX_HAND_TURN = np.radians(100.0)  # the most a re-fix turns the parts about the vertical in one grasp (the
# wrist's last joint: a 172 deg turn in one grasp swung peg_cap's cap out of the hand)


@dataclass
class ExecState:
    members: list[str] = field(default_factory=list)  # parts in the assembly, base first
    T_world_product: np.ndarray | None = None
    rotation: np.ndarray | None = None
    fixed: tuple[str, ...] = ()
    slot: int = 0
    arm_hold: bool = False  # the jig cannot hold this posture: the camera arm holds the assembly
    arm_hold_part: str | None = None
    frame_truth: bool = False  # skill: the product frame was read from the simulator (after a teleport)


class Locate(Protocol):
    """Where the presented part lies: (part_id, tray slot, T_tray (4, 4) as presented, look 0 or 1) ->
    (xy (2,) of the part frame in the world | None, info). ``look`` 1 is the second look, from another
    view. A locator takes from T_tray the part's height and searches near it; the position it returns comes
    from the detections (T_tray's is for scoring). Its info may hold ``R`` (3, 3), the part's believed
    orientation, and ``azimuth`` (how it was found); without ``R`` the pick takes T_tray's azimuth (the
    shortcut ``tray_yaw_truth``).

    A locator may also have ``presentation_yaw(part_id, R_world (3, 3), slot_pose (4, 4)) -> rad``: the turn
    about the vertical the tray holder gives the part so its camera sees it (arcell.learning.tray.facing_yaw);
    the executor adds it to the presentation's jitter.

    With ``tray_layout: random`` the executor tells it ``presented_in_area(part_id, R_world, lo (2,), hi (2,))``
    instead: the part's footprint centre is somewhere in that box, turned by an unknown azimuth.

    And ``hand_eye(part_id, T_believed (4, 4), fold, move_camera, toward_xy) -> (T (4, 4) | None, info)``: the
    look before the grasp (arcell.perception.hand_eye.look), the camera arm moved by the executor's
    ``move_camera(T_cam_wanted, T_cam_now) -> bool``."""

    def __call__(self, part_id: str, slot: int, T_tray: np.ndarray, look: int = 0
                 ) -> tuple[np.ndarray | None, dict]: ...


class Executor:
    """Runs steps of an assembly plan on a CellPort."""

    def __init__(self, port: CellPort, product: Product, mesh_files: dict[str, str],
                 params: ExecParams = ExecParams(), locate: Locate | None = None,
                 frame: Callable[[str], str | None] | None = None):
        self.port = port
        self.product = product
        self.mesh_files = mesh_files
        self.p = params
        self.locate = locate
        self.frame = frame
        self.rng = np.random.default_rng(params.seed)
        self.state = ExecState()
        self._pick_failed = False  # the last _pick_and_place gave up on the pick (unseen, or grasps failed)
        self._grasp_d = params.grasp_depth  # skill: the grasp depth planned for the step's seat
        self._grasp_axis = 0  # skill: the fingers close across the footprint's narrower (0) or wider (1) extent
        self._T_ee_part: np.ndarray | None = None  # skill: the in-hand pose estimated at the last grasp
        # part -> (slot, T_tray, believed pose | None): presented and looked at before its pick (a rebase looks at
        # the new base before the camera arm takes the sub-assembly: its hand-eye camera is busy after that)
        self._prelocated: dict[str, tuple[int, np.ndarray, np.ndarray | None]] = {}
        self._camera_arm_holds = False  # the camera arm holds a sub-assembly (a rebase): it cannot look
        # the steps still to come (set_plan): index -> (part, direction, fixing step | None); the look ahead before a
        # hold of the camera arm presents and looks at the parts picked while it lasts (_look_ahead)
        self._plan: dict[int, tuple[str, str, dict | None]] = {}
        self._index = 0  # the step being executed
        self._ahead: dict[str, StepRecord] = {}  # part -> its look's figures, looked at ahead of its step

    # ------------------------------------------------------------------ helpers
    def set_product(self, product: Product, mesh_files: dict[str, str]) -> None:
        """After a surprise part: same ids, possibly new meshes (a part looked at ahead with another mesh leaves
        the tray: it is presented again at its step)."""
        for pid in list(self._ahead):
            old, new = self.product.part(pid).mesh, product.part(pid).mesh
            if old.vertices.shape != new.vertices.shape or not np.allclose(old.vertices, new.vertices):
                self._unpresent(pid)
        self.product = product
        self.mesh_files = mesh_files

    def set_plan(self, order: list[str], directions: list[str], fixing_steps: list[dict]) -> None:
        """The steps the run will execute (the scenario's order, directions and Algorithm 1's fixing steps: step k
        >= 1 has fixing step k - 1). The look ahead before a hold of the camera arm (:meth:`_look_ahead`) reads
        them; a part looked at ahead that is no longer to come leaves the tray."""
        self._plan = {k: (order[k], directions[k], fixing_steps[k - 1] if k - 1 < len(fixing_steps) else None)
                      for k in range(1, len(order))}
        for pid in [p for p in self._ahead if p not in order]:
            self._unpresent(pid)

    @property
    def _skill(self) -> bool:
        return self.p.insertion == "skill"

    def _refresh_product_frame(self) -> None:
        """The product frame from the base part's pose in the simulator (a truth read: the caller labels it)."""
        self.state.frame_truth = True
        base = self.state.members[0]
        self.state.T_world_product = self.port.part_pose(base) @ np.linalg.inv(self.product.part(base).pose)

    def part_error(self, part_id: str) -> tuple[float, float]:
        base = self.state.members[0]
        return asm.relative_error(self.product, part_id, self.port.part_pose(part_id), base,
                                  self.port.part_pose(base))

    @staticmethod
    def _shortcut(rec: StepRecord, *kinds: str) -> None:
        """Label the step: it used these simulator shortcuts (SHORTCUTS), so it is not arm-built."""
        for kind in kinds:
            text = f"{kind}: {SHORTCUTS[kind]}"
            if text not in rec.shortcuts:
                rec.shortcuts.append(text)
        rec.method = "scripted"

    def _mass(self, part_id: str) -> dict:
        """The spawn's mass keyword: in the physics path the part's own (a 4.5 g steel pin, not the cell's default
        density's 0.7 g raised to the 1 g floor: a friction grasp squeezes a lighter part deeper); none else."""
        return {"mass": self.product.part(part_id).resolved_mass} if self._skill else {}

    def _sink(self) -> dict:
        """mount_pose's keyword for a base part the arm puts on the bed: on the physics path 0.5 mm into it, enough
        to touch it when the bed is evacuated under the hand; pressed 2 mm in, the part held there sprang back up
        2 mm when the bed was vented for a rebase (1.9 mm off the grasp the camera arm planned); the scripted path
        keeps its 2 mm."""
        return {"sink": BED_SINK} if self._skill else {}

    def _vertices(self, part_id: str, T: np.ndarray) -> np.ndarray:
        """The part's mesh vertices (n, 3) with the part at pose ``T`` (4, 4)."""
        return self.product.part(part_id).mesh.vertices @ T[:3, :3].T + T[:3, 3]

    def _footprint_centre(self, part_id: str, T: np.ndarray) -> np.ndarray:
        """The middle (2,) of the part's footprint (its vertices' x-y box) at pose ``T``."""
        v = self._vertices(part_id, T)
        return (v.min(axis=0) + v.max(axis=0))[:2] / 2

    def _graspable(self, part_id: str, R_world: np.ndarray) -> asm.Grasp:
        v = self.product.part(part_id).mesh.vertices @ R_world.T
        return asm.top_grasp(v, depth=self.p.grasp_depth)

    # ------------------------------------------------------------------ the base
    def start(self, base_id: str, fixing_step: dict) -> StepRecord:
        """Put the first part on the jig in the posture of the first fixing step and evacuate."""
        t0 = time.monotonic()
        R = np.asarray(fixing_step["rotation"], dtype=float)
        fixed = tuple(fixing_step["fixed_parts"])
        if base_id not in fixed:
            fixed = (base_id,)
        T_wp = asm.mount_pose(self.product, R, [base_id], self.port.jig_top(), **self._sink())
        target = asm.part_target(self.product, base_id, T_wp)
        rec = StepRecord(index=0, part=base_id, direction="-z", arm=self.p.assembly_arm,
                         fixed_part=base_id, posture=fixing_step.get("posture"))
        self.port.vacuum(False)
        placed_by_arm = self._pick_and_place(base_id, target, rec, join=False)
        if not placed_by_arm:
            self.port.spawn(base_id, self.mesh_files[base_id], asm.translation([0, 0, 0.003]) @ target)
            rec.note = (rec.note + "; " if rec.note else "") + "scripted base loading (not graspable)"
            self._shortcut(rec, "placed")
            self.port.wait(1.0)
        self.port.wait(0.5)
        held = self.port.vacuum(True)
        self.port.wait(self.p.settle_s)
        self.state = ExecState(members=[base_id], rotation=R, fixed=fixed, slot=self.state.slot)
        self.port.primitive("set_base", part=base_id)
        if self._skill:  # the frame the base was put down in (the plan), not the simulator's pose of it
            self.state.T_world_product = T_wp
        else:
            self._refresh_product_frame()
            self._shortcut(rec, "pose_truth")
        rec.success = base_id in held and not self._pick_failed  # a part not picked stays a failed step
        if base_id not in held:
            rec.note += "; the jig did not take the base part"
        rec.position_error_mm, rec.angle_error_deg = 0.0, 0.0
        rec.duration_s = time.monotonic() - t0
        if self.frame:
            rec.frame = self.frame(f"step_{0:02d}_{base_id}")
        return rec

    # ------------------------------------------------------------------ one part
    def _tray_area(self, part_id: str, R_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where a part at any azimuth fits wholly in the tray: (lo (2,), hi (2,)) of its footprint centre, the
        slots' span widened by half a pitch, less the part's largest radius about the vertical (5 mm kept)."""
        n = self.port.tray_slots()
        xy = np.array([np.asarray(self.port.tray_slot(i))[:2, 3] for i in range(n)])
        pitch = float(np.min([np.linalg.norm(a - b) for i, a in enumerate(xy) for b in xy[i + 1:]])) if n > 1 else 0.09
        v = self.product.part(part_id).mesh.vertices @ np.asarray(R_world, float).T
        r = float(np.max(np.linalg.norm(v[:, :2] - (v.min(axis=0) + v.max(axis=0))[:2] / 2, axis=1))) + 0.005
        lo, hi = xy.min(axis=0) - pitch / 2 + r, xy.max(axis=0) + pitch / 2 - r
        mid = (xy.min(axis=0) + xy.max(axis=0)) / 2
        return np.minimum(lo, mid), np.maximum(hi, mid)

    def _present(self, part_id: str, R_world: np.ndarray) -> tuple[int, np.ndarray]:
        n = self.port.tray_slots()
        taken = {s for s, _T, _g in self._prelocated.values()}  # holders with a part waiting for its pick
        for _ in range(n):
            slot = self.state.slot % n
            self.state.slot += 1
            if slot not in taken:
                break
        slot_pose = self.port.tray_slot(slot)
        if self.p.tray_layout == "random":  # anywhere in the tray, any azimuth: the locator is told only the area
            lo, hi = self._tray_area(part_id, R_world)
            S = np.array(slot_pose, dtype=float, copy=True)
            S[:2, 3] = self._free_spot(part_id, R_world, lo, hi)
            yaw = float(self.rng.uniform(-np.pi, np.pi))
            told = getattr(self.locate, "presented_in_area", None)
            if told is not None:
                told(part_id, R_world, lo, hi)
            T = asm.tray_presentation(self.product, part_id, R_world, S, lift=self.p.lift, yaw=yaw)
            self.port.spawn(part_id, self.mesh_files[part_id], T, hold=True)
            self.port.watch_contacts(part_id)
            return slot, T
        yaw = float(self.rng.uniform(-self.p.tray_yaw_jitter, self.p.tray_yaw_jitter))
        off = self.rng.uniform(-self.p.tray_xy_jitter, self.p.tray_xy_jitter, 2)
        # the holder turns a part the camera would see edge-on (a washer stood on edge) to face it (the locator
        # knows where its camera is); the part keeps its assembly orientation otherwise
        face = getattr(self.locate, "presentation_yaw", None)
        if face is not None:
            yaw += float(face(part_id, R_world, slot_pose))
        T = asm.tray_presentation(self.product, part_id, R_world, slot_pose, lift=self.p.lift,
                                  yaw=yaw, offset_xy=off)
        self.port.spawn(part_id, self.mesh_files[part_id], T, hold=True, **self._mass(part_id))
        self.port.watch_contacts(part_id)
        return slot, T

    def _free_spot(self, part_id: str, R_world: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """A seeded footprint centre (2,) in lo..hi whose circle about the vertical clears those of the parts waiting
        in the tray for their pick (looked at ahead: a random layout holds several then); the last draw when 200
        do not."""
        v = self.product.part(part_id).mesh.vertices @ np.asarray(R_world, float).T
        r = float(np.max(np.linalg.norm(v[:, :2] - (v.min(axis=0) + v.max(axis=0))[:2] / 2, axis=1)))
        others = []
        for pid, (_s, T, _g) in self._prelocated.items():
            w = self._vertices(pid, T)
            c = (w.min(axis=0) + w.max(axis=0))[:2] / 2
            others.append((c, float(np.max(np.linalg.norm(w[:, :2] - c, axis=1)))))
        for _ in range(200):
            xy = self.rng.uniform(lo, hi)
            if all(np.linalg.norm(xy - c) > r + ro + 0.005 for c, ro in others):
                break
        return xy

    def _pick_and_place(self, part_id: str, target: np.ndarray, rec: StepRecord, join: bool = True) -> bool:
        """Tray -> target along -z (world). False when the part cannot be grasped (caller scripts it).

        A grasp that fails is retried once with a new presentation; after that the step is
        marked failed and the part is placed by the scripted primitive so the run can go on.
        """
        R_world = target[:3, :3]
        self._pick_failed = False
        g0 = self._graspable(part_id, R_world)
        if not g0.feasible:
            rec.note = g0.reason
            return False
        if self._skill:
            depth, why = self._grasp_depth(part_id, target)
            if depth is None:
                rec.note = why
                return False
            self._grasp_d = depth
        for attempt in range(2):
            grasped = self._pick(part_id, R_world, rec)
            if grasped or rec.detected is False:  # unseen: no second presentation, no pick at a nominal pose
                break
            rec.note = (rec.note + "; " if rec.note else "") + f"grasp {attempt + 1} failed"
        if not grasped:
            self._pick_failed = True
            rec.note += "; placed by the scripted primitive so the run can go on"
            if join:
                self._scripted_place(part_id, target, rec, "not detected" if rec.detected is False
                                     else "after failed grasps", success=False)
            else:
                self.port.spawn(part_id, self.mesh_files[part_id], asm.translation([0, 0, 0.003]) @ target)
                self._shortcut(rec, "placed")
            rec.success = False
            return True
        if self._insert(part_id, target, rec, join) != "jig_let_go":
            return True
        # the jig let go under the insertion: fix the assembly again, the camera arm holds it, retry once
        rec.jig_lost = True
        self._refix({"rotation": self.state.rotation.tolist(), "fixed_parts": list(self.state.fixed), "up": "same"},
                    rec)
        if not self.state.arm_hold:
            self._arm_lift(rec, self.p.arm_hold_lift, "the jig let go under the insertion")
        self._refresh_product_frame()
        target = asm.part_target(self.product, part_id, self.state.T_world_product)
        if not self._pick(part_id, R_world, rec):
            self._scripted_place(part_id, target, rec, "after the jig let go and the grasp failed", success=False)
            return True
        self._insert(part_id, target, rec, join)  # the arm holds now: the jig cannot let go again
        return True

    def _pick(self, part_id: str, R_world: np.ndarray, rec: StepRecord) -> bool:
        arm = self.p.assembly_arm
        if part_id in self._prelocated:
            slot, T_tray, T_guess = self._prelocated.pop(part_id)
            ahead = self._ahead.pop(part_id, None)
            if ahead is not None:  # looked at before the camera arm's hold: the figures of that look
                self._take_look(ahead, rec)
        else:
            slot, T_tray = self._present(part_id, R_world)
            T_guess = self._believed_pose(part_id, slot, T_tray, rec)
        if T_guess is None:
            rec.note = (rec.note + "; " if rec.note else "") + "not detected on either look: not picked"
            self.port.primitive("forget", part=part_id)
            self.port.remove(part_id)
            return False
        # grasp from the believed pose; the fingers centre the part as they close
        v = self._vertices(part_id, T_guess)
        g = self._top_grasp(v, self._grasp_d, self._grasp_axis) if self._skill else asm.top_grasp(
            v, depth=self.p.grasp_depth)
        pre = asm.translation([0, 0, self.p.approach]) @ g.T_world_ee
        self.port.gripper(arm, False)
        self.port.move(arm, pre, linear=False, speed=self.p.free_speed)
        if not self.port.move(arm, g.T_world_ee, linear=True, speed=self.p.free_speed / 2):
            # the descent stalled (a snag, an IK branch change): back up and come down once more
            self.port.move(arm, pre, linear=False, speed=self.p.free_speed)
            self.port.move(arm, g.T_world_ee, linear=True, speed=self.p.free_speed / 4)
        grasped = self.port.gripper(arm, True)
        if self._skill:  # held or not by the measured finger opening; the in-hand pose is the planned grasp's
            grasped = part_id if self._grasp_measured(g, rec) else None
            self._T_ee_part = np.linalg.inv(g.T_world_ee) @ T_guess
            if grasped and self.port.grasp_model() != "friction":
                self._shortcut(rec, "grasp_constraint")
        elif grasped == part_id:
            self._shortcut(rec, "grasp_constraint")
        if grasped != part_id:
            self.port.gripper(arm, False)
            self.port.move(arm, pre, linear=True, speed=self.p.free_speed)
            self.port.primitive("forget", part=part_id)
            self.port.remove(part_id)
            return False
        self._pre = pre
        picked = getattr(self.locate, "picked", None)  # the locator times a surprise part's learning to here
        if picked is not None:
            picked(part_id)
        return True

    def _believed_pose(self, part_id: str, slot: int, T_tray: np.ndarray, rec: StepRecord) -> np.ndarray | None:
        """The pose the pick aims at: the detected position (first look, with the assembly arm's hand moved
        ``look_aside`` outward, off the overhead camera's line of sight; else a second look at a new frame,
        the part turned in its holder first where the locator follows it: :meth:`_turn_in_holder`),
        None when neither look found the part. Without a locator, the presented pose itself (a shortcut)."""
        if self.locate is None:
            self._shortcut(rec, "tray_truth")
            return T_tray
        if getattr(self.locate, "arm", None) == self.p.camera_arm and (self.state.arm_hold or self._camera_arm_holds):
            rec.looks, rec.detected = 0, False
            self._note(rec, f"not looked at: the {self.p.camera_arm} arm (the locator's camera) holds the assembly")
            return None
        # the assembly arm's hand out of the overhead camera's line of sight first (at home it hides two of the
        # six tray slots)
        arm = self.p.assembly_arm
        T = np.array(self.port.home_pose(arm), dtype=float)  # from home: wherever the last step left the arm
        T[1, 3] += (1.0 if T[1, 3] >= 0 else -1.0) * self.p.look_aside
        self.port.move(arm, T, linear=False, speed=self.p.free_speed)
        xy, info = self.locate(part_id, slot, T_tray, look=0)
        rec.looks = 1
        if xy is None:  # a second look: the part turned in its holder, a new frame, the second-look threshold
            T_tray = self._turn_in_holder(part_id, T_tray)
            xy, info = self.locate(part_id, slot, T_tray, look=1)
            rec.looks = 2
        rec.detected = xy is not None
        if xy is None:
            return None
        rec.detection_error_mm = float(np.linalg.norm(np.asarray(xy) - T_tray[:2, 3]) * 1000)  # scoring only
        T = T_tray.copy()
        R = info.get("R") if isinstance(info, dict) else None
        if R is None:
            self._shortcut(rec, "tray_yaw_truth")
        else:  # the locator's azimuth (vision, or the holder's nominal one where it cannot matter or be seen)
            T[:3, :3] = np.asarray(R, dtype=float)
            rec.azimuth = str(info.get("azimuth"))
        T[:2, 3] = xy
        if isinstance(info, dict) and info.get("T") is not None:  # the locator measured the whole pose
            T = np.array(info["T"], dtype=float)
            rec.hand_eye = info.get("hand_eye")
        if R is not None:
            T = self._hand_eye_look(part_id, T, rec)
            self._score_azimuth(part_id, T, T_tray, rec)
        return T

    def _fold(self, part_id: str, R_world: np.ndarray) -> int:
        """The part's symmetry about the vertical as presented (arcell.perception.hand_eye.vertical_symmetry):
        0 needs no azimuth, k >= 1 needs it modulo 360/k degrees."""
        from arcell.perception.hand_eye import vertical_symmetry

        mesh = self.product.part(part_id).mesh
        return vertical_symmetry(mesh.vertices, mesh.faces, R_world)

    def _hand_eye_look(self, part_id: str, T: np.ndarray, rec: StepRecord) -> np.ndarray:
        """The believed pose refined by a hand-eye look before the grasp (the locator's ``hand_eye``,
        arcell.perception.hand_eye.look): the camera arm hovers over the detected position, looks down at the
        part, and goes home again. Skipped for a part that needs no azimuth (symmetric about the vertical), when
        the locator has no hand-eye look, and while the camera arm holds the assembly; then, or when the look
        does not settle it, the overhead look's pose stands (rec.hand_eye says why)."""
        fold = self._fold(part_id, T[:3, :3])
        rec.azimuth_fold = fold
        if fold == 0:
            rec.azimuth = "irrelevant"
            return T
        if rec.azimuth == "irrelevant":  # the locator took it for round (by its inertia): it is the holder's
            rec.azimuth = "nominal"
        look = getattr(self.locate, "hand_eye", None)
        if look is None or not self.p.hand_eye_look:
            return T
        if self.state.arm_hold:
            rec.hand_eye = {"why": f"not looked: the {self.p.camera_arm} arm (the camera's) holds the assembly"}
            return T
        from arcell.cell.locator import camera_mover

        arm = self.p.camera_arm
        move_camera = camera_mover(self.port, arm, self.p.free_speed)  # the hand-eye camera to a wanted pose
        home = np.asarray(self.port.home_pose(arm), float)
        try:
            T2, info = look(part_id, T, fold, move_camera, home[:2, 3])
        finally:
            self.port.home(arm)
        rec.hand_eye = {k: v for k, v in info.items() if k != "R"}
        if T2 is None:
            return T
        rec.azimuth = "hand_eye"
        return np.asarray(T2, dtype=float)

    def _look_ahead(self, rec: StepRecord) -> None:
        """Before the camera arm starts holding the assembly (:meth:`_arm_lift`): the parts it would otherwise not
        see are presented now and looked at while it is free, each waiting in its holder (fixed there: it does
        not move) until its step picks it with this look's pose (``_prelocated``; the figures go into that step's
        record). Those are the picks from the current step (when its part is not in the assembly yet) through the
        steps the hold lasts: up to the next re-fix or new base of the plan (:meth:`set_plan`), and no more than
        the tray has free holders. A pick needs the camera arm's look when its part needs an azimuth (not
        symmetric about the vertical), or, for a locator that looks with the camera arm itself (``locate.arm``),
        always. Steps the arms do not pick in (a ring, a move that is not downward, a part the hand cannot hold)
        are left out."""
        look = getattr(self.locate, "hand_eye", None)
        own = getattr(self.locate, "arm", None) == self.p.camera_arm
        if self.locate is None or not self._plan or ((look is None or not self.p.hand_eye_look) and not own):
            return
        k = self._index
        here = self._plan.get(k)
        R_fix = np.asarray(here[2]["rotation"] if here is not None and here[2] is not None else self.state.rotation,
                           dtype=float)
        J = np.asarray(self.port.jig_top(), dtype=float)[:3, :3]
        if self.state.rotation is not None and np.allclose(R_fix, self.state.rotation, atol=1e-6) and \
                self.state.T_world_product is not None:
            # the posture the assembly is in now: its product frame as the pick will take it (on the join path read
            # from the base's pose, a few degrees off the plan's; the plan's made output_shaft, so tilted, look
            # symmetric about the vertical and go unlooked)
            J = np.asarray(self.state.T_world_product, dtype=float)[:3, :3] @ R_fix.T
        ahead = []
        for j in sorted(i for i in self._plan if i >= k):
            part_id, direction, fstep = self._plan[j]
            if j > k and fstep is not None and (part_id in fstep.get("fixed_parts", ()) or
                                                not np.allclose(fstep["rotation"], R_fix, atol=1e-6)):
                break  # the hold ends there (a new base or a re-fix vents the jig and lets go)
            if part_id in self.state.members or part_id in self._prelocated or part_id in ahead:
                continue
            if len(self._prelocated) >= self.port.tray_slots():
                break
            part = self.product.part(part_id)
            R_world = J @ R_fix @ np.asarray(part.pose, dtype=float)[:3, :3]
            if part.deformable == "ring" or (J @ R_fix @ asm.direction_vector(direction))[2] > -0.9:
                continue  # scripted, not picked
            if not self._graspable(part_id, R_world).feasible or (not own and self._fold(part_id, R_world) == 0):
                continue
            if not ahead:  # the hand may be over the jig (after a jig that let go): straight up first, then home;
                # moving aside from there swept it through the assembly that nothing holds yet (output_pulley 50 mm
                # off at its seat)
                arm = self.p.assembly_arm
                T_up = np.array(self.port.ee_pose(arm), dtype=float)
                T_up[2, 3] += LOOK_AHEAD_RISE
                self.port.move(arm, T_up, linear=True, speed=self.p.free_speed)
                self.port.home(arm)
            slot, T_tray = self._present(part_id, R_world)
            seen = StepRecord(index=j, part=part_id, direction=direction, arm=self.p.assembly_arm)
            T_guess = self._believed_pose(part_id, slot, T_tray, seen)
            if seen.hand_eye is not None:
                seen.hand_eye = {**seen.hand_eye, "looked_ahead_in_step": k}
            self._note(seen, f"looked at in step {k}, before the {self.p.camera_arm} arm's hold; it waited in its "
                             "holder")
            self._prelocated[part_id] = (slot, T_tray, T_guess)
            self._ahead[part_id] = seen
            ahead.append(part_id)
        if ahead:
            self._note(rec, f"looked at {', '.join(ahead)} before the {self.p.camera_arm} arm's hold (picked in "
                            "their steps)")

    def _take_look(self, seen: StepRecord, rec: StepRecord) -> None:
        """A look made ahead (:meth:`_look_ahead`): its figures, shortcuts and note into the record of the step
        that picks the part."""
        for name in ("looks", "detected", "detection_error_mm", "azimuth", "azimuth_error_deg", "azimuth_fold",
                     "hand_eye", "pick_error_mm"):
            setattr(rec, name, getattr(seen, name))
        for text in seen.shortcuts:
            self._shortcut(rec, text.split(":", 1)[0])
        if seen.note:
            self._note(rec, seen.note)

    def _score_azimuth(self, part_id: str, T: np.ndarray, T_tray: np.ndarray, rec: StepRecord) -> None:
        """Scoring only: the pick's azimuth error against the presented pose, modulo the part's symmetry about
        the vertical (None when it needs none), and its position error after the hand-eye look."""
        from arcell.perception.hand_eye import azimuth_error

        fold = rec.azimuth_fold if rec.azimuth_fold is not None else self._fold(part_id, T_tray[:3, :3])
        rec.azimuth_fold = fold
        if fold == 0:
            rec.azimuth = "irrelevant"
        rec.azimuth_error_deg = azimuth_error(T[:3, :3] @ T_tray[:3, :3].T, fold)
        rec.pick_error_mm = float(np.linalg.norm(self._footprint_centre(part_id, T)
                                                 - self._footprint_centre(part_id, T_tray)) * 1000)

    def _turn_in_holder(self, part_id: str, T_tray: np.ndarray) -> np.ndarray:
        """The part presented again turned by ``second_look_turn`` about the vertical through its footprint
        centre (the holder turns it: another side of it faces the camera), when the locator follows the turn
        (its ``turned(part_id, rad)``); else T_tray as it is. Returns the part's pose now."""
        turned = getattr(self.locate, "turned", None)
        if turned is None or not self.p.second_look_turn:
            return T_tray
        T = T_tray.copy()
        T[:3, :3] = asm.rot_z(self.p.second_look_turn)[:3, :3] @ T_tray[:3, :3]
        T[:2, 3] += self._footprint_centre(part_id, T_tray) - self._footprint_centre(part_id, T)
        self.port.primitive("forget", part=part_id)
        self.port.remove(part_id)
        self.port.spawn(part_id, self.mesh_files[part_id], T, hold=True, **self._mass(part_id))
        self.port.watch_contacts(part_id)
        turned(part_id, self.p.second_look_turn)
        return T

    def _insert(self, part_id: str, target: np.ndarray, rec: StepRecord, join: bool) -> bool | str:
        """Bring the grasped part to ``target`` and fasten it. True, or "jig_let_go" when the jig lost the
        assembly under the push (nothing fastened, the part removed: the caller re-fixes and retries)."""
        if self._skill:
            return self._insert_by_skill(part_id, target, rec) if join else self._place_by_arm(part_id, target, rec)
        arm = self.p.assembly_arm
        pre = self._pre
        ok = True
        self.port.primitive("settle_grip", arm=arm)
        self.port.primitive("release_from_tray", part=part_id)
        self.port.move(arm, pre, linear=True, speed=self.p.free_speed / 2)
        # in-hand pose -> hand pose above the target, then measure again there (the part may have settled)
        T_ee_part = self.port.in_hand(arm, part_id)
        self._shortcut(rec, "in_hand_truth")
        above = asm.translation([0, 0, self.p.approach])
        self.port.move(arm, above @ asm.hand_target(target, T_ee_part), linear=False, speed=self.p.free_speed)
        T_ee_part = self.port.in_hand(arm, part_id)
        Th = asm.hand_target(target, T_ee_part)
        self.port.move(arm, above @ Th, linear=True, speed=self.p.insert_speed)
        if join:
            self.port.primitive("join", part=part_id)
            self.port.primitive("set_arm_contact", arm=arm, enabled=False)
            self._shortcut(rec, "join")
        ok &= self.port.move(arm, Th, linear=True, speed=self.p.insert_speed)
        self.port.wait(self.p.settle_s)
        # in-hand pose measured once more at the seat: one corrective move if the part slipped in the grasp
        e_mm = e_deg = 0.0
        if join:  # the target in the product frame as the base lies now
            self._refresh_product_frame()
            target = asm.part_target(self.product, part_id, self.state.T_world_product)
            Th2 = asm.hand_target(target, self.port.in_hand(arm, part_id))
            e_mm, e_deg = asm.pose_error(Th2, self.port.ee_pose(arm))
            if e_mm > 5.0 or e_deg > 10.0:  # not a slip in the grasp: leave it to the error check
                rec.note = (rec.note + "; " if rec.note else "") + f"off by {e_mm:.1f} mm / {e_deg:.1f} deg at the seat"
                e_mm = e_deg = 0.0
        if join and not self.state.arm_hold and self.state.members[0] not in self.port.vacuum(True):
            # the push broke the jig's hold (a tall stance): back out before anything is fastened
            rec.note = (rec.note + "; " if rec.note else "") + "the jig let go under the insertion"
            self.port.gripper(arm, False)
            self.port.move(arm, above @ Th, linear=True, speed=self.p.free_speed / 2)
            self.port.primitive("unsettle_grip", arm=arm, part=part_id)
            self.port.primitive("set_arm_contact", arm=arm, enabled=True)
            self.port.primitive("forget", part=part_id)
            self.port.remove(part_id)
            return "jig_let_go"
        if e_mm > self.p.correct_mm or e_deg > self.p.correct_deg:
            self.port.move(arm, Th2, linear=True, speed=self.p.insert_speed / 2)
            self.port.wait(self.p.settle_s)
            rec.note = (rec.note + "; " if rec.note else "") + f"corrected {e_mm:.1f} mm / {e_deg:.1f} deg at the seat"
        if join:
            self.port.primitive("fasten", part=part_id)
            self._shortcut(rec, "fasten")
        self.port.gripper(arm, False)
        self.port.move(arm, above @ Th, linear=True, speed=self.p.free_speed / 2)
        self.port.primitive("unsettle_grip", arm=arm, part=part_id)  # fingers clear: they collide again
        if join:
            self.port.primitive("set_arm_contact", arm=arm, enabled=True)
        rec.success = bool(ok)
        return True

    # ------------------------------------------------------------------ the physics insertion path ('skill')
    def _member_poses(self) -> dict[str, np.ndarray]:
        """The assembly's parts where the executor believes they are: in the skill path, where the plan put
        them in the product frame (no simulator read) unless that frame came from the simulator anyway."""
        if self._skill and not self.state.frame_truth:
            return {m: self.state.T_world_product @ self.product.part(m).pose for m in self.state.members}
        return self.port.part_poses(self.state.members)

    def _mates_top(self, normals: np.ndarray, offsets: np.ndarray) -> float | None:
        """The highest point (world z) of the assembly's parts, as believed (_member_poses), inside the vertical
        prism {xy: normals (k, 2) @ xy + offsets (k,) <= 0} (unit normals), or None when none reaches into it.
        The meshes are cut by the prism's sides, so a face crossing it counts where it has no vertex
        (arcell.cell.clearance, the rule the sequence planner's cell model shares)."""
        return clearance.mates_top((self.product.part(m).mesh.copy().apply_transform(T)
                                    for m, T in self._member_poses().items()), normals, offsets)

    def _top_grasp(self, v: np.ndarray, depth: float, axis: int) -> asm.Grasp:
        """asm.top_grasp of world vertices (n, 3), closing across the narrower (axis 0) or, turned a quarter
        about its z, the wider (axis 1) extent of the footprint."""
        g = asm.top_grasp(v, depth=depth)
        if axis == 0:
            return g
        T = g.T_world_ee @ asm.rot_z(np.pi / 2)
        width = float(np.ptp((v - T[:3, 3]) @ T[:3, 1]))
        return asm.Grasp(T, width, width <= asm.GRIPPER_MAX_OPENING,
                         "" if width <= asm.GRIPPER_MAX_OPENING else f"part is {width * 1000:.0f} mm wide")

    def _grasp_depth(self, part_id: str, target: np.ndarray) -> tuple[float | None, str]:
        """Plan the grasp for the seat: across the narrower extent of the part, else the wider one within the
        stroke, as deep (m below the part's top) as lets the fingertips stay ``finger_clearance`` above the
        mates beside them at the seat (no join lets them pass through). Sets the closing axis; returns the
        depth, or None and why when no grasp keeps MIN_GRASP_DEPTH of the part between the fingers."""
        best, why, closest = None, "", -np.inf
        for axis in (0, 1):  # the axis that keeps more of the part between the pads (the narrower on a tie)
            depth, why_here, stands = self._grasp_check(part_id, target, axis)
            if depth is None:
                if stands > closest:  # the report names the axis that came nearest (the part highest over its mates)
                    why, closest = why_here, stands
            elif best is None or depth > best[0] + 1e-9:
                best = (depth, axis)
        if best is None:
            return None, why
        self._grasp_axis = best[1]
        return best[0], ""

    def _grasp_depth_on(self, part_id: str, target: np.ndarray, axis: int) -> tuple[float | None, str]:
        """:meth:`_grasp_depth` for one closing axis: (depth, '') or (None, why)."""
        return self._grasp_check(part_id, target, axis)[:2]

    def _grasp_check(self, part_id: str, target: np.ndarray, axis: int) -> tuple[float | None, str, float]:
        """(depth | None, why, how far the part's top stands above the mates beside the fingers, m: inf when none
        are beside them, -inf when the hand cannot close across this axis)."""
        v = self._vertices(part_id, target)
        g = self._top_grasp(v, self.p.grasp_depth, axis)
        if not g.feasible:
            return None, g.reason, -np.inf
        top = float(v[:, 2].max())
        # the pads on the part's widest section (a bolt's head, a motor's body under its shaft): the grasp frame
        # grasp_depth below the top, but no higher than lets the pads' full height lie on the section, no lower than
        # its bottom, and never so deep that the palm meets the part's top
        across = (v - g.T_world_ee[:3, 3]) @ g.T_world_ee[:3, 1]
        section = v[np.abs(across) >= g.width / 2 - 0.0005, 2]
        frame = max(float(section.min()), min(top - self.p.grasp_depth, float(section.max()) - PAD_ABOVE))
        depth = min(max(top - frame, MIN_GRASP_DEPTH), MAX_GRASP_DEPTH)
        # the fingers' prisms at the seat: from 1 mm inside the part's width to FINGER_REACH past it, each side
        prisms = clearance.finger_prisms(g.T_world_ee[:2, 3], g.T_world_ee[:2, 0], g.T_world_ee[:2, 1], g.width)
        tops = [t for t in (self._mates_top(n, off) for n, off in prisms) if t is not None]
        if not tops:
            return depth, "", np.inf
        # the fingertips (FINGERTIP_BELOW past the grasp frame) above the mates beside them, with MIN_GRASP_DEPTH
        # of the part still between the pads: the frame may rise above the part's top (depth < 0)
        mates_top = max(tops)
        lowest_tip = mates_top + self.p.finger_clearance
        if lowest_tip > top - MIN_GRASP_DEPTH:
            return None, (f"no collision-free grasp: at the seat {part_id} stands {(top - mates_top) * 1000:.1f} mm "
                          f"above the mates beside the fingers, which need "
                          f"{(MIN_GRASP_DEPTH + self.p.finger_clearance) * 1000:.1f} mm (the pads on a lower strip "
                          f"of it: it turns in them about the squeeze axis under the push)"), top - mates_top
        return min(depth, top - lowest_tip - FINGERTIP_BELOW), "", top - mates_top

    def _grasp_measured(self, g: asm.Grasp, rec: StepRecord) -> bool:
        """The fingers closed on something no wider than the planned grasp (the measured opening)."""
        width = float(self.port.gripper_width(self.p.assembly_arm))
        if asm.closed_on(width, g.width):
            return True
        rec.note = (rec.note + "; " if rec.note else "") + (
            f"the fingers closed to {width * 1000:.1f} mm for a {g.width * 1000:.1f} mm grasp")
        return False

    def _entry(self, part_id: str, target: np.ndarray) -> tuple[float, float]:
        """(depth, z of the planned entry) of the insertion along world -z: the entry is where the part's tip
        meets the highest mate under its footprint (parts of the assembly within 1 mm of its outline seen from
        above), ``depth`` above the tip's seat; a part that sits on its mates gets min_entry_depth."""
        from scipy.spatial import ConvexHull, QhullError

        tip = float(self._vertices(part_id, target)[:, 2].min())
        depth = 0.0
        if self.state.members:
            # each connected piece's own outline: the hull of a pair of bolts would take in the motor's shaft that
            # stands between them (20 mm above the plate they enter)
            for piece in self._pieces(part_id):
                v = piece @ target[:3, :3].T + target[:3, 3]
                try:
                    eq = ConvexHull(v[:, :2]).equations  # unit outward normals: offsets - 1 mm grow it by 1 mm
                except QhullError:  # a piece seen edge-on from above (no area): its neighbours' outlines count
                    continue
                top = self._mates_top(eq[:, :2], eq[:, 2] - 0.001)
                if top is not None:
                    depth = max(depth, top - float(v[:, 2].min()))
        depth = max(depth, self.p.min_entry_depth)
        return depth, tip + depth

    def _pieces(self, part_id: str) -> list[np.ndarray]:
        """The part's connected pieces, each its vertices (n, 3) in the part frame (a pair of bolts: two)."""
        mesh = self.product.part(part_id).mesh
        pieces = [m.vertices for m in mesh.split(only_watertight=False) if len(m.vertices) >= 3]
        return pieces or [mesh.vertices]

    def _place_by_arm(self, part_id: str, target: np.ndarray, rec: StepRecord) -> bool:
        """A base part onto the jig: down to its target with the estimated in-hand pose, vacuum on, and let go."""
        arm = self.p.assembly_arm
        self.port.primitive("release_from_tray", part=part_id)
        self.port.move(arm, self._pre, linear=True, speed=self.p.free_speed / 2)
        Th = asm.hand_target(target, self._T_ee_part)
        above = asm.translation([0, 0, self.p.approach])
        self.port.move(arm, above @ Th, linear=False, speed=self.p.free_speed)
        ok = self.port.move(arm, Th, linear=True, speed=self.p.insert_speed)
        self.port.wait(self.p.settle_s)
        # the bed evacuated while the hand still holds the part where it was put (_sink): let go on the vented bed
        # (250 N/m a contact) the plate sprang back 2 mm, and motor_plate_bolts' 0.25 kg motor sank 4.9 mm (set on
        # the surface) or jumped 11 mm aside (pressed 2 mm in), off the frame the plan believes
        self.port.vacuum(True)
        self.port.gripper(arm, False)
        self.port.move(arm, above @ Th, linear=True, speed=self.p.free_speed / 2)
        rec.success = bool(ok)
        return True

    def _insert_by_skill(self, part_id: str, target: np.ndarray, rec: StepRecord) -> bool:
        """The held part into its seat by the compliant skill (arcell.cell.skills.insert) on the wrist wrench:
        no join, no fastening. Seated when the skill says so and the hand (its forward kinematics) stopped within
        seat_tol_mm of its planned seat (past it: the part slipped in the fingers); otherwise the step failed: the record names the parts
        the inserted one touched (what blocked it) and the part is taken back out and set aside."""
        from arcell.cell.skills import InsertParams

        arm = self.p.assembly_arm
        self.port.primitive("release_from_tray", part=part_id)
        self.port.move(arm, self._pre, linear=True, speed=self.p.free_speed / 2)
        Th = asm.hand_target(target, self._T_ee_part)
        depth, entry_z = self._entry(part_id, target)
        tip_offset = float(Th[2, 3] - (entry_z - depth))  # the tip below the grasp frame
        above = asm.translation([0, 0, self.p.approach]) @ Th
        self.port.move(arm, above, linear=False, speed=self.p.free_speed)
        # straight down to 5 mm above the entry, then the skill's guarded approach
        self.port.move(arm, asm.translation([0, 0, depth + 0.005]) @ Th, linear=True, speed=self.p.insert_speed)
        res, touched = run_insert(self.port, arm, np.array([Th[0, 3], Th[1, 3], entry_z]), np.array([0.0, 0.0, -1.0]),
                                  tip_offset, InsertParams(depth=depth, timeout=self.p.insert_timeout_s), part_id)
        short = float(self.port.ee_pose(arm)[2, 3] - Th[2, 3])  # m the hand stopped above its seat
        rec.insertion, rec.seated_depth_mm = res.outcome, round(res.depth * 1000, 2)
        rec.note = (rec.note + "; " if rec.note else "") + f"insertion {res.outcome}: {res.reason}"
        if not res.success or abs(short) > self.p.seat_tol_mm / 1000:
            if short >= 0:  # it stopped short of its seat: what it touched blocked it (past it: a slip)
                rec.blocked_by = sorted(touched & set(self.state.members))
            rec.note += (f"; the hand stopped {short * 1000:.1f} mm above its seat" if short >= 0 else
                         f"; the hand went {-short * 1000:.1f} mm past its seat: the part slipped in the fingers")
            if rec.blocked_by:
                rec.note += f"; blocked by {', '.join(rec.blocked_by)} (touched)"
            # back out with the part and set it aside: it is not in the assembly
            self.port.move(arm, above, linear=True, speed=self.p.free_speed / 2)
            self.port.gripper(arm, False)
            self.port.primitive("forget", part=part_id)
            self.port.remove(part_id)
            rec.note += "; taken back out and set aside"
            rec.success = False
            return True
        self.port.gripper(arm, False)
        self.port.move(arm, above, linear=True, speed=self.p.free_speed / 2)
        self.port.wait(self.p.settle_s)
        # scoring (contact query): the part rests in contact with its mates
        rec.touching = sorted(set(self.port.touching(part_id)) & set(self.state.members))
        rec.success = bool(rec.touching)
        if not rec.touching:
            rec.note += "; after release it touches none of its mates"
        return True

    def _scripted_place(self, part_id: str, target: np.ndarray, rec: StepRecord, why: str,
                        success: bool = True) -> None:
        self.port.spawn(part_id, self.mesh_files[part_id], target, join=True)  # joined + fastened at once
        rec.note = (rec.note + "; " if rec.note else "") + f"scripted placement ({why})"
        self._shortcut(rec, "placed")
        rec.success = success

    def _refix(self, fixing_step: dict, rec: StepRecord) -> bool:
        """Turn the sub-assembly to the step's posture on the jig: by the arms on the physics path where they can
        (:meth:`_refix_by_arms`), else by a scripted primitive (labelled ``refix``). False when the re-fix failed."""
        if self._skill and not rec.jig_lost:
            done = self._refix_by_arms(fixing_step, rec)
            if done is not None:
                return done
        R = np.asarray(fixing_step["rotation"], dtype=float)
        members = self.state.members
        T_new = asm.mount_pose(self.product, R, [m for m in fixing_step["fixed_parts"] if m in members] or members,
                               self.port.jig_top())
        self._refresh_product_frame()
        now = self.port.part_poses(members)
        move = T_new @ np.linalg.inv(self.state.T_world_product)  # rigid: the parts keep their errors
        self._unhold()
        self.port.vacuum(False)
        self.port.primitive("place_all", poses={m: move @ now[m] for m in members}, grip=self._hold_part())
        self._secure(rec, gripped=True)
        self.state.rotation = R
        self.state.fixed = tuple(fixing_step["fixed_parts"])
        self._refresh_product_frame()
        rec.note = (rec.note + "; " if rec.note else "") + f"scripted re-fix to posture up={fixing_step.get('up')}"
        self._shortcut(rec, "refix")
        return True

    def _refix_by_arms(self, fixing_step: dict, rec: StepRecord) -> bool | None:
        """Re-fix by the arms (physics path): vent; the camera arm grasps the part that carries the others, lifts
        it, turns it to the new posture and sets it on the bed; vacuum on, held or not by the jig's state. One hand
        does a turn about the vertical, and a quarter tilt about the horizontal axis a (regrasp.tilt_axis): the
        pads close along a at the height of the sub-assembly's centre of mass (gravity then has no lever about
        the pads' line, about which a friction grasp would let it swing), the hand turns onto its side and sets
        it down, its fingers clear of the bed. None (nothing moved, the note says why) for other tilts, a part
        wider than the stroke along a, or one too thin across it for the fingers to stay off the bed."""
        from arcell.cell import regrasp

        R = np.asarray(fixing_step["rotation"], dtype=float)
        members = list(self.state.members)
        carry, others = members[0], members[1:]
        fixed = [m for m in fixing_step["fixed_parts"] if m in members] or members
        # set down on the bed's surface, not pressed into it: let go pressed, a part springs back (2 mm) and shifts
        T_new = asm.mount_pose(self.product, R, fixed, self.port.jig_top(), sink=0.0)
        R_cur = self.state.T_world_product[:3, :3]
        quarter = None
        turn = regrasp.turn_about_vertical(R_cur, T_new[:3, :3])
        if turn is not None and abs(turn) > MAX_HAND_TURN:
            # farther than the wrist turns with the parts in hand: set them down half way and grasp again
            J = self.port.jig_top()[:3, :3]
            half = {**fixing_step, "rotation": (J.T @ asm.rot_z(turn / 2)[:3, :3] @ R_cur).tolist()}
            first = self._refix_by_arms(half, rec)
            if not first:
                return first
            self._note(rec, f"set down half way ({np.degrees(turn / 2):.0f} deg) and grasped again")
            return self._refix_by_arms(fixing_step, rec)
        if turn is None:
            quarter = regrasp.tilt_axis(R_cur, T_new[:3, :3])
            if quarter is None:
                self._note(rec, f"re-fix scripted: a tilt of {regrasp.tilt_deg(R_cur, T_new[:3, :3]):.0f} deg needs a "
                                "regrasp (not done yet); one hand tilts a quarter turn at most")
                return None
            if not self.p.refix_tilt:
                self._note(rec, "re-fix scripted: the quarter tilt by one hand is off (ExecParams.refix_tilt): the part "
                                "turns and slides in the friction grasp on the way (peg_cap's cap: 6-13 deg, 8-15 mm)")
                return None
        believed = self._member_poses()
        if self.state.frame_truth:
            self._shortcut(rec, "pose_truth")
        if quarter is None:
            g, why = self._carry_grasp(carry, others, believed)
            if g is None:
                self._note(rec, f"re-fix scripted: no grasp of {carry} that carries the sub-assembly ({why})")
                return None
            T_grasp, width = g.T_world_ee, g.width
        else:
            T_grasp, width, why = self._tilt_grasp(carry, members, believed, quarter[0])
            if T_grasp is None:
                self._note(rec, f"re-fix scripted: {why}")
                return None
        arm = self.p.camera_arm
        holder = regrasp.Holder(self.port, arm, regrasp.HoldParams(
            approach=self.p.approach, aside=0.0, free_speed=self.p.free_speed, slow_speed=self.p.insert_speed,
            settle_s=self.p.settle_s))
        self.port.home(self.p.assembly_arm)
        self._unhold()
        self.port.vacuum(False)
        self.port.wait(self.p.settle_s)
        why = holder.grasp(carry, T_grasp, width, believed)
        if why:
            self._note(rec, f"re-fix failed: {why}")
            self.port.home(arm)
            return False
        holder.lift_aside(0.0)
        T_hand = holder.hand_for(carry, T_new @ self.product.part(carry).pose)
        placed = holder.place(T_hand, self.p.approach)
        holder.release()
        self.port.home(arm)
        self.state.rotation, self.state.fixed = R, tuple(fixing_step["fixed_parts"])
        self.state.T_world_product, self.state.frame_truth = T_new, False
        how = "tilted a quarter turn" if quarter is not None else "turned about the vertical"
        self._note(rec, f"re-fixed by the {arm} arm ({how}, held by {carry}"
                        + (f"; {', '.join(others)} held on it by their fits only" if others else "") + ")")
        if not placed:
            self._note(rec, "the hand did not reach its placing pose")
        self.port.vacuum(True)
        self.port.wait(self.p.settle_s)
        held = self.port.vacuum(True)  # what the jig holds once the parts have settled on it
        if carry not in held:
            self._note(rec, f"re-fix failed: the jig does not hold {carry} after the re-fix")
            return False
        return True

    def _tilt_grasp(self, carry: str, members: list[str], believed: dict[str, np.ndarray], axis: np.ndarray
                    ) -> tuple[np.ndarray | None, float, str]:
        """The top-down grasp for a quarter tilt about the horizontal ``axis`` (3,): pads closing along it on
        ``carry``, centred on the footprint, at the height of the sub-assembly's centre of mass (within the
        carrying part, MIN_GRASP_DEPTH below its top at the highest). (grasp (4, 4), width m, '') or (None, 0,
        why)."""
        vc = self._vertices(carry, believed[carry])
        v = np.vstack([self._vertices(m, believed[m])
                       for m in members])
        y = np.asarray(axis, dtype=float)
        u = np.cross([0.0, 0.0, 1.0], y)  # across the pads, horizontal: after the tilt it points up
        width = float(np.ptp(vc @ y))
        if width > asm.GRIPPER_MAX_OPENING:
            return None, 0.0, f"{carry} is {width * 1000:.0f} mm wide along the tilt axis (the stroke: " \
                              f"{asm.GRIPPER_MAX_OPENING * 1000:.0f} mm)"
        half_u = float(np.ptp(v @ u)) / 2
        if half_u < FINGER_HALF_WIDTH + self.p.finger_clearance:
            return None, 0.0, (f"the sub-assembly is {2 * half_u * 1000:.0f} mm across the pads' width: after the tilt "
                               "the fingers would reach the bed")
        masses = [self.product.part(m).resolved_mass for m in members]
        coms = [believed[m][:3, :3] @ self.product.part(m).mesh.center_mass + believed[m][:3, 3] for m in members]
        com = np.average(np.asarray(coms), axis=0, weights=masses)
        z = float(np.clip(com[2], vc[:, 2].min() + MIN_GRASP_DEPTH, vc[:, 2].max() - MIN_GRASP_DEPTH))
        c = (vc @ y).min() + width / 2, (vc @ u).min() + float(np.ptp(vc @ u)) / 2
        T = np.eye(4)
        T[:3, 1], T[:3, 2] = y, [0.0, 0.0, -1.0]
        T[:3, 0] = np.cross(T[:3, 1], T[:3, 2])
        T[:3, 3] = c[0] * y + c[1] * u
        T[2, 3] = z
        return T @ asm.rot_z(np.pi), width, ""

    def _secure(self, rec: StepRecord, gripped: bool = False) -> None:
        """Evacuate the jig under the assembly just placed on it; if the jig cannot hold it in this
        posture (a tall, narrow stance: sim.jig's holding model), the camera arm holds it instead.

        The hold is scripted: a fixed constraint on the base part stands in for the second arm's grasp.
        """
        base = self.state.members[0]
        grip = self._hold_part()
        if not gripped:  # held while the bed jams around it
            self.port.primitive("hold_in_tray", part=grip)
        self.port.wait(0.01)
        self.port.vacuum(True)
        self.port.wait(self.p.settle_s)
        held = self.port.vacuum(True)
        if base in held:
            self.port.primitive("release_from_tray", part=grip)
            self.state.arm_hold = False
        else:
            self._arm_lift(rec, self.p.arm_hold_lift, f"the jig cannot hold {base} in this posture")

    def _arm_lift(self, rec: StepRecord, lift: float, why: str) -> None:
        """The camera arm holds the assembly ``lift`` above the jig, vented (scripted: a fixed constraint
        on the heaviest member). A bed that froze only some members, or pushed on the others, would
        fight the arm's hold and pull fastened parts out of place."""
        if not self.state.arm_hold:  # the camera arm is free until now: it looks at what is picked while it holds
            self._look_ahead(rec)
        grip = self._hold_part()
        self.port.vacuum(False)
        members = list(self.state.members)
        up = asm.translation([0.0, 0.0, lift])
        now = self.port.part_poses(members)
        self.port.primitive("place_all", poses={m: up @ now[m] for m in members}, grip=grip)
        self.port.wait(self.p.settle_s)
        self.state.arm_hold = True
        self.state.arm_hold_part = grip
        rec.arm_hold = True
        self._shortcut(rec, "arm_hold")
        rec.note = (rec.note + "; " if rec.note else "") + (
            f"{why}: the {self.p.camera_arm} arm holds the assembly {lift * 1000:.0f} mm above the jig (scripted)")

    @functools.cached_property
    def _jig_radius(self) -> float:
        return self.port.jig_radius()

    def _protrusion(self, part_id: str, target: np.ndarray) -> float:
        """How far (m) the part at ``target`` reaches into the jig's bed, over the bed's footprint: below
        the assembly's lowest point there, or below the bed's surface when the assembly is held above it
        (Algorithm 1 does not model the bed: a long shaft inserted downwards hits it)."""
        top = self.port.jig_top()
        radius = self._jig_radius

        def over_bed(v: np.ndarray) -> np.ndarray:
            return v[np.linalg.norm(v[:, :2] - top[:2, 3], axis=1) < radius]

        now = self._member_poses()
        low = float(top[2, 3])
        for m in self.state.members:
            v = over_bed(self._vertices(m, now[m]))
            if len(v):
                low = min(low, float(v[:, 2].min()))
        v = over_bed(self._vertices(part_id, target))
        return low - float(v[:, 2].min()) if len(v) else 0.0

    def _hold_part(self, members: list[str] | None = None) -> str:
        """The member the holding arm grasps: the heaviest (the load does not hang on a small part)."""
        return max(members or self.state.members, key=lambda m: self.product.part(m).resolved_mass)

    def _unhold(self) -> None:
        if self.state.arm_hold and self.state.arm_hold_part:
            self.port.primitive("release_from_tray", part=self.state.arm_hold_part)
        self.state.arm_hold, self.state.arm_hold_part = False, None

    def _new_base(self, part_id: str, fixing_step: dict, rec: StepRecord) -> bool:
        """The new part lies on the jig and the sub-assembly is lowered onto it (Table 4.2, Case 2). False when
        the step failed.

        On the physics path (``insertion='skill'``) the arms do it where they can (:meth:`_new_base_by_arms`);
        otherwise the arm puts the new part on the jig and the sub-assembly is parked, turned and lowered by a
        scripted primitive (labelled ``rebase``).
        """
        if self._skill:
            done = self._new_base_by_arms(part_id, fixing_step, rec)
            if done is not None:
                return done
        R = np.asarray(fixing_step["rotation"], dtype=float)
        members = list(self.state.members)
        self._unhold()
        self.port.vacuum(False)
        park = asm.translation([0.0, -0.9, 0.5])  # out of the arms' way
        # lift the sub-assembly clear of the jig and hold it there
        now = self.port.part_poses(members)
        self.port.primitive("place_all", poses={m: park @ now[m] for m in members}, grip=self._hold_part())
        self.state.frame_truth = True  # teleported: where the plan put them is not where they are
        T_wp = asm.mount_pose(self.product, R, [part_id], self.port.jig_top())
        target = asm.part_target(self.product, part_id, T_wp)
        if not self._pick_and_place(part_id, target, rec, join=False):
            self.port.spawn(part_id, self.mesh_files[part_id], asm.translation([0, 0, 0.003]) @ target)
            rec.note = (rec.note + "; " if rec.note else "") + "scripted base loading (not graspable)"
            self._shortcut(rec, "placed")
        self.port.wait(0.5)
        self.port.vacuum(True)
        self.port.wait(self.p.settle_s)
        self._unhold()
        self.port.vacuum(False)
        # measured after venting: freed from the bed's hold, the new base springs back a little (1.4 deg on
        # belt_drive's motor), and the sub-assembly is placed on it as it lies now
        self.port.wait(self.p.settle_s)
        T_wp = self.port.part_pose(part_id) @ np.linalg.inv(self.product.part(part_id).pose)
        parked = self.port.part_poses(members)
        T_sub = parked[members[0]] @ np.linalg.inv(self.product.part(members[0]).pose)
        move = T_wp @ np.linalg.inv(T_sub)  # rigid: the sub-assembly keeps its errors
        # down onto the new base, every member fastened to the hub (the heaviest part)
        self.port.primitive("rebase", part=part_id, poses={m: move @ parked[m] for m in members},
                            grip=self._hold_part([part_id, *members]))
        self.state.members = [part_id, *members]
        self._secure(rec, gripped=True)
        self.state.rotation = R
        self.state.fixed = tuple(fixing_step["fixed_parts"])
        self._refresh_product_frame()
        rec.note = (rec.note + "; " if rec.note else "") + "sub-assembly lowered onto the new base by a scripted primitive"
        self._shortcut(rec, "rebase", "pose_truth")
        return True

    def _unpresent(self, part_id: str) -> None:
        """A part presented and looked at for a pick that is not made: out of the tray again."""
        self._ahead.pop(part_id, None)
        if self._prelocated.pop(part_id, None) is not None:
            self.port.primitive("forget", part=part_id)
            self.port.remove(part_id)

    def _note(self, rec: StepRecord, text: str) -> None:
        rec.note = (rec.note + "; " if rec.note else "") + text

    def _new_base_by_arms(self, part_id: str, fixing_step: dict, rec: StepRecord) -> bool | None:
        """Rebase by the arms (physics path): vent; the camera arm grasps the part that carries the others (the
        sub-assembly's base: the rest sit on it, placed from above) with a planned grasp, lifts it and holds it
        aside; the assembly arm puts the new base on the jig bed, vacuum on; the camera arm lowers the
        sub-assembly onto it with the compliant skill along the vertical (force-limited), opens and retreats.
        The believed poses come from the planned grasp and the fixing plan, never from the simulator.

        None (nothing moved yet, the note says why) when the hands cannot do it: the posture change tilts the
        sub-assembly (one hand grasping from above turns it about the vertical only), or no grasp of the
        carrying part keeps the fingers off the others. Else True when the sub-assembly was seated on the new
        base (by the skill's verdict and the hand's forward kinematics), False when the step failed."""
        from arcell.cell import regrasp

        members = list(self.state.members)
        carry, others = members[0], members[1:]
        R = np.asarray(fixing_step["rotation"], dtype=float)
        jig_top = self.port.jig_top()
        T_wp = asm.mount_pose(self.product, R, [part_id], jig_top, **self._sink())
        turn = regrasp.turn_about_vertical(self.state.T_world_product[:3, :3], T_wp[:3, :3])
        if turn is None:
            tilt = regrasp.tilt_deg(self.state.T_world_product[:3, :3], T_wp[:3, :3])
            self._note(rec, f"rebase scripted: the sub-assembly must tilt {tilt:.0f} deg onto the new base; a hand "
                            "grasping from above turns it about the vertical only (a regrasp through the other arm "
                            "is not done yet)")
            return None
        believed = self._member_poses()
        if self.state.frame_truth:
            self._shortcut(rec, "pose_truth")
        g, why = self._carry_grasp(carry, others, believed, seat=(part_id, T_wp))
        if g is None:
            self._note(rec, f"rebase scripted: no grasp of {carry} that carries the sub-assembly ({why})")
            return None
        target = asm.part_target(self.product, part_id, T_wp)
        if self.locate is not None and self._skill:  # the new base looked at while the camera arm is free
            slot, T_tray = self._present(part_id, target[:3, :3])
            self._prelocated[part_id] = (slot, T_tray, self._believed_pose(part_id, slot, T_tray, rec))
        arm = self.p.camera_arm
        holder = regrasp.Holder(self.port, arm, regrasp.HoldParams(approach=self.p.approach,
                                                                   free_speed=self.p.free_speed,
                                                                   slow_speed=self.p.insert_speed,
                                                                   settle_s=self.p.settle_s,
                                                                   aside=REBASE_ASIDE))
        T_grasp = regrasp.facing(g.T_world_ee, self.port.home_pose(arm))
        self.port.home(self.p.assembly_arm)  # out of the way: the last step may have left it over the jig
        self._unhold()
        self.port.vacuum(False)
        self.port.wait(self.p.settle_s)
        why = holder.grasp(carry, T_grasp, g.width, believed)
        if why:
            self._note(rec, f"rebase failed: {why}")
            self.port.home(arm)
            self._unpresent(part_id)
            return False
        self._note(rec, f"the {arm} arm holds the sub-assembly by {carry}" + (
            f" ({', '.join(others)} resting on it, nothing fastened)" if others else ""))
        away = float(self.port.home_pose(arm)[1, 3] - jig_top[1, 3])
        holder.lift_aside(away)
        if not holder.held():
            self._note(rec, "rebase failed: the sub-assembly slipped out of the hand when lifted")
            holder.release()
            self.port.home(arm)
            self._unpresent(part_id)
            return False
        # the assembly arm puts the new base on the bed (the sub-assembly is not on the jig now)
        self.state.members = []
        self._camera_arm_holds = True
        try:
            if not self._pick_and_place(part_id, target, rec, join=False):
                self.port.spawn(part_id, self.mesh_files[part_id], asm.translation([0, 0, 0.003]) @ target)
                self._note(rec, "scripted base loading (not graspable)")
                self._shortcut(rec, "placed")
        finally:
            self.state.members = members
            self._camera_arm_holds = False
            self._prelocated.pop(part_id, None)
        self.port.home(self.p.assembly_arm)
        self.port.wait(0.5)
        if part_id not in self.port.vacuum(True):
            self._note(rec, "the jig did not take the new base")
        ok = self._lower_onto(holder, part_id, T_wp, members, rec)
        self.port.home(arm)
        self.state.members = [part_id, *members]
        self.state.T_world_product, self.state.frame_truth = T_wp, False
        self.state.rotation = R
        self.state.fixed = tuple(fixing_step["fixed_parts"])
        if abs(turn) > 1e-3:
            self._note(rec, f"turned {np.degrees(turn):.0f} deg about the vertical in the hand")
        return ok

    def _carry_grasp(self, carry: str, others: list[str], believed: dict[str, np.ndarray],
                     seat: tuple[str, np.ndarray] | None = None) -> tuple[asm.Grasp | None, str]:
        """A top-down grasp of ``carry`` where it is believed to be, planned as the seat grasps are
        (:meth:`_grasp_depth_on`): the fingers clear of the ``others`` (the mates beside them) now and, with
        ``seat`` = (new base, its product frame (4, 4)), of the new base where the hand puts the part down.
        None and why when no closing axis does both."""
        v = self._vertices(carry, believed[carry])
        saved = self.state.members, self.state.T_world_product, self.state.frame_truth
        why = ""
        try:
            for axis in (0, 1):
                self.state.members, self.state.T_world_product, self.state.frame_truth = list(others), *saved[1:]
                depth, why = self._grasp_depth_on(carry, believed[carry], axis)
                if depth is None:
                    continue
                g = self._top_grasp(v, depth, axis)
                if seat is None:
                    return g, ""
                base, T_wp = seat
                T_seat = T_wp @ self.product.part(carry).pose
                y_seat = (T_seat @ np.linalg.inv(believed[carry]) @ g.T_world_ee)[:3, 1]  # the fingers' axis there
                self.state.members, self.state.T_world_product, self.state.frame_truth = [base], T_wp, False
                v_seat = self._vertices(carry, T_seat)
                for axis_seat in (0, 1):
                    if abs(float(self._top_grasp(v_seat, depth, axis_seat).T_world_ee[:3, 1] @ y_seat)) < 0.99:
                        continue  # another pair of sides: not the grasp the hand holds
                    d_seat, why = self._grasp_depth_on(carry, T_seat, axis_seat)
                    if d_seat is not None:
                        return self._top_grasp(v, min(depth, d_seat), axis), ""
                why = why or "the fingers' sides at the seat are not the grasp's"
        finally:
            self.state.members, self.state.T_world_product, self.state.frame_truth = saved
        return None, why

    def _lower_onto(self, holder, base: str, T_wp: np.ndarray, members: list[str], rec: StepRecord) -> bool:
        """The held sub-assembly ``members`` down onto ``base`` (on the jig, product frame ``T_wp``) by the
        compliant skill along world -z, the planned entry where the sub-assembly's lowest point meets the highest
        point of the base under its footprint (as :meth:`_entry` plans a part's). Seated when the skill says so
        and the hand stopped within seat_tol_mm of its planned seat; then the hand opens and backs off."""
        from scipy.spatial import ConvexHull

        from arcell.cell.skills import InsertParams

        carry = members[0]
        arm = holder.arm
        Th = holder.hand_for(carry, T_wp @ self.product.part(carry).pose)
        v = np.vstack([self._vertices(m, T_wp @ self.product.part(m).pose) for m in members])
        low = float(v[:, 2].min())
        eq = ConvexHull(v[:, :2]).equations
        saved = self.state.members, self.state.T_world_product, self.state.frame_truth
        self.state.members, self.state.T_world_product, self.state.frame_truth = [base], T_wp, False
        try:
            top = self._mates_top(eq[:, :2], eq[:, 2] - 0.001)
        finally:
            self.state.members, self.state.T_world_product, self.state.frame_truth = saved
        clear = max((top if top is not None else low) - low, self.p.min_entry_depth)
        holder.over(Th, self.p.approach + clear)
        holder.down_to(Th, clear + 0.005)
        res, touched = run_insert(self.port, arm, np.array([Th[0, 3], Th[1, 3], low + clear]), np.array([0.0, 0.0, -1.0]),
                                  float(Th[2, 3] - low), InsertParams(depth=clear, timeout=self.p.insert_timeout_s,
                                                                      seat_force=REBASE_SEAT_FORCE), carry)
        short = float(self.port.ee_pose(arm)[2, 3] - Th[2, 3])
        rec.insertion, rec.seated_depth_mm = res.outcome, round(res.depth * 1000, 2)
        self._note(rec, f"sub-assembly onto {base} by the {arm} arm: insertion {res.outcome}: {res.reason}")
        ok = res.success and abs(short) <= self.p.seat_tol_mm / 1000
        if not ok:
            if short >= 0:
                rec.blocked_by = sorted(touched & {base})
            self._note(rec, f"the hand stopped {short * 1000:.1f} mm above its seat" if short >= 0 else
                       f"the hand went {-short * 1000:.1f} mm past its seat: the sub-assembly slipped in the fingers")
        holder.release()
        self.port.wait(self.p.settle_s)
        if ok:  # scoring (contact query): the sub-assembly rests on the new base
            rec.touching = sorted({base} & {t for m in members for t in self.port.touching(m)})
            ok = bool(rec.touching)
            if not ok:
                self._note(rec, "after release the sub-assembly touches not the new base")
        return ok

    def step(self, index: int, part_id: str, direction: str, fixing_step: dict | None, plan: str = "initial"
             ) -> StepRecord:
        """Assemble one part with the assembly on the jig."""
        t0 = time.monotonic()
        self._index = index
        rec = StepRecord(index=index, part=part_id, direction=direction, arm=self.p.assembly_arm, plan=plan)
        part = self.product.part(part_id)
        placed = False
        if fixing_step is not None:
            rec.fixed_part, rec.posture = fixing_step.get("fixed_part"), fixing_step.get("posture")
            if part_id in fixing_step.get("fixed_parts", ()):
                ok = self._new_base(part_id, fixing_step, rec)
                placed = True
                rec.success = ok and part_id in self._known_parts() and not self._pick_failed
            else:
                R = np.asarray(fixing_step["rotation"], dtype=float)
                if self.state.rotation is None or not np.allclose(R, self.state.rotation, atol=1e-6):
                    if not self._refix(fixing_step, rec):
                        placed = True  # the sub-assembly is not where the step needs it: no insertion
                        rec.success = False
        if not placed:
            if not self._skill or self.state.frame_truth:
                self._refresh_product_frame()
                self._shortcut(rec, "pose_truth")  # the target comes from the base's simulated pose
            target = asm.part_target(self.product, part_id, self.state.T_world_product)
            d_world = self.state.T_world_product[:3, :3] @ asm.direction_vector(direction)
            if part.deformable == "ring":
                self._scripted_place(part_id, target, rec, "deformable ring laid around its pulleys")
            elif d_world[2] > -0.9:
                # the fixing plan turns every motion to point down; one that does not is scripted
                self._scripted_place(part_id, target, rec, f"direction {direction} is not downward in this posture")
            else:
                below = self._protrusion(part_id, target)
                if below > 0.001:
                    self._arm_lift(rec, below + self.p.arm_hold_lift,
                                   f"{part_id} reaches {below * 1000:.0f} mm below the assembly into the bed")
                    self._refresh_product_frame()
                    target = asm.part_target(self.product, part_id, self.state.T_world_product)
                if not self._pick_and_place(part_id, target, rec):
                    self._scripted_place(part_id, target, rec, rec.note or "not graspable")
            if part_id in self._known_parts():
                self.state.members.append(part_id)
        held = self.port.vacuum(True)
        if self.state.members and self.state.members[0] not in held and not self.state.arm_hold:
            rec.note = (rec.note + "; " if rec.note else "") + "the jig lost the assembly: scripted re-fix"
            rec.jig_lost = True
            self._refix({"rotation": self.state.rotation.tolist(), "fixed_parts": list(self.state.fixed),
                         "up": "same"}, rec)
        rec.peak_contact_force_n = self._peak_contact(part_id)
        if part_id in self._known_parts():
            # the arm goes home first: hovering over a tall assembly its wrist links can lean on it
            self.port.home(self.p.assembly_arm)
            # a new base: the error of the sub-assembly put onto it (its first part), not of the base itself
            judged = self.state.members[1] if placed and len(self.state.members) > 1 and \
                self.state.members[0] == part_id else part_id
            rec.position_error_mm, rec.angle_error_deg = self._error_at_rest(judged)
            if rec.success and (rec.position_error_mm > self.p.tolerance_mm or rec.angle_error_deg > self.p.tolerance_deg):
                rec.success = False
                rec.note = (rec.note + "; " if rec.note else "") + "outside 2 mm / 2 deg"
        rec.duration_s = time.monotonic() - t0
        if self.frame:
            rec.frame = self.frame(f"step_{index:02d}_{part_id}")
        return rec

    def scripted_step(self, index: int, part_id: str, why: str) -> StepRecord:
        """Put the part at its place in the assembly by the scripted primitive (spawned there, fastened:
        labelled 'placed'), e.g. to set up a state the arms are not asked to build."""
        rec = StepRecord(index=index, part=part_id, direction="-z", arm=self.p.assembly_arm)
        target = asm.part_target(self.product, part_id, self.state.T_world_product)
        self._scripted_place(part_id, target, rec, why)
        self.state.members.append(part_id)
        return rec

    def _peak_contact(self, part_id: str) -> float | None:
        """The step's peak contact force on the part (watched since it was presented), or None. The watch
        ends here: the cell samples a watched part's contacts every physics step."""
        try:
            return round(float(self.port.peak_contact(part_id, stop=True)), 2)
        except Exception:  # noqa: BLE001 - not watched (a scripted placement) or a port without force sensing
            return None

    def _error_at_rest(self, part_id: str) -> tuple[float, float]:
        """The step's pose error once the assembly has stopped rocking on the soft bed after the
        insertion (re-measured every settle_s until it changes by < 0.05 mm / 0.05 deg, at most rest_s)."""
        e = self.part_error(part_id)
        for _ in range(max(1, int(round(self.p.rest_s / self.p.settle_s)))):
            self.port.wait(self.p.settle_s)
            e2 = self.part_error(part_id)
            if abs(e2[0] - e[0]) < 0.05 and abs(e2[1] - e[1]) < 0.05:
                return e2
            e = e2
        return e

    def _known_parts(self) -> set[str]:
        getter = getattr(self.port, "part_ids", None)
        return set(getter()) if getter else set(self.product.ids)

    def final_errors(self) -> dict[str, tuple[float, float]]:
        """Pose error of every assembled part, measured at the end (parts may move later)."""
        return {m: self.part_error(m) for m in self.state.members}


class PortArm:
    """arcell.cell.skills.ForceArm over a CellPort's arm; also collects the parts ``watched`` touches meanwhile
    (the contact query every ``every`` ticks: what an insertion ran into)."""

    def __init__(self, port: CellPort, arm: str, watched: str | None = None, every: int = 5):
        self.port, self.arm, self.watched, self.every = port, arm, watched, every
        self.touched: set[str] = set()
        self._n = 0

    def ee_pose(self) -> np.ndarray:
        return self.port.ee_pose(self.arm)

    def wrench_world(self) -> np.ndarray:
        return np.asarray(self.port.wrench(self.arm), dtype=float)

    def gripper_width(self) -> float:
        return float(self.port.gripper_width(self.arm))

    def servo(self, T_world_ee: np.ndarray) -> None:
        self.port.servo(self.arm, T_world_ee)

    def wait(self, seconds: float) -> None:
        self.port.wait(seconds)
        self._n += 1
        if self.watched is not None and self._n % self.every == 0:
            self.touched.update(self.port.touching(self.watched))

    def now(self) -> float:
        return float(self.port.sim_time())


def run_insert(port: CellPort, arm: str, entry: np.ndarray, axis: np.ndarray, tip_offset: float, params,
               watched: str | None = None) -> tuple:
    """arcell.cell.skills.insert of the part held by ``arm`` (InsertParams ``params``): (InsertResult, the parts
    ``watched`` touched meanwhile). A port whose arm controller runs the skill itself (``insert``: RosPort, the
    cell_sim node's sim.controller, lock-step with its physics) is handed the goal; otherwise the skill runs here
    on the port's signals, tick by tick (:class:`PortArm`: DirectPort, whose calls step the physics)."""
    own = getattr(port, "insert", None)
    if own is not None:
        res, touched = own(arm, entry, axis, tip_offset, params, watched)
        return res, set(touched)
    from arcell.cell.skills import insert

    watch = PortArm(port, arm, watched)
    return insert(watch, entry, axis, tip_offset, params), watch.touched


class DirectPort:
    """A CellPort over an in-process ``sim.Cell`` (physics stepped by the calls themselves).

    Queries and assembly primitives go through the same ``sim.commands.CommandServer`` the cell_sim
    node serves on ``/cell/command``, so both ports run the same operations.
    """

    def __init__(self, cell):
        from sim.commands import CommandServer  # sim is optional for users of the core

        self.cell = cell
        self.server = CommandServer(cell)

    def _cmd(self, op: str, **kw) -> dict:
        return self.server.handle({"op": op, **kw})

    def spawn(self, part_id, mesh_file, pose, hold=False, join=False, mass=None):
        self._cmd("spawn", part=part_id, mesh=str(mesh_file), pose=pose, hold=hold, join=join,
                  **({} if mass is None else {"mass": float(mass)}))

    def part_poses(self, part_ids):
        poses = self._cmd("part_poses")["poses"]
        return {p: np.asarray(poses[p]) for p in part_ids}

    def remove(self, part_id):
        self.server.part_removed(part_id)
        self.cell.remove_part(part_id)

    def part_ids(self):
        return self.cell.part_ids()

    def part_pose(self, part_id):
        return self.cell.part_pose(part_id)

    def ee_pose(self, arm):
        return self.cell.ee_pose(arm)

    def in_hand(self, arm, part_id):
        return np.asarray(self._cmd("in_hand", arm=arm, part=part_id)["pose"])

    def move(self, arm, T, linear=False, speed=0.1):
        if linear:
            return self.cell.move_arm_linear(arm, T, speed=speed, tol=0.002)
        return self.cell.move_arm_to(arm, T, tol=0.003)

    def gripper(self, arm, closed):
        self.cell.set_gripper(arm, closed)
        self.cell.step(int(0.4 * self.cell.params.physics_hz))
        return self.cell.grasped_part(arm)

    def vacuum(self, on):
        self.cell.set_vacuum(on)
        self.cell.step(int(0.1 * self.cell.params.physics_hz))
        return self.cell.held_parts()

    def primitive(self, op, **kw):
        self._cmd(op, **kw)

    def jig_top(self):
        return self.cell.jig_top_pose()

    def jig_radius(self):
        return float(self.cell.params.jig_radius)

    def tray_slot(self, i):
        return self.cell.tray_slot_pose(i)

    def tray_slots(self):
        return int(self._cmd("tray_slots")["n"])

    def wait(self, seconds):
        self.cell.step(max(1, int(seconds * self.cell.params.physics_hz)))

    def home(self, arm):
        return self.cell.move_arm_to(arm, self.home_pose(arm))

    def home_pose(self, arm):
        return self.cell.fk(arm, self.cell.params.arm_home)

    def watch_contacts(self, part_id):
        self._cmd("watch_contacts", part=part_id)

    def peak_contact(self, part_id, stop=False):
        return float(self._cmd("peak_contact", part=part_id, stop=bool(stop))["force_n"])

    def wrench(self, arm):
        from arcell.cell.skills import CellArm

        return CellArm(self.cell, arm).wrench_world()

    def gripper_width(self, arm):
        return self.cell.gripper_width(arm)

    def servo(self, arm, T):
        self.cell.servo_ee(arm, T)

    def sim_time(self):
        return float(self.cell.time_s)

    def touching(self, part_id):
        return list(self._cmd("touching", part=part_id)["parts"])

    def grasp_model(self):
        return str(self.cell.params.grasp_model)

    # the cameras (arcell.cell.locator): what a real cell's camera drivers and calibration give
    def camera(self, name):
        """(K (3, 3), T_cam (4, 4) world_T_optical) of camera ``name`` now (its calibration, the arm's FK)."""
        return self.cell.camera_model(name).K, self.cell.camera_pose(name)

    def image(self, name):
        """(h, w, 3) uint8 RGB of camera ``name`` now."""
        return self.cell.render(name, mask=False)[0]
