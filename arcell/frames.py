"""Frames, directions and poses: the one ROS-free vocabulary every layer of arcell uses.

Poses are (4, 4) float64 homogeneous matrices; rotations (3, 3); quaternions (x, y, z, w), the
order of geometry_msgs/Quaternion and scipy. Directions are the six product axes of the
dissertation ('+x', '-x', '+y', '-y', '+z', '-z', in Eq 4.2's order); '-z' = downwards.

Angles are computed with formulas that keep their precision everywhere: the angle of a rotation
is ``2 atan2(|v|, |w|)`` of its quaternion and the angle between two vectors ``atan2(|a x b|, a . b)``.
``arccos`` of a cosine near 1 loses half the digits (``arccos(1 - eps)`` is already 1.2e-6 deg), so
a tolerance below that would depend on the rounding of one machine's arithmetic.
"""

from __future__ import annotations

import math

import numpy as np

DIRECTIONS: tuple[str, ...] = ("+x", "-x", "+y", "-y", "+z", "-z")
"""The six axis directions, in the order of Eq 4.2 (and of every (6, ...) array in arcell)."""

AXES: dict[str, np.ndarray] = {
    "+x": np.array([1.0, 0.0, 0.0]), "-x": np.array([-1.0, 0.0, 0.0]),
    "+y": np.array([0.0, 1.0, 0.0]), "-y": np.array([0.0, -1.0, 0.0]),
    "+z": np.array([0.0, 0.0, 1.0]), "-z": np.array([0.0, 0.0, -1.0]),
}
for _v in AXES.values():
    _v.setflags(write=False)
_INDEX = {d: n for n, d in enumerate(DIRECTIONS)}

ROTATION_ATOL = 1e-5
"""How far ``R Rᵀ`` may be from the identity for :func:`as_pose` to accept R as a rotation: poses
arrive as float32 from some tools and as 6-digit text from others (1e-6 relative per entry)."""


def check_direction(d: str) -> str:
    """``d`` itself when it is one of :data:`DIRECTIONS`, else ValueError naming the valid ones."""
    if d not in _INDEX:
        raise ValueError(f"unknown direction {d!r}; one of {', '.join(DIRECTIONS)}")
    return d


def direction_index(d: str) -> int:
    """Position of ``d`` in :data:`DIRECTIONS`."""
    return _INDEX[check_direction(d)]


def direction_vector(d: str) -> np.ndarray:
    """(3,) unit vector of direction ``d`` (a fresh, writable copy)."""
    return AXES[check_direction(d)].copy()


def opposite(d: str) -> str:
    """'-z' for '+z' and so on."""
    check_direction(d)
    return ("-" if d[0] == "+" else "+") + d[1]


def as_pose(T, name: str = "pose", rotation: bool = True) -> np.ndarray:
    """``T`` as a (4, 4) float64 pose; ValueError naming ``name`` and the problem.

    Strict: finite, shape (4, 4), last row (0, 0, 0, 1) and, with ``rotation``, a proper rotation
    block (``R Rᵀ = I`` within :data:`ROTATION_ATOL`, ``det R > 0``).
    """
    T = np.asanyarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or inf")
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=ROTATION_ATOL):
        raise ValueError(f"{name} last row must be (0, 0, 0, 1), got {T[3].tolist()}")
    if rotation:
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=ROTATION_ATOL) or np.linalg.det(R) <= 0:
            raise ValueError(f"{name} rotation block is not a rotation")
    return T


def translation(xyz) -> np.ndarray:
    """(4, 4) pure translation by ``xyz`` (3,)."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(xyz, dtype=np.float64).reshape(3)
    return T


def rot_z(yaw: float) -> np.ndarray:
    """(4, 4) rotation by ``yaw`` radians about +z."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def quat_from_matrix(R) -> np.ndarray:
    """(x, y, z, w) unit quaternion of a (3, 3) rotation matrix, w >= 0 (Shepperd's branches)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def matrix_from_quat(q) -> np.ndarray:
    """(3, 3) rotation of an (x, y, z, w) quaternion (normalised here; ValueError if it is ~0)."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("quaternion is zero or not finite")
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotation_angle(R) -> float:
    """Angle in radians, in [0, pi], of the rotation R (3, 3): ``2 atan2(|v|, |w|)`` of its quaternion.

    Accurate to a few float eps at every angle, 0 and pi included (``arccos((tr R - 1) / 2)``
    is off by up to ``sqrt(2 eps)`` ~ 2e-8 rad near 0).
    """
    q = quat_from_matrix(R)
    return float(2.0 * math.atan2(float(np.linalg.norm(q[:3])), abs(float(q[3]))))


def angle_between(a, b) -> float:
    """Angle in radians, in [0, pi], between two (3,) vectors: ``atan2(|a x b|, a . b)``."""
    a, b = np.asarray(a, dtype=np.float64).reshape(3), np.asarray(b, dtype=np.float64).reshape(3)
    return float(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def pose_error(T_actual, T_target) -> tuple[float, float]:
    """(position error in mm, rotation error in degrees) between two poses."""
    A, B = as_pose(T_actual, "actual pose", rotation=False), as_pose(T_target, "target pose", rotation=False)
    dp = float(np.linalg.norm(A[:3, 3] - B[:3, 3]) * 1000.0)
    return dp, math.degrees(rotation_angle(A[:3, :3].T @ B[:3, :3]))
