"""CAD import: STEP assemblies (OpenCASCADE), GLB/OBJ scenes and folders of one mesh per part.

STEP is read through OpenCASCADE's XDE reader (the ``cadquery-ocp-novtk`` package, which
build123d installs): one part per solid, named from the assembly tree (the instance's name,
else its product's), the assembled pose from the composed placements, lengths converted from
the file's own unit. Each solid is tessellated with a linear deflection ``tolerance_mm`` and
an angular deflection ``angular_rad``, then repaired like any mesh (arcell.products.repair).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh
import yaml

from arcell.products.format import (
    PRODUCT_FILE,
    SCENE_SUFFIXES,
    UNITS,
    ProductError,
    _kind_from_name,
    _unique,
    load_folder,
    load_scene,
    parse_pose,
    validate,
)
from arcell.products.model import Part, Product
from arcell.products.repair import RepairParams, repair_mesh

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".3mf", ".glb", ".gltf")
POSES_FILES = ("poses.yaml", "poses.yml", "poses.json")
STEP_SUFFIXES = (".step", ".stp")

Progress = Callable[[str, int, int], None]
"""progress(what, done, total): 'read' (0 of 1, then 1 of 1) and 'solids' (done of total)."""


_OCP_NAMES = {
    "BRep": ["BRep_Tool"], "BRepMesh": ["BRepMesh_IncrementalMesh"], "collections": ["Sequence_TDF_Label"],
    "IFSelect": ["IFSelect_RetDone"], "STEPCAFControl": ["STEPCAFControl_Reader"],
    "TCollection": ["TCollection_AsciiString", "TCollection_ExtendedString"], "TDataStd": ["TDataStd_Name"],
    "TDF": ["TDF_Label", "TDF_Tool"], "TDocStd": ["TDocStd_Document"], "TopAbs": ["TopAbs_FACE", "TopAbs_REVERSED", "TopAbs_SOLID"],
    "TopExp": ["TopExp_Explorer"], "TopLoc": ["TopLoc_Location"], "TopoDS": ["TopoDS"],
    "XCAFDoc": ["XCAFDoc_DocumentTool"],
}


def _ocp() -> dict:
    """The OpenCASCADE names the reader uses (imported late: an optional heavy dependency)."""
    import importlib

    try:
        return {n: getattr(importlib.import_module(f"OCP.{m}"), n) for m, names in _OCP_NAMES.items() for n in names}
    except ImportError as e:
        raise ProductError(f"STEP import needs OpenCASCADE: pip install cadquery-ocp-novtk (or build123d) ({e})") \
            from None


def _matrix(trsf) -> np.ndarray:
    M = np.eye(4)
    for i in range(3):
        for j in range(4):
            M[i, j] = trsf.Value(i + 1, j + 1)
    return M


def _tessellate(oc: dict, solid, tolerance_mm: float, angular_rad: float) -> trimesh.Trimesh:
    """Triangles of one solid (with its own sub-location), in mm."""
    oc["BRepMesh_IncrementalMesh"](solid, tolerance_mm, False, angular_rad, True)
    Vs, Fs, off = [], [], 0
    ex = oc["TopExp_Explorer"](solid, oc["TopAbs_FACE"])
    while ex.More():
        face = oc["TopoDS"].Face(ex.Current())
        loc = oc["TopLoc_Location"]()
        tri = oc["BRep_Tool"].Triangulation_s(face, loc)
        ex.Next()
        if tri is None or tri.NbTriangles() == 0:
            continue
        T = _matrix(loc.Transformation())
        nodes = np.array([(p.X(), p.Y(), p.Z()) for p in (tri.Node(i) for i in range(1, tri.NbNodes() + 1))])
        nodes = nodes @ T[:3, :3].T + T[:3, 3]
        tris = np.array([tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)], dtype=np.int64) - 1
        if face.Orientation() == oc["TopAbs_REVERSED"]:
            tris = tris[:, ::-1]
        Vs.append(nodes)
        Fs.append(tris + off)
        off += len(nodes)
    if not Fs:
        return trimesh.Trimesh()
    return trimesh.Trimesh(np.vstack(Vs), np.vstack(Fs), process=False)


def read_step(path: str | Path, tolerance_mm: float = 0.02, angular_rad: float = 0.2,
              progress: Progress | None = None) -> tuple[list[tuple[str, trimesh.Trimesh, np.ndarray]], dict]:
    """The solids of a STEP file: ([(name, mesh in mm, (4, 4) pose in mm)], info).

    Names come from the assembly tree (instance name, else product name; a solid of a
    multi-solid shape gets ``_1``, ``_2``...). info: {"unit": the file's length unit, "solids": n}.
    """
    path = Path(path)
    if not path.is_file():
        raise ProductError(f"STEP file {str(path)!r} not found")
    if not tolerance_mm > 0 or not angular_rad > 0:
        raise ProductError(f"tessellation tolerance must be > 0 (got {tolerance_mm} mm, {angular_rad} rad)")
    oc = _ocp()
    if progress:
        progress("read", 0, 1)
    doc = oc["TDocStd_Document"](oc["TCollection_ExtendedString"]("XCAF"))
    reader = oc["STEPCAFControl_Reader"]()
    reader.SetNameMode(True)
    status = reader.ReadFile(str(path))
    if status != oc["IFSelect_RetDone"] or not reader.Transfer(doc):
        raise ProductError(f"STEP file {str(path)!r} is corrupt or unreadable (OpenCASCADE status {status}); "
                           f"fix: re-export it as STEP AP203/AP214/AP242")
    if progress:
        progress("read", 1, 1)
    tool = oc["XCAFDoc_DocumentTool"].ShapeTool_s(doc.Main())
    Seq, Label = oc["Sequence_TDF_Label"], oc["TDF_Label"]

    def name(label) -> str:
        a = oc["TDataStd_Name"]()
        if label.FindAttribute(oc["TDataStd_Name"].GetID_s(), a):
            return oc["TCollection_AsciiString"](a.Get()).ToCString().strip()
        return ""

    leaves = []  # (name, referred label, location)

    def walk(label, loc, inst_name: str, depth: int) -> None:
        if depth > 64:
            raise ProductError(f"STEP file {str(path)!r}: assembly tree deeper than 64 levels (a cycle?)")
        if tool.IsAssembly_s(label):
            comps = Seq()
            tool.GetComponents_s(label, comps)
            for k in range(1, comps.Length() + 1):
                c = comps.Value(k)
                ref = Label()
                if tool.IsReference_s(c):
                    tool.GetReferredShape_s(c, ref)
                else:
                    ref = c
                walk(ref, loc.Multiplied(tool.GetLocation_s(c)), name(c) or name(ref), depth + 1)
        else:
            leaves.append((inst_name or name(label), label, loc))

    free = Seq()
    tool.GetFreeShapes(free)
    for k in range(1, free.Length() + 1):
        lab = free.Value(k)
        walk(lab, oc["TopLoc_Location"](), name(lab), 0)
    solids = []
    for nm, label, loc in leaves:
        shape = tool.GetShape_s(label)
        ex = oc["TopExp_Explorer"](shape, oc["TopAbs_SOLID"])
        found = []
        while ex.More():
            found.append(ex.Current())
            ex.Next()
        entry = oc["TCollection_AsciiString"]()
        oc["TDF_Tool"].Entry_s(label, entry)
        for k, s in enumerate(found):  # instances of one product share its label: tessellate it once
            solids.append((nm if len(found) == 1 else f"{nm}_{k + 1}", (entry.ToCString(), k), s, loc))
    cache: dict = {}
    out = []
    for k, (nm, key, solid, loc) in enumerate(solids):
        mesh = cache.get(key)
        if mesh is None:
            mesh = _tessellate(oc, solid, tolerance_mm, angular_rad)
            cache[key] = mesh
        out.append((nm or "part", mesh.copy(), _matrix(loc.Transformation())))
        if progress:
            progress("solids", k + 1, len(solids))
    if not out:
        raise ProductError(f"STEP file {str(path)!r} has zero solids (surfaces or wires only); fix: export solids")
    return out, {"unit": "mm (converted by the reader from the file's unit)", "solids": len(out)}


def _recentre(mesh: trimesh.Trimesh, T: np.ndarray) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Geometry already in the product frame: put the part's frame at its bounding-box centre."""
    mesh = mesh.copy()
    mesh.apply_transform(T)
    P = np.eye(4)
    P[:3, 3] = mesh.bounds.mean(axis=0)
    mesh.apply_translation(-P[:3, 3])
    return mesh, P


def import_step(path: str | Path, tolerance_mm: float = 0.02, angular_rad: float = 0.2,
                repair: RepairParams | None = None, progress: Progress | None = None,
                name: str | None = None) -> Product:
    """A Product (metres) from a STEP assembly: one part per solid, meshes repaired."""
    path = Path(path)
    solids, _ = read_step(path, tolerance_mm, angular_rad, progress)
    used: set[str] = set()
    parts, reports = [], {}
    for nm, mesh_mm, T in solids:
        pid = _unique(nm, used)
        where = f"part {pid!r}"
        if np.allclose(T, np.eye(4)):
            mesh_mm, T = _recentre(mesh_mm, T)
        mesh = mesh_mm.copy()
        mesh.apply_scale(1e-3)
        T = T.copy()
        T[:3, 3] *= 1e-3
        if abs(np.linalg.det(T[:3, :3]) - 1.0) > 1e-6:
            raise ProductError(f"{where}: its STEP placement scales or mirrors the solid (det {np.linalg.det(T[:3, :3]):.4g}); "
                               f"fix: apply the scale in the CAD model and re-export")
        if len(mesh.faces) == 0:
            raise ProductError(f"{where}: the solid has no tessellated faces; fix: check the solid in the CAD tool")
        mesh, reports[pid] = repair_mesh(mesh, where, repair)
        parts.append(Part(id=pid, name=nm, mesh=mesh, pose=T, deformable=_kind_from_name(pid)))
    product = Product(name=name or path.stem, parts=parts, source=path, repairs=reports)
    return validate(product)


def _mesh_folder(folder: Path, units: str | None, repair: RepairParams | None) -> Product:
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise ProductError(f"{str(folder)!r}: no mesh files ({', '.join(MESH_SUFFIXES)}) and no {PRODUCT_FILE}")
    poses_raw, poses_units = {}, None
    poses_file = next((folder / n for n in POSES_FILES if (folder / n).is_file()), None)
    if poses_file is not None:
        try:
            doc = yaml.safe_load(poses_file.read_text()) or {}
        except yaml.YAMLError as e:
            raise ProductError(f"{str(poses_file)!r}: invalid YAML/JSON ({e})") from None
        if not isinstance(doc, dict):
            raise ProductError(f"{str(poses_file)!r}: expected {{units: mm, poses: {{part: pose}}}}")
        poses_units = doc.get("units")
        poses_raw = doc.get("poses", {k: v for k, v in doc.items() if k != "units"})
        if not isinstance(poses_raw, dict):
            raise ProductError(f"{str(poses_file)!r}: poses must map part names to 4x4 or {{xyz, rpy}}")
    u = units or poses_units or "mm"
    if u not in UNITS:
        raise ProductError(f"unknown units {u!r} (use mm or m)")
    scale = UNITS[u]
    stems = {p.stem for p in files}
    unknown = sorted(set(poses_raw) - stems)
    if unknown:
        raise ProductError(f"{str(poses_file)!r}: poses for parts with no mesh file: {unknown} "
                           f"(meshes: {sorted(stems)})", part=unknown[0])
    parts, reports, used = [], {}, set()
    for f in files:
        pid = _unique(f.stem, used)
        where = f"part {pid!r} ({f.name})"
        try:
            mesh = trimesh.load(str(f), force="mesh", process=False)
        except Exception as e:
            raise ProductError(f"{where}: mesh file is corrupt or unreadable ({type(e).__name__}: {e})", part=pid) \
                from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ProductError(f"{where}: mesh file is corrupt or empty (no triangles)", part=pid)
        mesh = mesh.copy()
        mesh.apply_scale(scale)
        mesh, reports[pid] = repair_mesh(mesh, where, repair)
        if pid in poses_raw:
            T = parse_pose(poses_raw[pid], scale, where)
        else:  # meshes exported in the assembly frame
            mesh, T = _recentre(mesh, np.eye(4))
        parts.append(Part(id=pid, name=pid, mesh=mesh, pose=T, deformable=_kind_from_name(pid)))
    return validate(Product(name=folder.name, parts=parts, source=folder, repairs=reports))


def import_cad(src: str | Path, units: str | None = None, tolerance_mm: float = 0.02, angular_rad: float = 0.2,
               repair: RepairParams | None = None, progress: Progress | None = None) -> Product:
    """A Product from a STEP file, a GLB/OBJ scene, a folder of meshes (+ poses.yaml) or a product folder.

    units : what the numbers of unit-less files mean (STL, OBJ, PLY; default mm). STEP carries
        its own unit and glTF is metres by specification.
    """
    src = Path(src)
    if not src.exists():
        raise ProductError(f"{str(src)!r} not found")
    if src.is_dir():
        if (src / PRODUCT_FILE).is_file():
            return load_folder(src, repair=repair)
        return _mesh_folder(src, units, repair)
    suf = src.suffix.lower()
    if suf in STEP_SUFFIXES:
        return import_step(src, tolerance_mm, angular_rad, repair, progress)
    if suf in (".glb", ".gltf"):
        return load_scene(src, units=units or "m", repair=repair)
    if suf in SCENE_SUFFIXES:
        return load_scene(src, units=units or "mm", repair=repair)
    raise ProductError(f"{str(src)!r}: not a STEP file, scene file ({', '.join(SCENE_SUFFIXES)}), mesh folder "
                       f"or product folder")
