"""The tray detector trained from the cell's own collection: stage frames adapted to the tray scene (ch. 2.4).

ROS-free. The collect phase (arcell.cell.collect_phase) writes the product's parts as a COCO set of
marker-annotated frames on the rotating stage (violet backdrop, the hand-eye camera at 30° / 60°).
:func:`train_from_collection` cuts every annotated part out of its frame (the annotator's box and
marker pose give the region: arcell.perception.adaptation.object_region) and composes tray frames
from those cut-outs on unlabelled overhead frames of the empty cell (the work scene), at the scale
a pinhole camera gives the part in the tray (f / Z of the overhead camera over f / Z of the stage
frame). Methods (Table 2.10's names):

- ``Original``: the cut-out's whole box, stage backdrop and all, pasted;
- ``BS`` (background substitution): the part alone, alpha-matted onto the tray frame;
- ``Mixed``: per part, Original or BS at random.

BS+HM+EQ is not offered: histogram matching needs crops of the parts in the work scene, and the
tray scene has none without labels. Every label comes from where a cut-out was pasted; no simulator
ground truth goes into the training. The checkpoint is an ordinary tray detector
(arcell.learning.tray) whose meta says ``training_source: adapted:<method>`` and the dataset.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from arcell.learning import tray
from arcell.learning.checkpoint import CheckpointError
from arcell.products.format import file_stem

log = logging.getLogger(__name__)

METHODS = ("Original", "BS", "Mixed")
N_BACKGROUNDS = 8


def _check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"adaptation method {method!r} is not one the tray scene supports: {METHODS} "
                         "(BS+HM+EQ needs crops of the parts in the work scene, which it has none of without labels)")
    return method


def load_cutouts(dataset: str | Path, product, db=None, min_elevation_deg: float = 0.0) -> list[dict]:
    """Every annotated part of a collection as a cut-out: rgb (h, w, 3) uint8 and alpha (h, w) float of its
    box, the part id, the stage camera's fx and the part's depth Z (m) in that frame (the marker pose).
    ``min_elevation_deg``: only frames whose camera looks down at least this steeply (the overhead camera
    looks down at about 73° onto the tray)."""
    from arcell.perception import adaptation as da
    from arcell.perception.adapted_sets import CHROMA, _silhouette
    from arcell.perception.objects import load_db

    root = Path(dataset)
    data = json.loads((root / "annotations.json").read_text())
    cats = {c["id"]: c["name"] for c in data.get("categories", [])}
    db = (db if db is not None else load_db()).with_product(product)
    anns: dict[int, dict] = {}
    for a in data.get("annotations", []):
        anns.setdefault(a["image_id"], a)  # one part per collected frame
    out = []
    for rec in data.get("images", []):
        a = anns.get(rec["id"])
        intr = rec.get("intrinsics")
        if a is None or not intr or a.get("pose") is None:
            continue
        if min_elevation_deg > 0 and rec.get("camera_pose") is not None:
            down = -float(np.asarray(rec["camera_pose"], float)[2, 2])  # the optical axis' downward component
            if np.degrees(np.arcsin(np.clip(down, -1, 1))) < min_elevation_deg - 1e-6:
                continue
        bgr = cv2.imread(str(root / rec["file_name"]), cv2.IMREAD_COLOR)
        if bgr is None:
            continue
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        label = cats.get(a["category_id"], "")
        sil = _silhouette(db, label, a["pose"], intr, rgb.shape)
        if sil is None:
            continue
        region = da.object_region(rgb, sil, CHROMA)
        x, y, w, h = (int(round(v)) for v in a["bbox"])
        x0, y0 = max(x - 2, 0), max(y - 2, 0)
        x1, y1 = min(x + w + 2, rgb.shape[1]), min(y + h + 2, rgb.shape[0])
        if x1 - x0 < 2 or y1 - y0 < 2 or not region[y0:y1, x0:x1].any():
            continue
        alpha = cv2.GaussianBlur(region[y0:y1, x0:x1].astype(np.float32), (3, 3), 0)
        out.append({"part": label.split("/", 1)[-1], "rgb": rgb[y0:y1, x0:x1].copy(), "alpha": alpha,
                    "fx": float(intr[2]), "z": float(np.asarray(a["pose"], float)[2, 3])})
    if not out:
        raise ValueError(f"no usable annotated part in the collection {root}")
    return out


class TrayCompositor:
    """Tray frames composed from cut-outs on overhead frames of the empty cell (no part in them).

    ``sample(rng)`` -> {rgb: the tray ROI (side, side, 3), objects: [{label, part, keypoint (2,), box (4,)}]}
    in ROI pixels, like tray.train_tray_detector's rendered frames.
    """

    def __init__(self, product, cutouts: list[dict], method: str, config: tray.TrayConfig, cell_params=None,
                 seed: int = 0):
        os.environ.setdefault("LP_NUM_THREADS", "1")
        from sim.cell import Cell
        from sim.params import CellParams

        self.method = _check_method(method)
        self.config = config
        self.cutouts = cutouts
        self.classes, self.part_class = tray.part_classes(product, config.grouping)
        rng = np.random.default_rng(seed)
        cell = Cell(cell_params or CellParams(), render_only=True)
        try:
            self.K = cell.camera_model("overhead").K
            self.T_cam = cell.camera_pose("overhead")
            self.region = tray.tray_region(cell)
            P = cell.params
            self.image_wh = (P.overhead_width, P.overhead_height)
            self.roi = tray.roi_of(self.K, self.T_cam, self.region, self.image_wh)
            self.slots = [cell.tray_slot_pose(i)[:3, 3].copy() for i in range(P.tray_rows * P.tray_cols)]
            home = np.asarray(P.arm_home, np.float64)
            self.backgrounds = []
            ox, oy, side = self.roi
            for k in range(N_BACKGROUNDS):  # the arms pass over the tray: some frames with them moved
                for arm in ("left", "right"):
                    cell.set_arm_positions(arm, home + (rng.normal(0, config.arm_jitter, 7) if k % 2 else 0.0))
                rgb, _, _ = cell.render("overhead")
                self.backgrounds.append(rgb[oy:oy + side, ox:ox + side].copy())
        finally:
            cell.close()
        self.lift = config.lift
        # the part's centre height above the tray from its CAD mesh (as assembled: how the cell presents it)
        self.centre_height = {p.id: config.lift + float(p.mesh.extents[2]) / 2 for p in product.parts}
        by_part: dict[str, list[int]] = {}
        for i, c in enumerate(cutouts):
            by_part.setdefault(c["part"], []).append(i)
        self.by_part = by_part
        self.parts = sorted(by_part)

    def sample(self, rng: np.random.Generator) -> dict:
        cfg = self.config
        img = self.backgrounds[int(rng.integers(len(self.backgrounds)))].astype(np.float32)
        k = min(int(rng.choice(np.arange(1, cfg.max_parts + 1), p=tray._decay(cfg.max_parts))), len(self.slots))
        ox, oy, side = self.roi
        objs = []
        for slot in rng.choice(len(self.slots), size=k, replace=False):
            part = self.parts[int(rng.integers(len(self.parts)))]
            c = self.cutouts[self.by_part[part][int(rng.integers(len(self.by_part[part])))]]
            p = self.slots[int(slot)] + [*rng.uniform(-cfg.xy_jitter, cfg.xy_jitter, 2),
                                         self.centre_height.get(part, 0.03)]
            T = np.linalg.inv(self.T_cam)
            z_over = float((T[:3, :3] @ p + T[:3, 3])[2])
            scale = (self.K[0, 0] / z_over) / (c["fx"] / c["z"])
            uv = tray.project(self.K, self.T_cam, p[None])[0] - (ox, oy)
            box = self._paste(img, c, scale, uv, rng)
            if box is not None:
                objs.append({"label": self.classes.index(self.part_class.get(part, tray.GENERIC)), "part": part,
                             "keypoint": np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2]), "box": box})
        return {"rgb": np.clip(img, 0, 255).astype(np.uint8), "objects": objs}

    def _paste(self, img: np.ndarray, c: dict, scale: float, uv, rng) -> np.ndarray | None:
        """Paste cut-out ``c`` scaled by ``scale`` and centred at uv (ROI px) into img (float, in place)."""
        h0, w0 = c["rgb"].shape[:2]
        w, h = max(1, int(round(w0 * scale))), max(1, int(round(h0 * scale)))
        fg = cv2.resize(c["rgb"], (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
        if rng.random() < self.config.recolor + 0.4:  # a collected grey part: any paint (the cell's or another)
            fg *= rng.uniform(0.25, 1.1, 3)[None, None, :] * (255.0 / max(float(fg.max()), 1.0))
        method = self.method if self.method != "Mixed" else ("Original", "BS")[int(rng.integers(2))]
        alpha = (np.ones((h, w), np.float32) if method == "Original"
                 else cv2.resize(c["alpha"], (w, h), interpolation=cv2.INTER_AREA))
        x0, y0 = int(round(uv[0] - w / 2)), int(round(uv[1] - h / 2))
        H, W = img.shape[:2]
        xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
        if xb - xa < 1 or yb - ya < 1:
            return None
        a = alpha[ya - y0:yb - y0, xa - x0:xb - x0, None]
        img[ya:yb, xa:xb] = a * fg[ya - y0:yb - y0, xa - x0:xb - x0] + (1 - a) * img[ya:yb, xa:xb]
        ys, xs = np.nonzero(alpha > 0.5)
        if xs.size == 0:
            return None
        return np.array([x0 + xs.min(), y0 + ys.min(), x0 + xs.max() + 1, y0 + ys.max() + 1], np.float64)


def cached_path(product, dataset: str | Path, cache_dir: str | Path, method: str, config: tray.TrayConfig,
                cell_params=None) -> Path:
    """Where the collection-trained tray detector is cached: keyed by the product, the collection folder
    (its name carries the collection's content hash), the method and the settings."""
    _check_method(method)
    key = hashlib.sha1(f"{tray.product_hash(product, config, cell_params)}|{Path(dataset).name}|{method}".encode())
    return Path(cache_dir).expanduser() / (f"tray_{file_stem(product.name, keep='-_', limit=40)}_"
                                           f"{method.replace('+', '-')}_{key.hexdigest()[:16]}.pt")


def train_from_collection(product, dataset: str | Path, out: str | Path, method: str = "BS",
                          config: tray.TrayConfig = tray.TrayConfig(), cell_params=None,
                          progress: Callable[[dict], None] | None = None) -> dict:
    """Train a tray detector on tray frames composed from ``dataset``'s cut-outs (a fresh frame per image,
    ``config.budget_s`` s, at least ``config.min_steps`` steps); write ``out``. Returns a summary."""
    with tray.seeded_threads(config) as rng:
        return _train(product, dataset, out, method, config, cell_params, progress, rng)


def _train(product, dataset, out, method: str, config: tray.TrayConfig, cell_params, progress, rng) -> dict:
    t0 = time.monotonic()
    cutouts = load_cutouts(dataset, product)
    comp = TrayCompositor(product, cutouts, method, config, cell_params, seed=config.seed)
    prep_s = time.monotonic() - t0
    seen = [0]

    def frame(r):
        seen[0] += 1
        return comp.sample(r)

    batch = tray.roi_batches(frame, comp.roi[2], config)
    net, step, ema, bf16 = tray.fit_tray_net(len(comp.classes), config, batch, max(config.budget_s - prep_s, 10.0),
                                             rng, progress, t0)
    wall = time.monotonic() - t0
    parts = sorted({c["part"] for c in cutouts})
    meta = {
        "format": tray.TRAY_FORMAT, "product": product.name, "grouping": config.grouping,
        "part_class": comp.part_class, "region": comp.region, "input_size": config.input_size,
        "train_K": np.asarray(comp.K).tolist(), "train_camera_pose": np.asarray(comp.T_cam).tolist(),
        "train_image_wh": list(comp.image_wh),
        "centre_height": {tray.GENERIC: float(np.median(list(comp.centre_height.values())))},
        "config": asdict(config), "frames": seen[0], "steps": step, "render_s": prep_s, "seconds": wall,
        "final_loss": ema, "bf16": bf16, "training_source": f"adapted:{method}",
        "dataset": str(dataset), "cutouts": len(cutouts), "collected_parts": parts,
    }
    tray.save_tray(out, comp.classes, config, net, meta)
    log.info("tray detector for %s from %d collected cut-outs (%s): %d steps in %.0f s -> %s", product.name,
             len(cutouts), method, step, wall, out)
    return {"checkpoint": str(out), "cutouts": len(cutouts), "frames": seen[0], "steps": step, "seconds": wall,
            "training_source": f"adapted:{method}", "final_loss": ema, "parts": parts}


def ensure_from_collection(product, dataset: str | Path, cache_dir: str | Path, *, method: str = "BS",
                           budget_s: float = 240.0, config: tray.TrayConfig | None = None, cell_params=None,
                           progress: Callable[[dict], None] | None = None) -> Path:
    """The collection-trained tray detector from the cache, or trained now (about ``budget_s`` s)."""
    config = tray.TrayConfig(**{**asdict(config or tray.TrayConfig()), "budget_s": float(budget_s)})
    path = cached_path(product, dataset, cache_dir, method, config, cell_params)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_file():
        try:
            tray.load_tray(path)
            return path
        except CheckpointError as exc:
            log.warning("cached tray detector unusable (%s); training again", exc)
    train_from_collection(product, dataset, path, method, config, cell_params, progress)
    return path
