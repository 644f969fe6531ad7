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

from arcell.frames import direction_vector
from arcell.planning.relations import Tolerances, stretch_ring, string_tips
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
    return SweepChecker(product, tol, step, ring_scale).check(order, directions)


class SweepChecker:
    """recheck_sequence for many sequences of one product: meshes and BVHs are built once."""

    def __init__(self, product: Product, tol: Tolerances | None = None, step: float = 1e-3,
                 ring_scale: dict[str, float] | None = None):
        tol = tol or Tolerances()
        ring_scale = ring_scale or {}
        self.ids = list(product.ids)
        self.step = step
        shrink = tol.contact * np.sqrt(3.0)  # box corners move faces in by shrink / sqrt(3)
        self.placed_meshes: dict[str, trimesh.Trimesh] = {}
        self.moving_meshes: dict[str, trimesh.Trimesh] = {}
        for p in product.parts:
            m = p.mesh_in_product()
            if p.deformable == "string":
                m = string_tips(m)
            self.placed_meshes[p.id] = m
            if p.deformable == "ring" and ring_scale.get(p.id, 1.0) != 1.0:
                m = stretch_ring(m, ring_scale[p.id])
            self.moving_meshes[p.id] = _shrunk(m, shrink)
        self.lo = np.min([m.bounds[0] for m in self.placed_meshes.values()], axis=0)
        self.hi = np.max([m.bounds[1] for m in self.placed_meshes.values()], axis=0)
        self.placed_objs = {pid: fcl.CollisionObject(_bvh(m), fcl.Transform()) for pid, m in self.placed_meshes.items()}
        self.moving_objs = {pid: fcl.CollisionObject(_bvh(m), fcl.Transform()) for pid, m in self.moving_meshes.items()}
        self._memo: dict[tuple, float] = {}  # (part, direction, parts placed) -> distance of the first hit, 0 = none

    def _sweep(self, manager, obj, v: np.ndarray, length: float) -> float:
        """Distance before its place at which ``obj`` moving along v first collides; 0.0 if it never does."""
        for t in np.arange(self.step, length + self.step, self.step):
            obj.setTransform(fcl.Transform(np.eye(3), -v * t))
            data = fcl.CollisionData(request=fcl.CollisionRequest())
            manager.collide(obj, data, fcl.defaultCollisionCallback)
            if data.result.is_collision:
                return float(t)
        return 0.0

    def check(self, order: list[str], directions: list[str]) -> list[str]:
        """Problems of one sequence (see recheck_sequence); empty means feasible."""
        if sorted(order) != sorted(self.ids) or len(order) != len(directions):
            return ["the sequence is not a permutation of the product's parts with one direction each"]
        step = self.step
        manager = fcl.DynamicAABBTreeCollisionManager()
        problems: list[str] = []
        placed_lo, placed_hi = np.full(3, np.inf), np.full(3, -np.inf)  # box of the parts placed so far
        for k, (pid, d) in enumerate(zip(order, directions)):
            if k > 0:
                mesh = self.moving_meshes[pid]
                v = direction_vector(d)
                a = int(np.argmax(np.abs(v)))
                length = (self.hi[a] - self.lo[a]) + mesh.extents[a] + 2 * step
                # beyond where its box leaves the placed parts' box the part cannot collide: stop there
                across = [b for b in range(3) if b != a]
                if np.any(mesh.bounds[0, across] > placed_hi[across]) or \
                        np.any(mesh.bounds[1, across] < placed_lo[across]):
                    length = 0.0
                elif v[a] > 0:
                    length = min(length, mesh.bounds[1, a] - placed_lo[a] + 2 * step)
                else:
                    length = min(length, placed_hi[a] - mesh.bounds[0, a] + 2 * step)
                key = (pid, d, frozenset(order[:k]))
                hit = self._memo.get(key)
                if hit is None:
                    hit = self._sweep(manager, self.moving_objs[pid], direction_vector(d), length)
                    self._memo[key] = hit
                if hit:
                    problems.append(f"step {k + 1}: part {pid!r} moving {d} collides {hit * 1e3:.1f} mm before "
                                    f"its place with parts placed before it")
            b = self.placed_meshes[pid].bounds
            placed_lo, placed_hi = np.minimum(placed_lo, b[0]), np.maximum(placed_hi, b[1])
            manager.registerObject(self.placed_objs[pid])
            manager.setup()
        return problems
