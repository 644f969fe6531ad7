"""Pedestals with textured ArUco markers, and objects standing on them, in a PyBullet client.

Works on any ``BulletClient`` (the cell's ``cell.client`` or a standalone one): the pedestal is one
OBJ mesh with explicit UVs and an atlas texture (primitive boxes map textures badly, see
shared/ENVIRONMENT.md); the object is its approximate shape (the six database objects) or a
product part's mesh. ``PedestalScene`` is a minimal standalone scene (a table and cameras you
place freely) for annotator tests and benchmarks.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p
from pybullet_utils import bullet_client

from arcell.perception.markers import DEFAULT_CACHE, write_pedestal_assets, write_pedestal_geometry
from arcell.perception.objects import ObjectModel
from sim.cameras import CameraModel, look_at, view_matrix

_TEX_CACHE: dict[tuple[int, str], int] = {}


@dataclass
class PedestalBodies:
    """Body ids of one object on its pedestal; object frame pose in the world."""

    label: str
    pedestal: int
    object: int | None
    pose: np.ndarray


def _quat(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()


def _object_obj(obj: ObjectModel, cache: Path, mesh=None) -> Path:
    """OBJ file of the object's visual mesh in its object frame."""
    import trimesh

    if mesh is None:
        m = obj.trimesh()
    else:
        m = mesh.copy()
        m.apply_transform(obj.mesh_offset)
    key = hashlib.sha1(m.vertices.tobytes() + m.faces.tobytes()).hexdigest()[:16]
    path = cache / f"object_{key}.obj"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        trimesh.exchange.export.export_mesh(m, str(tmp), file_type="obj", include_texture=False)
        tmp.replace(path)
    return path


def spawn_on_pedestal(client, obj: ObjectModel, pose_world_object, dict_name: str, *,
                      cache_dir: str | Path | None = None, with_object: bool = True, mesh=None,
                      fixed: bool = True, style: str = "geometry") -> PedestalBodies:
    """Create the pedestal (markers textured) and the object standing on it.

    pose_world_object : (4, 4) float, object frame (bottom centre, z up) in the world
    mesh : the object's own trimesh in its part frame (product parts); None: the approximate shape
    style : 'geometry' (markers' black cells as a flat black mesh on a white disc: renders the same in
        TinyRenderer and EGL) or 'texture' (one OBJ with explicit UVs and an atlas PNG; TinyRenderer only:
        the EGL plugin mixed up texture ids here once several textured bodies existed)
    Bodies are static (mass 0) unless ``fixed`` is false.
    """
    T_wo = np.asarray(pose_world_object, float)
    if T_wo.shape != (4, 4):
        raise ValueError("pose_world_object must be (4, 4)")
    cache = Path(cache_dir) if cache_dir is not None else DEFAULT_CACHE
    T_wp = T_wo @ obj.pedestal_in_object()
    col = client.createCollisionShape(p.GEOM_CYLINDER, radius=obj.pedestal.radius, height=obj.pedestal.thickness,
                                      collisionFramePosition=[0, 0, -obj.pedestal.thickness / 2])
    mass = 0.0 if fixed else 0.05
    if style == "geometry":
        disc_path, cells_path = write_pedestal_geometry(obj.pedestal, dict_name, list(obj.marker_ids), cache)
        vis = client.createVisualShape(p.GEOM_MESH, fileName=str(disc_path), rgbaColor=[0.97, 0.97, 0.97, 1])
        cells = client.createVisualShape(p.GEOM_MESH, fileName=str(cells_path), rgbaColor=[0.02, 0.02, 0.02, 1])
        ped = client.createMultiBody(
            mass, col, vis, basePosition=T_wp[:3, 3].tolist(), baseOrientation=_quat(T_wp[:3, :3]),
            linkMasses=[0.0], linkCollisionShapeIndices=[-1], linkVisualShapeIndices=[cells],
            linkPositions=[[0, 0, 0]], linkOrientations=[[0, 0, 0, 1]], linkInertialFramePositions=[[0, 0, 0]],
            linkInertialFrameOrientations=[[0, 0, 0, 1]], linkParentIndices=[0], linkJointTypes=[p.JOINT_FIXED],
            linkJointAxis=[[0, 0, 1]])
    elif style == "texture":
        obj_path, png_path = write_pedestal_assets(obj.pedestal, dict_name, list(obj.marker_ids), cache)
        vis = client.createVisualShape(p.GEOM_MESH, fileName=str(obj_path), rgbaColor=[1, 1, 1, 1])
        ped = client.createMultiBody(mass, col, vis, basePosition=T_wp[:3, 3].tolist(),
                                     baseOrientation=_quat(T_wp[:3, :3]))
        key = (id(client), str(png_path))
        tex = _TEX_CACHE.get(key)
        if tex is None:
            tex = client.loadTexture(str(png_path))
            _TEX_CACHE[key] = tex
        client.changeVisualShape(ped, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1])
    else:
        raise ValueError(f"pedestal style must be 'geometry' or 'texture', got {style!r}")
    body = None
    if with_object:
        path = _object_obj(obj, cache, mesh)
        vis_o = client.createVisualShape(p.GEOM_MESH, fileName=str(path), rgbaColor=list(obj.rgba))
        col_o = client.createCollisionShape(p.GEOM_MESH, fileName=str(path))
        body = client.createMultiBody(0.0 if fixed else 0.2, col_o, vis_o, basePosition=T_wo[:3, 3].tolist(),
                                      baseOrientation=_quat(T_wo[:3, :3]))
    return PedestalBodies(obj.label, ped, body, T_wo)


