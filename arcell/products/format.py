"""Product folders (product.yaml + meshes), assembled scene import, and validation.

product.yaml::

    name: motor_plate_bolts
    units: mm                      # mm or m: meshes and pose translations
    parts:
      - id: motor                  # unique
        name: geared DC motor      # optional, defaults to id
        mesh: meshes/motor.stl     # any trimesh-readable file, relative to the folder
        pose: [[1,0,0,0],[0,1,0,0],[0,0,1,-25],[0,0,0,1]]   # 4x4 row-major, or
        # pose: {xyz: [0, 0, -25], rpy: [0, 0, 0]}         # rpy radians, R = Rz(yaw) Ry(pitch) Rx(roll)
        deformable: rigid          # rigid (default) | ring | string
        mass: 0.25                 # kg; or density: 2700 (kg/m^3, default 2700)
    fits:                          # optional: overlaps in the assembled pose that are meant
      - {parts: [bolt, plate], kind: thread}   # press | thread | snap; axis: x|y|z (else measured)
    truth:                         # optional ground truth (built-ins write it)
      insertions: [[bolts, plate], ...]

Meshes are repaired on load (:mod:`arcell.products.repair`: duplicate vertices, T-junctions,
small holes, winding); ``Product.repairs`` says per part what changed.

Mass is always kg and density kg/m^3 whatever ``units`` says. Bad input raises
:class:`ProductError` naming the part and the problem.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import trimesh
import yaml

from arcell.products.model import DEFORMABLE_KINDS, FIT_KINDS, Part, Product
from arcell.products.registry import builtin_product, list_products

log = logging.getLogger(__name__)

UNITS = {"mm": 1e-3, "m": 1.0}
PRODUCT_FILE = "product.yaml"
SCENE_SUFFIXES = (".glb", ".gltf", ".obj", ".step", ".stp", ".ply", ".stl", ".off", ".3mf", ".dae")


class ProductError(ValueError):
    """A product that cannot be used, with the part and the problem named in the message.

    ``part`` names the culprit when one part is (None for a product-wide problem).
    """

    def __init__(self, message: str, part: str | None = None):
        super().__init__(message)
        self.part = part


# ---------------------------------------------------------------------------------------------
# poses


def rpy_to_matrix(rpy) -> np.ndarray:
    """(3, 3) rotation from roll, pitch, yaw (radians), R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_rpy(R: np.ndarray) -> list[float]:
    """Inverse of :func:`rpy_to_matrix` (pitch in [-pi/2, pi/2])."""
    R = np.asarray(R, dtype=np.float64)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(math.cos(pitch)) > 1e-9:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put it all in yaw
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    return [roll, pitch, yaw]


