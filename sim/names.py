"""Joint and camera names of the simulated cell (same spelling as arcell_msgs_py.names, kept ROS-free)."""

from __future__ import annotations

ARMS = ("left", "right")
ARM_DOF = 7
STAGE_JOINT = "stage_yaw"
CAMERAS = ("hand_eye", "overhead")
HAND_EYE_ARM = "right"


def arm_joint_names(arm: str) -> list[str]:
    """The 7 revolute joint names of one arm, in chain order."""
    return [f"{arm}_panda_joint{i}" for i in range(1, ARM_DOF + 1)]


def finger_joint_names(arm: str) -> list[str]:
    return [f"{arm}_panda_finger_joint1", f"{arm}_panda_finger_joint2"]


def all_joint_names() -> list[str]:
    """Order of Cell.joint_state(): left arm, left fingers, right arm, right fingers, stage."""
    out: list[str] = []
    for arm in ARMS:
        out += arm_joint_names(arm) + finger_joint_names(arm)
    return out + [STAGE_JOINT]