PEDESTAL_SUFFIX = "__pedestal"
MARKERS_SUFFIX = "__markers"


def pedestal_parts(obj: ObjectModel, pose_world_object, dict_name: str, cache_dir: str | Path | None = None,
                   mesh=None) -> list[dict]:
    """The pedestal and its object as three fixed parts for ``Cell.spawn_part`` / the spawn service.

    Each dict has ``id``, ``mesh`` (an OBJ path), ``pose`` ((4, 4) float), ``fixed`` and ``rgba``: the
    white disc (``<label>__pedestal``), the black marker cells (``<label>__markers``) and the object
    (``<label>``; its approximate shape, or a product part's own ``mesh``).
    """
    T_wo = np.asarray(pose_world_object, float)
    if T_wo.shape != (4, 4):
        raise ValueError("pose_world_object must be (4, 4)")
    cache = Path(cache_dir) if cache_dir is not None else DEFAULT_CACHE
    disc, cells = write_pedestal_geometry(obj.pedestal, dict_name, list(obj.marker_ids), cache)
    T_wp = T_wo @ obj.pedestal_in_object()
    return [
        {"id": f"{obj.label}{PEDESTAL_SUFFIX}", "mesh": str(disc), "pose": T_wp, "fixed": True,
         "rgba": [0.97, 0.97, 0.97, 1.0]},
        {"id": f"{obj.label}{MARKERS_SUFFIX}", "mesh": str(cells), "pose": T_wp, "fixed": True,
         "rgba": [0.02, 0.02, 0.02, 1.0]},
        {"id": obj.label, "mesh": str(_object_obj(obj, cache, mesh)), "pose": T_wo, "fixed": True,
         "rgba": list(obj.rgba)},
    ]


def spawn_in_cell(cell, obj: ObjectModel, pose_world_object, dict_name: str, cache_dir=None,
                  mesh=None) -> PedestalBodies:
    """Stand ``obj`` on its pedestal in the simulated cell through ``cell.spawn_part`` (so the cell's
    render mirrors and part registry see it). Returns the body ids (pedestal = the disc)."""
    ids = {}
    for part in pedestal_parts(obj, pose_world_object, dict_name, cache_dir, mesh):
        ids[part["id"]] = cell.spawn_part(part["id"], part["mesh"], part["pose"], fixed=True, rgba=part["rgba"])
    return PedestalBodies(obj.label, ids[f"{obj.label}{PEDESTAL_SUFFIX}"], ids[obj.label],
                          np.asarray(pose_world_object, float))


