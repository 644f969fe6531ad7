"""Collision geometry for dynamic parts that keeps holes open: convex pieces, cached, with their fidelity.

pybullet collides a dynamic body only through convex shapes; one convex hull per part fills every
bore, slot and pocket, so no pin can physically enter a hole. Here a part becomes a compound of
convex prisms, built by slicing:

1. The part is cut into slabs along one of its axes, at every level where its cross-section
   changes shape (the mesh's vertex levels; a slab is split further where a sloped face would
   move more than ``tol`` across it). Consecutive slabs with the same cross-section merge.
2. Each slab's mid-level cross-section (shapely polygons with holes) is cut into convex pieces:
   a constrained Delaunay triangulation, then Hertel-Mehlhorn-style merging of neighbours while
   the merged piece's convex hull stays within ``tol`` of it (so a 128-gon bore becomes ~20 pieces
   whose chords reach at most ``tol`` into it, instead of 128).
3. Each piece is extruded over its slab: a convex prism.

Faces parallel to the slicing axis (bores, shafts, plate edges) are reproduced to within ``tol``;
the axis (x, y or z of the part frame) is the one that gives the fewest pieces. The outcome is
measured, not assumed (:class:`Fidelity`):

- ``max_deviation_mm``: how far the collision shape reaches outside the part's surface (the largest
  distance of a sampled point on a piece, outside the part, to the part's surface): this is what
  closes clearances;
- ``max_gap_mm``: how far the part's surface lies outside every piece (material the shape misses);
- ``volume_ratio``: total piece volume / part volume.

pybullet's V-HACD closed a 10.5 mm bore in a probe here, and CoACD's coarsest allowed threshold
(1 % of the part's size) reached 0.5 mm into one; both are kept out of this path.

A part that is convex already (hull volume within ``convex_tol`` of its own) keeps its hull. Each
result is cached per mesh content and parameters (SHA-1) as ``<cache>/<hash>.npz``.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import trimesh

log = logging.getLogger(__name__)

DEFAULT_CACHE = Path(os.environ.get("ARCELL_COLLISION_CACHE", Path.home() / ".cache" / "arcell" / "collision"))


@dataclass(frozen=True)
class DecompositionParams:
    """How parts are cut into convex pieces (metres)."""

    tol: float = 5e-5  # largest distance a piece may reach outside the part (a 0.1 mm clearance stays open)
    convex_tol: float = 0.002  # hull volume / part volume - 1 below this: the part is convex, its hull is exact
    level_merge: float = 1e-5  # vertex levels closer than this are one level (thinner slabs are unstable to section)
    max_slabs: int = 400  # per axis; an axis that needs more is not used
    max_pieces: int = 2000  # per part; more: fall back to the axis with the fewest
    deviation_samples: int = 3000  # surface points per check of max_deviation_mm / max_gap_mm

    def __post_init__(self):
        if not (self.tol > 0 and self.convex_tol >= 0 and self.max_slabs >= 1 and self.max_pieces >= 1):
            raise ValueError("tol must be > 0, convex_tol >= 0, max_slabs and max_pieces >= 1")

    def key(self) -> str:
        return repr(tuple(getattr(self, f.name) for f in fields(self) if f.name != "deviation_samples"))


@dataclass(frozen=True)
class Fidelity:
    """How well a part's collision pieces match its surface (see module doc)."""

    method: str  # 'hull' (the part is convex) or 'slabs:<axis>'
    pieces: int
    max_deviation_mm: float
    max_gap_mm: float
    volume_ratio: float
    seconds: float  # time to decompose (as computed; the cache keeps it)
    cached: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Decomposition:
    """Convex pieces of one part, in the part's mesh frame: (vertices (k, 3), faces (m, 3)) each."""

    pieces: list[tuple[np.ndarray, np.ndarray]]
    fidelity: Fidelity
    key: str = field(default="")


def mesh_key(mesh: trimesh.Trimesh, params: DecompositionParams) -> str:
    """Content hash of a mesh and the decomposition parameters (the cache key)."""
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(params.key().encode())
    return h.hexdigest()[:20]


