"""Two-part relations from meshes (§3.4): interference-free (M), insertion (I) and degree-of-constraint (C).

Everything is computed from rays cast along the three product axes on a regular grid
(``Tolerances.grid`` apart): for each part and axis the rasteriser records every crossing of
a ray with the part's surface (depth and outward normal), sorted per ray. From these layers:

* M, the sweep: part i arrives along +a from -infinity; it collides with part j iff on some
  ray shared by both, j has material below i's top, beyond their overlap in the assembled
  pose (the adaptive baseline of §3.4.1) by more than ``tol.contact``. Footprints are eroded
  by ``tol.lateral_cells`` so side-by-side contact and facet slivers are not blocks. Exact
  for nonconvex parts (only each ray's min/max matter), and a part inside another is seen
  (rays, unlike BVH collision, see volumes).
* C, Eq 3.1: contact points are crossings of i and j at the same place with opposite
  normals (gap <= ``tol.contact`` along the normal); the contact surface's centroid is the
  rotation centre; each of the 12 infinitesimal displacements (±x, ±y, ±z, ±θx, ±θy, ±θz) of
  i is blocked iff it drives a non-negligible share of the contact surface into j.
* I: i is inserted in j iff a cross-section of i (perpendicular to some axis, at one of
  j's section levels) fills at least ``tol.insert_fill`` of a hole of j's cross-section.

Overlaps in the assembled pose (real CAD is modelled at nominal size) are measured with a
boolean intersection and classified (:func:`classify_overlap`): a thin shell around an x, y or
z axis is an interference fit (press, thread or snap, or as declared in product.yaml's
``fits``); anything else is a modelling error. A fit up to ``tol.max_fit_overlap_frac`` of the
smaller part is accepted: the pair is in contact, constrained along the axis, and the
overlap's own rays do not block either part along that axis; a snap fit's smaller part
deforms over its partner like a ``ring``. Other overlaps up to ``tol.max_overlap_frac`` are
forgiven as CAD noise (the sweep's baseline); larger ones are refused, every one named.

Deformable parts (§3.4.4): a ``ring`` part's rows of M use its shape stretched radially (in
its plane, about its centroid) by the first of ``tol.ring_scales`` that frees a direction
(Fig 3.9); its insertion row and column are zero. A ``string`` part takes part in every
relation through its rigid tips only (its mesh's connected components except the most
elongated one, the wire).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import numpy as np
import trimesh
from scipy import ndimage

from arcell.frames import DIRECTIONS, check_direction
from arcell.products.format import ProductError
from arcell.products.model import DEFORMABLE_KINDS, Product

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class Tolerances:
    """All tolerances of relation extraction (metres unless noted)."""

    grid: float = 0.25e-3  # ray spacing; smaller than the smallest feature that must block
    contact: float = 0.2e-3  # surfaces this close touch; a sweep colliding by less is touching
    lateral_cells: int = 1  # footprint erosion in cells: side contacts / facet slivers do not block
    normal_cos: float = 0.15  # a displacement is blocked by contact normals within acos(.) of it
    block_area_frac: float = 0.02  # ... covering at least this share of the contact surface
    min_contact_area: float = 0.5e-6  # m^2; less is no contact (C = 0)
    insert_fill: float = 0.5  # share of a hole's section the male part must fill
    level_step: float = 1.5e-3  # spacing of a female part's section levels
    max_levels: int = 24
    ring_scales: tuple[float, ...] = (1.02, 1.05, 1.1, 1.15, 1.2, 1.3, 1.5, 1.75, 2.0)
    max_overlap_frac: float = 0.05  # a non-fit overlap (volume / smaller part's) beyond this is a modelling error
    max_fit_overlap_frac: float = 0.35  # an interference fit's overlap (volume / smaller part's) accepted up to this
    fit_max_thickness_frac: float = 0.25  # a fit's overlap is a shell at most this thick (radially, / its radius)
    fit_min_coverage: float = 0.6  # ... going this share of the way round its axis (36 sectors)
    snap_max_length_frac: float = 0.3  # a fit this short along its axis (/ radius) is a snap (ring in a groove)
    thread_min_depth_frac: float = 0.05  # a fit this deep (radial thickness / radius) is a thread, else a press fit
    max_part_size: float = 2.0  # a part larger than this (m, across its box) is refused with a units hint
    max_ray_mb: float = 2048.0  # memory cap of all parts' ray layers: the grid is coarsened to fit it ...
    max_grid: float = 2e-3  # ... up to this spacing; a product that needs a coarser grid is refused

    def key(self) -> str:
        return repr(tuple(getattr(self, f.name) for f in fields(self)))


@dataclass
class Relations:
    """Two-part relations of a product, rows and columns in ``ids`` order.

    M[d] : (n, n) bool, interference-free matrix of direction d in DIRECTIONS. M[d][i, j] is
        True iff part i, moved along d from outside to its assembled pose (d = '-z': it comes
        down from above), does not collide with part j in its assembled pose. Touching is not
        colliding. The diagonal is False (Fig 4.3 (c)). For rigid pairs M['-z'][i, j] ==
        M['+z'][j, i] (moving i up past j is moving j down past i); ring rows use the stretched shape.
    I : (n, n) bool, insertion matrix: I[i, j] iff male part i is inserted in female part j (Fig 3.13).
    C : (n, n) int, degree of constraint, Eq 3.1: 12 - sum of the 12 constraint-free flags of
        the pair's contact; 0 without contact; symmetric.
    contact : (n, n) bool, the pair touches (C > 0 implies contact).
    """

    ids: list[str]
    M: dict[str, np.ndarray]
    I: np.ndarray  # noqa: E741 - the dissertation's name
    C: np.ndarray
    contact: np.ndarray
    ring_scale: dict[str, float] = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    overlaps: list[dict] = field(default_factory=list)  # every assembled-pose overlap and how it was treated

    def index(self, part_id: str) -> int:
        try:
            return self.ids.index(part_id)
        except ValueError:
            raise KeyError(f"no part {part_id!r} in relations") from None

    def free(self, d: str, moving: str, present: str) -> bool:
        """Can ``moving`` be assembled along ``d`` with ``present`` in place?"""
        return bool(self.M[d][self.index(moving), self.index(present)])

    def free_to_leave(self, d: str) -> np.ndarray:
        """(n, n) bool, Fig 4.3 (c)'s reading of M, the one Algorithm 1 uses: [i, k] is True iff part k
        can be translated along ``d`` away from part i in the assembled product.

        It is ``M[d]`` itself, not a copy under another meaning: i arriving along d with k in place
        and k leaving i along d are the same relative motion (i at ``-t d`` from k, t from infinity
        to 0). Read-only view.
        """
        v = self.M[check_direction(d)].view()
        v.setflags(write=False)
        return v

    def stacked(self) -> np.ndarray:
        """(6, n, n) bool, M in DIRECTIONS order."""
        return np.stack([self.M[d] for d in DIRECTIONS])

    def insertions(self) -> list[tuple[str, str]]:
        """(male, female) pairs."""
        return [(self.ids[i], self.ids[j]) for i, j in zip(*np.nonzero(self.I))]

    def to_dict(self) -> dict:
        return {
            "ids": list(self.ids),
            "M": {d: self.M[d].astype(int).tolist() for d in DIRECTIONS},
            "I": self.I.astype(int).tolist(),
            "C": self.C.astype(int).tolist(),
            "ring_scale": dict(self.ring_scale),
            "overlaps": [dict(o) for o in self.overlaps],
        }


# ---------------------------------------------------------------------------------------------
# per-part ray layers


@dataclass
class _Rays:
    """One part's surface crossings along axis ``a``, on cells (iu, iv) of the global grid."""

    a: int
    iu0: int
    iv0: int
    shape: tuple[int, int]
    layers: np.ndarray  # (nu, nv, L) float depths along a, sorted, +inf padded
    normals: np.ndarray  # (nu, nv, L, 3) outward unit normals, 0 padded
    count: np.ndarray  # (nu, nv) int
    zmin: np.ndarray  # (nu, nv), +inf where empty
    zmax: np.ndarray  # (nu, nv), -inf where empty
    eroded: np.ndarray  # (nu, nv) bool
    sections: dict = field(default_factory=dict)  # level -> (labels, areas) of holes


