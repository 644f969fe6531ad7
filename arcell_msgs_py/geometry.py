"""geometry_msgs conversions: 4x4 homogeneous poses <-> Pose / PoseStamped / PoseArray / Transform; (6,) wrenches <-> WrenchStamped."""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import (
    Point,
    Pose,
    PoseArray,
    PoseStamped,
    Quaternion,
    Transform,
    Vector3,
    Wrench,
    WrenchStamped,
)
from std_msgs.msg import Header

from arcell.frames import as_pose, matrix_from_quat, quat_from_matrix


def _as_matrix(T) -> np.ndarray:
    return as_pose(T, "pose", rotation=False)


def pose_to_msg(T) -> Pose:
    T = _as_matrix(T)
    q = quat_from_matrix(T[:3, :3])
    return Pose(
        position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
    )


def pose_from_msg(msg: Pose) -> np.ndarray:
    q = [msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w]
    if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
        raise ValueError("pose orientation is not a valid quaternion")
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(q)
    T[:3, 3] = [msg.position.x, msg.position.y, msg.position.z]
    return T


def pose_stamped_to_msg(T, header: Header) -> PoseStamped:
    return PoseStamped(header=header, pose=pose_to_msg(T))


def pose_stamped_from_msg(msg: PoseStamped) -> np.ndarray:
    return pose_from_msg(msg.pose)


def pose_array_to_msg(poses, header: Header) -> PoseArray:
    """poses : (n, 4, 4) float or a sequence of (4, 4)."""
    return PoseArray(header=header, poses=[pose_to_msg(T) for T in poses])


def pose_array_from_msg(msg: PoseArray) -> np.ndarray:
    """(n, 4, 4) float."""
    if not msg.poses:
        return np.zeros((0, 4, 4))
    return np.stack([pose_from_msg(p) for p in msg.poses])


def transform_to_msg(T) -> Transform:
    p = pose_to_msg(T)
    return Transform(
        translation=Vector3(x=p.position.x, y=p.position.y, z=p.position.z), rotation=p.orientation
    )


def transform_from_msg(msg: Transform) -> np.ndarray:
    return pose_from_msg(
        Pose(
            position=Point(x=msg.translation.x, y=msg.translation.y, z=msg.translation.z),
            orientation=msg.rotation,
        )
    )


def wrench_to_msg(w, header: Header) -> WrenchStamped:
    """(6,) [fx, fy, fz, tx, ty, tz] N, N*m in header.frame_id -> WrenchStamped (ValueError unless 6 finite numbers)."""
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (6,) or not np.all(np.isfinite(w)):
        raise ValueError(f"a wrench is 6 finite numbers, got shape {w.shape}")
    return WrenchStamped(header=header, wrench=Wrench(force=Vector3(x=float(w[0]), y=float(w[1]), z=float(w[2])),
                                                      torque=Vector3(x=float(w[3]), y=float(w[4]), z=float(w[5]))))


def wrench_from_msg(msg: WrenchStamped) -> np.ndarray:
    """WrenchStamped -> (6,) [fx, fy, fz, tx, ty, tz]."""
    f, t = msg.wrench.force, msg.wrench.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z], dtype=np.float64)
