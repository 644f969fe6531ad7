"""geometry_msgs conversions: 4x4 homogeneous poses <-> Pose / PoseStamped / PoseArray / Transform."""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, Pose, PoseArray, PoseStamped, Quaternion, Transform, Vector3
from std_msgs.msg import Header


def _as_matrix(T) -> np.ndarray:
    T = np.asanyarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"pose must be (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("pose contains NaN or inf")
    return T


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) unit quaternion of a (3, 3) rotation matrix, w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def matrix_from_quat(q) -> np.ndarray:
    """(3, 3) rotation of an (x, y, z, w) quaternion (normalised here)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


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
