"""Object database: labels, marker ids, approximate shapes (stacked primitives) and pedestal offsets.

Dissertation §2.3.1, Fig 2.4: an object is approximated by 2-3 primitives (box, pyramid,
cylinder, cone) stacked along its vertical axis. The database maps every marker id to its object
and to the marker's index on that object's pedestal. Loaded from ``params/objects.yaml``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from arcell.params import PARAMS_DIR
from arcell.perception.markers import Pedestal, dictionary_size

log = logging.getLogger(__name__)

PRIMITIVE_TYPES = ("box", "pyramid", "cylinder", "cone")
OBJECTS_FILE = PARAMS_DIR / "objects.yaml"


@dataclass(frozen=True)
class Primitive:
    """One primitive of an approximate shape, in the object frame, from z0 to z0 + height (metres).

    box: size (x, y); pyramid: size at the bottom, top_size at the top (a frustum; (0, 0) = apex);
    cylinder: radius; cone: radius at the bottom, top_radius at the top (a frustum).
    """

    type: str
    height: float
    size: tuple[float, float] = (0.0, 0.0)
    top_size: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0
    top_radius: float = 0.0
    z0: float = 0.0
    xy: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        if self.type not in PRIMITIVE_TYPES:
            raise ValueError(f"unknown primitive {self.type!r}; one of {PRIMITIVE_TYPES}")
        if not self.height > 0:
            raise ValueError(f"{self.type}: height must be > 0")
        if self.type in ("box", "pyramid") and not min(self.size) > 0:
            raise ValueError(f"{self.type}: size must be > 0")
        if self.type in ("cylinder", "cone") and not self.radius > 0:
            raise ValueError(f"{self.type}: radius must be > 0")
        if min(self.top_size) < 0 or self.top_radius < 0:
            raise ValueError(f"{self.type}: negative top size")

    def rings(self, n: int = 48) -> tuple[np.ndarray, np.ndarray]:
        """(bottom, top): (m, 3) float outlines of the bottom and top faces in the object frame.

        Circles are sampled as circumscribed polygons so that projected extents are not underestimated.
        """
        z1 = self.z0 + self.height
        if self.type in ("box", "pyramid"):
            sx, sy = self.size
            tx, ty = (sx, sy) if self.type == "box" else self.top_size
            sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) / 2
            bot = np.c_[sq * [sx, sy], np.full(4, self.z0)]
            top = np.c_[sq * [tx, ty], np.full(4, z1)]
        else:
            t = np.linspace(0, 2 * math.pi, n, endpoint=False)
            k = 1.0 / math.cos(math.pi / n)
            cs = np.c_[np.cos(t), np.sin(t)] * k
            r1 = self.radius if self.type == "cylinder" else self.top_radius
            bot = np.c_[cs * self.radius, np.full(n, self.z0)]
            top = np.c_[cs * r1, np.full(n, z1)]
        off = np.array([self.xy[0], self.xy[1], 0.0])
        return bot + off, top + off

    def points(self, n: int = 48) -> np.ndarray:
        """(m, 3) float: outline points whose convex hull is the primitive."""
        b, t = self.rings(n)
        return np.vstack([b, t])

    def trimesh(self, sections: int = 48):
        """A watertight trimesh.Trimesh of the primitive (the sim renders objects from these)."""
        import trimesh

        b, t = self.rings(sections)
        if self.type in ("cylinder", "cone"):
            # true circle for the mesh (not the circumscribed one)
            k = math.cos(math.pi / sections)
            b = np.c_[b[:, :2] * k + np.array(self.xy) * (1 - k), b[:, 2]]
            t = np.c_[t[:, :2] * k + np.array(self.xy) * (1 - k), t[:, 2]]
        return trimesh.convex.convex_hull(np.vstack([b, t]))

    @property
    def top_z(self) -> float:
        return self.z0 + self.height


def _prim_from_dict(d: dict, z0: float) -> Primitive:
    known = {"type", "height", "size", "top_size", "radius", "top_radius", "xy"}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"primitive: unknown key(s) {unknown}")
    kw = dict(d)
    for key in ("size", "top_size", "xy"):
        if key in kw:
            v = kw[key]
            if not (isinstance(v, (list, tuple)) and len(v) == 2):
                raise ValueError(f"primitive {key} must be [x, y], got {v!r}")
            kw[key] = (float(v[0]), float(v[1]))
    for key in ("height", "radius", "top_radius"):
        if key in kw:
            kw[key] = float(kw[key])
    return Primitive(z0=z0, **kw)


def stack(prims: list[dict]) -> tuple[Primitive, ...]:
    """Primitives from dicts, stacked bottom-up (each starts where the previous ended)."""
    out, z = [], 0.0
    for d in prims:
        p = _prim_from_dict(d, z)
        out.append(p)
        z = p.top_z
    return tuple(out)


@dataclass(frozen=True)
class ObjectModel:
    """One object on its pedestal.

    offset : (4, 4) float, the object frame in the pedestal frame, M_o^p
    mesh_offset : (4, 4) float, a product part's mesh frame in the object frame (identity for the six objects)
    """

    label: str
    name: str
    marker_ids: tuple[int, ...]
    shape: tuple[Primitive, ...]
    pedestal: Pedestal
    offset: np.ndarray = field(default_factory=lambda: np.eye(4), compare=False)
    feature: str = ""
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    part_id: str | None = None
    mesh_offset: np.ndarray = field(default_factory=lambda: np.eye(4), compare=False)

    def __post_init__(self):
        if len(self.marker_ids) != self.pedestal.n_markers:
            raise ValueError(f"{self.label}: {len(self.marker_ids)} marker ids for {self.pedestal.n_markers} markers")
        if len(set(self.marker_ids)) != len(self.marker_ids):
            raise ValueError(f"{self.label}: duplicate marker ids")
        if not 1 <= len(self.shape) <= 3:
            raise ValueError(f"{self.label}: an approximate shape has 1-3 primitives, got {len(self.shape)}")
        off = np.asarray(self.offset, float)
        if off.shape != (4, 4):
            raise ValueError(f"{self.label}: offset must be (4, 4)")
        object.__setattr__(self, "offset", off)
        foot = self.footprint_radius()
        if foot > self.pedestal.inner_radius + 1e-9 + 0.25 * self.pedestal.marker_size:
            log.warning("%s: footprint radius %.3f m covers the markers (inner radius %.3f m)",
                        self.label, foot, self.pedestal.inner_radius)

    @property
    def height(self) -> float:
        return max(p.top_z for p in self.shape)

    def footprint_radius(self) -> float:
        pts = self.shape_points()
        pts = pts @ self.offset[:3, :3].T + self.offset[:3, 3]
        return float(np.max(np.hypot(pts[:, 0], pts[:, 1])))

    def shape_points(self, n: int = 48) -> np.ndarray:
        """(m, 3) float: outline points of all primitives in the object frame."""
        return np.vstack([p.points(n) for p in self.shape])

    def marker_to_object(self, k: int) -> np.ndarray:
        """(4, 4) float: M_o^{v_k}, the object frame in marker k's frame (Eq 2.3)."""
        return np.linalg.inv(self.pedestal.marker_pose(k)) @ self.offset

    def corners_in_object(self) -> np.ndarray:
        """(n_markers, 4, 3) float: marker corners in the object frame."""
        inv = np.linalg.inv(self.offset)
        c = self.pedestal.all_corners()
        return c @ inv[:3, :3].T + inv[:3, 3]

    def pedestal_in_object(self) -> np.ndarray:
        """(4, 4) float: the pedestal frame in the object frame."""
        return np.linalg.inv(self.offset)

    def trimesh(self):
        """The approximate shape as one trimesh (union by concatenation; primitives only touch)."""
        import trimesh

        return trimesh.util.concatenate([p.trimesh() for p in self.shape])


