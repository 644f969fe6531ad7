"""Geometry of the whole-cell scenario: mounting on the jig, tray presentation, grasps, pose errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from arcell.cell import assembly as asm
from arcell.products.model import Part, Product

# Pose errors come from a few (4, 4) products and an atan2 of the relative rotation's quaternion
# (arcell.frames.rotation_angle): each product adds at most a few ulp per entry and the angle inherits
# that error linearly, so 64 eps (1.4e-14 rad) bounds it on any IEEE-754 machine, whatever its SIMD path.
# (arccos of a cosine near 1 would be off by up to sqrt(2 eps) = 2.1e-8 rad = 1.2e-6 deg.)
ANGLE_TOL_DEG = float(np.degrees(64 * np.finfo(float).eps))


def _product() -> Product:
    plate = trimesh.creation.box((0.10, 0.06, 0.01))
    pin = trimesh.creation.cylinder(radius=0.004, height=0.03)
    return Product("toy", [
        Part("plate", "plate", plate, asm.translation([0, 0, 0.005])),
        Part("pin", "pin", pin, asm.translation([0.02, 0, 0.025])),
    ])


def test_mount_pose_rests_fixed_parts_on_the_jig():
    prod = _product()
    jig = asm.translation([0.55, 0.0, 0.06])
    T = asm.mount_pose(prod, np.eye(3), ["plate"], jig, sink=0.002)
    v = trimesh.transform_points(prod.part("plate").mesh_in_product().vertices, T)
    assert v[:, 2].min() == pytest.approx(0.058)
    assert np.allclose((v[:, :2].min(0) + v[:, :2].max(0)) / 2, [0.55, 0.0])
    # upside down: the plate's top face goes down, the pin points down into ... the plate still rests on the bed
    R = np.diag([1.0, -1.0, -1.0])
    T2 = asm.mount_pose(prod, R, ["plate"], jig, sink=0.0)
    v2 = trimesh.transform_points(prod.part("plate").mesh_in_product().vertices, T2)
    assert v2[:, 2].min() == pytest.approx(0.06)
    with pytest.raises(ValueError):
        asm.mount_pose(prod, np.ones((3, 3)), ["plate"], jig)


def test_tray_presentation_keeps_orientation_and_sits_on_the_holder():
    prod = _product()
    slot = asm.translation([0.4, 0.4, 0.01])
    R = asm.rot_z(0.3)[:3, :3]
    T = asm.tray_presentation(prod, "pin", R, slot, lift=0.02, yaw=0.1, offset_xy=(0.005, 0))
    v = trimesh.transform_points(prod.part("pin").mesh.vertices, T)
    assert v[:, 2].min() == pytest.approx(0.03)
    assert np.allclose(T[:3, :3], asm.rot_z(0.4)[:3, :3])
    assert np.allclose((v[:, :2].min(0) + v[:, :2].max(0)) / 2, [0.405, 0.4], atol=1e-9)


def test_top_grasp_closes_across_the_narrow_side():
    box = trimesh.creation.box((0.06, 0.02, 0.03))
    box.apply_transform(asm.rot_z(np.pi / 2) @ asm.translation([0, 0, 0.015]))
    g = asm.top_grasp(box.vertices, depth=0.01)
    assert g.feasible and g.width == pytest.approx(0.02)
    assert abs(g.T_world_ee[0, 1]) == pytest.approx(1.0)  # closing along world x (the box's narrow side)
    assert g.T_world_ee[2, 2] == pytest.approx(-1.0)
    assert g.T_world_ee[2, 3] == pytest.approx(0.02)
    wide = trimesh.creation.box((0.2, 0.1, 0.01))
    assert not asm.top_grasp(wide.vertices).feasible


def test_hand_target_and_errors():
    rng = np.random.default_rng(0)
    T_part = asm.rot_z(0.7) @ asm.translation([0.5, 0.1, 0.2])
    T_ee_part = asm.translation(rng.normal(size=3) * 0.01) @ asm.rot_z(0.2)
    T_ee = asm.hand_target(T_part, T_ee_part)
    assert np.allclose(T_ee @ T_ee_part, T_part)
    pe, ae = asm.pose_error(T_part @ asm.translation([0.001, 0, 0]), T_part)
    assert pe == pytest.approx(1.0) and ae == pytest.approx(0.0, abs=ANGLE_TOL_DEG)
    pe, ae = asm.pose_error(T_part @ asm.rot_z(np.radians(1.5)), T_part)
    assert ae == pytest.approx(1.5, abs=ANGLE_TOL_DEG)


def test_relative_error_uses_the_base_part_frame():
    prod = _product()
    T_wp = asm.rot_z(0.5) @ asm.translation([0.3, 0.2, 0.1])
    base = T_wp @ prod.part("plate").pose
    pin = T_wp @ prod.part("pin").pose @ asm.translation([0, 0, 0.0015])
    pe, ae = asm.relative_error(prod, "pin", pin, "plate", base)
    assert pe == pytest.approx(1.5) and ae == pytest.approx(0.0, abs=ANGLE_TOL_DEG)
    with pytest.raises(ValueError):
        asm.direction_vector("up")


def test_turn_about_a_symmetry_axis_is_no_error():
    """A screw turned about its own axis is still assembled; tilted, it is not."""
    from arcell.cell import assembly as asm
    from arcell.products import load_product

    p = load_product("belt_drive")
    screw, base = p.part("motor_plate_screw_1"), p.part("base_plate")
    assert asm.radial_symmetry(base.mesh) is None
    axis, com = asm.radial_symmetry(screw.mesh)
    T_base = np.eye(4)
    T_world_product = T_base @ np.linalg.inv(base.pose)
    target = asm.part_target(p, screw.id, T_world_product)

    def about(axis_part, angle):  # rotation about an axis through the centre of mass, in the part frame
        from scipy.spatial.transform import Rotation

        R = Rotation.from_rotvec(np.asarray(axis_part) * angle).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = com - R @ com
        return T

    mm, deg = asm.relative_error(p, screw.id, target @ about(axis, 0.9), base.id, T_base)
    assert mm < 1e-6 and deg < 1e-4
    tilt = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    mm, deg = asm.relative_error(p, screw.id, target @ about(tilt / np.linalg.norm(tilt), np.radians(5)), base.id, T_base)
    assert deg == pytest.approx(5.0, abs=1e-4)