def remove_from_cell(cell, label: str) -> None:
    """Remove an object and its pedestal spawned by ``spawn_in_cell``."""
    for pid in (label, f"{label}{PEDESTAL_SUFFIX}", f"{label}{MARKERS_SUFFIX}"):
        if pid in cell.part_ids():
            cell.remove_part(pid)


def table_pose(x: float, y: float, yaw_deg: float, pedestal_thickness: float, table_z: float = 0.0) -> np.ndarray:
    """(4, 4) float: object frame standing on its pedestal at table (x, y) with azimuth yaw."""
    a = math.radians(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T[:3, 3] = [x, y, table_z + pedestal_thickness]
    return T


class PedestalScene:
    """A standalone scene: a table top at z = 0 (world = table frame) and objects on pedestals.

    renderer : 'tiny' or 'egl' (EGL falls back to tiny when the plugin does not load)
    """

    def __init__(self, renderer: str = "tiny", table_rgba=(0.42, 0.45, 0.48, 1.0), cache_dir=None):
        self.client = bullet_client.BulletClient(connection_mode=p.DIRECT)
        self.cache_dir = cache_dir
        self.renderer = p.ER_TINY_RENDERER
        if renderer == "egl":
            try:
                import pkgutil

                egl = pkgutil.get_loader("eglRenderer")
                plugin = self.client.loadPlugin(egl.get_filename(), "_eglRendererPlugin") if egl else -1
                if plugin >= 0:
                    self.renderer = p.ER_BULLET_HARDWARE_OPENGL
            except Exception:  # no EGL here: TinyRenderer
                pass
        half = [1.0, 1.0, 0.01]
        vis = self.client.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(table_rgba))
        col = self.client.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        self.table = self.client.createMultiBody(0, col, vis, basePosition=[0, 0, -0.01])
        self.placed: dict[str, PedestalBodies] = {}

    def place(self, obj: ObjectModel, x: float, y: float, yaw_deg: float, dict_name: str, **kw) -> PedestalBodies:
        """Stand ``obj`` on its pedestal at table (x, y) metres with azimuth ``yaw_deg``."""
        if obj.label in self.placed:
            self.remove(obj.label)
        T = table_pose(x, y, yaw_deg, obj.pedestal.thickness)
        b = spawn_on_pedestal(self.client, obj, T, dict_name, cache_dir=self.cache_dir, **kw)
        self.placed[obj.label] = b
        return b

    def remove(self, label: str) -> None:
        b = self.placed.pop(label)
        self.client.removeBody(b.pedestal)
        if b.object is not None:
            self.client.removeBody(b.object)

    def clear(self) -> None:
        for label in list(self.placed):
            self.remove(label)

    def render(self, cam: CameraModel, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb (h, w, 3) uint8, body-id mask (h, w) int32, depth (h, w) float32 metres)."""
        _, _, rgba, depth, seg = self.client.getCameraImage(
            cam.width, cam.height, viewMatrix=view_matrix(T_world_cam), projectionMatrix=cam.projection_matrix(),
            renderer=self.renderer, flags=p.ER_NO_SEGMENTATION_MASK * 0, shadow=0,
            lightDirection=[0.3, 0.2, 1.0])
        rgb = np.asarray(rgba, np.uint8).reshape(cam.height, cam.width, 4)[:, :, :3].copy()
        seg = np.asarray(seg, np.int32).reshape(cam.height, cam.width)
        depth = cam.linear_depth(np.asarray(depth, np.float32).reshape(cam.height, cam.width))
        return rgb, seg, depth

    def close(self) -> None:
        try:
            self.client.disconnect()
        except Exception:  # already gone
            pass


def orbit_camera(target, distance: float, elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """(4, 4) world_T_optical of a camera on a sphere around ``target`` looking at it."""
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    t = np.asarray(target, float)
    eye = t + distance * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    up = (0.0, 0.0, 1.0) if elevation_deg < 89.0 else (1.0, 0.0, 0.0)
    return look_at(eye, t, up)