# --------------------------------------------------------------------------- 2-D convex pieces
def _almost_convex(poly, tol: float) -> bool:
    """Whether the convex hull of ``poly`` reaches at most ``tol`` beyond it (a polygon with a hole never does).

    The hull adds pockets, each between a hull edge (a chord) and a concave chain of ``poly`` that runs
    from one end of the chord to the other; every point of the chord is within the chain's depth below
    it of the chain. So the deepest vertex of ``poly`` under its hull's boundary bounds the reach.
    """
    import shapely

    if len(poly.interiors):
        return False
    hull = poly.convex_hull
    if hull.area - poly.area <= 1e-18:
        return True
    pts = shapely.points(np.asarray(poly.exterior.coords))
    return float(shapely.distance(hull.exterior, pts).max()) <= tol


def _edge_keys(poly) -> list:
    c = np.round(np.asarray(poly.exterior.coords)[:-1], 12)
    return [tuple(sorted((tuple(c[i]), tuple(c[(i + 1) % len(c)])))) for i in range(len(c))]


def convex_pieces_2d(poly, tol: float) -> list:
    """Convex polygons (shapely) covering ``poly`` (a shapely Polygon, holes allowed), each within ``tol``
    of the region it stands for: triangles of a constrained Delaunay triangulation, merged greedily
    across their longest shared edges (Hertel-Mehlhorn, with the convexity test relaxed by ``tol``)."""
    import shapely
    from shapely.geometry import Polygon

    if poly.is_empty or poly.area <= 0:
        return []
    if _almost_convex(poly, tol):
        return [poly.convex_hull]
    tris = [t for t in shapely.get_parts(shapely.constrained_delaunay_triangles(poly)) if t.area > 0]
    regions = dict(enumerate(tris))  # id -> the exact region (union of triangles) a piece stands for
    redges = {k: set(_edge_keys(t)) for k, t in regions.items()}
    owner: dict = {}
    for k, es in redges.items():
        for e in es:
            owner.setdefault(e, set()).add(k)
    for _ in range(4):  # passes; a merge can make a neighbour's merge possible
        merged = False
        shared = sorted((e for e, ks in owner.items() if len(ks) == 2),
                        key=lambda e: -((e[0][0] - e[1][0]) ** 2 + (e[0][1] - e[1][1]) ** 2))
        for e in shared:
            ks = owner.get(e)
            if not ks or len(ks) != 2:
                continue
            a, b = sorted(ks)
            u = regions[a].union(regions[b])
            if not isinstance(u, Polygon) or len(u.interiors) or not _almost_convex(u, tol):
                continue
            regions[a] = u
            del regions[b]
            eb = redges.pop(b)
            inner = redges[a] & eb  # edges inside the merged region now
            for e2 in eb:
                owner[e2].discard(b)
                owner[e2].add(a)
            for e2 in inner:
                owner.pop(e2, None)
            redges[a] = (redges[a] | eb) - inner
            merged = True
        if not merged:
            break
    return [r.convex_hull for r in regions.values()]


def _prism(poly2d, lo: float, hi: float, axis: int) -> tuple[np.ndarray, np.ndarray]:
    xy = np.asarray(poly2d.exterior.coords)[:-1]
    pts = np.vstack([np.column_stack([xy, np.full(len(xy), lo)]), np.column_stack([xy, np.full(len(xy), hi)])])
    pts = pts[:, _UNROLL[axis]]
    hull = trimesh.convex.convex_hull(pts)
    return np.asarray(hull.vertices), np.asarray(hull.faces)


# axis -> column order that maps (u, v, w=along axis) back to (x, y, z)
_ROLL = {0: [1, 2, 0], 1: [2, 0, 1], 2: [0, 1, 2]}
_UNROLL = {a: list(np.argsort(r)) for a, r in _ROLL.items()}


def _section(mesh: trimesh.Trimesh, axis: int, w: float):
    """The part's cross-section at level w along axis: a shapely (Multi)Polygon in the (u, v) plane."""
    from shapely.geometry import MultiLineString
    from shapely.ops import polygonize, unary_union

    normal = np.zeros(3)
    normal[axis] = 1.0
    origin = np.zeros(3)
    origin[axis] = w
    seg = trimesh.intersections.mesh_plane(mesh, normal, origin)
    if len(seg) == 0:
        return None
    # the plane's segments meet at shared points only up to rounding: snap them to 1e-9 m, node them
    seg2 = np.round(seg[:, :, _ROLL[axis][:2]], 9)
    seg2 = seg2[np.any(seg2[:, 0] != seg2[:, 1], axis=1)]
    faces = list(polygonize(unary_union(MultiLineString([tuple(map(tuple, s)) for s in seg2]))))
    if not faces:
        return None
    # polygonize gives every face of the line arrangement; keep those inside the part
    pts = []
    for f in faces:
        q = f.representative_point()
        p3 = np.zeros(3)
        p3[_ROLL[axis][0]], p3[_ROLL[axis][1]], p3[axis] = q.x, q.y, w
        pts.append(p3)
    inside = mesh.contains(np.asarray(pts))
    solid = [f for f, ok in zip(faces, inside) if ok]
    return unary_union(solid) if solid else None