def parse_pose(raw, scale: float, where: str) -> np.ndarray:
    """(4, 4) pose in metres from a 4x4 nested list or {xyz, rpy} given in product units."""
    if raw is None:
        return np.eye(4)
    try:
        if isinstance(raw, dict):
            unknown = set(raw) - {"xyz", "rpy"}
            if unknown:
                raise ProductError(f"{where}: pose has unknown keys {sorted(unknown)} (use xyz, rpy)")
            xyz = np.asarray(raw.get("xyz", [0, 0, 0]), dtype=np.float64)
            rpy = np.asarray(raw.get("rpy", [0, 0, 0]), dtype=np.float64)
            if xyz.shape != (3,) or rpy.shape != (3,):
                raise ProductError(f"{where}: pose xyz and rpy need 3 numbers each")
            T = np.eye(4)
            T[:3, :3] = rpy_to_matrix(rpy)
            T[:3, 3] = xyz
        else:
            T = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError) as e:
        if isinstance(e, ProductError):
            raise
        raise ProductError(f"{where}: pose is not numeric ({e})") from None
    if T.shape != (4, 4):
        raise ProductError(f"{where}: pose must be a 4x4 matrix or {{xyz, rpy}}, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ProductError(f"{where}: pose has NaN or infinite entries")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(
            T[3], [0, 0, 0, 1]):
        raise ProductError(f"{where}: pose is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    T = T.copy()
    T[:3, 3] *= scale
    return T


# ---------------------------------------------------------------------------------------------
# validation


def check_mesh(mesh: trimesh.Trimesh, where: str) -> trimesh.Trimesh:
    """Raise ProductError unless mesh is non-empty, finite and watertight; fix inverted normals."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ProductError(f"{where}: mesh has no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ProductError(f"{where}: mesh has NaN or infinite vertices")
    if not mesh.is_watertight:
        raise ProductError(f"{where}: mesh is not watertight (open edges); fix: close it in the CAD or mesh tool, "
                           f"or load it through a product folder / `arcell products import` (which repairs)")
    if mesh.volume < 0:
        mesh.invert()
        log.warning("%s: mesh normals pointed inwards; inverted", where)
    return mesh


def validate(product: Product) -> Product:
    """Check a product as a whole (ids, kinds, masses, meshes, poses); returns it unchanged."""
    if not product.parts:
        raise ProductError(f"product {product.name!r} has zero parts")
    seen: set[str] = set()
    for p in product.parts:
        where = f"part {p.id!r}"
        if not isinstance(p.id, str) or not p.id:
            raise ProductError(f"part id must be a non-empty string, got {p.id!r}")
        if p.id in seen:
            raise ProductError(f"{where}: duplicate part id")
        seen.add(p.id)
        if p.deformable not in DEFORMABLE_KINDS:
            raise ProductError(f"{where}: unknown deformable kind {p.deformable!r} (use one of {', '.join(DEFORMABLE_KINDS)})")
        if p.mass is not None and not (np.isfinite(p.mass) and p.mass > 0):
            raise ProductError(f"{where}: mass must be a positive number of kg, got {p.mass!r}")
        if p.mass is None and not (p.density is not None and np.isfinite(p.density) and p.density > 0):
            raise ProductError(f"{where}: density must be a positive number of kg/m^3, got {p.density!r}")
        check_mesh(p.mesh, where)
        pose = np.asarray(p.pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ProductError(f"{where}: pose must be a finite (4, 4) matrix")
    return product


# ---------------------------------------------------------------------------------------------
# folders


def _repair(mesh: trimesh.Trimesh, where: str, repair, reports: dict | None, pid: str) -> trimesh.Trimesh:
    from arcell.products.repair import repair_mesh  # repair imports ProductError from here

    mesh, rep = repair_mesh(mesh, where, repair)
    if reports is not None:
        reports[pid] = rep
    return mesh


def _load_mesh(path: Path, scale: float, where: str, repair=None, reports: dict | None = None,
               pid: str = "") -> trimesh.Trimesh:
    if not path.is_file():
        raise ProductError(f"{where}: mesh file {str(path)!r} not found")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types on corrupt files
        raise ProductError(f"{where}: mesh file {str(path)!r} is corrupt or unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ProductError(f"{where}: mesh file {str(path)!r} is corrupt or empty (no triangles)")
    # processing (merging vertices) drops non-finite vertices and their faces: check before it, so
    # the reason is the NaN, not the hole it would leave
    bad = ~np.all(np.isfinite(mesh.vertices), axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ProductError(f"{where}: mesh has NaN or infinite vertices ({int(bad.sum())} of {len(bad)}, "
                           f"first at index {k} in {str(path)!r})")
    mesh.process(validate=False)
    if scale != 1.0:
        mesh.apply_scale(scale)
    mesh = _repair(mesh, where, repair, reports, pid)
    return check_mesh(mesh, where)


def load_folder(folder: str | Path, repair=None) -> Product:
    """Load a product folder (or its product.yaml) into a Product in metres.

    repair : arcell.products.repair.RepairParams for the meshes (default tolerances when None).
    """
    folder = Path(folder)
    yml = folder if folder.is_file() else folder / PRODUCT_FILE
    folder = yml.parent
    if not yml.is_file():
        raise ProductError(f"{str(folder)!r}: no {PRODUCT_FILE} (not a product folder)")
    try:
        doc = yaml.safe_load(yml.read_text())
    except yaml.YAMLError as e:
        raise ProductError(f"{str(yml)!r}: invalid YAML ({e})") from None
    if not isinstance(doc, dict):
        raise ProductError(f"{str(yml)!r}: expected a mapping with name, units, parts")
    name = str(doc.get("name") or folder.name)
    units = doc.get("units", "m")
    if units not in UNITS:
        raise ProductError(f"product {name!r}: unknown units {units!r} (use mm or m)")
    scale = UNITS[units]
    raw_parts = doc.get("parts") or []
    if not isinstance(raw_parts, list) or not raw_parts:
        raise ProductError(f"product {name!r} has zero parts")
    parts: list[Part] = []
    seen: set[str] = set()
    reports: dict = {}
    for k, rp in enumerate(raw_parts):
        if not isinstance(rp, dict) or "id" not in rp:
            raise ProductError(f"product {name!r}: parts[{k}] needs at least id and mesh")
        pid = rp["id"]
        if not isinstance(pid, str) or not pid.strip():  # YAML reads `id: 7` as an int, `id: yes` as a bool
            what = {bool: "a boolean", int: "an integer", float: "a number", str: "empty"}.get(type(pid), "not text")
            raise ProductError(f"product {name!r}: parts[{k}] id {pid!r} is {what}: a part id must be a non-empty "
                               f"string; quote it in {PRODUCT_FILE} (id: '{pid}')", part=str(pid))
        where = f"part {pid!r}"
        if pid in seen:
            raise ProductError(f"{where}: duplicate part id")
        seen.add(pid)
        kind = rp.get("deformable", "rigid")
        if kind not in DEFORMABLE_KINDS:
            raise ProductError(f"{where}: unknown deformable kind {kind!r} (use one of {', '.join(DEFORMABLE_KINDS)})")
        if "mesh" not in rp:
            raise ProductError(f"{where}: no mesh given")
        mesh_file = str(rp["mesh"])
        mesh = _load_mesh(folder / mesh_file, scale, where, repair, reports, pid)
        pose = parse_pose(rp.get("pose"), scale, where)
        mass = rp.get("mass")
        density = rp.get("density", None if mass is not None else 2700.0)
        try:
            mass = None if mass is None else float(mass)
            density = None if density is None else float(density)
        except (TypeError, ValueError):
            raise ProductError(f"{where}: mass/density must be numbers") from None
        parts.append(Part(id=pid, name=str(rp.get("name", pid)), mesh=mesh, pose=pose, deformable=kind,
                          density=density, mass=mass, mesh_file=mesh_file))
    truth = _parse_truth(doc.get("truth") or {})
    fits = parse_fits(doc.get("fits"), seen)
    product = Product(name=name, parts=parts, truth=truth, source=folder, fits=fits, repairs=reports)
    validate(product)
    _check_truth_ids(product)
    return product


def parse_fits(raw, ids) -> list[dict]:
    """product.yaml's ``fits`` list as [{"parts": (a, b), "kind": ..., "axis": 'x'|'y'|'z'|None}]."""
    if raw is None:
        return []
    if not isinstance(raw, list):
        raise ProductError("fits: expected a list of {parts: [a, b], kind: press|thread|snap}")
    out = []
    for k, f in enumerate(raw):
        if not isinstance(f, dict) or not isinstance(f.get("parts"), (list, tuple)) or len(f["parts"]) != 2:
            raise ProductError(f"fits[{k}]: expected {{parts: [a, b], kind: press|thread|snap}}, got {f!r}")
        a, b = (str(x) for x in f["parts"])
        for pid in (a, b):
            if pid not in ids:
                raise ProductError(f"fits[{k}]: unknown part {pid!r}", part=pid)
        if a == b:
            raise ProductError(f"fits[{k}]: a part cannot fit itself ({a!r})", part=a)
        kind = f.get("kind", "press")
        if kind not in FIT_KINDS:
            raise ProductError(f"fits[{k}] ({a!r}, {b!r}): unknown kind {kind!r} (use {', '.join(FIT_KINDS)})",
                               part=a)
        axis = f.get("axis")
        if axis is not None and str(axis).lstrip("+-") not in ("x", "y", "z"):
            raise ProductError(f"fits[{k}] ({a!r}, {b!r}): axis must be x, y or z, got {axis!r}", part=a)
        unknown = set(f) - {"parts", "kind", "axis"}
        if unknown:
            raise ProductError(f"fits[{k}]: unknown keys {sorted(unknown)} (use parts, kind, axis)")
        out.append({"parts": (a, b), "kind": kind, "axis": None if axis is None else str(axis).lstrip("+-")})
    return out


def _parse_truth(raw: dict) -> dict:
    truth = dict(raw)
    for key in ("insertions", "contacts"):
        if key in truth:
            truth[key] = [tuple(str(x) for x in pair) for pair in truth[key]]
    if "interference_free" in truth:
        truth["interference_free"] = {d: [tuple(str(x) for x in pr) for pr in v]
                                      for d, v in truth["interference_free"].items()}
    return truth


def _check_truth_ids(product: Product) -> None:
    ids = set(product.ids)
    for key in ("insertions", "contacts"):
        for pair in product.truth.get(key, []):
            for pid in pair:
                if pid not in ids:
                    raise ProductError(f"truth {key}: unknown part {pid!r}")


def _plain(obj):
    """YAML-safe plain types (tuples to lists, numpy to float)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def file_stem(name: str, keep: str = "-_.", limit: int | None = None) -> str:
    """``name`` as a file-name stem: characters other than alphanumerics and ``keep`` become '_'."""
    stem = "".join(ch if ch.isalnum() or ch in keep else "_" for ch in name)
    return stem[:limit] if limit else stem


def mesh_file(part_id: str, mesh_ext: str = "stl") -> str:
    """Where save_product writes a part's mesh, relative to the product folder."""
    return f"meshes/{file_stem(part_id)}.{mesh_ext}"


def save_product(product: Product, folder: str | Path, units: str = "mm", pose_format: str = "matrix",
                 mesh_ext: str = "stl") -> Path:
    """Write ``product`` as folder/product.yaml + folder/meshes/<id>.<mesh_ext>; returns the yaml path.

    units : 'mm' or 'm' for meshes and pose translations
    pose_format : 'matrix' (4x4 row-major) or 'xyz_rpy'
    """
    if units not in UNITS:
        raise ProductError(f"unknown units {units!r} (use mm or m)")
    if pose_format not in ("matrix", "xyz_rpy"):
        raise ValueError(f"pose_format must be 'matrix' or 'xyz_rpy', got {pose_format!r}")
    validate(product)
    folder = Path(folder)
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    inv = 1.0 / UNITS[units]
    parts = []
    for p in product.parts:
        rel = mesh_file(p.id, mesh_ext)
        mesh = p.mesh.copy()
        mesh.apply_scale(inv)
        mesh.export(str(folder / rel))
        T = np.asarray(p.pose, dtype=np.float64).copy()
        T[:3, 3] *= inv
        if pose_format == "matrix":
            pose = [[float(round(v, 12)) for v in row] for row in T]
        else:
            pose = {"xyz": [float(round(v, 12)) for v in T[:3, 3]], "rpy": [float(v) for v in matrix_to_rpy(T[:3, :3])]}
        entry = {"id": p.id, "name": p.name, "mesh": rel, "pose": pose, "deformable": p.deformable}
        if p.mass is not None:
            entry["mass"] = float(p.mass)
        else:
            entry["density"] = float(p.density)
        parts.append(entry)
    doc = {"name": product.name, "units": units, "parts": parts}
    if product.fits:
        doc["fits"] = [{"parts": list(f["parts"]), "kind": f["kind"], **({"axis": f["axis"]} if f.get("axis") else {})}
                       for f in product.fits]
    if product.truth:
        doc["truth"] = _plain(product.truth)
    yml = folder / PRODUCT_FILE
    yml.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))
    return yml


