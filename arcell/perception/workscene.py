"""The work scene: a second simulated scene the detector is to work in (dissertation §2.4.2, Table 2.7).

It differs from the collection scene in lighting (direction, warm colour, ambient/diffuse
coefficients, shadows), table texture (procedural wood grain on the table top) and camera
distance (about 0.9 m instead of 0.38 m). Objects stand on the table without pedestals. What the
adaptation methods need from it (Table 2.7) is captured once into a folder:

    background.png        the empty table from the work camera (BS, SC)
    crops/<label>_<k>.png object crops, boxes from the simulator's segmentation (HM; and the
                          reference of the EMD / Bhattacharyya tables)
    scene.json            board_distance (Eq 2.6's d_t), intrinsics, camera pose, colour chart (CC)

``load_target(spec)`` accepts 'work' (the built-in scene, rendered now), a YAML file of
WorkSceneParams fields, or such a folder; an empty folder gives an empty TargetScene (its
``notes`` say what is missing) so callers report counts instead of failing.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from arcell.cache import mesh_content_key

# 24 colour-chart tiles (a Macbeth-like set, linear RGB 0-1), 6 x 4, 15 mm each
CHART_RGB = np.array([
    [0.45, 0.32, 0.26], [0.76, 0.59, 0.51], [0.38, 0.48, 0.61], [0.35, 0.42, 0.27], [0.51, 0.50, 0.69],
    [0.40, 0.74, 0.67], [0.85, 0.47, 0.17], [0.29, 0.36, 0.65], [0.76, 0.33, 0.38], [0.36, 0.24, 0.42],
    [0.62, 0.74, 0.25], [0.88, 0.63, 0.18], [0.20, 0.24, 0.58], [0.27, 0.58, 0.29], [0.69, 0.19, 0.22],
    [0.93, 0.78, 0.12], [0.73, 0.33, 0.58], [0.00, 0.52, 0.63], [0.95, 0.95, 0.95], [0.78, 0.79, 0.79],
    [0.63, 0.63, 0.63], [0.48, 0.48, 0.48], [0.33, 0.33, 0.34], [0.20, 0.20, 0.20]])
CHART_TILE = 0.015


def chart_tiles(centre_xyz) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre (3,), rgb (3,)) of each chart tile lying flat around ``centre_xyz``."""
    c = np.asarray(centre_xyz, float)
    out = []
    for k, rgb in enumerate(CHART_RGB):
        i, j = divmod(k, 6)
        out.append((c + [(j - 2.5) * CHART_TILE, (i - 1.5) * CHART_TILE, 0.0], rgb))
    return out


def measure_chart(rgb: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, tiles) -> np.ndarray:
    """(n, 3) mean colours (0-255) of the tiles' image patches (5 x 5 px around each projected centre)."""
    Tcw = np.linalg.inv(T_world_cam)
    h, w = rgb.shape[:2]
    out = []
    for centre, _ in tiles:
        pc = Tcw[:3, :3] @ centre + Tcw[:3, 3]
        u, v = K[0, 0] * pc[0] / pc[2] + K[0, 2], K[1, 1] * pc[1] / pc[2] + K[1, 2]
        x, y = int(round(u)), int(round(v))
        patch = rgb[max(y - 2, 0):min(y + 3, h), max(x - 2, 0):min(x + 3, w)]
        out.append(patch.reshape(-1, 3).mean(0) if patch.size else np.full(3, np.nan))
    return np.asarray(out)


def _tile_mesh():
    import trimesh

    return trimesh.creation.box((CHART_TILE * 0.96, CHART_TILE * 0.96, 0.002))


@dataclass(frozen=True)
class WorkSceneParams:
    """How the work scene differs from the collection scene."""

    light_direction: tuple[float, float, float] = (-0.5, 0.7, 0.6)
    light_color: tuple[float, float, float] = (1.0, 0.82, 0.62)  # warm
    ambient: float = 0.55
    diffuse: float = 0.45
    specular: float = 0.05
    shadows: bool = True
    table_rgb: tuple[float, float, float] = (0.62, 0.45, 0.30)  # wood
    grain: float = 0.25  # texture contrast
    camera_distance: float = 0.9
    elevation_deg: float = 55.0
    azimuth_deg: float = 200.0
    crops_per_object: int = 3
    width: int = 640
    height: int = 480
    fx: float = 615.0
    seed: int = 0

    def __post_init__(self):
        if not 0.2 <= self.camera_distance <= 3.0:
            raise ValueError("camera_distance must be in [0.2, 3] m")
        if not 5.0 <= self.elevation_deg <= 90.0:
            raise ValueError("elevation_deg must be in [5, 90]")
        if self.crops_per_object < 0:
            raise ValueError("crops_per_object must be >= 0")


