"""Collected datasets and their domain-adapted versions (dissertation §2.4, Tables 2.7-2.10).

- ``CollectionWriter``: the frames of a ``Collector`` as a COCO dataset (the annotator's masked
  images; pose, azimuth, board distance, intrinsics and viewpoint kept per image / annotation).
- ``adapt_dataset``: one adapted COCO dataset per method (Original, BS, BS+CC, SC, BS+HM, BS+HM+EQ,
  Mixed) for a work scene, and the EMD / Bhattacharyya tables per category (Tables 2.8, 2.9)
  between the adapted object crops and the work-scene crops.
- ``make_adapted_sets``: both in one ROS-free call, for training on adapted sets.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from arcell.perception import adaptation as da
from arcell.perception.workscene import TargetScene

log = logging.getLogger(__name__)

CHROMA = da.ChromaKey(h_min=122, h_max=148, s_min=90, v_min=30)  # the violet backdrop of collection.py


class CollectionWriter:
    """COCO dataset of collected frames: ``images/*.png`` and ``annotations.json``."""

    def __init__(self, out_dir: str | Path, labels=(), kept_only: bool = True):
        from arcell.recording.coco import CocoDataset

        self.out = Path(out_dir)
        (self.out / "images").mkdir(parents=True, exist_ok=True)
        self.ds = CocoDataset(labels, description="arcell multi-view collection on the rotating stage")
        self.kept_only = kept_only
        self.counts: Counter = Counter()

    def add(self, frame) -> bool:
        self.counts["frames"] += 1
        ann = frame.result.by_label().get(frame.label)
        if ann is None:
            self.counts["no_annotation"] += 1
            return False
        if self.kept_only and not frame.kept:
            self.counts["not_kept"] += 1
            return False
        name = f"images/{len(self.ds.images) + 1:06d}.png"
        cv2.imwrite(str(self.out / name), cv2.cvtColor(frame.result.masked, cv2.COLOR_RGB2BGR))
        w, h = frame.intrinsics[:2]
        image_id = self.ds.add_image(name, w, h, stamp_ns=frame.stamp_ns, viewpoint=frame.viewpoint,
                                     stage_deg=round(frame.stage_deg, 3), intrinsics=list(frame.intrinsics),
                                     camera_pose=np.asarray(frame.camera_pose).tolist(),
                                     board_distance=frame.board_distance)
        for d in frame.result.detections():
            self.ds.add_detection(image_id, d)
        self.counts["images"] += 1
        return True

    def close(self, **info) -> Path:
        self.ds.info.update(info)
        return self.ds.write(self.out / "annotations.json")


def _K(intr) -> np.ndarray:
    w, h, fx, fy, cx, cy = intr
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _silhouette(db, label: str, pose, intr, shape) -> np.ndarray | None:
    from arcell.perception.annotator import Annotator

    if label not in db or pose is None:
        return None
    ann = Annotator(db, intrinsics=_K(intr))
    m = np.zeros(shape[:2], np.uint8)
    ann.object_silhouette(m, db.get(label), np.asarray(pose, float))
    return cv2.dilate(m, np.ones((5, 5), np.uint8)) > 0


def _crop(img, bbox_xywh):
    x, y, w, h = (int(round(v)) for v in bbox_xywh)
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + w, img.shape[1]), min(y + h, img.shape[0])
    return img[y0:y1, x0:x1] if x1 > x0 and y1 > y0 else None


def _pixels(imgs) -> np.ndarray:
    return np.concatenate([i.reshape(-1, 3) for i in imgs])[:, None, :]


def adapt_dataset(dataset: str | Path, target: TargetScene, out_dir: str | Path, db=None,
                  methods=da.METHODS, seed: int = 0, source_chart=None) -> dict:
    """Write ``out_dir/<method>/{images,annotations.json}`` and ``out_dir/report.json``; the report.

    Images that cannot be read, annotations without a pose, and methods the target scene cannot
    serve (no background: BS, SC and their kin; no crop of a category: HM; no chart: CC) are
    skipped and counted; Original is always written.
    """
    from arcell.perception.objects import load_db
    from arcell.recording.coco import CocoDataset

    db = db if db is not None else load_db()
    src = Path(dataset)
    jpath = src / "annotations.json" if src.is_dir() else src
    root = jpath.parent
    data = json.loads(jpath.read_text())
    cats = {c["id"]: c["name"] for c in data.get("categories", [])}
    anns_by_img: dict[int, list] = {}
    for a in data.get("annotations", []):
        anns_by_img.setdefault(a["image_id"], []).append(a)
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    counts: Counter = Counter()
    sets = {m: CocoDataset(list(cats.values()), description=f"{data.get('info', {}).get('description', '')}"
                           f" adapted: {m}") for m in methods}
    for m in methods:
        (out / m / "images").mkdir(parents=True, exist_ok=True)
    chart_src = source_chart if source_chart is not None else data.get("info", {}).get("chart_source")
    can = {"background": target.background is not None,
           "chart": chart_src is not None and target.chart is not None}
    if not can["background"]:
        counts["target_without_background"] += 1
    crops_by_method: dict[str, dict[str, list]] = {m: {} for m in methods}
    for img_rec in data.get("images", []):
        counts["images"] += 1
        bgr = cv2.imread(str(root / img_rec["file_name"]), cv2.IMREAD_COLOR)
        if bgr is None:
            counts["unreadable_images"] += 1
            continue
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        anns = anns_by_img.get(img_rec["id"], [])
        if not anns:
            counts["images_without_annotations"] += 1
            continue
        a = anns[0]  # one object per collected frame
        label = cats.get(a["category_id"], "")
        intr = img_rec.get("intrinsics")
        sil = _silhouette(db, label, a.get("pose"), intr, rgb.shape) if intr else None
        if sil is None:
            counts["annotations_without_pose"] += 1
        region = da.object_region(rgb, sil, CHROMA) if sil is not None else None
        crops = target.crops.get(label) or []
        d_s = img_rec.get("board_distance")
        for m in methods:
            concrete = m
            if m == "Mixed":
                concrete = ("Original", "BS", "BS+HM+EQ")[int(rng.integers(3))]
            if concrete != "Original":
                why = None
                if region is None:
                    why = "no_region"
                elif not can["background"]:
                    why = "no_background"
                elif "HM" in concrete and not crops:
                    why = "no_target_crop"
                elif concrete == "BS+CC" and not can["chart"]:
                    why = "no_chart"
                if why:
                    counts[f"{m}: skipped ({why})"] += 1
                    continue
            ref = crops[int(rng.integers(len(crops)))] if crops else np.zeros((2, 2, 3), np.uint8)
            scene = da.WorkScene(background=target.background if target.background is not None else rgb,
                                 object_crop=ref,
                                 chart_source=None if chart_src is None else np.asarray(chart_src, float),
                                 chart_target=target.chart, board_distance=target.board_distance)
            bbox = list(a["bbox"])
            if concrete == "Original":
                img = rgb
            else:
                try:
                    img = da.adapt_image(rgb, region, bbox, concrete, scene, source_distance=d_s)
                except ValueError as exc:
                    counts[f"{m}: failed ({exc})"] += 1
                    continue
                if target.board_distance and d_s:
                    k = da.scale_factor(d_s, target.board_distance)
                    x, y, w, h = bbox
                    cx, cy = x + w / 2, y + h
                    bbox = [cx - k * w / 2, cy - k * h, k * w, k * h]
            ds = sets[m]
            name = Path(img_rec["file_name"]).name
            cv2.imwrite(str(out / m / "images" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            iid = ds.add_image(f"images/{name}", img.shape[1], img.shape[0], method=concrete,
                               source=img_rec["file_name"])
            extra = {k: a.get(k) for k in ("pose", "azimuth", "azimuth_bin", "position") if k in a}
            x, y, w, h = bbox
            ds.add_annotation(iid, label, (x, y, x + w, y + h), pose=extra.get("pose"),
                              azimuth_deg=extra.get("azimuth"), azimuth_bin=extra.get("azimuth_bin"),
                              position_mm=extra.get("position"))
            c = _crop(img, bbox)
            if c is not None and c.size:
                crops_by_method[m].setdefault(label, []).append(c)
            counts[f"{m}: images"] += 1
    for m in methods:
        sets[m].write(out / m / "annotations.json")
    tables = similarity_tables(crops_by_method, target)
    report = {"dataset": str(src), "target": target.source, "target_notes": target.notes, "methods": list(methods),
              "counts": dict(counts), **tables}
    (out / "report.json").write_text(json.dumps(report, indent=1))
    (out / "tables.md").write_text(format_tables(report))
    return report


def similarity_tables(crops_by_method: dict, target: TargetScene) -> dict:
    """EMD and Bhattacharyya distance per (category, method) between pooled object crops (Tables 2.8/2.9)."""
    emd, bd = {}, {}
    for m, by_label in crops_by_method.items():
        for label, crops in by_label.items():
            ref = target.crops.get(label) or []
            if not ref or not crops:
                continue
            a, b = _pixels(crops), _pixels(ref)
            emd.setdefault(label, {})[m] = round(da.emd(a, b), 4)
            bd.setdefault(label, {})[m] = round(da.bhattacharyya(a, b), 4)
    out = {"emd": emd, "bd": bd}
    for key, table in (("emd", emd), ("bd", bd)):
        means = {}
        for m in crops_by_method:
            vals = [row[m] for row in table.values() if m in row]
            if vals:
                means[m] = round(float(np.mean(vals)), 4)
        out[f"{key}_mean"] = means
    o, e = out["bd_mean"].get("Original"), out["bd_mean"].get("BS+HM+EQ")
    out["bd_reduction"] = None if o is None or e is None else {"Original": o, "BS+HM+EQ": e,
                                                                "relative": round(1 - e / o, 3) if o else None}
    return out


def format_tables(report: dict) -> str:
    lines = []
    methods = report["methods"]
    for key, title in (("emd", "EMD (Table 2.8 layout)"), ("bd", "Bhattacharyya distance (Table 2.9 layout)")):
        lines += [f"### {title}", "", "| category | " + " | ".join(methods) + " |",
                  "|---|" + "---|" * len(methods)]
        for label, row in sorted(report[key].items()):
            lines.append(f"| {label} | " + " | ".join(f"{row[m]:.3f}" if m in row else "-" for m in methods) + " |")
        mean = report[f"{key}_mean"]
        lines.append("| **mean** | " + " | ".join(f"{mean[m]:.3f}" if m in mean else "-" for m in methods) + " |")
        lines.append("")
    r = report.get("bd_reduction")
    if r:
        lines.append(f"BD Original {r['Original']:.3f} -> BS+HM+EQ {r['BS+HM+EQ']:.3f} "
                     f"({100 * (r['relative'] or 0):.0f} % lower)")
    return "\n".join(lines) + "\n"


def collect_dataset(out_dir: str | Path, labels, params=None, db=None, hidden_markers=(), cell_params=None,
                    on_frame=None, kept_only: bool = True) -> dict:
    """Run a Collector over ``labels`` and write its COCO dataset to ``out_dir``; the session summary."""
    import time

    from arcell.perception.collection import Collector
    from arcell.perception.objects import load_db

    db = db if db is not None else load_db()
    writer = CollectionWriter(out_dir, labels, kept_only=kept_only)
    t0 = time.perf_counter()
    with Collector(db, params, cell_params=cell_params, hidden_markers=tuple(hidden_markers)) as col:
        chart = col.chart_colours()

        def frame_cb(f):
            writer.add(f)
            if on_frame is not None:
                on_frame(f)

        reports = col.run(list(labels), frame_cb)
        wall = time.perf_counter() - t0
        frames = sum(r.frames for r in reports)
        summary = {"objects": [r.as_dict() for r in reports], "frames": frames, "wall_s": round(wall, 2),
                   "images_per_s": round(frames / wall, 2) if wall > 0 else None, "counts": dict(col.counts),
                   "writer": dict(writer.counts), "params": {k: v for k, v in vars(col.p).items()}}
    writer.close(chart_source=np.asarray(chart).tolist(), collection=summary)
    (Path(out_dir) / "collection.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary


def make_adapted_sets(out_dir: str | Path, labels=("PB-A", "C-A"), orientations: int = 24, per_bin: int = 1,
                      target: str | Path = "work", methods=da.METHODS, workers: int = 2, seed: int = 0) -> dict:
    """ROS-free: collect ``labels`` on the stage (closed loop) and write every adapted set.

    Returns {"collected": <dir>, "adapted": {method: <dir>}, "report": adapt report, "collection": summary}.
    Each adapted folder is a COCO dataset (annotations.json + images/) ready for arcell.learning.
    """
    from arcell.perception.collection import CollectionParams
    from arcell.perception.objects import load_db
    from arcell.perception.workscene import load_target

    out = Path(out_dir)
    db = load_db()
    params = CollectionParams(orientations=orientations, per_bin=per_bin, workers=workers, plan="closed")
    summary = collect_dataset(out / "collected", labels, params, db)
    scene = load_target(target, db, list(labels), out / "target")
    report = adapt_dataset(out / "collected", scene, out / "adapted", db, methods, seed)
    return {"collected": str(out / "collected"), "adapted": {m: str(out / "adapted" / m) for m in methods},
            "report": report, "collection": summary}
