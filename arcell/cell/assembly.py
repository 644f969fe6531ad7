"""Where every part goes in the cell: mounting the product on the jig, tray presentation, grasps, targets.

Pure geometry over :mod:`arcell.products` and the fixing plan (no ROS, no simulator).
World frame: table top z = 0, z up. Poses are (4, 4) float64 homogeneous matrices.

Conventions
- The fixing plan's step ``rotation`` R (3, 3) maps product-frame vectors to the jig frame;
  the jig frame is the jig bed's top-centre frame (z up). Moving parts are lowered onto the
  fixed ones from above (jig -z), which is what the fixing planner guarantees.
- ``mount_pose`` puts the product frame in the world so that the fixed parts rest on the bed
  with their lowest point ``sink`` below the membrane surface (the vented jig conforms) and
  their footprint centred on the jig.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from arcell.frames import AXES, as_pose, direction_vector, pose_error, rot_z, translation
from arcell.frames import angle_between as _angle_between
from arcell.products.model import Product

__all__ = ["AXES", "Grasp", "closed_on", "direction_vector", "hand_target", "mount_pose", "part_target", "pose_error",
           "radial_symmetry", "relative_error", "rot_z", "top_grasp", "translation", "tray_presentation"]

GRIPPER_MAX_OPENING = 0.078  # Panda: 2 x 40 mm, less a margin
MIN_FINGER_GAP = 0.001  # m: fingers closer than this hold nothing (as arcell.cell.skills.InsertParams.min_width)
FINGER_SLACK = 0.005  # m: a closed hand reads up to this much wider than the part (pads tilting on a thin edge,
# the collision margin of the part's pieces: 42.2 mm on case_study_1's 40 mm plate)


def closed_on(measured_width: float, grasp_width: float) -> bool:
    """The fingers, closed to ``measured_width`` m, hold something no wider than the planned ``grasp_width``."""
    return MIN_FINGER_GAP <= measured_width <= grasp_width + FINGER_SLACK


def _points(product: Product, ids: Sequence[str]) -> np.ndarray:
    pts = [product.part(i).mesh_in_product().vertices for i in ids]
    return np.vstack(pts) if pts else np.zeros((0, 3))


def mount_pose(product: Product, rotation, fixed_parts: Sequence[str], jig_top, sink: float = 0.002) -> np.ndarray:
    """(4, 4) world pose of the product frame with ``fixed_parts`` lying on the jig in posture ``rotation``.

    rotation : (3, 3) product -> jig frame (the fixing plan step's ``rotation``)
    """
    R = np.asarray(rotation, dtype=np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        raise ValueError("rotation must be a (3, 3) rotation matrix")
    J = as_pose(jig_top, "jig_top")
    pts = _points(product, fixed_parts) @ R.T  # fixed parts in the jig frame, before translation
    if len(pts) == 0:
        raise ValueError("no fixed parts to mount")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    t = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2] - sink])
    T_jig_product = np.eye(4)
    T_jig_product[:3, :3] = R
    T_jig_product[:3, 3] = t
    return J @ T_jig_product


def part_target(product: Product, part_id: str, T_world_product) -> np.ndarray:
    """(4, 4) world pose of a part at its assembled place."""
    return as_pose(T_world_product) @ product.part(part_id).pose


def tray_presentation(product: Product, part_id: str, R_world_part, slot_pose, lift: float = 0.02,
                      yaw: float = 0.0, offset_xy=(0.0, 0.0)) -> np.ndarray:
    """(4, 4) world pose of a part presented in a kitting-tray holder.

    The part keeps the orientation it will have when assembled (``R_world_part``, (3, 3)),
    turned by ``yaw`` about the vertical, its lowest point ``lift`` above the slot surface
    (the holder's post), its footprint centred on the slot plus ``offset_xy``.
    """
    S = as_pose(slot_pose, "slot_pose")
    part = product.part(part_id)
    R = rot_z(yaw)[:3, :3] @ np.asarray(R_world_part, dtype=np.float64)
    v = part.mesh.vertices @ R.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = S[:3, 3] + np.array([offset_xy[0] - (lo[0] + hi[0]) / 2, offset_xy[1] - (lo[1] + hi[1]) / 2,
                                    lift - lo[2]])
    return T


@dataclass(frozen=True)
class Grasp:
    """A top-down grasp: T_world_ee (4, 4) of the gripper's grasp frame (z down), opening in metres."""

    T_world_ee: np.ndarray
    width: float
    feasible: bool
    reason: str = ""


def top_grasp(mesh_world_vertices: np.ndarray, depth: float = 0.012) -> Grasp:
    """Top-down grasp of a part from its world-frame vertices (n, 3).

    Fingers close across the narrower horizontal extent of the part's oriented footprint
    (principal axes of the xy points); the grasp frame sits ``depth`` below the part's top
    (or at half height for flat parts), grasp z pointing down.
    """
    v = np.asarray(mesh_world_vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise ValueError("vertices must be (n, 3), n >= 3")
    xy = v[:, :2]
    c = xy.mean(axis=0)
    cov = np.cov((xy - c).T)
    w, vecs = np.linalg.eigh(cov)
    axes = vecs.T  # rows: minor, major principal direction
    proj = (xy - c) @ axes.T
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    centre = c + axes.T @ ((lo + hi) / 2)
    widths = hi - lo
    close_axis = axes[0] if widths[0] <= widths[1] else axes[1]
    width = float(min(widths))
    top, bottom = float(v[:, 2].max()), float(v[:, 2].min())
    z = max(top - depth, bottom + 0.5 * (top - bottom))
    # grasp frame: z down, y along the finger closing direction, x = y × z
    gz = np.array([0.0, 0.0, -1.0])
    gy = np.array([close_axis[0], close_axis[1], 0.0])
    gy /= np.linalg.norm(gy)
    gx = np.cross(gy, gz)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = gx, gy, gz
    T[:3, 3] = [centre[0], centre[1], z]
    if width > GRIPPER_MAX_OPENING:
        return Grasp(T, width, False, f"part is {width * 1000:.0f} mm wide, the gripper opens {GRIPPER_MAX_OPENING * 1000:.0f} mm")
    return Grasp(T, width, True)


def hand_target(T_world_part_target, T_ee_part) -> np.ndarray:
    """Grasp-frame pose that puts a part held with in-hand pose T_ee_part at its target."""
    return as_pose(T_world_part_target) @ np.linalg.inv(as_pose(T_ee_part))


def radial_symmetry(mesh) -> tuple[np.ndarray, np.ndarray] | None:
    """(axis unit vector, centre of mass) in the part frame when the mesh is radially symmetric.

    trimesh computes the symmetry once per mesh and caches it with the mesh's data.
    """
    try:
        if mesh.symmetry != "radial":
            return None
        return np.asarray(mesh.symmetry_axis, float), np.asarray(mesh.center_mass, float)
    except Exception:  # noqa: BLE001 - no symmetry information: the plain pose error
        return None


def relative_error(product: Product, part_id: str, T_world_part, base_id: str, T_world_base) -> tuple[float, float]:
    """Pose error of a part in the product frame, the product frame taken from the base part's actual pose.

    For a radially symmetric part (a screw, a washer, a shaft: trimesh's symmetry analysis) a turn
    about its own axis does not change the assembly: the error is the displacement of its centre of
    mass and the angle between its axis and the assembled one.
    """
    T_world_product = as_pose(T_world_base) @ np.linalg.inv(product.part(base_id).pose)
    T_t = part_target(product, part_id, T_world_product)
    T_a = as_pose(T_world_part)
    sym = radial_symmetry(product.part(part_id).mesh)
    if sym is None:
        return pose_error(T_a, T_t)
    axis, com = sym
    dp = float(np.linalg.norm((T_a[:3, :3] - T_t[:3, :3]) @ com + T_a[:3, 3] - T_t[:3, 3]) * 1000.0)
    return dp, float(np.degrees(_angle_between(T_a[:3, :3] @ axis, T_t[:3, :3] @ axis)))