def wood_texture(rgb, grain: float, seed: int = 0, size: int = 256) -> np.ndarray:
    """(size, size, 3) uint8 procedural wood grain."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    warp = cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 12) * 8
    rings = 0.5 + 0.5 * np.sin(2 * math.pi * (18 * y + 0.6 * np.sin(3 * x * math.pi) + warp))
    fine = cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 1.0)
    v = 1.0 - grain * rings + 0.04 * fine
    img = np.clip(np.asarray(rgb)[None, None, :] * v[..., None] * 255, 0, 255)
    return img.astype(np.uint8)


@dataclass
class TargetScene:
    """What the adaptation methods get from the work scene; ``notes`` name anything missing."""

    background: np.ndarray | None = None
    crops: dict[str, list[np.ndarray]] = field(default_factory=dict)
    board_distance: float | None = None
    chart: np.ndarray | None = None  # (24, 3) measured chart colours, 0-255
    notes: list[str] = field(default_factory=list)
    source: str = ""

    @property
    def empty(self) -> bool:
        return self.background is None and not any(self.crops.values())


class WorkScene:
    """The work scene in its own PyBullet client (TinyRenderer: it honours light colour and coefficients)."""

    def __init__(self, params: WorkSceneParams | None = None, cache_dir: str | Path | None = None):
        import pybullet as p
        import pybullet_data
        from pybullet_utils import bullet_client

        from sim.cameras import CameraModel

        self.p = params or WorkSceneParams()
        self.client = bullet_client.BulletClient(connection_mode=p.DIRECT)
        c = self.client
        c.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.table = c.loadURDF("plane.urdf", [0, 0, 0])
        self.cache = Path(cache_dir) if cache_dir is not None else Path.home() / ".cache" / "arcell" / "work"
        self.cache.mkdir(parents=True, exist_ok=True)
        tex_path = self.cache / f"wood_{self.p.seed}_{int(self.p.grain * 100)}.png"
        cv2.imwrite(str(tex_path), cv2.cvtColor(wood_texture(self.p.table_rgb, self.p.grain, self.p.seed),
                                                cv2.COLOR_RGB2BGR))
        tex = c.loadTexture(str(tex_path))
        c.changeVisualShape(self.table, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1])
        P = self.p
        self.cam = CameraModel(P.width, P.height, P.fx, P.fx, P.width / 2, P.height / 2, 0.02, 4.0)
        self.bodies: list[int] = []

    def camera_pose(self, target=(0.0, 0.0, 0.05)) -> np.ndarray:
        from sim.pedestal import orbit_camera

        return orbit_camera(target, self.p.camera_distance, self.p.elevation_deg, self.p.azimuth_deg)

    def render(self, T_world_cam) -> tuple[np.ndarray, np.ndarray]:
        import pybullet as p

        from sim.cameras import view_matrix

        P = self.p
        _, _, rgba, _, seg = self.client.getCameraImage(
            P.width, P.height, viewMatrix=view_matrix(T_world_cam), projectionMatrix=self.cam.projection_matrix(),
            renderer=p.ER_TINY_RENDERER, shadow=int(P.shadows), lightDirection=list(P.light_direction),
            lightColor=list(P.light_color), lightAmbientCoeff=P.ambient, lightDiffuseCoeff=P.diffuse,
            lightSpecularCoeff=P.specular)
        rgb = np.asarray(rgba, np.uint8).reshape(P.height, P.width, 4)[:, :, :3].copy()
        return rgb, np.asarray(seg, np.int32).reshape(P.height, P.width)

    def _add(self, mesh, rgba, T) -> int:
        import pybullet as p
        import trimesh
        from scipy.spatial.transform import Rotation

        key = mesh_content_key(mesh)
        path = self.cache / f"mesh_{key}.obj"
        if not path.exists():
            trimesh.exchange.export.export_mesh(mesh, str(path), file_type="obj", include_texture=False)
        vis = self.client.createVisualShape(p.GEOM_MESH, fileName=str(path), rgbaColor=list(rgba))
        b = self.client.createMultiBody(0, -1, vis, basePosition=T[:3, 3].tolist(),
                                        baseOrientation=Rotation.from_matrix(T[:3, :3]).as_quat().tolist())
        self.bodies.append(b)
        return b

    def clear(self) -> None:
        for b in self.bodies:
            self.client.removeBody(b)
        self.bodies = []

    def capture(self, db, labels, out_dir: str | Path) -> TargetScene:
        """Render background, object crops and the chart; write them to ``out_dir``; the TargetScene."""
        out = Path(out_dir)
        (out / "crops").mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng(self.p.seed)
        T_wc = self.camera_pose()
        bg, _ = self.render(T_wc)
        cv2.imwrite(str(out / "background.png"), cv2.cvtColor(bg, cv2.COLOR_RGB2BGR))
        K = self.cam.K
        # colour chart on the table
        tiles = chart_tiles((0.0, 0.0, 0.001))
        for centre, rgb in tiles:
            T = np.eye(4)
            T[:3, 3] = centre
            self._add(_tile_mesh(), [*rgb, 1.0], T)
        chart_img, _ = self.render(self.camera_pose((0.0, 0.0, 0.0)))
        chart = measure_chart(chart_img, K, self.camera_pose((0.0, 0.0, 0.0)), tiles)
        self.clear()
        scene = TargetScene(background=bg, board_distance=self.p.camera_distance, chart=chart, source=str(out))
        for label in labels:
            obj = db.get(label)
            scene.crops[label] = []
            for k in range(self.p.crops_per_object):
                T = np.eye(4)
                a = rng.uniform(0, 2 * math.pi)
                T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
                T[:2, 3] = rng.uniform(-0.08, 0.08, 2)
                body = self._add(obj.trimesh(), obj.rgba, T)
                rgb, seg = self.render(T_wc)
                self.clear()
                ys, xs = np.nonzero(seg == body)
                if len(xs) < 20:
                    scene.notes.append(f"{label}: crop {k} not visible")
                    continue
                crop = rgb[ys.min():ys.max() + 1, xs.min():xs.max() + 1]
                scene.crops[label].append(crop)
                cv2.imwrite(str(out / "crops" / f"{label.replace('/', '__')}_{k}.png"),
                            cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
        meta = {"board_distance": self.p.camera_distance, "intrinsics": [self.p.width, self.p.height, self.p.fx,
                                                                         self.p.fx, self.p.width / 2, self.p.height / 2],
                "camera_pose": T_wc.tolist(), "chart": chart.tolist(), "params": asdict(self.p)}
        (out / "scene.json").write_text(json.dumps(meta, indent=1))
        return scene

    def close(self) -> None:
        try:
            self.client.disconnect()
        except Exception:  # already gone
            pass


def read_target(folder: str | Path) -> TargetScene:
    """A TargetScene from a captured folder; whatever is missing is named in ``notes``."""
    d = Path(folder)
    scene = TargetScene(source=str(d))
    bg = cv2.imread(str(d / "background.png"), cv2.IMREAD_COLOR) if (d / "background.png").is_file() else None
    if bg is None:
        scene.notes.append("no background.png")
    else:
        scene.background = cv2.cvtColor(bg, cv2.COLOR_BGR2RGB)
    for f in sorted((d / "crops").glob("*.png")) if (d / "crops").is_dir() else []:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            scene.notes.append(f"unreadable crop {f.name}")
            continue
        label = f.stem.rsplit("_", 1)[0].replace("__", "/")
        scene.crops.setdefault(label, []).append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    if not any(scene.crops.values()):
        scene.notes.append("no object crops")
    meta = d / "scene.json"
    if meta.is_file():
        try:
            m = json.loads(meta.read_text())
            scene.board_distance = m.get("board_distance")
            if m.get("chart") is not None:
                scene.chart = np.asarray(m["chart"], float)
        except (ValueError, TypeError) as exc:
            scene.notes.append(f"bad scene.json: {exc}")
    else:
        scene.notes.append("no scene.json (no board distance: no scaling; no chart: no BS+CC)")
    return scene


def load_target(spec: str | Path, db=None, labels=(), out_dir: str | Path | None = None) -> TargetScene:
    """'work' / a YAML of WorkSceneParams fields (rendered into ``out_dir``) / a captured folder."""
    spec_s = str(spec)
    path = Path(spec_s)
    if spec_s == "work" or path.suffix in (".yaml", ".yml"):
        kw = {}
        if spec_s != "work":
            import yaml

            try:
                kw = yaml.safe_load(path.read_text()) or {}
            except (OSError, yaml.YAMLError) as exc:
                raise ValueError(f"cannot read work scene {path}: {exc}") from exc
            kw = {k: tuple(v) if isinstance(v, list) else v for k, v in kw.items()}
        try:
            params = WorkSceneParams(**kw)
        except TypeError as exc:
            raise ValueError(f"work scene {spec_s}: {exc}") from exc
        if out_dir is None:
            raise ValueError("rendering a work scene needs an output folder")
        ws = WorkScene(params, cache_dir=Path(out_dir) / ".cache")
        try:
            return ws.capture(db, labels, out_dir)
        finally:
            ws.close()
    if path.is_dir():
        return read_target(path)
    raise ValueError(f"target scene {spec_s!r}: not 'work', a .yaml file or a folder")
