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


CUTOUTS_FORMAT = "arcell.cutouts/1"


def cached_cutouts(dataset: str | Path, product, db=None) -> list[dict]:
    """:func:`load_cutouts`, kept beside the collection (``cutouts_<key>.npz``, keyed by its annotations and the
    product's name; the collection folder itself is keyed by content): a collection that every fine-tune uses
    is cut out once, not once per fine-tune. A cache that cannot be read or written is only logged."""
    root = Path(dataset)
    key = hashlib.sha1(CUTOUTS_FORMAT.encode() + product.name.encode()
                       + (root / "annotations.json").read_bytes()).hexdigest()[:16]
    f = root / f"cutouts_{key}.npz"
    if f.is_file():
        try:
            with np.load(f, allow_pickle=False) as z:
                return [{"part": str(z["parts"][i]), "rgb": z[f"rgb_{i}"], "alpha": z[f"alpha_{i}"],
                         "fx": float(z["fx"][i]), "z": float(z["z"][i])} for i in range(len(z["fx"]))]
        except (OSError, ValueError, KeyError) as exc:
            log.warning("cached cut-outs %s unusable (%s); cutting them out again", f, exc)
    cuts = load_cutouts(root, product, db)
    arrays = {"parts": np.array([c["part"] for c in cuts]), "fx": np.array([c["fx"] for c in cuts]),
              "z": np.array([c["z"] for c in cuts])}
    for i, c in enumerate(cuts):
        arrays[f"rgb_{i}"], arrays[f"alpha_{i}"] = c["rgb"], c["alpha"]
    tmp = f.with_name(f"{f.stem}.tmp{os.getpid()}.npz")
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, f)
    except OSError as exc:
        log.warning("cut-outs of %s not cached: %s", root, exc)
        tmp.unlink(missing_ok=True)
    return cuts


class TrayCompositor:
    """Tray frames composed from cut-outs on overhead frames of the empty cell (no part in them).

    ``sample(rng)`` -> {rgb: the tray ROI (side, side, 3), objects: [{label, part, keypoint (2,), box (4,)}]}
    in ROI pixels, like tray.train_tray_detector's rendered frames.
    """

    def __init__(self, product, cutouts: list[dict], method: str, config: tray.TrayConfig, cell_params=None,
                 seed: int = 0, part_weights: dict[str, float] | None = None):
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
        self.p_part = None  # None: every part as likely (a weight per part id: those parts more often)
        if part_weights:
            w = np.array([float(part_weights.get(p, 1.0)) for p in self.parts])
            if not np.all(w >= 0) or w.sum() <= 0:
                raise ValueError(f"part weights must be >= 0 and not all 0: {part_weights}")
            self.p_part = w / w.sum()

    def sample(self, rng: np.random.Generator) -> dict:
        cfg = self.config
        img = self.backgrounds[int(rng.integers(len(self.backgrounds)))].astype(np.float32)
        k = min(int(rng.choice(np.arange(1, cfg.max_parts + 1), p=tray._decay(cfg.max_parts))), len(self.slots))
        ox, oy, side = self.roi
        objs = []
        for slot in rng.choice(len(self.slots), size=k, replace=False):
            part = self.parts[int(rng.integers(len(self.parts)) if self.p_part is None
                                  else rng.choice(len(self.parts), p=self.p_part))]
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
        if method == "Original":
            alpha = np.ones((h, w), np.float32)
        else:
            alpha = cv2.resize(c["alpha"], (w, h), interpolation=cv2.INTER_AREA)
            peak = float(alpha.max())
            if peak < 0.05:  # nothing of the part is left at this scale
                return None
            # a part a few pixels thin (a pin, a screw: 3 px on the stage, 1 px in the tray) keeps under half
            # its alpha once blurred and shrunk, so it would be pasted faint and never labelled; the cell's
            # renderer draws it solid (no anti-aliasing): so is it here
            alpha = np.clip(alpha / peak, 0.0, 1.0)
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
    meta = _meta(product, comp, config, method, dataset, cutouts, frames=seen[0], steps=step, prep_s=prep_s,
                 seconds=wall, loss=ema, bf16=bf16)
    tray.save_tray(out, comp.classes, config, net, meta)
    log.info("tray detector for %s from %d collected cut-outs (%s): %d steps in %.0f s -> %s", product.name,
             len(cutouts), method, step, wall, out)
    return {"checkpoint": str(out), "cutouts": len(cutouts), "frames": seen[0], "steps": step, "seconds": wall,
            "training_source": f"adapted:{method}", "final_loss": ema, "parts": parts}