class ObjectDB:
    """Objects by label and by marker id; one ArUco dictionary for all."""

    def __init__(self, objects: list[ObjectModel], dictionary: str = "DICT_4X4_1000"):
        self.dictionary = dictionary
        self.objects: list[ObjectModel] = []
        self._by_label: dict[str, ObjectModel] = {}
        self._by_marker: dict[int, tuple[ObjectModel, int]] = {}
        self._size = dictionary_size(dictionary)
        for o in objects:
            self.add(o)

    def add(self, obj: ObjectModel) -> None:
        if obj.label in self._by_label:
            raise ValueError(f"duplicate object label {obj.label!r}")
        for mid in obj.marker_ids:
            if not 0 <= mid < self._size:
                raise ValueError(f"{obj.label}: marker id {mid} not in {self.dictionary} (0..{self._size - 1})")
            if mid in self._by_marker:
                raise ValueError(f"{obj.label}: marker id {mid} already used by {self._by_marker[mid][0].label}")
        for k, mid in enumerate(obj.marker_ids):
            self._by_marker[mid] = (obj, k)
        self.objects.append(obj)
        self._by_label[obj.label] = obj

    def __len__(self) -> int:
        return len(self.objects)

    def __iter__(self):
        return iter(self.objects)

    def __contains__(self, label: str) -> bool:
        return label in self._by_label

    @property
    def labels(self) -> list[str]:
        return [o.label for o in self.objects]

    def get(self, label: str) -> ObjectModel:
        if label not in self._by_label:
            raise KeyError(f"no object {label!r}; known: {self.labels}")
        return self._by_label[label]

    def owner(self, marker_id: int) -> tuple[ObjectModel, int] | None:
        """(object, marker index on its pedestal) of a marker id, or None for an unknown id."""
        return self._by_marker.get(int(marker_id))

    def next_free_id(self) -> int:
        return max(self._by_marker, default=-1) + 1

    def subset(self, labels: list[str]) -> ObjectDB:
        return ObjectDB([self.get(lb) for lb in labels], self.dictionary)

    def with_product(self, product, first_id: int | None = None) -> ObjectDB:
        """A new database with the product's parts added (approximate shapes from their meshes).

        product : an arcell.products.model.Product, or the name of a built-in product
        """
        if isinstance(product, str):
            from arcell.products import load_product  # provided by the products package

            product = load_product(product)
        db = ObjectDB(list(self.objects), self.dictionary)
        mid = db.next_free_id() if first_id is None else int(first_id)
        base = self.objects[0].pedestal if self.objects else Pedestal()
        for part in product.parts:
            obj = part_object(part, mid, base, label=f"{product.name}/{part.id}")
            db.add(obj)
            mid += obj.pedestal.n_markers
        return db