def _levels(mesh: trimesh.Trimesh, axis: int, p: DecompositionParams) -> np.ndarray:
    """Slab boundaries along axis: vertex levels, split further where sloped faces move more than tol."""
    w = np.sort(mesh.vertices[:, axis])
    keep = np.concatenate([[True], np.diff(w) > p.level_merge])
    lv = w[keep]
    n = mesh.face_normals
    tri = mesh.triangles[:, :, axis]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    # how fast a face's trace moves in the section plane per unit of w: |tan| of its tilt from the axis
    c = np.abs(n[:, axis])
    s = np.sqrt(np.clip(1.0 - c * c, 0.0, 1.0))
    slope = np.where(s > 1e-9, c / np.maximum(s, 1e-12), np.inf)
    out = [lv[0]]
    for a, b in zip(lv[:-1], lv[1:]):
        span = (lo < b - p.level_merge) & (hi > a + p.level_merge) & np.isfinite(slope)
        m = float(slope[span].max()) if span.any() else 0.0
        # the mid-level section extruded over a slab of height h is off by up to h/2 * slope
        k = max(1, int(np.ceil((b - a) * m / (2 * p.tol)))) if m > 0 else 1
        out += list(np.linspace(a, b, k + 1)[1:])
    return np.asarray(out)


def _slab_pieces(mesh: trimesh.Trimesh, axis: int, p: DecompositionParams):
    lv = _levels(mesh, axis, p)
    if len(lv) - 1 > p.max_slabs:
        return None
    out = []
    prev, prev_lo, prev_pieces = None, None, None
    for a, b in zip(lv[:-1], lv[1:]):
        sec = _section(mesh, axis, 0.5 * (a + b))
        if sec is not None and prev is not None and sec.symmetric_difference(prev).area <= 1e-12:
            prev_hi = b  # same cross-section: the slab below grows
            out[-len(prev_pieces):] = [_prism(q, prev_lo, prev_hi, axis) for q in prev_pieces]
            continue
        if sec is None or sec.is_empty:
            prev = None
            continue
        polys = [g for g in getattr(sec, "geoms", [sec]) if g.area > 0]
        pieces = [q for g in polys for q in convex_pieces_2d(g, p.tol)]
        out += [_prism(q, a, b, axis) for q in pieces]
        if len(out) > p.max_pieces:
            return None
        prev, prev_lo, prev_pieces = sec, a, pieces
    return out


def fidelity_of(mesh: trimesh.Trimesh, pieces, method: str, seconds: float, samples: int = 3000,
                seed: int = 0) -> Fidelity:
    """Fidelity of ``pieces`` (list of (vertices, faces)) as the collision shape of ``mesh`` (watertight)."""
    hulls = [trimesh.Trimesh(v, f, process=False) for v, f in pieces]
    vol = abs(float(mesh.volume))
    ratio = sum(abs(float(h.volume)) for h in hulls) / vol if vol > 0 else float("inf")
    union = trimesh.util.concatenate(hulls)
    # points on the pieces outside the part: where the shape bulges out (trimesh: signed distance > 0 inside)
    pts, _ = trimesh.sample.sample_surface(union, samples, seed=seed)
    sd = trimesh.proximity.signed_distance(mesh, pts)
    dev = float(max(0.0, -sd.min())) if len(sd) else 0.0
    # points on the part outside every piece: material the shape misses
    pts2, _ = trimesh.sample.sample_surface(mesh, samples, seed=seed + 1)
    gap = 0.0
    outside = np.ones(len(pts2), bool)
    for h in hulls:
        outside &= ~h.contains(pts2) if outside.any() else outside
    if outside.any():
        d = np.min([np.abs(trimesh.proximity.signed_distance(h, pts2[outside])) for h in hulls], axis=0)
        gap = float(d.max())
    return Fidelity(method, len(hulls), round(dev * 1000.0, 4), round(gap * 1000.0, 4), round(ratio, 5),
                    round(seconds, 3))