@dataclass
class _Geom:
    key: str
    mesh: trimesh.Trimesh  # in the product frame
    bounds: np.ndarray  # (2, 3)
    rays: list[_Rays]
    levels: list[np.ndarray]  # per axis: section levels


def _rasterise(V: np.ndarray, F: np.ndarray, N: np.ndarray, a: int, h: float):
    """Crossings of rays along axis a (through cell centres) with triangles: (iu, iv, depth, tri)."""
    ua, va = (a + 1) % 3, (a + 2) % 3
    keep = np.flatnonzero(np.abs(N[:, a]) > 1e-12)
    tri = V[F[keep]]
    U = tri[:, :, ua] / h - 0.5  # cell centre k sits at value k
    W = tri[:, :, va] / h - 0.5
    j0 = np.ceil(W.min(1)).astype(np.int64)
    j1 = np.ceil(W.max(1)).astype(np.int64)  # half-open rows: no crossing counted twice on shared edges
    nr = np.maximum(j1 - j0, 0)
    t = np.repeat(np.arange(len(tri)), nr)
    if t.size == 0:
        e = np.zeros(0, np.int64)
        return e, e, np.zeros(0), e
    offs = np.cumsum(nr) - nr
    j = j0[t] + (np.arange(t.size) - offs[t])
    vc = j.astype(np.float64)
    lo = np.full(t.size, np.inf)
    hi = np.full(t.size, -np.inf)
    Ut, Wt = U[t], W[t]
    for e0, e1 in ((0, 1), (1, 2), (2, 0)):
        pu, pv, qu, qv = Ut[:, e0], Wt[:, e0], Ut[:, e1], Wt[:, e1]
        ok = (vc >= np.minimum(pv, qv)) & (vc < np.maximum(pv, qv))
        with np.errstate(divide="ignore", invalid="ignore"):
            uu = pu + (vc - pv) * (qu - pu) / (qv - pv)
        lo = np.where(ok, np.minimum(lo, uu), lo)
        hi = np.where(ok, np.maximum(hi, uu), hi)
    valid = np.isfinite(lo) & np.isfinite(hi)
    i0 = np.where(valid, np.ceil(np.where(valid, lo, 0)), 0).astype(np.int64)
    i1 = np.where(valid, np.ceil(np.where(valid, hi, 0)), 0).astype(np.int64)
    nc = np.maximum(i1 - i0, 0)
    r = np.repeat(np.arange(t.size), nc)
    offs = np.cumsum(nc) - nc
    iu = i0[r] + (np.arange(r.size) - offs[r])
    iv = j[r]
    tt = t[r]
    fidx = keep[tt]
    n = N[fidx]
    p0 = V[F[fidx, 0]]
    um = (iu + 0.5) * h
    vm = (iv + 0.5) * h
    depth = p0[:, a] - (n[:, ua] * (um - p0[:, ua]) + n[:, va] * (vm - p0[:, va])) / n[:, a]
    return iu, iv, depth, fidx


