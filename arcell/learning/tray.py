"""Tray detector: find a product's parts lying in the cell's part tray, seen by the fixed overhead camera.

ROS-free. ``ensure_tray_detector(product, cache_dir)`` renders training frames with ``sim.Cell``
(render-only: the same scene, renderer and camera as the cell), trains a small CenterNet on the
tray's region of interest and caches the checkpoint under a hash of the product's content and the
settings. ``locate(ckpt, rgb, K, T_world_cam, table_z)`` returns the detections with the centre of
each part projected onto a horizontal plane in the world.

Classes: with ``grouping='part'`` (the default) one generic class ``part``: screws and washers are
3-7 px wide in the overhead image, too small to tell apart, and the cell knows which part it
presented; ``grouping='shape'`` gives one class per group of identical meshes (named after the
group's first part id; ``part_class`` in the checkpoint maps every part id to its class).

The detector's keypoint is trained on the image projection of the centre of the part's world
bounding box (not the 2-D box centre), so projecting it onto the plane at the part's centre height
gives the footprint centre without the parallax of the tray being ~0.4 m off the camera axis.
That footprint centre is what ``arcell.cell.assembly.tray_presentation`` puts at slot + offset;
``pose_at_located`` turns it back into a part pose.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from arcell.cache import mesh_content_key
from arcell.frames import rot_z
from arcell.learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from arcell.learning.data import color_jitter
from arcell.learning.infer import autocast
from arcell.learning.models import (
    CenterNet,
    DetectorConfig,
    centernet_loss,
    decode,
    gaussian_targets,
    to_tensor,
)
from arcell.products.format import file_stem

log = logging.getLogger(__name__)

TRAY_FORMAT = "arcell.tray_detector/1"
GENERIC = "part"


@dataclass(frozen=True)
class TrayConfig:
    """How a tray detector is trained. ``budget_s`` (wall) is split: ``render_share`` rendering, the rest
    training; ``min_frames`` / ``min_steps`` are done even when that takes longer (a busy CPU)."""

    grouping: str = "part"  # 'part' (one generic class) or 'shape' (identical meshes share a class)
    budget_s: float = 240.0
    render_share: float = 0.35
    max_frames: int = 600
    min_frames: int = 200  # rendered even past the budget (a contended CPU must not leave a 50-frame model)
    min_steps: int = 300  # trained even past the budget, for the same reason
    input_size: int = 192
    width: int = 12
    batch: int = 8
    lr: float = 3e-3
    seed: int = 0
    threads: int = 1
    max_parts: int = 3  # parts in the tray at once in a training frame
    xy_jitter: float = 0.008  # m, presentation offset in training (the cell uses 4 mm)
    recolor: float = 0.3  # share of training parts drawn in a random colour (the cell's default is orange)
    arm_jitter: float = 0.35  # rad, joint noise of the arms (they pass over the tray)
    lift: float = 0.02  # holder post height, as the executor presents parts

    def __post_init__(self):
        if self.grouping not in ("part", "shape"):
            raise ValueError(f"grouping must be 'part' or 'shape', got {self.grouping!r}")
        if self.budget_s <= 0 or not 0 < self.render_share < 1:
            raise ValueError("budget_s > 0 and 0 < render_share < 1 required")
        if self.input_size % 16 or self.input_size < 64:
            raise ValueError("input_size must be a multiple of 16, >= 64")


# ----------------------------------------------------------------------------- product content
_mesh_key = mesh_content_key


def part_classes(product, grouping: str = "part") -> tuple[list[str], dict[str, str]]:
    """(classes, part id -> class). 'shape': parts with identical meshes share the first one's id."""
    if grouping == "part":
        return [GENERIC], {p.id: GENERIC for p in product.parts}
    first: dict[str, str] = {}
    mapping = {}
    for p in product.parts:
        k = _mesh_key(p.mesh)
        first.setdefault(k, p.id)
        mapping[p.id] = first[k]
    return list(dict.fromkeys(mapping.values())), mapping


