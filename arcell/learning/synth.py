"""Synthetic training scenes: the six objects of Table 2.1 as stacked primitives, rendered by PyBullet.

Labels come from the renderer's segmentation mask (tight box of the visible pixels), so these are the
simulator's ground-truth labels. Each object carries an asymmetric feature (label patch, cap, tab,
spout) so its azimuth is visible from the camera. The bottles, whose bodies are round or square, carry
a front label and a different back label as real bottles do: with the front label alone their azimuth
could not be seen from behind (76-78 % azimuth accuracy on them against 89-95 % on the other four).
Used as the on-line "fresh sample" source while training and to write small held-out COCO sets (a
different light profile for test scenes).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

# label -> parts: (shape, dims, offset xyz in object frame [m], rgba). Object frame: origin at the
# bottom centre on the table, z up, x = azimuth 0. Shapes: ("box", half extents) or ("cyl", (r, length)).
_WHITE = (0.92, 0.92, 0.9, 1)
OBJECTS: dict[str, list[tuple]] = {
    "PB-A": [  # tall round bottle, blue front label facing +x, smaller red back label on -x
        ("cyl", (0.032, 0.15), (0, 0, 0.075), (0.75, 0.85, 0.95, 1)),
        ("cyl", (0.022, 0.04), (0, 0, 0.17), (0.75, 0.85, 0.95, 1)),
        ("cyl", (0.014, 0.02), (0.0, 0, 0.2), (0.1, 0.5, 0.1, 1)),
        ("box", (0.006, 0.022, 0.035), (0.031, 0, 0.08), (0.1, 0.2, 0.85, 1)),
        ("box", (0.006, 0.014, 0.02), (-0.031, 0, 0.06), (0.85, 0.15, 0.1, 1)),
    ],
    "PB-B": [  # tall square bottle, orange cap, red stripe on +x, dark blue back label on -x
        ("box", (0.03, 0.03, 0.08), (0, 0, 0.08), (0.95, 0.9, 0.6, 1)),
        ("cyl", (0.015, 0.03), (0.0, 0, 0.175), (0.95, 0.5, 0.05, 1)),
        ("box", (0.004, 0.026, 0.02), (0.031, 0, 0.1), (0.8, 0.1, 0.1, 1)),
        ("box", (0.004, 0.016, 0.016), (-0.031, 0, 0.06), (0.1, 0.15, 0.5, 1)),
    ],
    "P-A": [  # flat pouch, yellow, spout at +x
        ("box", (0.06, 0.045, 0.012), (0, 0, 0.012), (0.95, 0.8, 0.15, 1)),
        ("cyl", (0.01, 0.02), (0.06, 0, 0.02), (0.9, 0.2, 0.2, 1)),
        ("box", (0.02, 0.03, 0.002), (-0.025, 0, 0.025), _WHITE),
    ],
    "P-B": [  # flat pouch, green, dark band on +x half
        ("box", (0.055, 0.05, 0.014), (0, 0, 0.014), (0.25, 0.7, 0.3, 1)),
        ("box", (0.02, 0.05, 0.002), (0.035, 0, 0.029), (0.1, 0.15, 0.1, 1)),
    ],
    "C-A": [  # small red can, tab towards +x
        ("cyl", (0.028, 0.09), (0, 0, 0.045), (0.85, 0.1, 0.12, 1)),
        ("box", (0.01, 0.006, 0.002), (0.014, 0, 0.091), (0.7, 0.7, 0.7, 1)),
        ("box", (0.003, 0.014, 0.03), (0.028, 0, 0.045), _WHITE),
    ],
    "C-B": [  # small silver-blue can, shorter, yellow stripe on +x
        ("cyl", (0.026, 0.07), (0, 0, 0.035), (0.55, 0.6, 0.75, 1)),
        ("box", (0.01, 0.006, 0.002), (0.013, 0, 0.071), (0.3, 0.3, 0.3, 1)),
        ("box", (0.003, 0.012, 0.025), (0.026, 0, 0.035), (0.95, 0.85, 0.1, 1)),
    ],
}
CLASSES = tuple(OBJECTS)


def objects_hash() -> str:
    """Short hash of the object shapes: cached synthetic sets are keyed by it (a shape change makes new ones)."""
    import hashlib

    return hashlib.sha1(json.dumps(OBJECTS, sort_keys=True).encode()).hexdigest()[:8]

# Table area where objects stand (table frame, m): the 24 positions of §2.3.1 span this area.
TABLE_X = (-0.2, 0.2)
TABLE_Y = (-0.14, 0.14)


@dataclass(frozen=True)
class SceneConfig:
    """One family of scenes. ``light`` 'train' or 'test' (a different light range for held-out sets)."""

    width: int = 320
    height: int = 240
    min_objects: int = 1
    max_objects: int = 6
    distractors: int = 2
    light: str = "train"
    min_visible_px: int = 40
    fov_deg: float = 58.0
    camera_distance: float = 0.62
    camera_pitch_deg: float = -58.0
    camera_jitter: float = 0.25  # 1.0: +-20 mm target, +-5 % distance, +-4 deg; the cell's cameras are fixed
    classes: tuple[str, ...] = field(default=CLASSES)
    table_rgb: tuple[float, float, float] | None = None  # fixed table colour (e.g. a green collection backdrop)

    def __post_init__(self):
        if self.light not in ("train", "test"):
            raise ValueError(f"light must be 'train' or 'test', got {self.light!r}")
        unknown = [c for c in self.classes if c not in OBJECTS]
        if unknown:
            raise ValueError(f"no synthetic shape for class(es) {unknown}; known: {list(OBJECTS)}")
        if not 0 < self.min_objects <= self.max_objects:
            raise ValueError("need 0 < min_objects <= max_objects")


class SynthScene:
    """A PyBullet DIRECT client holding one body per object (moved, never recreated, per sample)."""

    def __init__(self, config: SceneConfig = SceneConfig(), seed: int = 0):
        import pybullet as p
        from pybullet_utils import bullet_client

        self.p = p
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.client = bullet_client.BulletClient(connection_mode=p.DIRECT)
        c = self.client
        self.table = c.createMultiBody(0, -1, c.createVisualShape(p.GEOM_BOX, halfExtents=[0.5, 0.35, 0.01],
                                                                    rgbaColor=[0.5, 0.5, 0.5, 1]),
                                       basePosition=[0, 0, -0.01])
        self.floor = c.createMultiBody(0, -1, c.createVisualShape(p.GEOM_BOX, halfExtents=[3, 3, 0.01],
                                                                    rgbaColor=[0.3, 0.3, 0.3, 1]),
                                       basePosition=[0, 0, -0.75])
        self.bodies: dict[str, int] = {name: self._make(parts) for name, parts in OBJECTS.items()
                                       if name in config.classes}
        self.distractor_ids = [self._make([("box", (0.03, 0.02, 0.02), (0, 0, 0.02), (0.5, 0.5, 0.5, 1))])
                               for _ in range(config.distractors)]
        self.label_of = {b: n for n, b in self.bodies.items()}
        self._park()

    def close(self) -> None:
        try:
            self.client.disconnect()
        except Exception:  # already gone
            pass

    def _make(self, parts) -> int:
        c, p = self.client, self.p
        vis = []
        for shape, dims, off, rgba in parts:
            if shape == "box":
                vis.append(c.createVisualShape(p.GEOM_BOX, halfExtents=list(dims), rgbaColor=list(rgba),
                                               visualFramePosition=list(off)))
            else:
                vis.append(c.createVisualShape(p.GEOM_CYLINDER, radius=dims[0], length=dims[1],
                                               rgbaColor=list(rgba), visualFramePosition=list(off)))
        n = len(vis) - 1
        return c.createMultiBody(
            baseMass=0, baseVisualShapeIndex=vis[0], basePosition=[0, 0, -5],
            linkMasses=[0] * n, linkCollisionShapeIndices=[-1] * n, linkVisualShapeIndices=vis[1:],
            linkPositions=[[0, 0, 0]] * n, linkOrientations=[[0, 0, 0, 1]] * n,
            linkInertialFramePositions=[[0, 0, 0]] * n, linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
            linkParentIndices=[0] * n, linkJointTypes=[self.p.JOINT_FIXED] * n,
            linkJointAxis=[[0, 0, 1]] * n)

    def _park(self) -> None:
        for i, b in enumerate(list(self.bodies.values()) + self.distractor_ids):
            self.client.resetBasePositionAndOrientation(b, [10 + i, 10, -5], [0, 0, 0, 1])

    def _footprint(self, body: int) -> float:
        label = self.label_of.get(body)
        if label is None:
            return 0.04
        return max(max(abs(o[0]) + (d[0] if s == "cyl" else max(d[0], d[1])), 0.0)
                   for s, d, o, _ in OBJECTS[label])

    def camera(self) -> tuple[np.ndarray, np.ndarray]:
        """Jittered view and projection matrices (pybullet column-major lists as arrays)."""
        cfg, r, c = self.config, self.rng, self.client
        j = cfg.camera_jitter
        view = c.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[r.uniform(-0.02, 0.02) * j, r.uniform(-0.02, 0.02) * j, 0.0],
            distance=cfg.camera_distance * (1 + r.uniform(-0.05, 0.05) * j), yaw=90 + r.uniform(-4, 4) * j,
            pitch=cfg.camera_pitch_deg + r.uniform(-4, 4) * j, roll=0, upAxisIndex=2)
        proj = c.computeProjectionMatrixFOV(cfg.fov_deg, cfg.width / cfg.height, 0.05, 3.0)
        return view, proj

    def sample(self) -> tuple[np.ndarray, list[dict]]:
        """One scene -> rgb (h, w, 3) uint8 and annotations [{label, bbox x0 y0 x1 y1 px, azimuth deg,
        position [x, y] m in the table frame, visible (fraction of the unoccluded area)}]."""
        cfg, r, c, p = self.config, self.rng, self.client, self.p
        self._park()
        names = list(self.bodies)
        k = int(r.integers(cfg.min_objects, min(cfg.max_objects, len(names)) + 1))
        chosen = [self.bodies[n] for n in r.choice(names, size=k, replace=False)]
        n_distr = int(r.integers(0, len(self.distractor_ids) + 1))
        placed: list[tuple[float, float, float]] = []
        truth = {}
        for body in chosen + self.distractor_ids[:n_distr]:
            rad = self._footprint(body)
            for _ in range(40):
                x, y = r.uniform(*TABLE_X), r.uniform(*TABLE_Y)
                # Some overlap of footprints is allowed on purpose: that is the clutter/occlusion case.
                if all(math.hypot(x - px, y - py) > 0.8 * (rad + pr) for px, py, pr in placed):
                    break
            else:
                continue
            yaw = r.uniform(0, 2 * math.pi)
            c.resetBasePositionAndOrientation(body, [x, y, 0], p.getQuaternionFromEuler([0, 0, yaw]))
            placed.append((x, y, rad))
            truth[body] = (x, y, math.degrees(yaw) % 360.0)
        for b in self.distractor_ids[:n_distr]:
            g = r.uniform(0.2, 0.9)
            c.changeVisualShape(b, -1, rgbaColor=[g * r.uniform(0.7, 1.1), g, g * r.uniform(0.7, 1.1), 1])
        self._color_table()
        view, proj = self.camera()
        light = self._light()
        _, _, rgba, _, seg = c.getCameraImage(cfg.width, cfg.height, viewMatrix=view, projectionMatrix=proj,
                                               renderer=p.ER_TINY_RENDERER, shadow=1, **light)
        rgb = np.asarray(rgba, np.uint8).reshape(cfg.height, cfg.width, 4)[:, :, :3].copy()
        seg = np.asarray(seg, np.int64).reshape(cfg.height, cfg.width)
        self.last_seg = seg  # body ids per pixel (-1 none), for background substitution
        anns = []
        for body in chosen:
            if body not in truth:
                continue
            ys, xs = np.nonzero(seg == body)
            if xs.size < cfg.min_visible_px:
                continue
            x, y, az = truth[body]
            anns.append({"label": self.label_of[body],
                         "bbox": [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)],
                         "azimuth": az, "position": [x, y], "area": int(xs.size)})
        return rgb, anns

    def scene_bodies(self) -> set[int]:
        """Body ids that are table or floor (not objects or distractors)."""
        return {self.table, self.floor}

    def background(self) -> np.ndarray:
        """An empty-table frame (objects parked) from the nominal camera: rgb (h, w, 3) uint8."""
        cfg, c, p = self.config, self.client, self.p
        self._park()
        self._color_table()
        view, proj = self.camera()
        _, _, rgba, _, _ = c.getCameraImage(cfg.width, cfg.height, viewMatrix=view, projectionMatrix=proj,
                                            renderer=p.ER_TINY_RENDERER, shadow=1, **self._light())
        return np.asarray(rgba, np.uint8).reshape(cfg.height, cfg.width, 4)[:, :, :3].copy()

    def _color_table(self) -> None:
        r, c, cfg = self.rng, self.client, self.config
        if cfg.table_rgb is not None:
            g = r.uniform(0.9, 1.1)
            c.changeVisualShape(self.table, -1, rgbaColor=[*(min(1.0, v * g) for v in cfg.table_rgb), 1])
            return
        t = r.uniform(0.35, 0.75)
        c.changeVisualShape(self.table, -1, rgbaColor=[t * r.uniform(0.85, 1.15), t, t * r.uniform(0.85, 1.15), 1])

    def _light(self) -> dict:
        cfg, r = self.config, self.rng
        if cfg.light == "train":
            light = dict(lightDirection=[r.uniform(-1, 1), r.uniform(-1, 1), r.uniform(0.8, 1.5)],
                         lightColor=[r.uniform(0.85, 1.0)] * 3, lightAmbientCoeff=r.uniform(0.5, 0.7),
                         lightDiffuseCoeff=r.uniform(0.3, 0.5), lightSpecularCoeff=r.uniform(0.0, 0.1))
        else:  # held-out light: warmer, lower and from other directions
            light = dict(lightDirection=[r.uniform(1.0, 2.0) * r.choice([-1, 1]), r.uniform(-2, 2),
                                         r.uniform(0.5, 0.9)],
                         lightColor=[1.0, r.uniform(0.8, 0.9), r.uniform(0.65, 0.8)],
                         lightAmbientCoeff=r.uniform(0.35, 0.5), lightDiffuseCoeff=r.uniform(0.5, 0.7),
                         lightSpecularCoeff=r.uniform(0.05, 0.2))
        return light


def write_coco(out_dir: str | Path, n: int, seed: int, config: SceneConfig = SceneConfig()) -> Path:
    """Render ``n`` scenes into ``out_dir`` (images/*.png + annotations.json, COCO with extra fields
    azimuth [deg] and position [mm] per annotation, as arcell.recording.coco writes). Returns the path of the json."""
    import cv2

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    scene = SynthScene(config, seed)
    cats = [{"id": i + 1, "name": name} for i, name in enumerate(config.classes)]
    cat_id = {c["name"]: c["id"] for c in cats}
    images, anns = [], []
    try:
        for i in range(n):
            rgb, objs = scene.sample()
            fn = f"images/{i:06d}.png"
            cv2.imwrite(str(out / fn), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            images.append({"id": i + 1, "file_name": fn, "width": config.width, "height": config.height})
            for o in objs:
                x0, y0, x1, y1 = o["bbox"]
                anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": cat_id[o["label"]],
                             "bbox": [x0, y0, x1 - x0, y1 - y0], "area": float((x1 - x0) * (y1 - y0)),
                             "iscrowd": 0, "azimuth": o["azimuth"],
                             "position": [1000.0 * o["position"][0], 1000.0 * o["position"][1]]})
    finally:
        scene.close()
    path = out / "annotations.json"
    path.write_text(json.dumps({
        "info": {"description": f"arcell synthetic scenes, seed {seed}, light {config.light}",
                 "position_unit": "mm", "azimuth_unit": "deg"},
        "images": images, "annotations": anns, "categories": cats}))
    return path