def _make_rays(mesh: trimesh.Trimesh, a: int, tol: Tolerances) -> _Rays:
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    N = np.asarray(mesh.face_normals, dtype=np.float64)
    iu, iv, depth, fidx = _rasterise(V, F, N, a, tol.grid)
    pad = tol.lateral_cells + 1
    if iu.size == 0:
        shape = (1, 1)
        return _Rays(a, 0, 0, shape, np.full(shape + (1,), np.inf), np.zeros(shape + (1, 3)),
                     np.zeros(shape, int), np.full(shape, np.inf), np.full(shape, -np.inf),
                     np.zeros(shape, bool))
    iu0, iv0 = int(iu.min()) - pad, int(iv.min()) - pad
    nu, nv = int(iu.max()) - iu0 + 1 + pad, int(iv.max()) - iv0 + 1 + pad
    flat = (iu - iu0) * nv + (iv - iv0)
    order = np.lexsort((depth, flat))
    flat, depth, fidx = flat[order], depth[order], fidx[order]
    count = np.bincount(flat, minlength=nu * nv)
    starts = np.cumsum(count) - count
    rank = np.arange(flat.size) - starts[flat]
    L = int(count.max())
    layers = np.full((nu * nv, L), np.inf)
    layers[flat, rank] = depth
    normals = np.zeros((nu * nv, L, 3))
    normals[flat, rank] = N[fidx]
    has = count > 0
    zmin = np.where(has, layers[:, 0], np.inf)
    zmax = np.full(nu * nv, -np.inf)
    zmax[has] = layers[np.flatnonzero(has), count[has] - 1]
    mask = has.reshape(nu, nv)
    eroded = ndimage.binary_erosion(mask, structure=np.ones((3, 3), bool), iterations=tol.lateral_cells) \
        if tol.lateral_cells > 0 else mask
    return _Rays(a, iu0, iv0, (nu, nv), layers.reshape(nu, nv, L), normals.reshape(nu, nv, L, 3),
                 count.reshape(nu, nv), zmin.reshape(nu, nv), zmax.reshape(nu, nv), eroded)


def _levels(bounds: np.ndarray, a: int, tol: Tolerances) -> np.ndarray:
    lo, hi = bounds[0, a], bounds[1, a]
    k = int(np.clip(np.ceil((hi - lo) / tol.level_step), 4, tol.max_levels))
    # an irrational nudge keeps levels off the round coordinates faces sit on
    return lo + (np.arange(k) + 0.5 + 0.0137 * np.sqrt(2)) * (hi - lo) / k


def mesh_key(mesh: trimesh.Trimesh, pose: np.ndarray, kind: str) -> str:
    """Content hash of a part's geometry, pose and deformable kind (the relation cache key)."""
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(pose, dtype=np.float64).tobytes())
    h.update(kind.encode())
    return h.hexdigest()


def _make_geom(key: str, mesh: trimesh.Trimesh, tol: Tolerances) -> _Geom:
    bounds = np.asarray(mesh.bounds, dtype=np.float64)
    rays = [_make_rays(mesh, a, tol) for a in range(3)]
    levels = [_levels(bounds, a, tol) for a in range(3)]
    return _Geom(key, mesh, bounds, rays, levels)