def _meta(product, comp: TrayCompositor, config: tray.TrayConfig, method: str, dataset, cutouts: list[dict], *,
          frames: int, steps: int, prep_s: float, seconds: float, loss, bf16: bool) -> dict:
    """The checkpoint's ``tray`` meta of a detector trained on ``comp``'s composed frames."""
    return {
        "format": tray.TRAY_FORMAT, "product": product.name, "grouping": config.grouping,
        "part_class": comp.part_class, "region": comp.region, "input_size": config.input_size,
        "train_K": np.asarray(comp.K).tolist(), "train_camera_pose": np.asarray(comp.T_cam).tolist(),
        "train_image_wh": list(comp.image_wh),
        "centre_height": {tray.GENERIC: float(np.median(list(comp.centre_height.values())))},
        "config": asdict(config), "frames": frames, "steps": steps, "render_s": prep_s, "seconds": seconds,
        "final_loss": loss, "bf16": bf16, "training_source": f"adapted:{method}",
        "dataset": str(dataset), "cutouts": len(cutouts), "collected_parts": sorted({c["part"] for c in cutouts}),
    }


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


# ----------------------------------------------------------------------------- fine-tune for a new part
FINETUNE_LR = 1e-3  # a third of a first training's: the weights start good for the old parts
FINETUNE_MIN_STEPS = 60  # done even past the budget (a contended CPU)
FINETUNE_WARMUP = 10


def finetune_config(base_meta: dict, budget_s: float) -> tray.TrayConfig:
    """The base detector's training settings (its network's shape) with the fine-tune's budget and rate."""
    known = set(tray.TrayConfig.__dataclass_fields__)
    cfg = {k: v for k, v in (base_meta.get("config") or {}).items() if k in known}
    return tray.TrayConfig(**{**cfg, "budget_s": float(budget_s), "lr": FINETUNE_LR,
                              "min_steps": FINETUNE_MIN_STEPS})


def finetuned_path(base_ckpt: str | Path, product, new_dataset: str | Path, cache_dir: str | Path, *,
                   method: str = "BS", budget_s: float = 90.0, precision: str = "auto", new_share: float = 0.5,
                   old_dataset: str | Path | None = None) -> Path:
    """Where the fine-tune of ``base_ckpt`` for ``product``'s new part(s) is cached: keyed by the base
    checkpoint's bytes, the product, both collections, the method and the settings."""
    _check_method(method)
    h = hashlib.sha1(Path(base_ckpt).read_bytes())
    h.update(f"{product.name}|{Path(new_dataset).name}|{Path(old_dataset).name if old_dataset else ''}|{method}|"
             f"{float(budget_s)}|{precision}|{float(new_share)}|{FINETUNE_LR}|{FINETUNE_MIN_STEPS}".encode())
    return Path(cache_dir).expanduser() / (f"tray_{file_stem(product.name, keep='-_', limit=40)}_"
                                           f"{method.replace('+', '-')}_ft_{h.hexdigest()[:16]}.pt")


