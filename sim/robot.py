"""The dual-arm robot: two pybullet_data Franka Pandas on a shared base, joint position control."""

from __future__ import annotations

import hashlib
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet_data

from sim.names import arm_joint_names, finger_joint_names

FINGER_OPEN = 0.04
EE_LINK = "panda_grasptarget"
HAND_LINK = "panda_hand"


# Box pads standing in for each finger's collision mesh (finger link frame, +y towards the finger's back; the
# right finger's mesh is turned half a turn about z in the URDF, so its boxes mirror y): the mesh's convex hull
# slants from 2.5 mm off the closing plane at its root to 0 at the 18 mm tall fingertip. (centre, size) in m.
FINGER_BOXES = (((0.0, 0.0142, 0.018), (0.021, 0.0236, 0.036)),  # root: z 0-36 mm, y 2.5-26 mm
                ((0.0, 0.0085, 0.045), (0.018, 0.017, 0.018)))  # pad: z 36-54 mm, y 0-17 mm, 18 mm wide


def _finger_boxes(mirror: bool) -> str:
    out = []
    for (x, y, z), (sx, sy, sz) in FINGER_BOXES:
        out.append(f'<collision><origin rpy="0 0 0" xyz="{x} {-y if mirror else y} {z}"/>'
                   f'<geometry><box size="{sx} {sy} {sz}"/></geometry></collision>')
    return "".join(out)


def panda_urdf(visual: str = "light", pads: bool = False) -> str:
    """Path of the Panda URDF; 'light' swaps the 10 MB visual meshes for the collision meshes.

    The light variant renders ~4x faster (triangle count dominates TinyRenderer/EGL cost here). ``pads``
    replaces each finger's collision mesh by boxes (FINGER_BOXES): a flat pad face. Variants are
    written once per machine to the temp dir, pointing at pybullet_data by absolute path.
    """
    src = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    if visual == "full" and not pads:
        return str(src)
    text = src.read_text()
    if pads:
        text = _pads(text)
    if visual != "full":
        text = text.replace("package://meshes/visual/", "package://meshes/collision/")
    text = text.replace("package://", f"{src.parent}/")
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    out = Path(tempfile.gettempdir()) / f"arcell_panda_light_{digest}.urdf"
    if not out.exists():
        tmp = out.with_suffix(f".{np.random.randint(1 << 30)}.tmp")
        tmp.write_text(text)
        tmp.replace(out)  # atomic: parallel cells may race here
    return str(out)


def _pads(text: str) -> str:
    """The URDF text with the two fingers' <collision> elements replaced by FINGER_BOXES."""
    import re

    for link, mirror in (("panda_leftfinger", False), ("panda_rightfinger", True)):
        start = text.index(f'<link name="{link}">')
        end = text.index("</link>", start)
        body = re.sub(r"<collision>.*?</collision>", "", text[start:end], flags=re.S)
        text = text[:start] + body + _finger_boxes(mirror) + text[end:]
    return text


@dataclass
class Arm:
    """Indices of one loaded Panda. joints: 7 arm joint indices; fingers: 2 finger joint indices."""

    name: str
    body: int
    joints: list[int]
    fingers: list[int]
    ee_link: int
    hand_link: int
    finger_links: list[int]
    lower: np.ndarray
    upper: np.ndarray

    @property
    def joint_names(self) -> list[str]:
        return arm_joint_names(self.name)

    @property
    def finger_names(self) -> list[str]:
        return finger_joint_names(self.name)


def load_arm(client, name: str, base_xyz, base_yaw: float, visual: str, finger_friction: float = 1.2,
             finger_spinning_friction: float = 0.01, pads: bool = False) -> Arm:
    """Load one Panda (fixed base, self-collision off between neighbours; ``pads``: box finger pads)."""
    orn = client.getQuaternionFromEuler([0.0, 0.0, base_yaw])
    body = client.loadURDF(panda_urdf(visual, pads), list(base_xyz), orn, useFixedBase=True,
                           flags=client.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT)
    by_joint, by_link = {}, {}
    for j in range(client.getNumJoints(body)):
        info = client.getJointInfo(body, j)
        by_joint[info[1].decode()] = j
        by_link[info[12].decode()] = j
    joints = [by_joint[f"panda_joint{i}"] for i in range(1, 8)]
    fingers = [by_joint["panda_finger_joint1"], by_joint["panda_finger_joint2"]]
    lower = np.array([client.getJointInfo(body, j)[8] for j in joints])
    upper = np.array([client.getJointInfo(body, j)[9] for j in joints])
    for j in range(client.getNumJoints(body)):
        client.changeDynamics(body, j, linearDamping=0.0, angularDamping=0.0)
    for f in fingers:
        client.changeDynamics(body, f, lateralFriction=finger_friction, spinningFriction=finger_spinning_friction)
    return Arm(name, body, joints, fingers, by_link[EE_LINK], by_link[HAND_LINK],
               [by_link["panda_leftfinger"], by_link["panda_rightfinger"]], lower, upper)