def string_tips(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A string part's rigid tips: its connected components except the most elongated (the wire)."""
    bodies = mesh.split(only_watertight=False)
    if len(bodies) <= 1:
        return mesh
    elong = [float(np.max(b.extents)) / max(abs(float(b.volume)), 1e-18) ** (1 / 3) for b in bodies]
    keep = [b for k, b in enumerate(bodies) if k != int(np.argmax(elong))]
    return trimesh.util.concatenate(keep)


def stretch_ring(mesh: trimesh.Trimesh, scale: float) -> trimesh.Trimesh:
    """Ring mesh scaled by ``scale`` in its plane about its centroid (Fig 3.9); thickness unchanged."""
    axis = np.asarray(mesh.principal_inertia_vectors)[int(np.argmax(mesh.principal_inertia_components))]
    axis = axis / np.linalg.norm(axis)
    c = mesh.centroid
    S = scale * np.eye(3) + (1.0 - scale) * np.outer(axis, axis)
    T = np.eye(4)
    T[:3, :3] = S
    T[:3, 3] = c - S @ c
    m = mesh.copy()
    m.apply_transform(T)
    return m


# ---------------------------------------------------------------------------------------------
# pair tests


def _window(ra: _Rays, rb: _Rays):
    lu, hu = max(ra.iu0, rb.iu0), min(ra.iu0 + ra.shape[0], rb.iu0 + rb.shape[0])
    lv, hv = max(ra.iv0, rb.iv0), min(ra.iv0 + ra.shape[1], rb.iv0 + rb.shape[1])
    if lu >= hu or lv >= hv:
        return None
    sa = (slice(lu - ra.iu0, hu - ra.iu0), slice(lv - ra.iv0, hv - ra.iv0))
    sb = (slice(lu - rb.iu0, hu - rb.iu0), slice(lv - rb.iv0, hv - rb.iv0))
    return sa, sb, (lu, lv)


def _sweep(ri: _Rays, rj: _Rays, tol: Tolerances, baseline: bool = True,
           exclude: _Rays | None = None) -> tuple[bool, bool]:
    """(blocked moving along +a, blocked moving along -a) for part i with part j in place.

    ``baseline``: forgive the overlap the two have in the assembled pose (CAD interpenetration)
    and side contact (eroded footprints); a stretched ring gets no such allowance: it must
    clear everything it passes. ``exclude``: the rays of an interference fit's overlap along
    this axis (dilated), which block neither part.
    """
    w = _window(ri, rj)
    if w is None:
        return False, False
    sa, sb, (lu, lv) = w
    if baseline:
        shared = ri.eroded[sa] & rj.eroded[sb]
    else:
        shared = (ri.count[sa] > 0) & (rj.count[sb] > 0)
    if exclude is not None:
        shared = shared & ~_footprint(exclude, lu, lv, shared.shape, tol.lateral_cells + 1)
    if not shared.any():
        return False, False
    ai, bi = ri.zmin[sa][shared], ri.zmax[sa][shared]
    aj, bj = rj.zmin[sb][shared], rj.zmax[sb][shared]
    base = np.maximum(0.0, np.minimum(bi, bj) - np.maximum(ai, aj)) if baseline else 0.0
    plus = bool(np.any((bi - aj) - base > tol.contact))
    minus = bool(np.any((bj - ai) - base > tol.contact))
    return plus, minus


def _footprint(r: _Rays, lu: int, lv: int, shape: tuple[int, int], dilate: int) -> np.ndarray:
    """(shape) bool: cells of the window starting at (lu, lv) that r's rays cross, dilated by ``dilate`` cells."""
    m = r.count > 0
    if dilate > 0:
        m = ndimage.binary_dilation(m, structure=np.ones((3, 3), bool), iterations=dilate)
    out = np.zeros(shape, bool)
    u0, v0 = r.iu0 - lu, r.iv0 - lv
    su = slice(max(u0, 0), min(u0 + m.shape[0], shape[0]))
    sv = slice(max(v0, 0), min(v0 + m.shape[1], shape[1]))
    if su.start < su.stop and sv.start < sv.stop:
        out[su, sv] = m[su.start - u0:su.stop - u0, sv.start - v0:sv.stop - v0]
    return out


def _overlap_depth(ri: _Rays, rj: _Rays, eroded: bool = True) -> float:
    """Largest per-ray overlap of the two parts' extents along this axis (a cheap overlap screen)."""
    w = _window(ri, rj)
    if w is None:
        return 0.0
    sa, sb, _ = w
    shared = ri.eroded[sa] & rj.eroded[sb] if eroded else (ri.count[sa] > 0) & (rj.count[sb] > 0)
    if not shared.any():
        return 0.0
    ai, bi = ri.zmin[sa][shared], ri.zmax[sa][shared]
    aj, bj = rj.zmin[sb][shared], rj.zmax[sb][shared]
    return float(np.max(np.minimum(bi, bj) - np.maximum(ai, aj)))


def _contact_points(ri: _Rays, rj: _Rays, tol: Tolerances):
    """Points of i's surface touching j along this axis' rays: (points (m,3), normals (m,3), weights (m,))."""
    w = _window(ri, rj)
    empty = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    if w is None:
        return empty
    sa, sb, (lu, lv) = w
    shared = (ri.count[sa] > 0) & (rj.count[sb] > 0)
    if not shared.any():
        return empty
    cu, cv = np.nonzero(shared)
    Li = ri.layers[sa][cu, cv]  # (s, L1)
    Lj = rj.layers[sb][cu, cv]  # (s, L2)
    Ni = ri.normals[sa][cu, cv]  # (s, L1, 3)
    Nj = rj.normals[sb][cu, cv]
    a = ri.a
    with np.errstate(invalid="ignore"):  # inf - inf on padded layers
        d = np.abs(Li[:, :, None] - Lj[:, None, :])  # (s, L1, L2)
        gap = d * np.abs(Ni[:, :, None, a])
    facing = np.einsum("sik,sjk->sij", Ni, Nj) < -0.5
    hit = (gap <= tol.contact) & facing & np.isfinite(d)
    touch = hit.any(axis=2)  # (s, L1)
    s_idx, l_idx = np.nonzero(touch)
    if s_idx.size == 0:
        return empty
    h = tol.grid
    pts = np.zeros((s_idx.size, 3))
    pts[:, (a + 1) % 3] = (cu[s_idx] + lu + 0.5) * h
    pts[:, (a + 2) % 3] = (cv[s_idx] + lv + 0.5) * h
    pts[:, a] = Li[s_idx, l_idx]
    nrm = Ni[s_idx, l_idx]
    wts = h * h * np.abs(nrm[:, a])  # summed over three axes this is the surface area
    return pts, nrm, wts


_ROT_AXES = np.eye(3)


def constraint_free(points: np.ndarray, normals: np.ndarray, weights: np.ndarray,
                    tol: Tolerances) -> np.ndarray:
    """(12,) int, F_j of Eq 3.1 for the contact surface given by points / i's outward normals / areas.

    Order: +x, -x, +y, -y, +z, -z translations, then +θx, -θx, +θy, -θy, +θz, -θz rotations
    about the contact surface's centroid. 1 = the infinitesimal displacement is free.
    """
    area = float(weights.sum())
    F = np.ones(12, dtype=int)
    if area <= 0:
        return F
    c = (points * weights[:, None]).sum(0) / area
    thresh = tol.block_area_frac * area
    for k in range(3):
        for s, sign in enumerate((1.0, -1.0)):
            d = sign * _ROT_AXES[k]
            blocked = weights[normals @ d > tol.normal_cos].sum() > thresh
            F[2 * k + s] = 0 if blocked else 1
    r = points - c
    for k in range(3):
        v = np.cross(_ROT_AXES[k], r)  # velocity of each point under +θk
        vl = np.linalg.norm(v, axis=1)
        far = vl > 2 * tol.grid  # points on the rotation axis hardly move
        vn = np.einsum("ij,ij->i", v, normals)
        q = np.where(far, vn / np.where(far, vl, 1.0), 0.0)  # cosine between motion and normal
        for s, sign in enumerate((1.0, -1.0)):
            blocked = weights[sign * q > tol.normal_cos].sum() > thresh
            F[6 + 2 * k + s] = 0 if blocked else 1
    return F


def _degree_of_constraint(gi: _Geom, gj: _Geom, tol: Tolerances, fit: trimesh.Trimesh | None = None,
                          fit_axis: int | None = None) -> tuple[int, float]:
    """C of Eq 3.1 and the contact area; an interference fit adds its overlap's surface to the contact
    surface and is constrained along its axis."""
    parts = [_contact_points(gi.rays[a], gj.rays[a], tol) for a in range(3)]
    if fit is not None and len(fit.faces):
        parts.append((np.asarray(fit.triangles_center), np.asarray(fit.face_normals), np.asarray(fit.area_faces)))
    P = np.concatenate([p[0] for p in parts])
    N = np.concatenate([p[1] for p in parts])
    W = np.concatenate([p[2] for p in parts])
    area = float(W.sum())
    if area < tol.min_contact_area and fit is None:
        return 0, area
    F = constraint_free(P, N, W, tol)
    if fit_axis is not None:
        F[2 * fit_axis] = F[2 * fit_axis + 1] = 0
    return int(12 - F.sum()), max(area, tol.min_contact_area)


def _holes(r: _Rays, level: float):
    """Hole labels and areas (in cells) of the part's cross-section at ``level`` along r.a."""
    got = r.sections.get(level)
    if got is None:
        inside = ((r.layers < level).sum(axis=2) % 2) == 1
        # holes = components of the outside that do not reach the grid's border (binary_fill_holes'
        # definition, same connectivity) in one labelling pass instead of its iterated dilation
        lab, n = ndimage.label(~inside)
        border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
        remap = np.zeros(n + 1, dtype=np.int64)
        hole_ids = np.setdiff1d(np.arange(1, n + 1), border)
        remap[hole_ids] = np.arange(1, hole_ids.size + 1)
        labels = remap[lab].astype(np.uint8 if hole_ids.size < 255 else np.int32)  # kept per level: keep it small
        areas = np.bincount(labels.ravel(), minlength=hole_ids.size + 1)
        got = (labels, areas)
        r.sections[level] = got
    return got


def _inserted(gi: _Geom, gj: _Geom, tol: Tolerances) -> bool:
    """Is part i (male) inserted in part j (female)?"""
    for a in range(3):
        ri, rj = gi.rays[a], gj.rays[a]
        w = _window(ri, rj)
        if w is None:
            continue
        si, sj, _ = w
        lo, hi = gi.bounds[0, a] + tol.contact, gi.bounds[1, a] - tol.contact
        for level in gj.levels[a]:
            if not lo < level < hi:
                continue
            labels, areas = _holes(rj, float(level))
            if len(areas) <= 1:
                continue
            lab = labels[sj]
            if not lab.any():
                continue
            inside_i = ((ri.layers[si] < level).sum(axis=2) % 2) == 1
            filled = np.bincount(lab[inside_i & (lab > 0)], minlength=len(areas))
            if np.any(filled[1:] >= tol.insert_fill * areas[1:]):
                return True
    return False


def _aabb_overlap(bi: np.ndarray, bj: np.ndarray, pad: float) -> bool:
    return bool(np.all(bi[0] - pad <= bj[1]) and np.all(bj[0] - pad <= bi[1]))


def _intersection(mi: trimesh.Trimesh, mj: trimesh.Trimesh) -> trimesh.Trimesh | None:
    """The two meshes' common volume as a mesh (None when empty or when manifold cannot take a mesh)."""
    import manifold3d as mf

    def man(m):
        return mf.Manifold(mf.Mesh(vert_properties=np.asarray(m.vertices, np.float64),
                                   tri_verts=np.asarray(m.faces, np.uint32)))

    try:
        out = (man(mi) ^ man(mj)).to_mesh()
    except Exception:  # a mesh manifold cannot take: do not call it interpenetration
        return None
    V = np.asarray(out.vert_properties, dtype=np.float64)[:, :3]
    F = np.asarray(out.tri_verts, dtype=np.int64)
    if len(F) == 0:
        return None
    return trimesh.Trimesh(V, F, process=False)


def _overlap_volume(mi: trimesh.Trimesh, mj: trimesh.Trimesh) -> float:
    X = _intersection(mi, mj)
    return 0.0 if X is None else abs(float(X.volume))


def classify_overlap(X: trimesh.Trimesh, tol: Tolerances, axis: int | None = None) -> dict:
    """Is the overlap X a thin shell around an x, y or z axis (an interference fit)?

    Returns {"axis": 0|1|2 or None, "radius", "thickness", "length" (m), "coverage" (share of 36
    sectors round the axis), "kind": 'snap'|'thread'|'press' or None when not a shell}. The
    axis is the one (of x, y, z, or ``axis`` alone when given) whose circle fits the overlap's
    surface best; thickness is the 5-95 % spread of the surface's distance to it.
    """
    C = np.asarray(X.triangles_center)
    area = np.asarray(X.area_faces)
    N = np.asarray(X.face_normals)
    Vf = np.asarray(X.vertices)[np.asarray(X.faces)]
    best = {"axis": None, "radius": 0.0, "thickness": 0.0, "length": 0.0, "coverage": 0.0, "kind": None}
    if len(C) < 3 or area.sum() <= 0:
        return best
    score = np.inf
    for a in ([axis] if axis is not None else range(3)):
        # the shell's side walls face away from (or towards) the axis: weight faces by the in-plane part
        # of their normal, so end rings and zero-thickness slivers of coplanar contact do not count
        w = area * (1.0 - N[:, a] ** 2)
        if w.sum() <= 1e-12 * area.sum():
            continue
        w = w / w.sum()
        u, v = C[:, (a + 1) % 3], C[:, (a + 2) % 3]
        A = np.column_stack([2 * u, 2 * v, np.ones_like(u)]) * np.sqrt(w)[:, None]
        b = (u * u + v * v) * np.sqrt(w)
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
        cu, cv, c0 = sol
        R2 = c0 + cu * cu + cv * cv
        if not R2 > 0:
            continue
        R = float(np.sqrt(R2))
        r = np.hypot(u - cu, v - cv)
        order = np.argsort(r)
        cw = np.cumsum(w[order])
        lo, hi = r[order][np.searchsorted(cw, 0.05)], r[order][min(np.searchsorted(cw, 0.95), len(r) - 1)]
        thick = float(hi - lo)
        ang = np.arctan2(v - cv, u - cu)
        sectors = np.bincount(((ang + np.pi) / (2 * np.pi) * 36).astype(int) % 36, weights=w, minlength=36)
        coverage = float(np.mean(sectors > 0.1 / 36))
        rel = thick / R
        if rel < score:
            score = rel
            side = w > 1e-3 / len(w)
            length = float(np.ptp(Vf[side][:, :, a])) if side.any() else 0.0
            best = {"axis": a, "radius": R, "thickness": thick, "length": length, "coverage": coverage, "kind": None}
    if best["axis"] is None:
        return best
    R, t = best["radius"], best["thickness"]
    if t <= tol.fit_max_thickness_frac * R and best["coverage"] >= tol.fit_min_coverage:
        if best["length"] <= tol.snap_max_length_frac * R:
            best["kind"] = "snap"
        elif t >= tol.thread_min_depth_frac * R:
            best["kind"] = "thread"
        else:
            best["kind"] = "press"
    return best


# ---------------------------------------------------------------------------------------------
# pair record, cache, extraction


@dataclass
class _Pair:
    """Relations of an unordered pair (i, j) computed from geometry keys (ki, kj)."""

    blocked_i: dict  # direction -> bool, i moving with j present
    blocked_j: dict  # direction -> bool, j moving with i present
    ins_ij: bool
    ins_ji: bool
    C: int
    area: float
    overlap: dict | None = None  # the assembled-pose overlap and its treatment (ids as computed)


class RelationCache:
    """Per-part ray layers and per-pair relations keyed by mesh content hash + pose.

    Re-extracting a product after a part swap recomputes only the swapped part's layers and
    the pairs that touch it. Tolerances are part of the key.
    """

    def __init__(self, max_geoms: int = 2000):
        self.geoms: dict[str, _Geom] = {}
        self.pairs: dict[tuple[str, str], _Pair] = {}
        self.rings: dict[tuple, tuple[float, dict]] = {}
        self.max_geoms = max_geoms

    def clear(self) -> None:
        self.geoms.clear()
        self.pairs.clear()
        self.rings.clear()

    def mark(self) -> tuple[set, set, set]:
        """What the cache holds now (for :meth:`rollback`)."""
        return set(self.geoms), set(self.pairs), set(self.rings)

    def rollback(self, mark: tuple[set, set, set]) -> int:
        """Drop what was added since ``mark`` (a failed plan's parts: their ray layers can be GBs); how many."""
        n = 0
        for store, keep in zip((self.geoms, self.pairs, self.rings), mark):
            for k in [k for k in store if k not in keep]:
                del store[k]
                n += 1
        return n


def validate_product(product: Product) -> None:
    """Raise ProductError naming the part and the problem for input relations cannot use."""
    if not product.parts:
        raise ProductError(f"product {product.name!r} has zero parts")
    if len(product.parts) == 1:  # the GA's crossover needs two cut points: say so before it fails
        only = product.parts[0].id
        raise ProductError(f"product {product.name!r} has one part ({only!r}): there is nothing to sequence; "
                           f"an assembly needs at least 2 parts", part=str(only))
    seen: set[str] = set()
    for p in product.parts:
        if not isinstance(p.id, str) or not p.id:
            raise ProductError(f"a part has an empty or non-string id {p.id!r}", part=str(p.id))
        if p.id in seen:
            raise ProductError(f"duplicate part id {p.id!r}", part=p.id)
        seen.add(p.id)
        if p.deformable not in DEFORMABLE_KINDS:
            raise ProductError(f"part {p.id!r}: unknown deformable kind {p.deformable!r} "
                               f"(one of {DEFORMABLE_KINDS})", part=p.id)
        T = np.asarray(p.pose, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ProductError(f"part {p.id!r}: pose must be a finite (4, 4) matrix", part=p.id)
        m = p.mesh
        if m is None or not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
            raise ProductError(f"part {p.id!r}: mesh is missing or empty", part=p.id)
        if not np.all(np.isfinite(m.vertices)):
            raise ProductError(f"part {p.id!r}: mesh has NaN or infinite vertices", part=p.id)
        if not m.is_watertight:
            raise ProductError(f"part {p.id!r}: mesh is not watertight (open or non-manifold surface)",
                               part=p.id)
        if abs(float(m.volume)) <= 0.0:
            raise ProductError(f"part {p.id!r}: mesh encloses no volume", part=p.id)


_BYTES_PER_CELL = 4 * (8 + 24) + 3 * 8 + 1  # 4 crossings (depth + normal) per ray, count, zmin, zmax, eroded:
# what belt_drive, case_study_1 and motor_plate_bolts hold (1.4-1.7x the two crossings of a convex part)


def _part_boxes(product: Product) -> np.ndarray:
    """(n, 3) extents of each part's bounding box in the product frame (its mesh box's corners posed)."""
    out = []
    for p in product.parts:
        lo, hi = np.asarray(p.mesh.bounds, dtype=np.float64)
        corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        c = corners @ np.asarray(p.pose, dtype=np.float64).T
        out.append(np.ptp(c[:, :3], axis=0))
    return np.asarray(out)


def _length(x: float) -> str:
    return f"{x:.3g} m" if x >= 1.0 else f"{x * 1e3:.3g} mm"


def ray_bytes(boxes: np.ndarray, h: float, tol: Tolerances) -> float:
    """About the bytes the ray layers of parts with these box extents take at grid spacing h (their boxes
    full of rays with 4 crossings each)."""
    pad = 2 * (tol.lateral_cells + 1) + 1
    with np.errstate(over="ignore", invalid="ignore"):
        n = np.ceil(boxes / h) + pad  # cells along x, y, z
        cells = n[:, 1] * n[:, 2] + n[:, 2] * n[:, 0] + n[:, 0] * n[:, 1]  # rays along x, y and z
    return float(np.sum(cells)) * _BYTES_PER_CELL


def pick_grid(product: Product, tol: Tolerances) -> float:
    """The ray spacing for ``product``: ``tol.grid``, coarsened so the ray layers fit ``tol.max_ray_mb``.

    Raises ProductError before anything is allocated when a part is larger than ``tol.max_part_size``
    or the cap would need a grid coarser than ``tol.max_grid``: both are what a units mistake (mm
    meshes read as metres) looks like, and the message says so.
    """
    boxes = _part_boxes(product)
    size = boxes.max(axis=1)
    big = int(np.argmax(size))
    pid = product.parts[big].id
    hint = ("is `units` right? (product.yaml `units: mm` for meshes in millimetres; a CAD scene: "
            "`--units mm`)")
    if size[big] > tol.max_part_size:
        raise ProductError(f"parts are {_length(size[big])} across (part {pid!r}; the cell takes parts up to "
                           f"{_length(tol.max_part_size)}): {hint}", part=pid)
    cap = tol.max_ray_mb * 1e6
    h = tol.grid
    for _ in range(40):
        need = ray_bytes(boxes, h, tol)
        if need <= cap:
            break
        h *= 1.02 * math.sqrt(need / cap)
    if h > tol.max_grid * (1 + 1e-9) or ray_bytes(boxes, h, tol) > cap:
        raise ProductError(f"relation extraction would need {ray_bytes(boxes, tol.grid, tol) / 1e9:.3g} GB of ray "
                           f"layers at a {_length(tol.grid)} grid, and a {_length(h)} grid to fit its "
                           f"{tol.max_ray_mb:g} MB cap (coarsest {_length(tol.max_grid)}): parts are "
                           f"{_length(size[big])} across, {len(size)} parts (largest {pid!r}): {hint}", part=pid)
    return h


def _relation_mesh(p) -> trimesh.Trimesh:
    m = p.mesh_in_product()
    if p.deformable == "string":
        m = string_tips(m)
    if m.volume < 0:  # inverted winding: rays need outward normals
        m.invert()
    return m


def extract_relations(product: Product, tol: Tolerances | None = None, cache: RelationCache | None = None,
                      progress: Callable[[str, float], None] | None = None) -> Relations:
    """Interference-free, insertion and degree-of-constraint matrices of ``product`` (§3.4).

    Raises ProductError (naming the part) on bad input: zero parts, duplicate ids, empty,
    NaN or non-watertight meshes, unknown deformable kinds, parts interpenetrating far
    beyond contact tolerance in the assembled pose. ``cache`` makes re-extraction after a
    part swap incremental; ``progress(stage, fraction)`` is called while it runs.
    """
    tol = tol or Tolerances()
    cache = cache if cache is not None else RelationCache()
    t0 = time.perf_counter()
    validate_product(product)
    grid = pick_grid(product, tol)  # refuses absurd sizes before any ray is cast
    if grid != tol.grid:
        log.warning("relations of %s: ray grid coarsened from %s to %s to stay within %g MB", product.name,
                    _length(tol.grid), _length(grid), tol.max_ray_mb)
        tol = dataclasses.replace(tol, grid=grid)
    declared = _declared_fits(product)
    parts = product.parts
    n = len(parts)
    ids = [p.id for p in parts]
    tkey = tol.key()

    geoms: list[_Geom] = []
    new_geoms = 0
    for k, p in enumerate(parts):
        key = hashlib.sha1((mesh_key(p.mesh, p.pose, p.deformable) + tkey).encode()).hexdigest()
        g = cache.geoms.get(key)
        if g is None:
            g = _make_geom(key, _relation_mesh(p), tol)
            cache.geoms[key] = g
            new_geoms += 1
        geoms.append(g)
        if progress:
            progress("rays", (k + 1) / n)
    t_rays = time.perf_counter()

    M = {d: np.zeros((n, n), dtype=bool) for d in DIRECTIONS}
    I = np.zeros((n, n), dtype=bool)  # noqa: E741
    C = np.zeros((n, n), dtype=int)
    contact = np.zeros((n, n), dtype=bool)
    computed = 0
    pad = tol.contact + tol.grid
    total = n * (n - 1) // 2
    done = 0
    overlaps: list[dict] = []
    snap_rings: set[int] = set()
    for i in range(n):
        for j in range(i + 1, n):
            gi, gj = geoms[i], geoms[j]
            fit = declared.get(frozenset((ids[i], ids[j])))
            pk = (gi.key, gj.key, None if fit is None else (fit["kind"], fit.get("axis")))
            rec = cache.pairs.get(pk)
            if rec is None:
                rec = _compute_pair(ids[i], ids[j], gi, gj, tol, pad, fit)
                cache.pairs[pk] = rec
                computed += 1
            if rec.overlap is not None:
                ov = dict(rec.overlap, parts=[ids[i], ids[j]])
                overlaps.append(ov)
                if ov["treatment"] == "fit" and ov["kind"] == "snap":
                    k = i if abs(gi.mesh.volume) <= abs(gj.mesh.volume) else j
                    if parts[k].deformable == "rigid":
                        snap_rings.add(k)
                        ov["note"] = f"{ids[k]!r} deforms over {ids[j if k == i else i]!r} (ring)"
            for d in DIRECTIONS:
                M[d][i, j] = not rec.blocked_i[d]
                M[d][j, i] = not rec.blocked_j[d]
            I[i, j], I[j, i] = rec.ins_ij, rec.ins_ji
            C[i, j] = C[j, i] = rec.C
            contact[i, j] = contact[j, i] = rec.area >= tol.min_contact_area
            done += 1
        if progress and total:
            progress("pairs", done / total)

    refused = [o for o in overlaps if o["treatment"] == "refused"]
    if refused:
        raise ProductError("; ".join(o["reason"] for o in refused), part=refused[0]["parts"][0])
    ring_scale: dict[str, float] = {}
    for i, p in enumerate(parts):
        if p.deformable == "ring" or i in snap_rings:
            I[i, :] = False
            I[:, i] = False
            ring_scale[p.id] = _ring_rows(i, parts, geoms, M, tol, cache)

    t_end = time.perf_counter()
    stats = {"grid_m": tol.grid, "parts": n, "pairs": total, "pairs_computed": computed, "parts_rasterised": new_geoms,
             "t_rays_s": t_rays - t0, "t_pairs_s": t_end - t_rays, "t_total_s": t_end - t0}
    log.info("relations of %s: %d parts, %d/%d pairs computed in %.2f s", product.name, n, computed,
             total, t_end - t0)
    return Relations(ids=ids, M=M, I=I, C=C, contact=contact, ring_scale=ring_scale, stats=stats,
                     overlaps=overlaps)


def _declared_fits(product: Product) -> dict[frozenset, dict]:
    out = {}
    ids = set(product.ids)
    for f in getattr(product, "fits", None) or []:
        a, b = f["parts"]
        if a not in ids or b not in ids:
            raise ProductError(f"fits: unknown part in {list(f['parts'])}", part=a if a not in ids else b)
        out[frozenset((a, b))] = f
    return out


def _mm(p) -> str:
    return "(" + ", ".join(f"{1e3 * float(v):.2f}" for v in p) + ") mm"


def _judge_overlap(id_i: str, id_j: str, X: trimesh.Trimesh, vi: float, vj: float, tol: Tolerances,
                   declared: dict | None) -> dict:
    """The overlap record: measured, classified, and treated as a fit, forgiven, or refused (with the reason)."""
    vol = abs(float(X.volume))
    smaller = max(min(abs(vi), abs(vj)), 1e-30)
    frac = vol / smaller
    axis = None if declared is None or not declared.get("axis") else "xyz".index(declared["axis"])
    cl = classify_overlap(X, tol, axis)
    at = np.asarray(X.vertices).mean(axis=0) if cl["axis"] is None else X.center_mass
    rec = {"volume_mm3": vol * 1e9, "frac": frac, "at_mm": [1e3 * float(v) for v in at],
           "axis": None if cl["axis"] is None else "xyz"[cl["axis"]], "kind": cl["kind"],
           "declared": declared is not None, "radius_mm": 1e3 * cl["radius"], "thickness_mm": 1e3 * cl["thickness"],
           "length_mm": 1e3 * cl["length"], "coverage": cl["coverage"]}
    head = (f"parts {id_i!r} and {id_j!r} interpenetrate in the assembled pose by {vol * 1e9:.3g} mm^3 "
            f"({100 * frac:.3g} % of the smaller part) around {_mm(at)}")
    decl = (f"declare it in product.yaml (fits: [{{parts: [{id_i}, {id_j}], kind: press|thread|snap, "
            f"axis: x|y|z}}])")
    if declared is not None:
        rec["kind"] = declared["kind"]
        if axis is None and cl["kind"] is None:
            rec["axis"] = None
            rec["treatment"] = "refused"
            rec["reason"] = (f"{head}: declared a {declared['kind']} fit, but the overlap is not a thin shell around "
                             f"an x, y or z axis; fix: give the fit's axis in product.yaml (axis: x|y|z)")
            return rec
        rec["axis"] = "xyz"[cl["axis"]]
        rec["treatment"] = "fit"
        rec["reason"] = f"declared {declared['kind']} fit along {rec['axis']}"
        return rec
    if cl["kind"] is not None and frac <= tol.max_fit_overlap_frac:
        rec["treatment"] = "fit"
        rec["reason"] = (f"{cl['kind']} fit along {rec['axis']} (a shell r {rec['radius_mm']:.2f} mm, "
                         f"{rec['thickness_mm']:.3g} mm thick, {rec['length_mm']:.3g} mm long)")
        return rec
    if cl["kind"] is not None:
        rec["treatment"] = "refused"
        rec["reason"] = (f"{head}: shaped like a {cl['kind']} fit along {rec['axis']}, but beyond the fit limit "
                         f"{100 * tol.max_fit_overlap_frac:g} % (max_fit_overlap_frac, --max-fit-overlap); fix: "
                         f"check the two diameters in the model, raise the limit, or {decl}")
        return rec
    if frac <= tol.max_overlap_frac:
        rec["treatment"] = "forgiven"
        rec["reason"] = (f"not a fit; within {100 * tol.max_overlap_frac:g} % (max_overlap_frac): CAD noise, "
                         f"forgiven as the sweep's baseline")
        return rec
    rec["treatment"] = "refused"
    rec["reason"] = (f"{head}, beyond {100 * tol.max_overlap_frac:g} % (max_overlap_frac) and not a fit (the overlap "
                     f"is not a thin shell around an x, y or z axis); fix: correct the model's poses or sizes, or "
                     f"{decl}")
    return rec


def _compute_pair(id_i: str, id_j: str, gi: _Geom, gj: _Geom, tol: Tolerances, pad: float,
                  declared: dict | None = None) -> _Pair:
    blocked_i = dict.fromkeys(DIRECTIONS, False)
    blocked_j = dict.fromkeys(DIRECTIONS, False)
    near = _aabb_overlap(gi.bounds, gj.bounds, pad)
    ov, X = None, None
    if near:
        depth = min(_overlap_depth(gi.rays[a], gj.rays[a], eroded=False) for a in range(3))
        if depth > tol.contact or declared is not None:
            X = _intersection(gi.mesh, gj.mesh)
            if X is not None and abs(float(X.volume)) > 0:
                ov = _judge_overlap(id_i, id_j, X, gi.mesh.volume, gj.mesh.volume, tol, declared)
            elif declared is not None:
                ov = {"volume_mm3": 0.0, "frac": 0.0, "kind": declared["kind"], "axis": declared.get("axis"),
                      "declared": True, "treatment": "contact",
                      "reason": "declared fit, but the parts do not overlap: plain contact"}
    fit_axis = "xyz".index(ov["axis"]) if ov is not None and ov["treatment"] == "fit" else None
    excl = _make_rays(X, fit_axis, tol) if fit_axis is not None else None
    for a, ax in enumerate("xyz"):
        plus, minus = _sweep(gi.rays[a], gj.rays[a], tol, exclude=excl if a == fit_axis else None)
        blocked_i["+" + ax], blocked_i["-" + ax] = plus, minus
        blocked_j["-" + ax], blocked_j["+" + ax] = plus, minus  # transposition symmetry
    if not near:
        return _Pair(blocked_i, blocked_j, False, False, 0, 0.0)
    if fit_axis is not None:
        c, area = _degree_of_constraint(gi, gj, tol, X, fit_axis)
    else:
        c, area = _degree_of_constraint(gi, gj, tol)
    return _Pair(blocked_i, blocked_j, _inserted(gi, gj, tol), _inserted(gj, gi, tol), c, area, ov)


def _ring_rows(i: int, parts, geoms: list[_Geom], M: dict, tol: Tolerances, cache: RelationCache) -> float:
    """Replace ring part i's rows of M by those of its stretched shape; return the scale adopted."""
    others = tuple(g.key for k, g in enumerate(geoms) if k != i)
    ck = (geoms[i].key, others)
    got = cache.rings.get(ck)
    if got is None:
        base = geoms[i].mesh
        n = len(parts)
        rows = None
        scale = 1.0
        for s in tol.ring_scales:
            g = _make_geom(f"{geoms[i].key}@{s}", stretch_ring(base, s), tol)
            rows = {d: np.ones(n, dtype=bool) for d in DIRECTIONS}
            for j in range(n):
                if j == i:
                    continue
                for a, ax in enumerate("xyz"):
                    plus, minus = _sweep(g.rays[a], geoms[j].rays[a], tol, baseline=False)
                    rows["+" + ax][j] = not plus
                    rows["-" + ax][j] = not minus
            scale = s
            if any(rows[d][np.arange(n) != i].all() for d in DIRECTIONS):
                break
        got = (scale, rows)
        cache.rings[ck] = got
    scale, rows = got
    for d in DIRECTIONS:
        M[d][i, :] = rows[d]
        M[d][i, i] = False
    return scale
