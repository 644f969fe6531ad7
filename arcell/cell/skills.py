"""A general compliant insertion skill: guarded approach, stop on force, spiral search, push to seat.

ROS-free and simulator-free: it sees the arm through :class:`ForceArm`, which offers only what a real
cell measures (the end-effector pose from joint states and forward kinematics, the wrist wrench, the
gripper width) and one command, a streamed end-effector target (a servo loop on position-controlled
joints). Compliance is an admittance law on that target: along the insertion axis the target moves so
the measured contact force tracks a set force; across it the target yields to lateral force.

The skill never learns where the hole really is, nor the true in-hand pose of the part: it is given the
planned axis and the planned point where the part's tip should meet the hole's entry, both in world
frame, and an estimate of the tip offset below the end effector. Its verdict is from what it measured
(depth travelled below the first contact, force at the end); scoring against the simulator's truth is
the caller's business (bench/insert.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


class ForceArm(Protocol):
    """What the skill may read and command (world frame, metres, newtons, seconds)."""

    def ee_pose(self) -> np.ndarray:
        """(4, 4) measured end-effector pose (forward kinematics of the joint states)."""

    def wrench_world(self) -> np.ndarray:
        """(6,) measured wrench on the hand in world axes [f (3,), torque (3,) about the end effector]."""

    def gripper_width(self) -> float:
        """measured finger opening, m."""

    def servo(self, T_world_ee: np.ndarray) -> None:
        """stream one end-effector target."""

    def wait(self, seconds: float) -> None:
        """let time pass (the physics runs, or the real controller)."""

    def now(self) -> float:
        """seconds on the cell's clock."""


@dataclass(frozen=True)
class InsertParams:
    """How the skill moves and what it tolerates. Forces N, lengths m, speeds m/s, times s."""

    approach_speed: float = 0.01  # guarded approach along the axis
    approach_overrun: float = 0.01  # no contact this far past the planned entry: nothing there, abort
    contact_force: float = 3.0  # axial force that says the part touched something
    search_force: float = 3.0  # axial force held during the search
    seat_force: float = 12.0  # axial force pushing the part home
    seat_speed: float = 0.01  # m/s at most while pushing home
    max_force: float = 30.0  # axial force that says jammed (abort)
    spiral_pitch: float = 0.0006  # m per turn: at most twice the radius within which the tip dips drop_detect
    # into the opening (a lead-in chamfer plus half the clearance, less drop_detect)
    spiral_speed: float = 0.006  # m/s along the spiral path
    search_radius: float = 0.0035  # m, how far from the planned entry the search looks (in-hand + planning error)
    drop_detect: float = 0.00015  # m below the contact height: the tip has found the opening
    depth: float = 0.015  # m the part must travel below the entry to be seated
    depth_tol: float = 0.0015  # m short of depth still counts as seated
    shallow: float = 0.0025  # m: a push that stalls above this depth had dipped over an edge (search on)
    retries: int = 3  # shallow stalls the search goes on after; one more: the part does not fit
    settle_time: float = 0.5  # s without progress: the part stopped
    k_axial: float = 0.004  # m/s of target motion per N of axial force error
    k_lateral: float = 0.002  # m/s of target motion per N of lateral force
    dt: float = 0.004  # s per control tick
    timeout: float = 30.0  # s for the whole skill
    min_width: float = 0.001  # m: fingers closer than this hold nothing

    def __post_init__(self):
        for name in ("approach_speed", "contact_force", "search_force", "seat_force", "max_force", "spiral_pitch",
                     "spiral_speed", "search_radius", "drop_detect", "depth", "settle_time", "k_axial", "dt", "seat_speed",
                     "timeout"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v}")
        if not self.contact_force < self.max_force or not self.seat_force < self.max_force:
            raise ValueError("contact_force and seat_force must be below max_force")


@dataclass
class InsertResult:
    """What the skill did and measured. ``outcome``: 'seated'; 'jammed' (over max_force, or stalled under
    seat_force short of the depth); 'no_contact' (nothing met along the axis); 'not_found' (search radius
    exhausted); 'not_held' (the fingers are closed on nothing); 'timeout'."""

    outcome: str
    reason: str
    depth: float = 0.0  # m travelled below the first contact
    peak_force: float = 0.0  # N, largest measured force magnitude
    duration: float = 0.0  # s on the cell's clock
    contact_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # where the entry was found, vs the plan
    phases: dict = field(default_factory=dict)  # phase -> seconds

    @property
    def success(self) -> bool:
        return self.outcome == "seated"


def spiral_offset(s: float, pitch: float) -> np.ndarray:
    """(2,) point of an Archimedean spiral r = pitch * theta / 2pi at path length s from its centre."""
    # arc length of r = b*theta is ~ b*theta^2/2 once past the first turn; exact enough for coverage
    b = pitch / (2 * math.pi)
    theta = math.sqrt(2.0 * max(s, 0.0) / b)
    r = b * theta
    return np.array([r * math.cos(theta), r * math.sin(theta)])


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (3,) across the unit axis (3,)."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, ref)
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


