"""Assembly primitives of the simulated cell: kitting-tray holders, joining the assembly, fastening.

Why these exist: PyBullet collides dynamic bodies through their convex hulls, which fill every
hole, so a pin cannot physically enter a bore. The sequence planner has already verified each
insertion on the exact meshes (and the executor re-checks it), so a part that joins the assembly
stops colliding with the parts already in it; when it arrives it is fastened to the base part
with a fixed constraint, standing in for the screw, press fit or nut that holds it in the real
cell. Parts wait in the tray in holders (a fixed constraint to the world, like a kitting tray's
pocket) so that parts with unstable resting poses are presented in their assembly orientation.
"""

from __future__ import annotations

import logging

import numpy as np
import pybullet as p

from sim.cell import Cell, pose_from_pq, pq_from_pose

log = logging.getLogger(__name__)

_HOLDER_FORCE = 2.0e3
_FASTEN_FORCE = 5.0e4
_ERP = 0.9  # error reduction of the fixed constraints: the default lets a loaded assembly creep


class Assembly:
    """Book-keeping of holders, joined parts and fasteners for one Cell."""

    def __init__(self, cell: Cell):
        self.cell = cell
        self.holders: dict[str, int] = {}
        self.members: list[str] = []  # parts in the assembly, base first
        self.fasteners: dict[str, int] = {}

    # --- tray holders ---
    def hold_in_tray(self, part_id: str) -> None:
        """Fix the part where it is (a kitting-tray holder)."""
        c = self.cell.client
        body = self.cell.body_id(part_id)
        pos, quat = c.getBasePositionAndOrientation(body)
        cid = c.createConstraint(body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                                 childFrameOrientation=quat)
        c.changeConstraint(cid, maxForce=_HOLDER_FORCE, erp=_ERP)
        self.holders[part_id] = cid

    def release_from_tray(self, part_id: str) -> None:
        cid = self.holders.pop(part_id, None)
        if cid is not None:
            self.cell.client.removeConstraint(cid)

    # --- joining and fastening ---
    def set_base(self, part_id: str) -> None:
        """The part the assembly is built on (it lies on the jig)."""
        self.cell.body_id(part_id)
        if part_id in self.members:
            self.members.remove(part_id)
        self.members.insert(0, part_id)

    def join(self, part_id: str) -> None:
        """From now on the part does not collide with the assembly's parts (see module doc)."""
        c = self.cell.client
        body = self.cell.body_id(part_id)
        for other in self.members:
            if other != part_id:
                c.setCollisionFilterPair(body, self.cell.body_id(other), -1, -1, 0)
        if part_id not in self.members:
            self.members.append(part_id)

    def fasten(self, part_id: str, to_id: str | None = None) -> None:
        """Fix the part to ``to_id`` (default: the hub, the heaviest member) at their current relative pose."""
        c = self.cell.client
        if to_id is None:
            hub = self.hub()
            to_id = hub if hub != part_id else self.members[0]
        a, b = self.cell.body_id(to_id), self.cell.body_id(part_id)
        Ta = pose_from_pq(*c.getBasePositionAndOrientation(a))
        Tb = pose_from_pq(*c.getBasePositionAndOrientation(b))
        pos, quat = pq_from_pose(np.linalg.inv(Ta) @ Tb)
        cid = c.createConstraint(a, -1, b, -1, p.JOINT_FIXED, [0, 0, 0], pos, [0, 0, 0],
                                 parentFrameOrientation=quat)
        c.changeConstraint(cid, maxForce=_FASTEN_FORCE, erp=_ERP)
        self.fasteners[part_id] = cid
        self.join(part_id)

    def rebase(self, new_base: str, poses: dict) -> None:
        """In one go (no physics step between): teleport the assembly's parts to ``poses`` {id: 4x4},
        make ``new_base`` (already lying on the jig) the base and fasten every part straight to the hub.

        What the executor needs when a sub-assembly is lowered onto a new base part (Table 4.2, Case 2).
        """
        self.cell.body_id(new_base)
        for pid, T in poses.items():
            self.release_from_tray(pid)
            self.cell.set_part_pose(pid, T)
        self.join(new_base)
        self.set_base(new_base)
        hub = self.hub()
        self.unfasten(hub)
        for pid in self.members:
            if pid != hub:
                self.unfasten(pid)
                self.fasten(pid, hub)

    def hub(self) -> str:
        """The part every other is fastened to: the heaviest (a star on a small part would sag)."""
        return max(self.members, key=self.cell.part_mass)

    def set_arm_contact(self, arm: str, enabled: bool) -> None:
        """Let the arm's hand and fingers pass through the assembly's parts (or collide again).

        Used for the last centimetres of an insertion, where real fingers would sit in a
        chamfer or a screwdriver bit would take over; the planner checked the part's path.
        """
        c = self.cell.client
        a = self.cell.arms[arm]
        links = [a.hand_link, *a.finger_links]
        for other in self.members:
            body = self.cell.body_id(other)
            for link in links:
                c.setCollisionFilterPair(a.body, body, link, -1, int(enabled))

    def settle_grip(self, arm: str) -> None:
        """Once the grasp constraint holds the part, the fingers stop pushing on it (no jitter)."""
        part_id = self.cell.grasped_part(arm)
        if part_id is None:
            return
        c = self.cell.client
        a = self.cell.arms[arm]
        body = self.cell.body_id(part_id)
        for link in a.finger_links:
            c.setCollisionFilterPair(a.body, body, link, -1, 0)

    def unsettle_grip(self, arm: str, part_id: str) -> None:
        c = self.cell.client
        a = self.cell.arms[arm]
        body = self.cell.body_id(part_id)
        for link in a.finger_links:
            c.setCollisionFilterPair(a.body, body, link, -1, 1)

    def unfasten(self, part_id: str) -> None:
        cid = self.fasteners.pop(part_id, None)
        if cid is not None:
            self.cell.client.removeConstraint(cid)

    def forget(self, part_id: str) -> None:
        """A part removed from the cell."""
        self.release_from_tray(part_id)
        self.unfasten(part_id)
        if part_id in self.members:
            self.members.remove(part_id)