def decompose(mesh: trimesh.Trimesh, params: DecompositionParams = DecompositionParams(),
              cache_dir: str | Path | None = DEFAULT_CACHE) -> Decomposition:
    """Convex pieces of ``mesh`` (its own frame) with their fidelity; from the cache when computed before.

    cache_dir None: no cache. ValueError for an empty mesh or one that encloses no volume.
    """
    if len(mesh.faces) == 0 or not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("mesh is empty or has non-finite vertices")
    key = mesh_key(mesh, params)
    path = Path(cache_dir) / f"{key}.npz" if cache_dir is not None else None
    if path is not None and path.is_file():
        try:
            return _load(path, key)
        except Exception as exc:  # noqa: BLE001 - a broken cache file is recomputed, not trusted
            log.warning("collision cache %s unreadable (%s): recomputing", path, exc)
    t0 = time.perf_counter()
    vol = abs(float(mesh.volume)) if mesh.is_watertight else 0.0
    if vol <= 0:
        raise ValueError("mesh is not watertight or encloses no volume: cannot cut it into convex pieces")
    hull = mesh.convex_hull
    if abs(float(hull.volume)) / vol - 1.0 <= params.convex_tol:
        pieces, method = [(np.asarray(hull.vertices), np.asarray(hull.faces))], "hull"
    else:
        best = None
        for axis in (2, 0, 1):
            got = _slab_pieces(mesh, axis, params)
            if not got:
                continue
            ratio = sum(abs(float(trimesh.Trimesh(v, f, process=False).volume)) for v, f in got) / vol
            if abs(ratio - 1.0) > 0.02:  # a section the slicer could not close: not this axis
                log.debug("slabs along %s: volume x%.3f, skipped", "xyz"[axis], ratio)
                continue
            if best is None or len(got) < len(best[0]):
                best = (got, f"slabs:{'xyz'[axis]}")
        if best is None:  # no axis within the limits: the hull, and the fidelity says how bad it is
            pieces, method = [(np.asarray(hull.vertices), np.asarray(hull.faces))], "hull (no slab axis fits)"
        else:
            pieces, method = best
    fid = fidelity_of(mesh, pieces, method, time.perf_counter() - t0, params.deviation_samples)
    dec = Decomposition(pieces, fid, key)
    if path is not None:
        _save(path, dec)
    log.info("collision pieces %s: %s, %d pieces, %.3f mm outside, %.3f mm gap, volume x%.4f, %.1f s",
             key, method, fid.pieces, fid.max_deviation_mm, fid.max_gap_mm, fid.volume_ratio, fid.seconds)
    return dec


def _save(path: Path, dec: Decomposition) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for n, (v, f) in enumerate(dec.pieces):
        arrays[f"v{n}"], arrays[f"f{n}"] = v, f
    f = dec.fidelity
    arrays["fidelity"] = np.array([f.pieces, f.max_deviation_mm, f.max_gap_mm, f.volume_ratio, f.seconds])
    arrays["method"] = np.array(f.method)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)  # atomic: another process never reads half a file


def _load(path: Path, key: str) -> Decomposition:
    with np.load(path) as z:
        n, dev, gap, ratio, secs = z["fidelity"].tolist()
        pieces = [(z[f"v{k}"], z[f"f{k}"]) for k in range(int(n))]
        method = str(z["method"])
    return Decomposition(pieces, Fidelity(method, int(n), float(dev), float(gap), float(ratio), float(secs),
                                          cached=True), key)


def pieces_obj(dec: Decomposition, cache_dir: str | Path | None = DEFAULT_CACHE) -> str:
    """The pieces as one OBJ file, one object per piece (pybullet makes each object a convex shape)."""
    base = Path(cache_dir) if cache_dir is not None else Path(tempfile.gettempdir()) / "arcell_collision"
    path = base / f"{dec.key or 'pieces'}.obj"
    if not path.is_file():
        lines, offset = [], 1
        for n, (v, f) in enumerate(dec.pieces):
            lines.append(f"o piece{n}")
            lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(v, float)]
            lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in np.asarray(f, int)]
            offset += len(v)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp")
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(path)
    return str(path)