# ---------------------------------------------------------------------------------------------
# assembled scene files (one body per part)


def _kind_from_name(name: str) -> str:
    low = name.lower()
    if any(w in low for w in ("belt", "band", "chain", "o-ring", "oring")):
        return "ring"
    if any(w in low for w in ("wire", "cable", "string", "rope", "hose")):
        return "string"
    return "rigid"


def load_scene(path: str | Path, units: str = "m", name: str | None = None, repair=None) -> Product:
    """Import one assembled scene file (GLB/GLTF/OBJ/..., STEP via cascadio) with one body per part.

    GLB nodes keep their transforms as part poses. Files without node transforms (OBJ) get
    each part's local frame at its bounding-box centre. ``units`` is what the file's numbers
    mean (glTF is metres by specification). Deformable kind is guessed from the body name
    (belt/band/chain -> ring, wire/cable -> string), as §3.4.4 assumes.
    """
    path = Path(path)
    if units not in UNITS:
        raise ProductError(f"unknown units {units!r} (use mm or m)")
    if not path.is_file():
        raise ProductError(f"scene file {str(path)!r} not found")
    if path.suffix.lower() in (".step", ".stp"):
        try:
            import cascadio  # noqa: F401
        except ImportError:
            raise ProductError("STEP import needs the 'cascadio' package: pip install cascadio") from None
    try:
        kw = {"split_objects": True, "group_material": False} if path.suffix.lower() == ".obj" else {}
        scene = trimesh.load(str(path), force="scene", **kw)
    except Exception as e:
        raise ProductError(f"scene file {str(path)!r} is corrupt or unreadable ({type(e).__name__}: {e})") from None
    scale = UNITS[units]
    parts: list[Part] = []
    used: set[str] = set()
    reports: dict = {}
    has_transforms = path.suffix.lower() in (".glb", ".gltf", ".dae", ".3mf", ".step", ".stp")
    # keep the file's body order (graph node order is not stable across formats)
    order = {g: k for k, g in enumerate(scene.geometry)}
    nodes = sorted(scene.graph.nodes_geometry, key=lambda n: (order.get(scene.graph[n][1], 0), str(n)))
    for node in nodes:
        T, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        pid = _unique(str(node), used)
        where = f"part {pid!r}"
        mesh = geom.copy()
        T = np.asarray(T, dtype=np.float64).copy()
        if not has_transforms or np.allclose(T, np.eye(4)):
            # geometry is already in the product frame: local frame at its bounding-box centre
            mesh.apply_transform(T)
            T = np.eye(4)
            T[:3, 3] = mesh.bounds.mean(axis=0)
            mesh.apply_translation(-T[:3, 3])
        mesh.apply_scale(scale)
        T[:3, 3] *= scale
        mesh = _repair(mesh, where, repair, reports, pid)
        check_mesh(mesh, where)
        parts.append(Part(id=pid, name=pid, mesh=mesh, pose=T, deformable=_kind_from_name(pid)))
    product = Product(name=name or path.stem, parts=parts, source=path, repairs=reports)
    if not parts:
        raise ProductError(f"scene file {str(path)!r} has zero parts (no triangle bodies)")
    return validate(product)