def _section_sizes(mesh, centre_xy, z_levels) -> np.ndarray:
    """(n, 3) float: per z level the half sizes (hx, hy) and radius of the mesh's horizontal section."""
    import trimesh

    out = np.zeros((len(z_levels), 3))
    for i, z in enumerate(z_levels):
        try:
            seg = trimesh.intersections.mesh_plane(mesh, [0, 0, 1.0], [0, 0, float(z)])
        except Exception:  # degenerate slice
            seg = np.zeros((0, 2, 3))
        if len(seg) == 0:
            continue
        d = seg.reshape(-1, 3)[:, :2] - centre_xy
        out[i] = [np.max(np.abs(d[:, 0])), np.max(np.abs(d[:, 1])), np.max(np.hypot(d[:, 0], d[:, 1]))]
    return out


def _split_levels(sizes: np.ndarray, max_parts: int = 3, penalty: float = 0.03) -> list[tuple[int, int]]:
    """Contiguous groups [a, b) of levels, at most ``max_parts``, minimising the area the groups'
    maxima add over the levels' own sizes (plus ``penalty`` x the largest size per extra group)."""
    n = len(sizes)
    top = float(np.max(sizes)) if n else 0.0

    def cost(a, b):
        return float(np.sum(np.max(sizes[a:b]) - sizes[a:b]))

    best: dict[tuple[int, int], tuple[float, list]] = {}

    def solve(a: int, k: int) -> tuple[float, list]:
        if (a, k) in best:
            return best[(a, k)]
        res = (cost(a, n), [(a, n)])
        if k > 1:
            for b in range(a + 1, n):
                c, rest = solve(b, k - 1)
                total = cost(a, b) + c + penalty * top * n / max(n, 1)
                if total < res[0] - 1e-12:
                    res = (total, [(a, b)] + rest)
        best[(a, k)] = res
        return res

    return solve(0, max_parts)[1]