class _Loop:
    """Shared state of one run: the streamed target, the force watch, the clock."""

    def __init__(self, arm: ForceArm, axis: np.ndarray, p: InsertParams):
        self.arm, self.axis, self.p = arm, axis, p
        self.T = arm.ee_pose().copy()  # the streamed target; orientation held at the start's
        self.bias = np.asarray(arm.wrench_world(), float)[:3]  # tare: the held part's weight
        self.t0 = arm.now()
        self.peak = 0.0

    def force(self) -> np.ndarray:
        f = np.asarray(self.arm.wrench_world(), float)[:3] - self.bias
        self.peak = max(self.peak, float(np.linalg.norm(f)))
        return f

    def axial(self, f: np.ndarray) -> float:
        """Force resisting motion along the axis (positive when pushing against something)."""
        return float(-f @ self.axis)

    def tick(self, move: np.ndarray) -> None:
        self.T[:3, 3] += move
        self.arm.servo(self.T)
        self.arm.wait(self.p.dt)

    def pos(self) -> np.ndarray:
        return self.arm.ee_pose()[:3, 3]

    def elapsed(self) -> float:
        return self.arm.now() - self.t0


def insert(arm: ForceArm, entry: np.ndarray, axis: np.ndarray, tip_offset: float,
           p: InsertParams = InsertParams()) -> InsertResult:
    """Insert the held part along ``axis`` (3,) (unit, world; the direction of motion) into the opening
    whose entry point is planned at ``entry`` (3,) world, the part's tip being ``tip_offset`` m ahead of
    the end effector along the axis (the nominal in-hand pose). The arm should be still, with the part
    aligned to the axis and its tip short of the entry; ValueError on bad arguments."""
    axis = np.asarray(axis, float)
    entry = np.asarray(entry, float)
    if axis.shape != (3,) or entry.shape != (3,) or not (np.all(np.isfinite(axis)) and np.all(np.isfinite(entry))):
        raise ValueError("entry and axis must be 3 finite numbers each")
    if not np.linalg.norm(axis) > 1e-9:
        raise ValueError("axis must not be zero")
    axis = axis / np.linalg.norm(axis)
    u, v = _frame(axis)
    L = _Loop(arm, axis, p)
    phases: dict = {}
    width = float(arm.gripper_width())
    if width < p.min_width:
        return InsertResult("not_held", f"the fingers are {width * 1e3:.2f} mm apart: they hold nothing")

    def done(outcome: str, reason: str, depth: float = 0.0, offset=np.zeros(3)) -> InsertResult:
        return InsertResult(outcome, reason, float(depth), L.peak, L.elapsed(), np.asarray(offset), phases)

    # 1. guarded approach: along the axis until the force says contact
    start_tip = L.pos() + axis * tip_offset
    to_go = float((entry - start_tip) @ axis)
    limit = to_go + p.depth + p.approach_overrun  # the part may slide straight in, down to the seat
    travelled = 0.0
    t_phase = L.elapsed()
    while True:
        f = L.force()
        if L.axial(f) > p.contact_force:
            break
        if travelled > limit:
            phases["approach"] = L.elapsed() - t_phase
            return done("no_contact", f"no contact within {limit * 1e3:.1f} mm along the axis")
        if L.elapsed() > p.timeout:
            return done("timeout", "approach timed out")
        step = p.approach_speed * p.dt
        travelled += step
        L.tick(axis * step)
    phases["approach"] = L.elapsed() - t_phase
    contact = L.pos()
    h0 = float(contact @ axis)  # height (along the axis) of the first contact
    already_in = travelled - to_go > p.drop_detect  # the contact is below the planned entry: the part went in
    if already_in:
        h0 -= travelled - to_go  # depth is counted from the planned entry
    # 2-3. spiral search under a held axial force until the tip drops into the opening, then push to
    # seat. A push that stalls shallow had the tip dipped over an edge, not into the opening: lift back to
    # the contact height and search on; after `retries` of them the part does not fit.
    centre = L.T[:3, 3].copy()
    s = 0.0
    found = already_in
    offset = np.zeros(3)
    stalls: list[np.ndarray] = []  # where pushes stalled shallow, across the axis
    while True:
        t_phase = L.elapsed()
        while not found:
            f = L.force()
            fa = L.axial(f)
            if fa > p.max_force:
                phases["search"] = phases.get("search", 0.0) + L.elapsed() - t_phase
                return done("jammed", f"force {fa:.1f} N over the limit during the search", float(L.pos() @ axis) - h0)
            if float(L.pos() @ axis) - h0 > p.drop_detect:
                break
            s += p.spiral_speed * p.dt
            d = spiral_offset(s, p.spiral_pitch)
            if np.linalg.norm(d) > p.search_radius:
                phases["search"] = phases.get("search", 0.0) + L.elapsed() - t_phase
                return done("not_found", f"no opening within {p.search_radius * 1e3:.1f} mm of the planned entry "
                            f"(force held {p.search_force:g} N, {len(stalls)} false drops)")
            if L.elapsed() > p.timeout:
                return done("timeout", "search timed out")
            lateral = centre + d[0] * u + d[1] * v
            along = float(L.T[:3, 3] @ axis) + p.k_axial * (p.search_force - fa) * p.dt
            L.T[:3, 3] = lateral - axis * float(lateral @ axis) + axis * along
            L.tick(np.zeros(3))
        phases["search"] = phases.get("search", 0.0) + L.elapsed() - t_phase
        offset = L.pos() - contact
        t_phase = L.elapsed()
        depth = _seat(L, h0)
        phases["seat"] = phases.get("seat", 0.0) + L.elapsed() - t_phase
        if isinstance(depth, InsertResult):
            depth.phases, depth.contact_offset = phases, offset
            return depth
        if depth >= p.shallow:
            break
        if len(stalls) >= p.retries:
            break
        stalls.append(L.pos() - (L.pos() @ axis) * axis)
        found = False
        # search on from half a turn further along the spiral, away from the rim it stalled on
        s += math.pi * float(np.linalg.norm(spiral_offset(s, p.spiral_pitch)))
        # back up over the spiral's last point, just above the contact height
        for _ in range(int(0.15 / p.dt)):
            L.tick(-axis * (float(L.T[:3, 3] @ axis) - h0 + p.drop_detect) * 0.1)
    # back off to zero force so the part is left resting, not pressed
    for _ in range(int(0.1 / p.dt)):
        L.tick(-axis * p.k_axial * max(L.axial(L.force()), 0.0) * p.dt)
    if depth < p.depth - p.depth_tol:
        return done("jammed", f"stalled at depth {depth * 1e3:.1f} mm of {p.depth * 1e3:.1f} mm: {p.seat_force:g} N "
                    f"does not push it further ({len(stalls)} earlier shallow stalls)", depth, offset)
    return done("seated", f"seated at depth {depth * 1e3:.1f} mm", depth, offset)


