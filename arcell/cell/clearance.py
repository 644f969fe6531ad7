"""Grasp clearance above the mates: how high the parts beside a top-down grasp reach into its fingers' prisms (ROS-free).

One rule for the executor (arcell.cell.executor ``Executor._mates_top``, the grasp planned for the seat and the
insertion's entry) and the sequence planner's cell model (arcell.planning.cell_feasible): the finger pads of a
grasp sweep vertical prisms beside the part; a mate whose highest point inside a prism stands too high meets the
fingertips before the part is seated (dissertation §3.7.6: the gripper and part swept along the insertion
direction against the parts already placed).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

# the Franka finger pads beside a grasped part (grasp frame): how far they reach past the part along the
# closing axis (y) and across it (x), for the grasp's clearance above the mates at the seat
FINGER_REACH, FINGER_HALF_WIDTH = 0.012, 0.011


def finger_prisms(c: np.ndarray, gx: np.ndarray, gy: np.ndarray, width: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The two finger pads' vertical prisms of a top-down grasp, as (normals (4, 2), offsets (4,)) each, the prism
    {xy: normals @ xy + offsets <= 0}: from 1 mm inside the part's ``width`` to FINGER_REACH past it along the
    closing axis, FINGER_HALF_WIDTH either side of the grasp centre across it.

    c : (2,) grasp centre (xy); gx, gy : (2,) unit horizontal axes of the grasp frame (gy: the closing axis)."""
    c, gx, gy = (np.asarray(a, dtype=np.float64)[:2] for a in (c, gx, gy))
    out = []
    for side in (1.0, -1.0):
        y = side * gy
        normals = np.array([-y, y, gx, -gx])
        offsets = np.array([y @ c + width / 2 - 0.001, -(y @ c) - width / 2 - FINGER_REACH,
                            -(gx @ c) - FINGER_HALF_WIDTH, gx @ c - FINGER_HALF_WIDTH])
        out.append((normals, offsets))
    return out


def top_inside(mesh, normals: np.ndarray, offsets: np.ndarray) -> float | None:
    """The highest z of a trimesh ``mesh`` inside the vertical prism {xy: normals (k, 2) @ xy + offsets (k,) <= 0}
    (unit normals), or None when no part of it reaches in. The mesh is cut by the prism's sides, so a face crossing
    the prism counts where it has no vertex. ``mesh`` is not changed."""
    import trimesh

    for n, off in zip(np.asarray(normals, dtype=np.float64), np.asarray(offsets, dtype=np.float64)):
        if mesh is None or not len(mesh.faces):
            return None
        n3 = np.array([n[0], n[1], 0.0])
        mesh = trimesh.intersections.slice_mesh_plane(mesh, -n3, -off * n3)
    if mesh is None or not len(mesh.faces):
        return None
    return float(mesh.vertices[:, 2].max())


def mates_top(meshes: Iterable, normals: np.ndarray, offsets: np.ndarray) -> float | None:
    """The highest point (z) of any of ``meshes`` (trimesh, in one frame, z up) inside the prism (top_inside), or
    None when none reaches into it."""
    tops = [t for t in (top_inside(m, normals, offsets) for m in meshes) if t is not None]
    return max(tops) if tops else None


__all__ = ["FINGER_HALF_WIDTH", "FINGER_REACH", "finger_prisms", "mates_top", "top_inside"]