def part_object(part, first_id: int, base: Pedestal, label: str | None = None, levels: int = 16) -> ObjectModel:
    """An ObjectModel for a product part standing on its mesh's lowest face (its local frame's -z).

    The approximate shape stacks 1-3 boxes (the convex hull of the horizontal outline fills >= 92 %
    of its bounding box) or cylinders (round and polygonal parts), fitted to horizontal sections
    of the mesh at ``levels`` heights and grouped where the section size changes (a screw: head
    and shank) - Fig 2.4's primitives, derived from the mesh.
    """
    mesh = part.mesh
    lo, hi = mesh.bounds
    ext = hi - lo
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    mesh_offset = np.eye(4)
    mesh_offset[:3, 3] = [-cx, -cy, -lo[2]]
    height = max(float(ext[2]), 1e-3)
    xy = mesh.vertices[:, :2] - [cx, cy]
    r_hull = max(float(np.max(np.hypot(xy[:, 0], xy[:, 1]))), 1e-9)
    try:
        from scipy.spatial import ConvexHull

        hull_area = ConvexHull(xy).volume
    except Exception:  # degenerate (flat) outlines
        hull_area = ext[0] * ext[1]
    fill = hull_area / max(ext[0] * ext[1], 1e-12)
    # a box when the outline fills its bounding box; else a cylinder (round parts, and polygonal
    # ones such as hex nuts with the radius of the circle of equal area, so corners cancel out)
    round_ = fill < 0.92
    radius_factor = min(1.0, math.sqrt(hull_area / math.pi) / r_hull) if round_ else 1.0
    dz = height / levels
    z = lo[2] + (np.arange(levels) + 0.5) * dz
    sizes = _section_sizes(mesh, np.array([cx, cy]), z)
    if not np.any(sizes):
        sizes[:] = [ext[0] / 2, ext[1] / 2, math.hypot(ext[0], ext[1]) / 2]
    key = sizes[:, 2] if round_ else sizes[:, 0] + sizes[:, 1]
    shape = []
    z0 = 0.0
    for a, b in _split_levels(key):
        h = (b - a) * dz
        seg = sizes[a:b]
        if round_:
            shape.append(Primitive("cylinder", h, radius=max(radius_factor * float(seg[:, 2].max()), 5e-4), z0=z0))
        else:
            shape.append(Primitive("box", h, size=(max(2 * float(seg[:, 0].max()), 1e-3),
                                                   max(2 * float(seg[:, 1].max()), 1e-3)), z0=z0))
        z0 += h
    foot = max(float(np.max(sizes[:, 2])), 1e-3)
    ped = base
    need = foot + base.marker_size / 2 + 0.004
    if need > base.ring_radius:
        # a bigger ring keeps the markers clear of a large part
        ring = need
        ped = Pedestal(radius=ring + base.radius - base.ring_radius, thickness=base.thickness, ring_radius=ring,
                       marker_size=base.marker_size, n_markers=base.n_markers,
                       angle_offset_deg=base.angle_offset_deg)
    return ObjectModel(label=label or part.id, name=getattr(part, "name", part.id),
                       marker_ids=tuple(range(first_id, first_id + ped.n_markers)), shape=tuple(shape), pedestal=ped,
                       feature="product part", part_id=part.id, mesh_offset=mesh_offset)


def _offset_from(d) -> np.ndarray:
    T = np.eye(4)
    if d is None:
        return T
    if isinstance(d, list):
        T = np.asarray(d, float)
        if T.shape != (4, 4):
            raise ValueError("offset as a matrix must be 4x4")
        return T
    unknown = sorted(set(d) - {"xyz", "yaw_deg"})
    if unknown:
        raise ValueError(f"offset: unknown key(s) {unknown}")
    a = math.radians(float(d.get("yaw_deg", 0.0)))
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T[:3, 3] = [float(v) for v in d.get("xyz", [0, 0, 0])]
    return T


def _pedestal_from(d: dict | None, base: Pedestal | None = None) -> Pedestal:
    import dataclasses

    d = dict(d or {})
    base = base or Pedestal()
    kw = dataclasses.asdict(base)
    unknown = sorted(set(d) - set(kw))
    if unknown:
        raise ValueError(f"pedestal: unknown key(s) {unknown}")
    kw.update({k: (int(v) if k == "n_markers" else float(v)) for k, v in d.items()})
    return Pedestal(**kw)


_OBJECT_KEYS = {"label", "name", "feature", "rgba", "shape", "offset", "pedestal", "marker_ids", "first_marker_id"}


def load_db(path: str | Path | None = None) -> ObjectDB:
    """Read ``params/objects.yaml`` (or ``path``) into an ObjectDB; ValueError names the bad entry."""
    path = Path(path) if path is not None else OBJECTS_FILE
    data = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(data, dict) or "objects" not in data:
        raise ValueError(f"{path}: expected a mapping with 'objects'")
    ped = _pedestal_from(data.get("pedestal"))
    objs = []
    next_id = 0
    for i, od in enumerate(data["objects"]):
        try:
            if not isinstance(od, dict):
                raise TypeError("an object entry must be a mapping")
            unknown = sorted(set(od) - _OBJECT_KEYS)
            if unknown:
                raise ValueError(f"unknown key(s) {unknown}")
            opad = _pedestal_from(od.get("pedestal"), ped) if od.get("pedestal") else ped
            if "marker_ids" in od:
                ids = tuple(int(v) for v in od["marker_ids"])
            else:
                first = int(od.get("first_marker_id", next_id))
                ids = tuple(range(first, first + opad.n_markers))
            next_id = max(ids) + 1
            objs.append(ObjectModel(
                label=str(od["label"]), name=str(od.get("name", od["label"])), marker_ids=ids,
                shape=stack(od["shape"]), pedestal=opad, offset=_offset_from(od.get("offset")),
                feature=str(od.get("feature", "")),
                rgba=tuple(float(v) for v in od.get("rgba", (0.7, 0.7, 0.7, 1.0))),
            ))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: object #{i} ({od.get('label', '?') if isinstance(od, dict) else od}): "
                             f"{exc}") from None
    return ObjectDB(objs, str(data.get("dictionary", "DICT_4X4_1000")))