def product_hash(product, config: TrayConfig, cell_params=None) -> str:
    """Hash of the part meshes, the training settings and the cell's camera/tray parameters."""
    h = hashlib.sha1(TRAY_FORMAT.encode())
    for p in product.parts:
        h.update(p.id.encode() + _mesh_key(p.mesh).encode())
    h.update(json.dumps(asdict(config), sort_keys=True).encode())
    if cell_params is not None:
        d = asdict(cell_params)
        keep = {k: v for k, v in d.items() if k.startswith(("overhead", "tray", "renderer", "shadows", "camera"))}
        h.update(json.dumps(keep, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------- geometry
def axis_rotations() -> list[np.ndarray]:
    """The 24 rotations that map axes onto axes ((3, 3) each), identity first."""
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for signs in np.ndindex(2, 2, 2):
            R = np.zeros((3, 3))
            for i, (j, s) in enumerate(zip(perm, signs)):
                R[i, j] = -1.0 if s else 1.0
            if np.linalg.det(R) > 0:
                out.append(R)
    out.sort(key=lambda R: -np.trace(R))
    return out


def centre_of(vertices_local: np.ndarray, T_world_part: np.ndarray) -> np.ndarray:
    """(3,) world centre of the axis-aligned world bounding box of a part's vertices (n, 3) at pose T."""
    v = np.asarray(vertices_local, np.float64) @ T_world_part[:3, :3].T + T_world_part[:3, 3]
    return (v.min(0) + v.max(0)) / 2


def pose_at_located(T_nominal: np.ndarray, vertices_local: np.ndarray, xy_world) -> np.ndarray:
    """T_nominal (4, 4) moved horizontally so the part's footprint centre is at ``xy_world`` (2,) m."""
    T = np.array(T_nominal, dtype=np.float64, copy=True)
    c = centre_of(vertices_local, T)
    T[:2, 3] += np.asarray(xy_world, np.float64)[:2] - c[:2]
    return T


def seen_area(vertices_local: np.ndarray, R_world: np.ndarray, at_xyz, eye_xyz) -> float:
    """Area (m², convex hull) of a part's silhouette seen from a camera at ``eye_xyz`` (3,), the part's
    vertices (n, 3) turned by R_world (3, 3) and centred at ``at_xyz`` (3,): the part projected along the
    line of sight onto the plane across it (orthographic about the part: it is small against its range)."""
    from scipy.spatial import ConvexHull, QhullError

    d = np.asarray(eye_xyz, np.float64) - np.asarray(at_xyz, np.float64)
    d /= np.linalg.norm(d)
    e1 = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    v = np.asarray(vertices_local, np.float64) @ np.asarray(R_world, np.float64).T
    uv = np.stack([v @ e1, v @ e2], axis=1)
    try:
        return float(ConvexHull(uv).volume)  # a 2-D hull's "volume" is its area
    except (QhullError, ValueError):  # a degenerate silhouette (a line): nothing to see
        return 0.0


def facing_yaw(vertices_local: np.ndarray, R_world: np.ndarray, at_xyz, eye_xyz, *, keep: float = 0.8,
               steps: int = 72) -> float:
    """The turn about the vertical (rad, in [-pi, pi)) that a tray holder gives a part presented in
    orientation R_world (3, 3) at ``at_xyz`` so the camera at ``eye_xyz`` sees enough of it: 0 when the
    part as oriented shows at least ``keep`` of the largest silhouette any turn gives (:func:`seen_area`),
    else the smallest turn that shows (within 3 %) the largest. A thin part stood on edge (a washer assembled along a horizontal
    axis) is invisible edge-on from above; turned to face the camera it shows its face."""
    R = np.asarray(R_world, np.float64)
    yaws = np.linspace(-math.pi, math.pi, steps, endpoint=False)
    yaws = yaws[np.argsort(np.abs(yaws), kind="stable")]  # 0 first, then the smallest turns
    areas = np.array([seen_area(vertices_local, rot_z(a)[:3, :3] @ R, at_xyz, eye_xyz) for a in yaws])
    best = float(areas.max())
    if best <= 0.0 or areas[0] >= keep * best:
        return 0.0
    return float(yaws[int(np.argmax(areas >= 0.97 * best))])  # turned: as far as it shows (nearly) all it can


def project(K: np.ndarray, T_world_cam: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points (n, 3) world -> (n, 2) px with K (3, 3) and world_T_optical (4, 4)."""
    T = np.linalg.inv(T_world_cam)
    pc = np.asarray(points, np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    uv = pc @ np.asarray(K, np.float64).T
    return uv[:, :2] / uv[:, 2:3]


def pixel_to_plane(K: np.ndarray, T_world_cam: np.ndarray, uv, z: float) -> np.ndarray | None:
    """Ray through pixel uv (2,) intersected with the plane z = const -> (3,) world point (None: parallel/behind)."""
    d_cam = np.linalg.solve(np.asarray(K, np.float64), np.array([uv[0], uv[1], 1.0]))
    d = T_world_cam[:3, :3] @ d_cam
    o = T_world_cam[:3, 3]
    if abs(d[2]) < 1e-9:
        return None
    t = (z - o[2]) / d[2]
    return o + t * d if t > 0 else None


def silhouette_box_centre(K: np.ndarray, T_world_cam: np.ndarray, vertices_local: np.ndarray,
                          T_world_part: np.ndarray) -> np.ndarray:
    """(2,) px centre of the image box of a part's projected vertices at pose T (its silhouette's box)."""
    v = np.asarray(vertices_local, np.float64) @ T_world_part[:3, :3].T + T_world_part[:3, 3]
    uv = project(K, T_world_cam, v)
    return (uv.min(0) + uv.max(0)) / 2


def box_centre_to_plane(K: np.ndarray, T_world_cam: np.ndarray, uv, vertices_local: np.ndarray,
                        T_nominal: np.ndarray, iterations: int = 3) -> np.ndarray | None:
    """The footprint centre (3,) world (at the part's centre height) of a part in orientation T_nominal
    (4, 4) whose silhouette box is centred at pixel ``uv`` (2,). Eq 2.4 back-projects a pixel onto a plane;
    a part's silhouette box centre is not the image of its centre (its near side and top lean outward, the
    tray being ~0.4 m off the camera axis: 2.5 px on a 94 mm plate here), so the offset between the two is
    taken from the part's mesh at the estimate and the pixel corrected by it, ``iterations`` times (the
    offset changes little over the few mm the estimate moves). None: the ray misses the plane."""
    T_nominal = np.asarray(T_nominal, np.float64)
    z = float(centre_of(vertices_local, T_nominal)[2])
    uv = np.asarray(uv, np.float64)
    p = pixel_to_plane(K, T_world_cam, uv, z)
    for _ in range(iterations):
        if p is None:
            return None
        T = pose_at_located(T_nominal, vertices_local, p[:2])
        off = silhouette_box_centre(K, T_world_cam, vertices_local, T) - project(
            K, T_world_cam, centre_of(vertices_local, T)[None])[0]
        p = pixel_to_plane(K, T_world_cam, uv - off, z)
    return p


def roi_of(K: np.ndarray, T_world_cam: np.ndarray, region: dict, image_wh: tuple[int, int]) -> tuple[int, int, int]:
    """Square ROI (x0, y0, side) px covering the tray region (world box, see ``tray_region``)."""
    x0, x1, y0, y1 = region["xy"]
    pts = [[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (region["z"], region["z"] + region["height"])]
    pts = np.array(pts)
    T = np.linalg.inv(T_world_cam)
    if np.any(pts @ T[2, :3] + T[2, 3] <= 0):
        raise ValueError("the tray is not in this image (behind the camera)")
    uv = project(K, T_world_cam, pts)
    lo, hi = uv.min(0) - region["margin_px"], uv.max(0) + region["margin_px"]
    w, h = image_wh
    inside = np.clip(np.minimum(hi, (w, h)) - np.maximum(lo, 0), 0, None).prod()
    if inside < 0.5 * np.prod(hi - lo):
        raise ValueError(f"the tray is not in this image (projects to {lo.round()}..{hi.round()} px)")
    side = int(math.ceil(max(hi - lo)))
    c = (lo + hi) / 2
    side = min(side, w, h)
    ox = int(np.clip(round(c[0] - side / 2), 0, w - side))
    oy = int(np.clip(round(c[1] - side / 2), 0, h - side))
    return ox, oy, side


def overhead_frame(cell_params=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One overhead frame of the empty cell as locate() takes it: (rgb, K, world_T_optical, tray z)."""
    from sim.cell import Cell

    cell = Cell(cell_params, render_only=True)
    try:
        rgb, _, _ = cell.render("overhead")
        return rgb, cell.camera_model("overhead").K, cell.camera_pose("overhead"), float(cell.tray_slot_pose(0)[2, 3])
    finally:
        cell.close()


def tray_region(cell) -> dict:
    """World box of the tray top of a sim.Cell: xy (x0, x1, y0, y1), z (surface), height above it, margin."""
    P = cell.params
    tw = P.tray_pitch * (P.tray_rows + 0.5) / 2
    tl = P.tray_pitch * (P.tray_cols + 0.5) / 2
    z = float(cell.tray_slot_pose(0)[2, 3])
    return {"xy": [P.tray_xy[0] - tw, P.tray_xy[0] + tw, P.tray_xy[1] - tl, P.tray_xy[1] + tl], "z": z,
            "height": 0.08, "margin_px": 6}


# ----------------------------------------------------------------------------- training frames
class TrayScene:
    """A render-only sim.Cell with one body per part shape, placed in tray slots per sample."""

    def __init__(self, product, classes: list[str], part_class: dict[str, str], config: TrayConfig,
                 cell_params=None, seed: int = 0):
        os.environ.setdefault("LP_NUM_THREADS", "1")  # llvmpipe: one render thread per core otherwise
        from sim.cell import Cell
        from sim.params import CellParams

        self.cell = Cell(cell_params or CellParams(), render_only=True)
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.classes = classes
        self.K = self.cell.camera_model("overhead").K
        self.T_cam = self.cell.camera_pose("overhead")
        self.region = tray_region(self.cell)
        self.n_slots = self.cell.params.tray_rows * self.cell.params.tray_cols
        self.rotations = axis_rotations()
        seen: dict[str, str] = {}
        for p in product.parts:  # identical meshes render alike: one body each
            seen.setdefault(_mesh_key(p.mesh), p.id)
        self.parts = [product.part(pid) for pid in seen.values()]
        self.label = {p.id: classes.index(part_class[p.id]) for p in self.parts}
        self.bodies = {}
        for i, p in enumerate(self.parts):
            self.bodies[p.id] = self.cell.spawn_part(p.id, p.mesh, self._park(i))
        self.home = np.asarray(self.cell.params.arm_home, np.float64)
        # large parts (plates, motor) vary most with posture: drawn more often than screws and washers
        w = np.array([math.sqrt(float(max(p.mesh.extents))) for p in self.parts])
        self.weights = w / w.sum()

    def _park(self, i: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = [20.0 + 0.5 * i, 20.0, 0.0]
        return T

    def close(self) -> None:
        self.cell.close()

    def present(self, part, slot: int, R: np.ndarray, yaw: float, offset_xy) -> np.ndarray:
        from arcell.cell.assembly import tray_presentation

        return tray_presentation(_OnePart(part), part.id, R, self.cell.tray_slot_pose(slot), lift=self.config.lift,
                                 yaw=yaw, offset_xy=offset_xy)

    def sample(self, yaw_range: float = math.pi, xy_jitter: float | None = None, recolor: float | None = None,
               arm_jitter: float | None = None, n_parts: int | None = None, parts: list | None = None) -> dict:
        """One overhead frame: rgb (h, w, 3), and per visible part: label index, part id, mask box (4,),
        keypoint (2,) px of the world box centre, centre (3,) world, slot."""
        cfg, r, cell = self.config, self.rng, self.cell
        xy_jitter = cfg.xy_jitter if xy_jitter is None else xy_jitter
        recolor = cfg.recolor if recolor is None else recolor
        arm_jitter = cfg.arm_jitter if arm_jitter is None else arm_jitter
        for i, p in enumerate(self.parts):
            cell.set_part_pose(p.id, self._park(i))
        if parts is None:
            k = n_parts or int(r.choice(np.arange(1, cfg.max_parts + 1), p=_decay(cfg.max_parts)))
            k = min(k, len(self.parts), self.n_slots)
            parts = [self.parts[j] for j in r.choice(len(self.parts), size=k, replace=False, p=self.weights)]
        slots = r.choice(self.n_slots, size=len(parts), replace=False)
        placed = []
        for p, slot in zip(parts, slots):
            R = self.rotations[int(r.integers(len(self.rotations)))] if r.random() < 0.7 else self.rotations[0]
            T = self.present(p, int(slot), R, float(r.uniform(-yaw_range, yaw_range)),
                             r.uniform(-xy_jitter, xy_jitter, 2))
            cell.set_part_pose(p.id, T)
            rgba = [0.8, 0.5, 0.2, 1.0] if r.random() >= recolor else [*r.uniform(0.1, 0.95, 3), 1.0]
            cell.client.changeVisualShape(self.bodies[p.id], -1, rgbaColor=rgba)
            placed.append((p, int(slot), T))
        for arm in ("left", "right"):
            q = self.home + (r.normal(0, arm_jitter, 7) if r.random() < 0.6 else 0.0)
            cell.set_arm_positions(arm, q)
        rgb, seg, _ = cell.render("overhead")
        objs = []
        for p, slot, T in placed:
            ys, xs = np.nonzero(seg == self.bodies[p.id])
            if xs.size < 3:
                continue
            c = centre_of(p.mesh.vertices, T)
            kp = project(self.K, self.T_cam, c[None])[0]
            objs.append({"label": self.label[p.id], "part": p.id, "slot": slot, "centre": c, "keypoint": kp,
                         "box": np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64),
                         "pixels": int(xs.size)})
        return {"rgb": rgb, "objects": objs}


class _OnePart:
    """Product stand-in holding one part (tray_presentation only asks product.part(id))."""

    def __init__(self, part):
        self._p = part

    def part(self, part_id):
        return self._p


def _decay(n: int) -> np.ndarray:
    w = 0.5 ** np.arange(n)
    return w / w.sum()


def _roi_input(rgb: np.ndarray, roi: tuple[int, int, int], size: int, rng=None, shift: float = 0.06,
               zoom: float = 0.08) -> tuple[np.ndarray, np.ndarray]:
    """Crop the ROI (jittered with rng) and resize to size x size -> (image, A (2, 3) full px -> input px)."""
    ox, oy, side = roi
    s = side
    if rng is not None:
        s = side * (1 + rng.uniform(-zoom, zoom))
        ox = ox + rng.uniform(-shift, shift) * side
        oy = oy + rng.uniform(-shift, shift) * side
    k = size / s
    A = np.array([[k, 0, -ox * k], [0, k, -oy * k]], np.float64)
    img = cv2.warpAffine(rgb, A.astype(np.float32), (size, size), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    return img, A


def _train_boxes(objs: list[dict], A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boxes in input px centred on the keypoint, sized like the mask box (the net's centre = keypoint)."""
    boxes, labels = [], []
    k = A[0, 0]
    for o in objs:
        kp = A[:, :2] @ o["keypoint"] + A[:, 2]
        w, h = (o["box"][2] - o["box"][0]) * k, (o["box"][3] - o["box"][1]) * k
        boxes.append([kp[0] - w / 2, kp[1] - h / 2, kp[0] + w / 2, kp[1] + h / 2])
        labels.append(o["label"])
    return np.array(boxes, np.float64).reshape(-1, 4), np.array(labels, np.int64)


# ----------------------------------------------------------------------------- train / cache
@contextmanager
def seeded_threads(config: TrayConfig):
    """A training's torch threads and seeds: yields its rng; the old thread count is back afterwards."""
    old = torch.get_num_threads()
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    try:
        yield np.random.default_rng(config.seed)
    finally:
        torch.set_num_threads(old)


def roi_batches(next_frame: Callable[[np.random.Generator], dict], side: int, config: TrayConfig) -> Callable:
    """batch(rng) for :func:`fit_tray_net` from ROI frames ({rgb (side, side, 3), objects [{label, keypoint,
    box}]} in ROI px) that ``next_frame(rng)`` gives, each cropped with jitter to the net's input."""

    def batch(rng):
        imgs, boxes, labels = [], [], []
        for _ in range(config.batch):
            f = next_frame(rng)
            img, A = _roi_input(f["rgb"], (0, 0, side), config.input_size, rng)
            b, lab = _train_boxes(f["objects"], A)
            imgs.append(img)
            boxes.append(b)
            labels.append(lab)
        return imgs, boxes, labels

    return batch


def fit_tray_net(n_classes: int, config: TrayConfig, batch: Callable, train_budget: float,
                 rng: np.random.Generator, progress: Callable[[dict], None] | None = None, t0: float | None = None,
                 *, init: dict | None = None, precision: str = "auto", warmup: int = 30):
    """Train a tray CenterNet for ``train_budget`` s (at least ``config.min_steps`` steps) on the batches
    ``batch(rng)`` gives: (images (size, size, 3) uint8, boxes (n, 4) input px centred on the keypoints,
    labels (n,)) per image. Returns (net, steps, smoothed loss, bf16 used).

    init : a state dict to start from (a fine-tune), else random weights
    precision : 'auto' (bf16 autocast where the CPU runs it natively), 'fp32' or 'bf16'
    warmup : steps of linear learning-rate warm-up"""
    t0 = time.monotonic() if t0 is None else t0
    fmt = torch.channels_last  # oneDNN's fast layout; with bf16 where native (arcell.learning.infer.autocast)
    net = CenterNet(n_classes, DetectorConfig(width=config.width, head=2 * config.width))
    if init is not None:
        net.load_state_dict(init)
    net = net.to(memory_format=fmt)
    amp, bf16 = autocast(torch.device("cpu"), precision)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=1e-4)
    t1 = time.monotonic()
    step, ema = 0, None
    net.train()
    while time.monotonic() - t1 < train_budget or step < config.min_steps:
        frac = (time.monotonic() - t1) / train_budget
        lr = config.lr * min(1.0, (step + 1) / max(warmup, 1)) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))
        for g in opt.param_groups:
            g["lr"] = lr
        imgs, boxes, labels = batch(rng)
        imgs = [color_jitter(img, rng, 0.7) if rng.random() < 0.8 else img for img in imgs]
        tgt = gaussian_targets(boxes, labels, n_classes, size=config.input_size)
        with amp:
            pred = net(to_tensor(np.stack(imgs)).contiguous(memory_format=fmt))
        loss, _parts = centernet_loss({k: v.float() for k, v in pred.items()}, tgt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        step += 1
        ema = loss.item() if ema is None else 0.97 * ema + 0.03 * loss.item()
        if progress is not None and step % 10 == 0:
            progress({"phase": "train", "step": step, "min_steps": config.min_steps, "loss": ema,
                      "train_s": time.monotonic() - t1, "budget_s": train_budget, "t": time.monotonic() - t0})
    return net, step, ema, bf16


def train_tray_detector(product, out: str | Path, config: TrayConfig = TrayConfig(), cell_params=None,
                        progress: Callable[[dict], None] | None = None) -> dict:
    """Render frames, train, write the checkpoint ``out``. Returns a summary dict."""
    with seeded_threads(config) as rng:
        return _train_rendered(product, out, config, cell_params, progress, rng)


def _train_rendered(product, out, config: TrayConfig, cell_params, progress, rng) -> dict:
    t0 = time.monotonic()
    classes, part_class = part_classes(product, config.grouping)
    scene = TrayScene(product, classes, part_class, config, cell_params, seed=config.seed)
    frames = []
    heights: dict[int, list[float]] = {}
    try:
        roi = roi_of(scene.K, scene.T_cam, scene.region, (scene.cell.params.overhead_width,
                                                           scene.cell.params.overhead_height))
        render_budget = config.budget_s * config.render_share
        while len(frames) < config.max_frames and (time.monotonic() - t0 < render_budget
                                                     or len(frames) < max(config.min_frames, 1)):
            s = scene.sample()
            ox, oy, side = roi
            s["rgb"] = s["rgb"][oy:oy + side, ox:ox + side].copy()  # keep only the ROI (memory)
            for o in s["objects"]:
                o["keypoint"] = o["keypoint"] - (ox, oy)
                o["box"] = o["box"] - (ox, oy, ox, oy)
                heights.setdefault(o["label"], []).append(float(o["centre"][2] - scene.region["z"]))
            frames.append(s)
            if progress is not None and len(frames) % 10 == 0:
                progress({"phase": "render", "frames": len(frames), "min_frames": config.min_frames,
                          "max_frames": config.max_frames, "budget_s": render_budget, "t": time.monotonic() - t0})
        region, K, T_cam = scene.region, scene.K, scene.T_cam
        cam_wh = (scene.cell.params.overhead_width, scene.cell.params.overhead_height)
    finally:
        scene.close()
    render_s = time.monotonic() - t0
    batch = roi_batches(lambda r: frames[int(r.integers(len(frames)))], roi[2], config)
    net, step, ema, _bf16 = fit_tray_net(len(classes), config, batch, max(config.budget_s - render_s, 10.0), rng,
                                         progress, t0)
    wall = time.monotonic() - t0
    meta = {
        "format": TRAY_FORMAT, "product": product.name, "grouping": config.grouping, "part_class": part_class,
        "region": region, "input_size": config.input_size, "train_K": np.asarray(K).tolist(),
        "train_camera_pose": np.asarray(T_cam).tolist(), "train_image_wh": list(cam_wh),
        "centre_height": {classes[k]: float(np.median(v)) for k, v in heights.items()},
        "config": asdict(config), "frames": len(frames), "steps": step, "render_s": render_s, "seconds": wall,
        "final_loss": ema, "bf16": _bf16, "training_source": "simulator",
    }
    save_tray(out, classes, config, net, meta)
    log.info("tray detector for %s: %d frames, %d steps in %.0f s -> %s", product.name, len(frames), step, wall, out)
    return {"checkpoint": str(out), "frames": len(frames), "steps": step, "seconds": wall, "render_s": render_s,
            "classes": classes, "final_loss": ema}


def save_tray(out: str | Path, classes: list[str], config: TrayConfig, net: CenterNet, meta: dict) -> Path:
    """Write a tray checkpoint (atomically: a node watching the file never reads half of it)."""
    return save_checkpoint(out, {
        "classes": classes, "detector_config": DetectorConfig(width=config.width, head=2 * config.width).to_dict(),
        "detector": {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}, "orientation": None,
        "position": None, "position_image_size": None, "tray": meta})


def cached_path(product, cache_dir: str | Path, *, budget_s: float = 240.0, config: TrayConfig | None = None,
                cell_params=None) -> Path:
    """Where the tray detector for ``product`` (with these settings) is cached, whether or not it is there."""
    config = TrayConfig(**{**asdict(config or TrayConfig()), "budget_s": float(budget_s)})
    key = product_hash(product, config, cell_params)
    return Path(cache_dir).expanduser() / f"tray_{file_stem(product.name, keep='-_', limit=40)}_{key}.pt"


def cached(product, cache_dir: str | Path, **kw) -> Path | None:
    """The cached, loadable tray detector for ``product`` (see :func:`cached_path`), or None."""
    path = cached_path(product, cache_dir, **kw)
    if not path.is_file():
        return None
    try:
        load_tray(path)
        return path
    except CheckpointError as exc:
        log.warning("cached tray detector unusable (%s); it will be trained again", exc)
        return None


def ensure_tray_detector(product, cache_dir: str | Path, *, budget_s: float = 240.0, config: TrayConfig | None = None,
                         cell_params=None, progress: Callable[[dict], None] | None = None) -> Path:
    """Checkpoint path of a tray detector for ``product``: loaded from the cache when one with the same
    product content, settings and camera exists, else trained (about ``budget_s`` seconds on CPU)."""
    config = TrayConfig(**{**asdict(config or TrayConfig()), "budget_s": float(budget_s)})
    path = cached_path(product, cache_dir, budget_s=budget_s, config=config, cell_params=cell_params)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_file():
        try:
            load_tray(path)
            log.info("tray detector for %s from the cache: %s", product.name, path)
            return path
        except CheckpointError as exc:
            log.warning("cached tray detector unusable (%s); training again", exc)
    train_tray_detector(product, path, config, cell_params, progress)
    return path


class TrainingJob:
    """:func:`ensure_tray_detector` in a child process, so the run goes on while it trains.

    ``product`` is a built-in product name or folder (the child loads it: the same content hash as
    the parent's ``load_product(product)``). With ``dataset`` (a collection's COCO folder) the detector is
    trained from it, adapted by ``method`` (arcell.learning.tray_adapt), instead of from simulator renders;
    with ``finetune`` as well ({base: checkpoint, new_parts: [...], old_dataset, old_product, precision,
    new_share, reuse}) the checkpoint ``base`` is fine-tuned for the new parts of ``product`` collected in
    ``dataset`` (arcell.learning.tray_adapt.ensure_finetuned). The child's stdout/stderr (pybullet and EGL banners
    included) and its log records go to ``log_file``; its progress dicts (``train_tray_detector``'s)
    come back through :meth:`poll`. ``nice`` lowers the child's CPU priority, so work the run waits
    for first (collection, planning, the cell) is not slowed by it on a small machine.
    """

    def __init__(self, product: str, cache_dir: str | Path, *, budget_s: float = 240.0,
                 log_file: str | Path | None = None, nice: int = 0, dataset: str | Path | None = None,
                 method: str = "BS", finetune: dict | None = None):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # no fork of a process with ROS / render threads
        self._queue = ctx.Queue()
        self.path: Path | None = None
        self.error: str | None = None
        self.done_at: float | None = None
        self.last: dict = {}
        self._lock = threading.Lock()
        self._proc = ctx.Process(target=_training_child, name="tray-detector-training", daemon=True,
                                 args=(product, str(cache_dir), float(budget_s),
                                       None if log_file is None else str(log_file), int(nice), self._queue,
                                       None if dataset is None else str(dataset), method, finetune))
        self._proc.start()

    def poll(self) -> list[dict]:
        """Progress dicts that arrived since the last poll (the result is taken in passing). Thread-safe."""
        import queue as _q

        out = []
        with self._lock:
            return self._drain(_q, out)

    def _drain(self, _q, out: list) -> list[dict]:
        while True:
            try:
                kind, payload = self._queue.get_nowait()
            except _q.Empty:
                break
            if kind == "progress":
                self.last = payload
                out.append(payload)
            elif kind == "done":
                self.path = Path(payload)
                self.done_at = time.monotonic()  # when the parent heard it (as often as it polls)
            elif kind == "error":
                self.error = payload
        return out

    def done(self) -> bool:
        self.poll()
        if self.path is not None or self.error is not None:
            return True
        if not self._proc.is_alive():
            self.poll()
            if self.path is None and self.error is None:
                self.error = f"the training process ended without a result (exit code {self._proc.exitcode})"
            return True
        return False

    def result(self, timeout: float | None = None, on_progress: Callable[[dict], None] | None = None) -> Path:
        """Wait for the checkpoint (``on_progress`` gets each progress dict meanwhile). RuntimeError: failed."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while not self.done():
            if t_end is not None and time.monotonic() > t_end:
                raise TimeoutError("the tray detector is not trained yet")
            for d in self.poll():
                if on_progress is not None:
                    on_progress(d)
            time.sleep(0.2)
        for d in self.poll():
            if on_progress is not None:
                on_progress(d)
        self._proc.join(timeout=10.0)
        if self.path is None:
            raise RuntimeError(self.error or "no checkpoint")
        return self.path

    def cancel(self) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=5.0)


def _training_child(product: str, cache_dir: str, budget_s: float, log_file: str | None, nice: int, q,
                    dataset: str | None = None, method: str = "BS", finetune: dict | None = None) -> None:
    if log_file is not None:
        fd = os.open(log_file, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                            stream=open(1, "w", buffering=1, closefd=False))
        logging.captureWarnings(True)
    if nice:
        try:
            os.nice(nice)
        except OSError:
            pass
    try:
        from arcell.products import load_product

        def progress(d):
            q.put(("progress", _plain(d)))

        if finetune is not None:  # a detector fine-tuned for a new part (arcell.learning.tray_adapt)
            from arcell.learning.tray_adapt import ensure_finetuned

            kw = dict(finetune)
            old = kw.pop("old_product", None)
            path = ensure_finetuned(kw.pop("base"), load_product(product), dataset, kw.pop("new_parts"), cache_dir,
                                    method=method, budget_s=budget_s, progress=progress,
                                    old_product=None if old is None else load_product(old), **kw)
        elif dataset is None:
            path = ensure_tray_detector(load_product(product), cache_dir, budget_s=budget_s, progress=progress)
        else:  # from the cell's collection, adapted to the tray scene
            from arcell.learning.tray_adapt import ensure_from_collection

            path = ensure_from_collection(load_product(product), dataset, cache_dir, method=method,
                                          budget_s=budget_s, progress=progress)
        q.put(("done", str(path)))
    except BaseException as exc:  # noqa: BLE001 - the parent must hear why
        log.exception("tray detector training failed")
        q.put(("error", f"{type(exc).__name__}: {exc}"))


def _plain(d: dict) -> dict:
    return {k: (float(v) if isinstance(v, (np.floating, np.integer)) else v) for k, v in d.items()}


# ----------------------------------------------------------------------------- inference
@dataclass
class TrayModel:
    net: CenterNet
    classes: list[str]
    meta: dict
    source: str


_CACHE: dict[tuple[str, float], TrayModel] = {}


def load_tray(path: str | Path) -> TrayModel:
    """Restore a tray detector; CheckpointError names what is wrong. Cached per (path, mtime)."""
    path = Path(path)
    key = (str(path.resolve()), path.stat().st_mtime if path.is_file() else -1.0)
    if key in _CACHE:
        return _CACHE[key]
    ck = load_checkpoint(path)
    meta = ck.get("tray")
    if not isinstance(meta, dict) or meta.get("format") != TRAY_FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a tray detector ({TRAY_FORMAT})")
    try:
        net = CenterNet(len(ck["classes"]), DetectorConfig(**ck["detector_config"]))
        net.load_state_dict(ck["detector"])
    except (RuntimeError, TypeError, KeyError) as exc:
        raise CheckpointError(f"checkpoint {path}: weights do not fit the model: {exc}") from None
    model = TrayModel(net.eval(), list(ck["classes"]), meta, str(path))
    _CACHE[key] = model
    return model


@torch.no_grad()
def locate(ckpt: str | Path | TrayModel, image_rgb: np.ndarray, camera_K, camera_pose_world, table_z: float, *,
           score_threshold: float = 0.3, centre_z: float | None = None, threads: int = 1) -> list[dict]:
    """Detect parts in the tray in an overhead frame.

    image_rgb : (h, w, 3) uint8; camera_K : (3, 3); camera_pose_world : (4, 4) world_T_optical;
    table_z : z (m) of the tray surface. Each detection's keypoint is projected onto the plane
    z = centre_z (default table_z + the class's typical centre height above the tray, from training;
    pass the presented part's centre z, ``centre_of(vertices, T_tray)[2]``, for the best accuracy).
    ``threads`` torch threads for this call (0: leave torch's setting).
    Returns [{label, score, box [x0, y0, x1, y1] px (full image), keypoint [u, v] px, xy_world [x, y] m}],
    best first. ValueError on a bad image, CheckpointError on a bad checkpoint.
    """
    model = ckpt if isinstance(ckpt, TrayModel) else load_tray(ckpt)
    if not isinstance(image_rgb, np.ndarray) or image_rgb.ndim != 3 or image_rgb.shape[2] != 3 \
            or image_rgb.dtype != np.uint8:
        raise ValueError(f"locate expects (h, w, 3) uint8 RGB, got {getattr(image_rgb, 'shape', None)} "
                         f"{getattr(image_rgb, 'dtype', '')}")
    K = np.asarray(camera_K, np.float64).reshape(3, 3)
    T = np.asarray(camera_pose_world, np.float64).reshape(4, 4)
    h, w = image_rgb.shape[:2]
    meta = model.meta
    region = dict(meta["region"], z=float(table_z))
    roi = roi_of(K, T, region, (w, h))
    if roi[2] < 16:
        raise ValueError(f"the tray is too small in this image (ROI {roi})")
    size = int(meta["input_size"])
    img, A = _roi_input(image_rgb, roi, size)
    old_threads = torch.get_num_threads()
    if threads > 0 and threads != old_threads:
        torch.set_num_threads(threads)  # one small frame: more threads only contend (0.26 s vs 8 ms on 2 busy cores)
    try:
        out = model.net(to_tensor(img[None]))
    finally:
        if threads > 0 and threads != old_threads:
            torch.set_num_threads(old_threads)
    d = decode(out, score_threshold=score_threshold, nms_iou=0.3)[0]
    inv = 1.0 / A[0, 0]
    dets = []
    for box, score, cls in zip(d["boxes"], d["scores"], d["classes"]):
        label = model.classes[int(cls)]
        b = box * inv + np.array([roi[0], roi[1], roi[0], roi[1]])
        kp = ((b[0] + b[2]) / 2, (b[1] + b[3]) / 2)
        z = centre_z if centre_z is not None else table_z + float(meta["centre_height"].get(label, 0.03))
        p = pixel_to_plane(K, T, kp, z)
        dets.append({"label": label, "score": float(score), "box": [float(v) for v in b],
                     "keypoint": [float(kp[0]), float(kp[1])],
                     "xy_world": [float(p[0]), float(p[1])] if p is not None else None})
    return dets


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """(h, w, 2) r and g of the intensity-normalised colour (r + g + b = 1): a shade or a shadow on a
    surface leaves it (about) as it is, another surface's paint does not."""
    f = np.asarray(rgb, np.float32)
    return f[..., :2] / np.maximum(f.sum(axis=-1, keepdims=True), 1.0)


def tray_top_mask(K, T_world_cam, region: dict, image_wh: tuple[int, int]) -> np.ndarray:
    """(h, w) bool: the tray's top surface (``region``'s xy box at its z) in the image."""
    x0, x1, y0, y1 = region["xy"]
    pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)
    uv = project(K, T_world_cam, np.c_[pts, np.full(4, region["z"])])
    m = np.zeros((image_wh[1], image_wh[0]), np.uint8)
    cv2.fillPoly(m, [np.round(uv).astype(np.int32)], 1)
    return m.astype(bool)


def refine_box(rgb: np.ndarray, box, tray_rg, **kw) -> list[float] | None:
    """:func:`cut_out`'s silhouette box [x0, y0, x1, y1] px, or None."""
    cut = cut_out(rgb, box, tray_rg, **kw)
    return None if cut is None else cut["box"]


def axis_of(points_or_mask, binary: bool = False) -> tuple[float, float]:
    """(principal axis angle in the image, rad in [0, pi), elongation sqrt(l_max / l_min) >= 1) of a region:
    a polygon (n, 2) float32 px (its area's moments, exact) or, ``binary``, a mask (h, w) uint8."""
    m = cv2.moments(points_or_mask, binaryImage=binary)
    if m["m00"] <= 0:
        return 0.0, 1.0
    a, b, c = m["mu20"] / m["m00"], m["mu11"] / m["m00"], m["mu02"] / m["m00"]
    root = math.sqrt(max((a - c) ** 2 / 4 + b * b, 0.0))
    lo, hi = (a + c) / 2 - root, (a + c) / 2 + root
    return float((0.5 * math.atan2(2 * b, a - c)) % math.pi), float(math.sqrt(hi / max(lo, 1e-12)))


def cut_out(rgb: np.ndarray, box, tray_rg, *, within: np.ndarray | None = None, grow: float = 0.3,
            min_side_px: float = 10.0, threshold: float = 0.06) -> dict | None:
    """The part under a detection's ``box``: {box: its silhouette box [x0, y0, x1, y1] px, axis: the
    silhouette's principal axis (rad in [0, pi), image), elongation} (:func:`axis_of`). The silhouette is the connected region of
    pixels whose chromaticity differs from the tray's (``tray_rg`` (2,), :func:`chromaticity`) by more than
    ``threshold``, that holds the box centre or is nearest to it, inside the box grown by ``grow`` of its
    size (once more in a window grown by twice that when the region met the window's edge) and inside
    ``within`` ((h, w) bool, e.g. :func:`tray_top_mask`: the table beside the tray is not the tray's colour
    either; a tall part leaning over the tray's edge loses its pixels beyond it). None (keep the detector's box) for a box under ``min_side_px`` (a binary silhouette's box is
    whole pixels, no better than the net's keypoint there) or a region cut by the window's edge (it runs
    into an arm or off the tray)."""
    b = np.asarray(box, np.float64)
    w, h = b[2] - b[0], b[3] - b[1]
    if max(w, h) < min_side_px:
        return None
    cut = _cut_once(rgb, b, tray_rg, within, grow, threshold)
    if cut is None and grow < 1.0:  # the net's box off the part (a large part): once more in a window twice as big
        cut = _cut_once(rgb, b, tray_rg, within, 2 * grow + 0.2, threshold)
    return cut


def _cut_once(rgb, b, tray_rg, within, grow: float, threshold: float) -> dict | None:
    w, h = b[2] - b[0], b[3] - b[1]
    H, W = rgb.shape[:2]
    gx, gy = grow * w + 3, grow * h + 3
    x0, y0 = int(max(math.floor(b[0] - gx), 0)), int(max(math.floor(b[1] - gy), 0))
    x1, y1 = int(min(math.ceil(b[2] + gx), W)), int(min(math.ceil(b[3] + gy), H))
    if x1 - x0 < 3 or y1 - y0 < 3:
        return None
    d = np.linalg.norm(chromaticity(rgb[y0:y1, x0:x1]) - np.asarray(tray_rg, np.float32), axis=-1)
    fg = d > threshold
    if within is not None:
        fg &= within[y0:y1, x0:x1]
    n, lab, stats, cents = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    if n < 2:
        return None
    c = np.array([(b[0] + b[2]) / 2 - x0, (b[1] + b[3]) / 2 - y0])
    cu, cv_ = int(np.clip(c[0], 0, x1 - x0 - 1)), int(np.clip(c[1], 0, y1 - y0 - 1))
    k = int(lab[cv_, cu])
    if k == 0:  # the centre fell between pixels of the part: the largest region nearest to it
        dist = np.linalg.norm(cents[1:] - c, axis=1) - np.sqrt(stats[1:, cv2.CC_STAT_AREA])
        k = 1 + int(np.argmin(dist))
    sx, sy, sw, sh, area = (int(v) for v in stats[k])
    if area < 4 or sx == 0 or sy == 0 or sx + sw == x1 - x0 or sy + sh == y1 - y0:
        return None
    axis, elong = axis_of((lab == k).astype(np.uint8), binary=True)
    return {"box": [float(x0 + sx), float(y0 + sy), float(x0 + sx + sw), float(y0 + sy + sh)], "axis": axis,
            "elongation": elong}


def predicted_axis(K: np.ndarray, T_world_cam: np.ndarray, vertices_local: np.ndarray,
                   T_world_part: np.ndarray) -> tuple[float, float]:
    """:func:`axis_of` the convex hull of a part's projected vertices at pose T (its silhouette, near enough
    for the parts' outlines here)."""
    v = np.asarray(vertices_local, np.float64) @ T_world_part[:3, :3].T + T_world_part[:3, 3]
    hull = cv2.convexHull(project(K, T_world_cam, v).astype(np.float32))
    return axis_of(hull)


def azimuth_from_axis(axis: float, K: np.ndarray, T_world_cam: np.ndarray, vertices_local: np.ndarray,
                      T_nominal: np.ndarray, *, search: float = math.radians(25.0), step: float = math.radians(0.5),
                      min_elongation: float = 1.2) -> float | None:
    """The turn about the vertical (rad, within +-``search``) of a part presented at nominal pose T_nominal
    (4, 4; its footprint centre where it was found) whose silhouette's principal axis in the image is ``axis``
    (rad, :func:`cut_out`): the turn whose predicted silhouette (:func:`predicted_axis`) has its axis
    at it (mod pi, interpolated). None where the silhouette has no clear axis (elongation under
    ``min_elongation`` for every turn searched: a round part seen down its axis, a hex nut), where its axis
    does not turn with the part (a tall part's parallax sets it), or where no turn searched gives it."""
    T_nominal = np.asarray(T_nominal, np.float64)
    c = centre_of(vertices_local, T_nominal)
    turns = np.arange(-search, search + step / 2, step)
    pred = []
    for d in turns:
        T = np.array(T_nominal, copy=True)
        T[:3, :3] = rot_z(float(d))[:3, :3] @ T_nominal[:3, :3]
        T[:2, 3] += c[:2] - centre_of(vertices_local, T)[:2]
        pred.append(predicted_axis(K, T_world_cam, vertices_local, T))
    a = np.unwrap(np.array([p[0] for p in pred]) * 2) / 2  # continuous over the search (the axis is mod pi)
    if max(p[1] for p in pred) < min_elongation:
        return None
    # the axis must turn with the part (not a tall part's parallax, a square's diagonal): at least half as fast
    if abs(a[-1] - a[0]) < 0.5 * (turns[-1] - turns[0]) or np.any(np.diff(a) * np.sign(a[-1] - a[0]) < -1e-9):
        return None
    m = a[0] + ((axis - a[0] + math.pi / 2) % math.pi - math.pi / 2)  # the measurement next to the first
    lo, hi = min(a[0], a[-1]), max(a[0], a[-1])
    for shift in (0.0, math.pi, -math.pi):
        if lo <= m + shift <= hi:
            return float(np.interp(m + shift, a if a[-1] > a[0] else a[::-1], turns if a[-1] > a[0] else turns[::-1]))
    return None  # the silhouette's axis is no turn within the search: something else is in the cut-out


def nearest(dets: list[dict], xy, max_dist: float = 0.045) -> dict | None:
    """The detection whose xy_world is closest to ``xy`` (e.g. the slot the part was presented in)."""
    best, bd = None, max_dist
    for d in dets:
        if d["xy_world"] is None:
            continue
        dist = math.hypot(d["xy_world"][0] - xy[0], d["xy_world"][1] - xy[1])
        if dist <= bd:
            best, bd = d, dist
    return best


def locate_presented(dets: list[dict], K, T_world_cam, vertices_local: np.ndarray, T_tray: np.ndarray, *,
                     score_threshold: float = 0.3, max_dist: float = 0.045) -> tuple[np.ndarray | None, dict]:
    """The presented part's position from a frame's detections: (xy (2,) of the part frame | None, info).

    dets : [{keypoint [u, v] px, score, label}] (:func:`locate`'s or :func:`keypoints_from_payload`'s);
    K (3, 3), T_world_cam (4, 4) world_T_optical of the frame; vertices_local (n, 3) the part's mesh;
    T_tray (4, 4) where the part was presented (its nominal pose: only its centre height and the slot
    are used). Each keypoint, the centre of the part's silhouette box, is taken back onto the plane at the
    part's centre height (:func:`box_centre_to_plane`: Eq 2.4 with the part's own parallax); the detection
    nearest the nominal footprint centre (within ``max_dist`` m, scoring at least ``score_threshold``)
    gives the footprint centre, turned back into the part frame's xy (what the pick puts into
    T_guess[:2, 3]).
    """
    c = centre_of(vertices_local, T_tray)
    K = np.asarray(K, np.float64).reshape(3, 3)
    T = np.asarray(T_world_cam, np.float64).reshape(4, 4)
    cands = []
    for d in dets:
        if d["score"] < score_threshold:
            continue
        p = box_centre_to_plane(K, T, d["keypoint"], vertices_local, T_tray)
        cands.append({**d, "xy_world": None if p is None else [float(p[0]), float(p[1])]})
    info = {"detections": len(dets), "candidates": len(cands)}
    best = nearest(cands, c[:2], max_dist)
    if best is None:
        return None, info
    xy = pose_at_located(T_tray, vertices_local, best["xy_world"])[:2, 3]
    return xy, {**info, "score": best["score"], "label": best["label"], "centre_xy": best["xy_world"],
                "keypoint": list(best["keypoint"]), "axis": best.get("axis")}


def keypoints_from_payload(data: dict) -> list[dict]:
    """An arcell.detections/1 payload (the detector node's) -> [{keypoint [u, v] px, score, label}]: the
    tray detector's keypoint is its box centre (vision_msgs' bbox.center)."""
    out = []
    for d in data.get("detections", ()):
        hyp = d["results"][0]["hypothesis"]
        pos = d["bbox"]["center"]["position"]
        ax = d.get("silhouette_axis_deg")
        out.append({"keypoint": [float(pos["x"]), float(pos["y"])], "score": float(hyp["score"]),
                    "label": str(hyp["class_id"]), "axis": None if ax is None else math.radians(float(ax))})
    return out


def executor_locate(ckpt: str | Path, frame: Callable[[], tuple[np.ndarray, np.ndarray, np.ndarray]], table_z: float,
                    product, *, score_threshold: float = 0.3, max_dist: float = 0.045):
    """A ``Locate`` callback for arcell.cell.executor run in-process: (part_id, slot, T_tray) -> (xy | None, info).

    frame() returns the current overhead (rgb, K (3, 3), world_T_optical (4, 4)); see :func:`locate_presented`.
    """
    model = load_tray(ckpt)

    def _locate(part_id: str, slot: int, T_tray: np.ndarray, look: int = 0):
        verts = product.part(part_id).mesh.vertices
        c = centre_of(verts, T_tray)
        rgb, K, T = frame()
        dets = locate(model, rgb, K, T, table_z, score_threshold=0.0, centre_z=float(c[2]))
        xy, info = locate_presented(dets, K, T, verts, T_tray, score_threshold=score_threshold, max_dist=max_dist)
        info.update(slot=slot, detections=sum(d["score"] >= score_threshold for d in dets))
        if "keypoint" in info:
            best = next(d for d in dets if list(d["keypoint"]) == info["keypoint"])
            info["box"] = best["box"]
        return xy, info

    return _locate


class TrayDetector:
    """A tray checkpoint served as the detector node serves arcell.learning.infer.Detector: ``detect(rgb)``.

    The frames must come from the camera it was trained for: the checkpoint carries that camera's
    calibration (``train_K``, ``train_camera_pose``, the tray region), which is part of its cache key.
    Each detection's box is the part's silhouette box where it can be cut out against the tray's colour
    (:func:`refine_box`: parts 10 px and larger), else the net's box, centred on its keypoint (which the
    collection-trained net learned at the centre of the part's box too; a simulator-trained one at the
    image of the part's world box centre, within a pixel of it for parts that small). ``position_mm`` is the
    net's keypoint on the plane at the class's typical centre height above the tray (a consumer that knows
    which part it presented takes the box centre back at that part's height: :func:`box_centre_to_plane`).
    There is no orientation head: ``azimuth_deg`` is None.
    """

    method = "tray_centernet"

    def __init__(self, model: TrayModel):
        self.model = model
        self.classes = list(model.classes)
        self.source = model.source
        meta = model.meta
        self.K = np.asarray(meta["train_K"], np.float64)
        self.T_cam = np.asarray(meta["train_camera_pose"], np.float64)
        self.image_wh = tuple(int(v) for v in meta["train_image_wh"])
        self.table_z = float(meta["region"]["z"])
        self.tray_mask = tray_top_mask(self.K, self.T_cam, meta["region"], self.image_wh)

    @classmethod
    def load(cls, path: str | Path, expected_classes: list[str] | None = None) -> TrayDetector:
        model = load_tray(path)
        if expected_classes and list(expected_classes) != model.classes:
            raise CheckpointError(f"checkpoint {path} is for classes {model.classes}, expected {list(expected_classes)}")
        return cls(model)

    def detect(self, rgb: np.ndarray, score_threshold: float = 0.3) -> list[dict]:
        """(h, w, 3) uint8 RGB of the trained camera -> detections in infer.Detector's format. ValueError: an
        image of another size (another camera) or a bad array."""
        if getattr(rgb, "shape", None) is not None and tuple(rgb.shape[1::-1]) != self.image_wh:
            raise ValueError(f"the tray detector was trained on {self.image_wh[0]}x{self.image_wh[1]} frames of its "
                             f"camera, got {tuple(getattr(rgb, 'shape', ()))}")
        dets = locate(self.model, rgb, self.K, self.T_cam, self.table_z, score_threshold=score_threshold)
        if dets and self.tray_mask.any():
            tray_rg = np.median(chromaticity(rgb)[self.tray_mask], axis=0)
            for d in dets:
                cut = cut_out(rgb, d["box"], tray_rg, within=self.tray_mask)
                if cut is not None:
                    d["box"] = cut["box"]
                    d["silhouette_axis_deg"] = math.degrees(cut["axis"]) if cut["elongation"] >= 1.2 else None
        return [{"label": d["label"], "class_index": self.classes.index(d["label"]), "score": d["score"],
                 "bbox": d["box"], "azimuth_bin": -1, "azimuth_deg": None, "azimuth_score": 0.0,
                 "position_mm": None if d["xy_world"] is None else [1000 * d["xy_world"][0], 1000 * d["xy_world"][1]],
                 "method": self.method, "silhouette_axis_deg": d.get("silhouette_axis_deg")}
                for d in dets]


# ----------------------------------------------------------------------------- evaluation
def evaluate_tray(ckpt: str | Path, product, n: int = 60, seed: int = 1000, cell_params=None,
                  yaw_range: float = 0.15, xy_jitter: float = 0.004, use_centre_z: bool = False) -> dict:
    """Held-out presentations as the executor makes them (one part, yaw +-0.15 rad, +-4 mm), each part
    in a random axis-aligned posture: detection rate and xy error (mm) of the detection nearest the slot."""
    model = load_tray(ckpt)
    classes, part_class = part_classes(product, model.meta["grouping"])
    cfg = TrayConfig(**model.meta["config"])
    scene = TrayScene(product, classes, part_class, cfg, cell_params, seed=seed)
    errs, per_part, t_inf = [], {}, []
    found = 0
    try:
        for i in range(n):
            p = scene.parts[i % len(scene.parts)]
            s = scene.sample(yaw_range=yaw_range, xy_jitter=xy_jitter, recolor=0.0, arm_jitter=0.0, parts=[p])
            if not s["objects"]:
                continue
            o = s["objects"][0]
            t = time.perf_counter()
            dets = locate(model, s["rgb"], scene.K, scene.T_cam, scene.region["z"],
                          centre_z=float(o["centre"][2]) if use_centre_z else None)
            t_inf.append(time.perf_counter() - t)
            d = nearest(dets, o["centre"][:2])
            rec = per_part.setdefault(p.id, {"n": 0, "found": 0, "err_mm": []})
            rec["n"] += 1
            if d is not None and d["score"] >= 0.3:
                found += 1
                rec["found"] += 1
                e = 1000 * math.hypot(d["xy_world"][0] - o["centre"][0], d["xy_world"][1] - o["centre"][1])
                errs.append(e)
                rec["err_mm"].append(e)
    finally:
        scene.close()
    e = np.asarray(errs)
    return {
        "n": int(sum(r["n"] for r in per_part.values())), "found": found,
        "detection_rate": found / max(1, sum(r["n"] for r in per_part.values())),
        "err_mm_mean": float(e.mean()) if e.size else None, "err_mm_median": float(np.median(e)) if e.size else None,
        "err_mm_p95": float(np.percentile(e, 95)) if e.size else None, "err_mm_max": float(e.max()) if e.size else None,
        "infer_ms": 1000 * float(np.mean(t_inf)) if t_inf else None,
        "per_part": {k: {"n": v["n"], "found": v["found"],
                         "err_mm_mean": float(np.mean(v["err_mm"])) if v["err_mm"] else None}
                     for k, v in per_part.items()},
    }