def _unique(name: str, used: set[str]) -> str:
    base = name or "part"
    out, k = base, 1
    while out in used:
        k += 1
        out = f"{base}_{k}"
    used.add(out)
    return out


def save_scene(product: Product, path: str | Path) -> Path:
    """Write the assembled product as one GLB scene (metres), one node per part, named by id."""
    scene = trimesh.Scene()
    for p in product.parts:
        scene.add_geometry(p.mesh, node_name=p.id, geom_name=p.id, transform=np.asarray(p.pose, dtype=np.float64))
    path = Path(path)
    path.write_bytes(scene.export(file_type="glb"))
    return path


# ---------------------------------------------------------------------------------------------
# one entry point


def load_product(name_or_path: str | Path, units: str | None = None, repair=None) -> Product:
    """A Product from a built-in name, a product folder, a product.yaml, or an assembled scene file.

    units : only for scene files (default 'm'; STEP files carry their own).
    repair : arcell.products.repair.RepairParams for the meshes of folders and scene files.
    """
    s = str(name_or_path)
    if not isinstance(name_or_path, Path) and s in list_products():
        return builtin_product(s)
    path = Path(name_or_path)
    if path.is_dir() or path.name == PRODUCT_FILE:
        return load_folder(path, repair=repair)
    if path.is_file() and path.suffix.lower() in (".yaml", ".yml"):
        return load_folder(path, repair=repair)
    if path.is_file() and path.suffix.lower() in (".step", ".stp"):
        from arcell.products.cad import import_step

        return import_step(path, repair=repair)
    if path.is_file() and path.suffix.lower() in SCENE_SUFFIXES:
        return load_scene(path, units=units or "m", repair=repair)
    if not path.exists():
        raise ProductError(f"{s!r} is neither a built-in product ({', '.join(list_products())}) nor an existing path")
    raise ProductError(f"{s!r}: not a product folder, product.yaml or scene file ({', '.join(SCENE_SUFFIXES)})")