def _seat(L: _Loop, h0: float) -> float | InsertResult:
    """Push along the axis at seat_force, yielding across it, until the part stops: the depth reached
    (m below h0), or a 'jammed' / 'timeout' result."""
    p, axis = L.p, L.axis
    best, t_best = float(L.pos() @ axis) - h0, L.elapsed()
    while True:
        f = L.force()
        fa = L.axial(f)
        depth = float(L.pos() @ axis) - h0
        if fa > p.max_force:
            if depth >= p.depth - p.depth_tol:  # the part hit the bottom of its seat
                return depth
            return InsertResult("jammed", f"force {fa:.1f} N over the limit at depth {depth * 1e3:.1f} mm "
                                f"of {p.depth * 1e3:.1f} mm", depth, L.peak, L.elapsed())
        if depth > best + 1e-4:
            best, t_best = depth, L.elapsed()
        elif L.elapsed() - t_best > p.settle_time:
            return depth
        if L.elapsed() > p.timeout:
            return InsertResult("timeout", f"seating timed out at depth {depth * 1e3:.1f} mm", depth, L.peak,
                                L.elapsed())
        lateral = (f - (f @ axis) * axis) * p.k_lateral * p.dt  # yield to the walls: move as they push
        # the admittance speed is capped: a part that drops free must not hit what is below it hard
        speed = min(p.k_axial * (p.seat_force - fa), p.seat_speed)
        L.tick(axis * speed * p.dt + lateral)


class CellArm:
    """:class:`ForceArm` over a simulated cell (sim.cell.Cell, passed in: this module imports no simulator).

    Reads only the measured signals (FK pose, contact wrench, finger joints); commands the servo target.
    """

    def __init__(self, cell, arm: str):
        self.cell, self.arm = cell, arm

    def ee_pose(self) -> np.ndarray:
        return self.cell.ee_pose(self.arm)

    def wrench_world(self) -> np.ndarray:
        """The wrist wrench in world axes, torque about the end effector."""
        w = self.cell.wrench_world(self.arm)
        lever = self.cell.ee_pose(self.arm)[:3, 3] - self.cell.hand_pose(self.arm)[:3, 3]
        return np.concatenate([w[:3], w[3:] - np.cross(lever, w[:3])])

    def gripper_width(self) -> float:
        return self.cell.gripper_width(self.arm)

    def servo(self, T_world_ee: np.ndarray) -> None:
        self.cell.servo_ee(self.arm, T_world_ee)

    def wait(self, seconds: float) -> None:
        self.cell.step(max(1, int(round(seconds * self.cell.params.physics_hz))))

    def now(self) -> float:
        return self.cell.time_s
