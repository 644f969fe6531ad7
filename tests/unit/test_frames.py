"""arcell.frames: directions, strict poses, quaternions and angles that keep their precision."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arcell import frames

EPS = np.finfo(float).eps


def test_directions_axes_and_opposites():
    assert frames.DIRECTIONS == ("+x", "-x", "+y", "-y", "+z", "-z")  # Eq 4.2's order
    for n, d in enumerate(frames.DIRECTIONS):
        v = frames.direction_vector(d)
        assert frames.direction_index(d) == n
        assert np.array_equal(frames.direction_vector(frames.opposite(d)), -v)
        assert frames.opposite(frames.opposite(d)) == d
    frames.direction_vector("+x")[0] = 5.0  # a copy: the table stays intact
    assert frames.AXES["+x"][0] == 1.0
    for bad in ("z", "+w", "", "up"):
        with pytest.raises(ValueError, match="unknown direction"):
            frames.opposite(bad)


@pytest.mark.parametrize("T, match", [
    (np.eye(3), r"\(4, 4\)"),
    (np.full((4, 4), np.nan), "NaN"),
    (np.diag([1.0, 1.0, -1.0, 1.0]), "not a rotation"),  # a reflection
    (np.diag([2.0, 1.0, 1.0, 1.0]), "not a rotation"),
    (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "last row"),
])
def test_as_pose_is_strict(T, match):
    with pytest.raises(ValueError, match=match):
        frames.as_pose(T, "pose")


def test_quaternion_round_trip_on_every_branch():
    Rs = list(Rotation.random(200, random_state=4).as_matrix())
    Rs += [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)]  # half turns
    for R in Rs:
        q = frames.quat_from_matrix(R)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 4 * EPS
        assert np.allclose(frames.matrix_from_quat(q), R, atol=16 * EPS)
        sq = Rotation.from_matrix(R).as_quat()
        assert min(np.abs(q - sq).max(), np.abs(q + sq).max()) < 1e-12  # scipy agrees (up to sign)
    with pytest.raises(ValueError):
        frames.matrix_from_quat([0, 0, 0, 0])


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-6, 0.3, 1.5, math.pi - 1e-9, math.pi])
def test_rotation_angle_keeps_its_digits_at_every_angle(angle):
    """arccos((tr R - 1) / 2) returns 0 for angles below ~2e-8 rad; atan2 of the quaternion does not."""
    for axis in ([0, 0, 1.0], [1.0, 2.0, -0.5]):
        a = np.asarray(axis) / np.linalg.norm(axis)
        R = Rotation.from_rotvec(a * angle).as_matrix()
        got = frames.rotation_angle(R)
        # R's entries are rounded to float64 (|dR| <= a few eps), which moves the angle by as much
        assert got == pytest.approx(angle, rel=1e-6, abs=16 * EPS)


def test_angle_between_vectors():
    a = np.array([1.0, 0, 0])
    for t in (0.0, 1e-10, 0.5, math.pi - 1e-10, math.pi):
        b = np.array([math.cos(t), math.sin(t), 0.0]) * 3.0
        assert frames.angle_between(a, b) == pytest.approx(t, rel=1e-6, abs=8 * EPS)


def test_pose_error():
    T = frames.rot_z(0.7) @ frames.translation([0.5, 0.1, 0.2])
    dp, da = frames.pose_error(T @ frames.translation([0, 0.002, 0]) @ frames.rot_z(1e-9), T)
    assert dp == pytest.approx(2.0) and da == pytest.approx(math.degrees(1e-9), rel=1e-6)