def finetune_from_collection(base_ckpt: str | Path, product, new_dataset: str | Path, new_parts: list[str],
                             out: str | Path, *, old_dataset: str | Path | None = None, old_product=None,
                             method: str = "BS", budget_s: float = 90.0, precision: str = "auto",
                             new_share: float = 0.5, cell_params=None,
                             progress: Callable[[dict], None] | None = None) -> dict:
    """Fine-tune the tray detector ``base_ckpt`` for the new part(s) of ``product`` (a variant): trained on,
    from its own weights, tray frames composed from the new collection's cut-outs of ``new_parts`` (a share
    ``new_share`` of the pasted parts) and the old collection's cut-outs of the other parts (``old_dataset``,
    annotated for ``old_product``; the old versions of ``new_parts`` left out), ``budget_s`` s in all
    (cut-outs, backgrounds and at least FINETUNE_MIN_STEPS steps). Writes ``out``; returns a summary."""
    _check_method(method)
    if not 0 < new_share <= 1:
        raise ValueError(f"new_share must be in (0, 1], got {new_share}")
    t0 = time.monotonic()
    base = tray.load_tray(base_ckpt)
    config = finetune_config(base.meta, budget_s)
    with tray.seeded_threads(config) as rng:
        new = [c for c in load_cutouts(new_dataset, product) if c["part"] in set(new_parts)]
        if not new:
            raise ValueError(f"no cut-out of {new_parts} in the collection {new_dataset}")
        old = []
        if old_dataset is not None:
            old = [c for c in cached_cutouts(old_dataset, old_product or product) if c["part"] not in set(new_parts)]
        old_parts, got = sorted({c["part"] for c in old}), sorted({c["part"] for c in new})
        weights = None
        if old_parts and new_share < 1:
            weights = {**{p: (1 - new_share) / len(old_parts) for p in old_parts},
                       **{p: new_share / len(got) for p in got}}
        cutouts = old + new
        comp = TrayCompositor(product, cutouts, method, config, cell_params, seed=config.seed,
                              part_weights=weights if old_parts else None)
        if comp.classes != base.classes:
            raise ValueError(f"the base detector's classes {base.classes} are not the product's {comp.classes}")
        prep_s = time.monotonic() - t0
        seen = [0]

        def frame(r):
            seen[0] += 1
            return comp.sample(r)

        init = {k: v.detach().clone() for k, v in base.net.state_dict().items()}
        net, step, ema, bf16 = tray.fit_tray_net(len(comp.classes), config, tray.roi_batches(frame, comp.roi[2], config),
                                                 max(budget_s - prep_s, 5.0), rng, progress, t0, init=init,
                                                 precision=precision, warmup=FINETUNE_WARMUP)
    wall = time.monotonic() - t0
    meta = _meta(product, comp, config, method, new_dataset, cutouts, frames=seen[0], steps=step, prep_s=prep_s,
                 seconds=wall, loss=ema, bf16=bf16)
    meta.update(finetuned_from=str(base_ckpt), base_training_source=base.meta.get("training_source"),
                old_dataset=None if old_dataset is None else str(old_dataset), new_parts=got,
                new_cutouts=len(new), old_cutouts=len(old), new_share=new_share if weights else None,
                precision="bf16" if bf16 else "fp32")
    tray.save_tray(out, comp.classes, config, net, meta)
    log.info("tray detector for %s fine-tuned from %s on %d new + %d old cut-outs (%s, %s): %d steps in %.0f s -> %s",
             product.name, base_ckpt, len(new), len(old), method, meta["precision"], step, wall, out)
    return {"checkpoint": str(out), "cutouts": len(cutouts), "new_cutouts": len(new), "old_cutouts": len(old),
            "frames": seen[0], "steps": step, "seconds": wall, "prep_s": prep_s, "bf16": bf16,
            "training_source": f"adapted:{method}", "final_loss": ema, "new_parts": got}


def ensure_finetuned(base_ckpt: str | Path, product, new_dataset: str | Path, new_parts: list[str],
                     cache_dir: str | Path, *, reuse: bool = True, **kw) -> Path:
    """The fine-tuned detector from the cache (``reuse``), or fine-tuned now (about ``budget_s`` s); ``kw``
    as :func:`finetune_from_collection`."""
    keys = ("method", "budget_s", "precision", "new_share", "old_dataset")
    path = finetuned_path(base_ckpt, product, new_dataset, cache_dir, **{k: kw[k] for k in keys if k in kw})
    path.parent.mkdir(parents=True, exist_ok=True)
    if reuse and path.is_file():
        try:
            tray.load_tray(path)
            return path
        except CheckpointError as exc:
            log.warning("cached fine-tuned tray detector unusable (%s); fine-tuning again", exc)
    finetune_from_collection(base_ckpt, product, new_dataset, new_parts, path, **kw)
    return path
