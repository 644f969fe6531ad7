"""The fixing plan's moves done by the arms: one arm holds a sub-assembly by a planned grasp (ROS-free core).

A :class:`Holder` drives one arm through a :class:`arcell.cell.executor.CellPort` (imported by type only):
it grasps a part of the sub-assembly top-down with the planned grasp, lifts it off the vented jig, carries
it, turns it (short joint moves), and sets it back on the bed (:meth:`Holder.place`); the executor lowers it
onto a new base with the compliant skill (:func:`arcell.cell.skills.insert`) on this arm. It knows what a real cell measures: the hand's pose from forward
kinematics, the finger opening, the wrist wrench. Where the sub-assembly is believed to be comes from the
planned grasp (the hand pose at the grasp times the grasp's in-hand pose), never from the simulator's part
poses.

What one two-finger hand grasping from above cannot do is turn a sub-assembly about a horizontal axis
(:func:`turn_about_vertical` says whether a posture change is a turn about the vertical only); the executor
leaves such moves scripted and says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from arcell.cell.assembly import closed_on
from arcell.frames import rot_z, translation

TURN_ATOL = 1e-6  # |R[2, 2] - 1| of the relative turn below this: a turn about the vertical only


@dataclass(frozen=True)
class HoldParams:
    """How the holding arm moves (metres, m/s, seconds)."""

    approach: float = 0.08  # the hand comes down onto the grasp from this far above
    lift: float = 0.12  # lifted this far above where it was grasped, clear of the jig and a new base on it
    aside: float = 0.16  # then carried this far sideways (away from the jig, towards its own base)
    free_speed: float = 0.25
    slow_speed: float = 0.04  # grasp descent, lift off, lowering to the entry
    settle_s: float = 0.25
    turn_step: float = 0.05  # rad: the most the hand turns the held parts in one joint move

    def __post_init__(self):
        for name in ("approach", "lift", "free_speed", "slow_speed", "settle_s", "turn_step"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v}")
        if not (math.isfinite(self.aside) and self.aside >= 0):
            raise ValueError(f"aside must be a finite number >= 0, got {self.aside}")


def turn_about_vertical(R_from: np.ndarray, R_to: np.ndarray) -> float | None:
    """The angle (rad) about the world vertical that turns posture ``R_from`` (3, 3) into ``R_to`` (3, 3), or
    None when the change also tilts the vertical (a turn about a horizontal axis)."""
    E = np.asarray(R_to, dtype=float) @ np.asarray(R_from, dtype=float).T
    if abs(E[2, 2] - 1.0) > TURN_ATOL:
        return None
    return float(math.atan2(E[1, 0], E[0, 0]))


def tilt_deg(R_from: np.ndarray, R_to: np.ndarray) -> float:
    """How far (deg) the change of posture tilts the world vertical."""
    E = np.asarray(R_to, dtype=float) @ np.asarray(R_from, dtype=float).T
    return float(np.degrees(math.atan2(math.hypot(E[0, 2], E[1, 2]), E[2, 2])))


def tilt_axis(R_from: np.ndarray, R_to: np.ndarray) -> tuple[np.ndarray, float] | None:
    """A quarter tilt split as E = Rz(beta) @ Rot(a, 90 deg): (a (3,), beta rad), a the horizontal world axis the
    sub-assembly tips over about, beta the turn about the vertical after it; None unless E tilts the vertical by
    90 deg. The direction u = E^T z (what will point up) lies horizontal and a = u x z."""
    E = np.asarray(R_to, dtype=float) @ np.asarray(R_from, dtype=float).T
    u = E.T @ np.array([0.0, 0.0, 1.0])
    if abs(u[2]) > 1e-6:
        return None
    a = np.cross(u, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    Z = E @ rotation_about(a, math.pi / 2).T
    return a, float(math.atan2(Z[1, 0], Z[0, 0]))


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` rad about the unit ``axis`` (3,) (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


def facing(T_grasp: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """The grasp (4, 4; z down) or the same grasp turned a half turn about its z (the two pads swap), whichever
    keeps the hand's x nearer the reference pose's (the arm's home): the wrist turns less."""
    T = np.asarray(T_grasp, dtype=float)
    flipped = T @ rot_z(math.pi)
    if float(T[:3, 0] @ T_ref[:3, 0]) >= float(flipped[:3, 0] @ T_ref[:3, 0]):
        return T
    return flipped


class Holder:
    """One arm that holds a sub-assembly: grasp, lift aside, bring back, lower, release.

    ``T_ee_part`` maps the grasp frame to each held part (believed, from the planned grasp); the hand's
    pose (forward kinematics) times it is where the executor believes the parts are."""

    def __init__(self, port, arm: str, p: HoldParams = HoldParams()):
        self.port, self.arm, self.p = port, arm, p
        self.T_ee_part: dict[str, np.ndarray] = {}
        self.part: str | None = None  # the part between the fingers
        self.T_grasp: np.ndarray | None = None
        self.width = 0.0  # planned grasp width, m
        self.measured = 0.0

    # ------------------------------------------------------------------ grasp and lift
    def grasp(self, part_id: str, T_grasp: np.ndarray, width: float, believed: dict[str, np.ndarray]) -> str:
        """Come down onto ``T_grasp`` (4, 4) and close on ``part_id`` (planned ``width`` m); ``believed`` the
        held parts' world poses (4, 4) as the executor believes them. '' when the measured finger opening
        says the part is held, else why not (the hand opened again and backed off)."""
        port, arm, p = self.port, self.arm, self.p
        T_grasp = np.asarray(T_grasp, dtype=float)
        pre = translation([0.0, 0.0, p.approach]) @ T_grasp
        port.gripper(arm, False)
        port.move(arm, pre, linear=False, speed=p.free_speed)
        if not port.move(arm, T_grasp, linear=True, speed=p.slow_speed):
            port.move(arm, pre, linear=False, speed=p.free_speed)
            port.move(arm, T_grasp, linear=True, speed=p.slow_speed / 2)
        port.gripper(arm, True)
        self.measured = float(port.gripper_width(arm))
        if not closed_on(self.measured, width):
            port.gripper(arm, False)
            port.move(arm, pre, linear=True, speed=p.free_speed)
            return (f"the {arm} hand closed to {self.measured * 1000:.1f} mm for a {width * 1000:.1f} mm grasp "
                    f"of {part_id}")
        # the in-hand poses from the grasp as planned (the hand as commanded), not from the simulator
        inv = np.linalg.inv(T_grasp)
        self.T_ee_part = {m: inv @ np.asarray(T, dtype=float) for m, T in believed.items()}
        self.part, self.T_grasp, self.width = part_id, T_grasp, float(width)
        return ""

    def held(self) -> bool:
        """The fingers still hold something no wider than the grasp (measured opening)."""
        w = float(self.port.gripper_width(self.arm))
        return closed_on(w, self.width)

    def believed(self) -> dict[str, np.ndarray]:
        """World poses (4, 4) of the held parts from the hand's forward kinematics and the planned grasp."""
        T = self.port.ee_pose(self.arm)
        return {m: T @ X for m, X in self.T_ee_part.items()}

    def lift_aside(self, away_y: float) -> bool:
        """Straight up by ``lift``, then ``aside`` sideways (world y, sign of ``away_y``): clear of the jig."""
        port, arm, p = self.port, self.arm, self.p
        T = port.ee_pose(arm)
        up = translation([0.0, 0.0, p.lift]) @ T
        ok = port.move(arm, up, linear=True, speed=p.slow_speed)
        if p.aside > 0:
            side = translation([0.0, math.copysign(p.aside, away_y), 0.0]) @ up
            ok &= port.move(arm, side, linear=True, speed=p.free_speed / 2)
        port.wait(p.settle_s)
        return bool(ok)

    # ------------------------------------------------------------------ back down
    def hand_for(self, part_id: str, T_world_part: np.ndarray) -> np.ndarray:
        """The grasp-frame pose (4, 4) that puts held ``part_id`` at ``T_world_part`` (4, 4)."""
        return np.asarray(T_world_part, dtype=float) @ np.linalg.inv(self.T_ee_part[part_id])

    def over(self, T_hand: np.ndarray, height: float) -> bool:
        """To ``height`` m above the hand pose ``T_hand`` (joint move), then still."""
        ok = self.port.move(self.arm, translation([0.0, 0.0, height]) @ T_hand, linear=False,
                            speed=self.p.free_speed)
        self.port.wait(self.p.settle_s)
        return bool(ok)

    def down_to(self, T_hand: np.ndarray, height: float) -> bool:
        """Straight down to ``height`` m above ``T_hand``."""
        return bool(self.port.move(self.arm, translation([0.0, 0.0, height]) @ T_hand, linear=True,
                                   speed=self.p.slow_speed))

    def release(self, retreat: float | None = None) -> None:
        """Open the hand and back off by ``retreat`` (default: the approach distance) along its approach axis
        (straight up for a hand pointing down, out sideways for one lying on its side), then up."""
        port, arm = self.port, self.arm
        port.gripper(arm, False)
        T = port.ee_pose(arm)
        d = self.p.approach if retreat is None else retreat
        back = T.copy()
        back[:3, 3] -= T[:3, 2] * d
        port.move(arm, back, linear=True, speed=self.p.free_speed / 2)
        if T[2, 2] > -0.9:  # on its side: clear of the parts, then up
            port.move(arm, translation([0.0, 0.0, d]) @ back, linear=True, speed=self.p.free_speed / 2)
        self.T_ee_part, self.part = {}, None

    def turn_to(self, T_goal: np.ndarray) -> bool:
        """To the hand pose ``T_goal`` (4, 4) by short joint moves, the orientation turned at most ``turn_step`` rad
        per move (slerp) and the position moved in step: one fast joint move swings the held parts out of a
        friction grasp (case in point: peg_cap's cap, dropped from a quarter tilt in one move)."""
        from scipy.spatial.transform import Rotation, Slerp

        T0 = self.port.ee_pose(self.arm)
        T_goal = np.asarray(T_goal, dtype=float)
        angle = float(Rotation.from_matrix(T0[:3, :3].T @ T_goal[:3, :3]).magnitude())
        n = max(1, int(math.ceil(angle / self.p.turn_step)))
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T_goal[:3, :3]])))
        ok = True
        for s in np.linspace(0.0, 1.0, n + 1)[1:]:
            T = np.eye(4)
            T[:3, :3] = slerp([s]).as_matrix()[0]
            T[:3, 3] = (1 - s) * T0[:3, 3] + s * T_goal[:3, 3]
            ok = bool(self.port.move(self.arm, T, linear=False, speed=self.p.slow_speed))
        self.port.wait(self.p.settle_s)
        return ok

    def place(self, T_hand: np.ndarray, above: float) -> bool:
        """The held parts onto the bed: to ``above`` m over ``T_hand`` (4, 4), the wrist turning on the way
        (:meth:`turn_to`), then straight down onto it."""
        ok = self.turn_to(translation([0.0, 0.0, above]) @ np.asarray(T_hand, dtype=float))
        return bool(self.port.move(self.arm, T_hand, linear=True, speed=self.p.slow_speed) and ok)

