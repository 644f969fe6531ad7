"""Independent feasibility check of a sequence: sweep each part along its direction past the parts placed before it.

Independent of the ray layers of :mod:`arcell.planning.relations`: python-fcl BVH collision
between meshes at discrete positions. Touching is not colliding: the moving part is shrunk
by about ``tol.contact`` along its vertex normals (fcl reports touching faces
inconsistently). Steps are ``step`` apart: a collision is seen when the moving part's length
plus the obstacle's thickness along the path exceeds a step, so a part cannot hop a wall.
"""

from __future__ import annotations

import fcl
import numpy as np
import trimesh

from arcell.planning.relations import Tolerances, direction_vector, stretch_ring, string_tips
from arcell.products.model import Product


def _bvh(mesh: trimesh.Trimesh) -> fcl.BVHModel:
    m = fcl.BVHModel()
    m.beginModel(len(mesh.vertices), len(mesh.faces))
    m.addSubModel(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32))
    m.endModel()
    return m


def _shrunk(mesh: trimesh.Trimesh, by: float) -> trimesh.Trimesh:
    m = mesh.copy()
    m.vertices = m.vertices - m.vertex_normals * by
    return m


def recheck_sequence(product: Product, order: list[str], directions: list[str], tol: Tolerances | None = None,
                     step: float = 1e-3, ring_scale: dict[str, float] | None = None) -> list[str]:
    """Problems found sweeping each part of ``order`` along its direction; empty means feasible.

    Part k starts far away on the side it comes from and moves along ``directions[k]`` to its
    assembled pose while parts order[:k] sit in theirs. String parts sweep their rigid tips;
    ring parts sweep stretched by ``ring_scale[id]`` (as extracted) and sit assembled.
    """
    tol = tol or Tolerances()
    ring_scale = ring_scale or {}
    if sorted(order) != sorted(product.ids) or len(order) != len(directions):
        return ["the sequence is not a permutation of the product's parts with one direction each"]
    shrink = tol.contact * np.sqrt(3.0)  # box corners move faces in by shrink / sqrt(3)
    placed_meshes: dict[str, trimesh.Trimesh] = {}
    moving_meshes: dict[str, trimesh.Trimesh] = {}
    for p in product.parts:
        m = p.mesh_in_product()
        if p.deformable == "string":
            m = string_tips(m)
        placed_meshes[p.id] = m
        if p.deformable == "ring" and ring_scale.get(p.id, 1.0) != 1.0:
            m = stretch_ring(m, ring_scale[p.id])
        moving_meshes[p.id] = _shrunk(m, shrink)
    lo = np.min([m.bounds[0] for m in placed_meshes.values()], axis=0)
    hi = np.max([m.bounds[1] for m in placed_meshes.values()], axis=0)

    manager = fcl.DynamicAABBTreeCollisionManager()
    keep_alive = []
    problems: list[str] = []
    for k, (pid, d) in enumerate(zip(order, directions)):
        if k > 0:
            mesh = moving_meshes[pid]
            obj = fcl.CollisionObject(_bvh(mesh), fcl.Transform())
            v = direction_vector(d)
            a = int(np.argmax(np.abs(v)))
            length = (hi[a] - lo[a]) + mesh.extents[a] + 2 * step
            for t in np.arange(step, length + step, step):
                obj.setTransform(fcl.Transform(np.eye(3), -v * t))
                data = fcl.CollisionData(request=fcl.CollisionRequest())
                manager.collide(obj, data, fcl.defaultCollisionCallback)
                if data.result.is_collision:
                    problems.append(f"step {k + 1}: part {pid!r} moving {d} collides {t * 1e3:.1f} mm before "
                                    f"its place with parts placed before it")
                    break
        placed = fcl.CollisionObject(_bvh(placed_meshes[pid]), fcl.Transform())
        keep_alive.append(placed)
        manager.registerObject(placed)
        manager.setup()
    return problems
