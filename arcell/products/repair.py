"""Mesh repair on load: duplicate vertices, degenerate faces, T-junctions, small holes, winding.

Vendor meshes (STL from catalogues, tessellated CAD) are rarely closed: a vertex left on
another triangle's edge (a T-junction: a zero-area hole), a few missing triangles, faces
wound the wrong way. :func:`repair_mesh` fixes what it can without changing the part's shape
and reports what it changed; it refuses (ProductError naming the part, the defect, where it
is and the fix) only when a repair would change the volume beyond ``max_volume_change_pct``.

The volume a hole's patch decides is measured as the cone from the repaired part's centroid
over the patch (the share of the divergence-theorem volume that comes from the added
triangles): zero for T-junctions and zero-area holes, 1/6 for a cube's missing face.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field

import numpy as np
import trimesh
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from arcell.products.format import ProductError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RepairParams:
    """Tolerances of mesh repair (lengths in the mesh's units after scaling: metres in arcell)."""

    merge_distance: float = 1e-6  # vertices closer than this are one vertex
    tjunction_distance: float = 1e-6  # a boundary vertex this close to another boundary edge splits it
    max_volume_change_pct: float = 1.0  # refuse a repair whose patches decide more of the volume than this
    max_passes: int = 8  # T-junction splitting passes (each pass closes every T-junction it finds)

    def __post_init__(self):
        if self.merge_distance < 0 or self.tjunction_distance < 0:
            raise ValueError("merge_distance and tjunction_distance must be >= 0")
        if not self.max_volume_change_pct >= 0:
            raise ValueError("max_volume_change_pct must be >= 0")


@dataclass
class RepairReport:
    """What :func:`repair_mesh` changed in one part's mesh (positions in mm of the mesh's own frame)."""

    merged_vertices: int = 0
    removed_faces: int = 0  # degenerate or duplicate triangles
    tjunctions_closed: int = 0
    holes_closed: int = 0
    holes: list[dict] = field(default_factory=list)  # {edges, area_mm2, at_mm}
    flipped_faces: int = 0
    volume_change_pct: float = 0.0

    @property
    def changed(self) -> bool:
        return bool(self.merged_vertices or self.removed_faces or self.tjunctions_closed or self.holes_closed
                    or self.flipped_faces)

    def summary(self) -> str:
        if not self.changed:
            return "no repair needed"
        bits = []
        if self.merged_vertices:
            bits.append(f"{self.merged_vertices} duplicate vertices merged")
        if self.removed_faces:
            bits.append(f"{self.removed_faces} degenerate/duplicate triangles removed")
        if self.tjunctions_closed:
            bits.append(f"{self.tjunctions_closed} T-junctions closed")
        if self.holes_closed:
            bits.append(f"{self.holes_closed} holes closed")
        if self.flipped_faces:
            bits.append(f"{self.flipped_faces} triangles re-wound")
        bits.append(f"volume change {self.volume_change_pct:.3g} %")
        return ", ".join(bits)

    def to_dict(self) -> dict:
        return {**asdict(self), "changed": self.changed}


def _mm(p) -> str:
    return "(" + ", ".join(f"{1e3 * float(v):.2f}" for v in p) + ") mm"


def _merge(V: np.ndarray, F: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge vertices closer than ``tol`` (transitively); unreferenced vertices are dropped."""
    used = np.unique(F)
    V = V[used]
    F = np.searchsorted(used, F)
    n = len(V)
    pairs = cKDTree(V).query_pairs(max(tol, 0.0), output_type="ndarray") if tol > 0 else np.zeros((0, 2), int)
    # exact duplicates are merged even with tol = 0
    _, inv = np.unique(V, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    rows = np.concatenate([pairs[:, 0], np.arange(n)])
    cols = np.concatenate([pairs[:, 1], inv + n])
    g = sparse.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(2 * n, 2 * n))
    _, lab = connected_components(g, directed=False)
    lab = lab[:n]
    uniq, first, newid = np.unique(lab, return_index=True, return_inverse=True)
    return V[first], newid.reshape(-1)[F], n - len(uniq)


def _clean_faces(F: np.ndarray) -> tuple[np.ndarray, int]:
    """Drop triangles with a repeated vertex and duplicate triangles (either winding)."""
    ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])
    G = F[ok]
    _, first = np.unique(np.sort(G, axis=1), axis=0, return_index=True)
    G = G[np.sort(first)]
    return G, len(F) - len(G)


def _boundary(F: np.ndarray) -> np.ndarray:
    """(m, 3) int: directed half-edges (u, v, face) whose undirected edge has one face."""
    he = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    fid = np.tile(np.arange(len(F)), 3)
    key = np.sort(he, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    one = cnt[inv.reshape(-1)] == 1
    return np.column_stack([he[one], fid[one]])


def _nonmanifold_edges(F: np.ndarray) -> np.ndarray:
    he = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    e, cnt = np.unique(he, axis=0, return_counts=True)
    return e[cnt > 2]


def _split_tjunctions(V: np.ndarray, F: np.ndarray, tol: float) -> tuple[np.ndarray, int]:
    """One pass: every boundary vertex lying inside another boundary edge splits that edge's face."""
    B = _boundary(F)
    if len(B) == 0:
        return F, 0
    verts = np.unique(B[:, :2])
    P = V[verts]
    splits: dict[int, list[tuple[float, int]]] = {}  # boundary half-edge row -> [(t, vertex)]
    chunk = max(1, 2_000_000 // max(len(verts), 1))
    for s in range(0, len(B), chunk):
        b = B[s:s + chunk]
        A, C = V[b[:, 0]], V[b[:, 1]]
        d = C - A
        L2 = np.einsum("ij,ij->i", d, d)
        t = np.einsum("ikj,ij->ik", P[None, :, :] - A[:, None, :], d) / np.where(L2 > 0, L2, 1.0)[:, None]
        foot = A[:, None, :] + t[..., None] * d[:, None, :]
        dist = np.linalg.norm(P[None, :, :] - foot, axis=2)
        L = np.sqrt(L2)[:, None]
        inner = (t * L > tol) & ((1 - t) * L > tol)
        ii, kk = np.nonzero((dist <= tol) & inner & (L2[:, None] > 0))
        for i, k in zip(ii.tolist(), kk.tolist()):
            if verts[k] in (b[i, 0], b[i, 1]):
                continue
            splits.setdefault(s + i, []).append((float(t[i, k]), int(verts[k])))
    if not splits:
        return F, 0
    keep = np.ones(len(F), bool)
    new = []
    count = 0
    for row, pts in splits.items():
        u, v, f = (int(x) for x in B[row])
        if not keep[f]:
            continue  # this face is split through another edge this pass; the next pass sees the rest
        tri = F[f].tolist()
        w = next(x for x in tri if x not in (u, v))
        chain = [u] + [p for _, p in sorted(pts)] + [v]
        keep[f] = False
        new.extend([chain[k], chain[k + 1], w] for k in range(len(chain) - 1))
        count += len(pts)
    F2 = np.concatenate([F[keep], np.asarray(new, dtype=F.dtype).reshape(-1, 3)])
    return F2, count


def _loops(B: np.ndarray) -> list[list[int]]:
    """Hole loops as vertex lists, walked against the existing faces' boundary half-edges."""
    nxt: dict[int, list[int]] = {}
    for u, v, _ in B.tolist():
        nxt.setdefault(v, []).append(u)  # the patch uses v -> u
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop = [start]
        cur = start
        while True:
            outs = nxt.get(cur)
            if not outs:
                break
            nx = outs.pop()
            if not outs:
                del nxt[cur]
            if nx == start:
                break
            loop.append(nx)
            cur = nx
            if len(loop) > len(B):
                break
        if len(loop) >= 3:
            loops.append(loop)
    return loops


def repair_mesh(mesh: trimesh.Trimesh, where: str, params: RepairParams | None = None
                ) -> tuple[trimesh.Trimesh, RepairReport]:
    """A watertight, consistently wound, outward-facing copy of ``mesh`` and what was changed.

    Raises ProductError (naming ``where``, the defect, its position and the fix) for meshes with
    no triangles or non-finite vertices, for non-manifold edges, and when closing the holes would
    change the volume by more than ``params.max_volume_change_pct``.
    """
    params = params or RepairParams()
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ProductError(f"{where}: mesh has no triangles; fix: export the part as a solid mesh")
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    if not np.all(np.isfinite(V)):
        raise ProductError(f"{where}: mesh has NaN or infinite vertices; fix: re-export the mesh")
    rep = RepairReport()
    V, F, rep.merged_vertices = _merge(V, F, params.merge_distance)
    F, rep.removed_faces = _clean_faces(F)
    for _ in range(params.max_passes):
        F, k = _split_tjunctions(V, F, params.tjunction_distance)
        rep.tjunctions_closed += k
        if k == 0:
            break
    bad = _nonmanifold_edges(F)
    if len(bad):
        at = V[bad[0]].mean(axis=0)
        raise ProductError(f"{where}: mesh is not a closed solid: {len(bad)} non-manifold edges (shared by more "
                           f"than two triangles), the first at {_mm(at)}; fix: re-export the part as one closed "
                           f"solid (no touching shells)")
    B = _boundary(F)
    patch: list[list[int]] = []
    if len(B):
        for loop in _loops(B):
            P = V[loop]
            c = P.mean(axis=0)
            if len(loop) == 3:
                tris = [loop]
            else:
                V = np.vstack([V, c])
                ci = len(V) - 1
                tris = [[ci, loop[k], loop[(k + 1) % len(loop)]] for k in range(len(loop))]
            tv = V[np.asarray(tris)]
            area = 0.5 * float(np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1).sum())
            rep.holes.append({"edges": len(loop), "area_mm2": area * 1e6, "at_mm": [1e3 * float(x) for x in c]})
            patch.extend(tris)
        rep.holes_closed = len(rep.holes)
        F = np.concatenate([F, np.asarray(patch, dtype=np.int64).reshape(-1, 3)])
    out = trimesh.Trimesh(V, F, process=False)
    before = out.faces.copy()
    trimesh.repair.fix_winding(out)
    if out.volume < 0:
        out.invert()
    rep.flipped_faces = int(np.sum(np.any(out.faces != before, axis=1)))
    if not out.is_watertight:
        b = _boundary(np.asarray(out.faces))
        at = V[b[0, :2]].mean(axis=0) if len(b) else V.mean(axis=0)
        raise ProductError(f"{where}: mesh is not watertight after repair: {len(b)} open edges remain, the first at "
                           f"{_mm(at)}; fix: close the surface in the CAD or mesh tool and re-export")
    vol = float(out.volume)
    if not vol > 0:
        raise ProductError(f"{where}: mesh encloses no volume; fix: export the part as a solid")
    if patch:
        # the volume the patches decide: the cone from the repaired part's centroid over them
        cen = out.center_mass if np.isfinite(out.center_mass).all() else V.mean(axis=0)
        pf = np.asarray(out.faces)[len(out.faces) - len(patch):]
        tv = V[pf] - cen
        cone = abs(float(np.einsum("ij,ij->i", tv[:, 0], np.cross(tv[:, 1], tv[:, 2])).sum()) / 6.0)
        rep.volume_change_pct = 100.0 * cone / vol
        if rep.volume_change_pct > params.max_volume_change_pct:
            big = max(rep.holes, key=lambda h: h["area_mm2"])
            raise ProductError(
                f"{where}: mesh is not watertight: {rep.holes_closed} hole(s), the largest of {big['edges']} edges "
                f"and {big['area_mm2']:.3g} mm^2 at ({', '.join(f'{x:.2f}' for x in big['at_mm'])}) mm; closing "
                f"them would change the volume by {rep.volume_change_pct:.3g} % (limit "
                f"{params.max_volume_change_pct:g} %); fix: close the surface in the CAD or mesh tool and "
                f"re-export, or raise the repair limit (--max-repair-volume)")
    if rep.changed:
        log.info("%s: mesh repaired: %s", where, rep.summary())
    return out, rep
