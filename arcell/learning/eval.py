"""Evaluation: P/R/F per class at IoU 0.5 and confidence 0.5 (Table 2.3), COCO AP, azimuth accuracy,
position error; JSON + a PNG grid of detections."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import time
from pathlib import Path

import cv2
import numpy as np

from arcell.learning.models import azimuth_bin, box_iou

log = logging.getLogger(__name__)


def match(pred_boxes: np.ndarray, pred_scores: np.ndarray, pred_classes: np.ndarray,
          gt_boxes: np.ndarray, gt_classes: np.ndarray, iou_threshold: float = 0.5) -> np.ndarray:
    """Greedy per-class matching, best score first. Returns (n_pred,) index of the matched gt or -1."""
    pred_boxes = np.asarray(pred_boxes, np.float64).reshape(-1, 4)
    gt_boxes = np.asarray(gt_boxes, np.float64).reshape(-1, 4)
    out = np.full(len(pred_boxes), -1, np.int64)
    if not len(pred_boxes) or not len(gt_boxes):
        return out
    iou = box_iou(pred_boxes, gt_boxes)
    used = np.zeros(len(gt_boxes), bool)
    for i in np.argsort(-np.asarray(pred_scores), kind="stable"):
        cand = np.flatnonzero((np.asarray(gt_classes) == pred_classes[i]) & ~used)
        if not cand.size:
            continue
        j = cand[np.argmax(iou[i, cand])]
        if iou[i, j] >= iou_threshold:
            out[i] = j
            used[j] = True
    return out


def prf(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    """Precision, recall, F-measure (0 where undefined)."""
    p = tp / (tp + fp) if tp + fp else 0.0
    r = tp / (tp + fn) if tp + fn else 0.0
    f = 2 * p * r / (p + r) if p + r else 0.0
    return p, r, f


def metrics_from_predictions(preds: list[list[dict]], gts: list[dict], classes: list[str],
                             score_threshold: float = 0.5, iou_threshold: float = 0.5) -> dict:
    """Detection, orientation and position metrics.

    preds[i] : detections of image i (dicts with class_index, score, bbox, azimuth_bin, position_mm);
    gts[i] : {boxes (n, 4), labels (n,), azimuth (n,) deg, position (n, 2) mm}.
    """
    k = len(classes)
    tp, fp, fn = np.zeros(k, int), np.zeros(k, int), np.zeros(k, int)
    az_ok, az_n = np.zeros(k, int), np.zeros(k, int)
    pos_err: list[list[float]] = [[] for _ in range(k)]
    for dets, gt in zip(preds, gts):
        dets = [d for d in dets if d["score"] >= score_threshold]
        pb = np.array([d["bbox"] for d in dets], np.float64).reshape(-1, 4)
        ps = np.array([d["score"] for d in dets])
        pc = np.array([d["class_index"] for d in dets], np.int64)
        gl = np.asarray(gt["labels"], np.int64)
        m = match(pb, ps, pc, gt["boxes"], gl, iou_threshold)
        for c in range(k):
            tp[c] += int(np.sum((pc == c) & (m >= 0)))
            fp[c] += int(np.sum((pc == c) & (m < 0)))
            fn[c] += int(np.sum(gl == c)) - int(np.sum((pc == c) & (m >= 0)))
        for i, j in enumerate(m):
            if j < 0:
                continue
            c = int(pc[i])
            az = gt["azimuth"][j] if "azimuth" in gt else np.nan
            if np.isfinite(az) and dets[i].get("azimuth_bin", -1) >= 0:
                az_n[c] += 1
                az_ok[c] += int(dets[i]["azimuth_bin"] == azimuth_bin(az))
            gp = np.asarray(gt["position"][j]) if "position" in gt else np.array([np.nan, np.nan])
            if dets[i].get("position_mm") is not None and np.all(np.isfinite(gp)):
                pos_err[c].append(float(np.hypot(*(np.asarray(dets[i]["position_mm"]) - gp))))
    per_class = {}
    for c, name in enumerate(classes):
        p, r, f = prf(int(tp[c]), int(fp[c]), int(fn[c]))
        per_class[name] = {
            "tp": int(tp[c]), "fp": int(fp[c]), "fn": int(fn[c]), "precision": p, "recall": r, "f": f,
            "orientation_accuracy": az_ok[c] / az_n[c] if az_n[c] else None, "orientation_n": int(az_n[c]),
            "position_error_mm_mean": float(np.mean(pos_err[c])) if pos_err[c] else None,
        }
    present = [n for n in classes if per_class[n]["tp"] + per_class[n]["fn"] > 0]
    allerr = [e for c in range(k) for e in pos_err[c]]
    return {
        "score_threshold": score_threshold, "iou_threshold": iou_threshold,
        "per_class": per_class,
        "mean": {key: float(np.mean([per_class[n][key] for n in present])) if present else 0.0
                 for key in ("f", "precision", "recall")},
        "orientation_accuracy": float(az_ok.sum() / az_n.sum()) if az_n.sum() else None,
        "orientation_n": int(az_n.sum()),
        "position_error_mm": {"mean": float(np.mean(allerr)), "median": float(np.median(allerr)),
                              "p90": float(np.percentile(allerr, 90)), "n": len(allerr)} if allerr else None,
    }


def coco_ap(dataset, preds: list[list[dict]]) -> dict:
    """COCO AP / AP50 / AP75 of all detections with pycocotools (the dataset's own COCO object)."""
    from pycocotools.cocoeval import COCOeval

    res = []
    for image_id, dets in zip(dataset.image_ids, preds):
        for d in dets:
            if d["class_index"] not in dataset.index_to_cat:
                continue
            x0, y0, x1, y1 = d["bbox"]
            res.append({"image_id": int(image_id), "category_id": int(dataset.index_to_cat[d["class_index"]]),
                        "bbox": [x0, y0, x1 - x0, y1 - y0], "score": float(d["score"])})
    if not res:
        return {"AP": 0.0, "AP50": 0.0, "AP75": 0.0}
    with contextlib.redirect_stdout(io.StringIO()):
        dt = dataset.coco.loadRes(res)
        ev = COCOeval(dataset.coco, dt, "bbox")
        ev.params.imgIds = list(dataset.image_ids)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    s = ev.stats
    return {"AP": float(max(s[0], 0)), "AP50": float(max(s[1], 0)), "AP75": float(max(s[2], 0))}


def format_table(metrics: dict, title: str = "") -> str:
    """Table 2.3 layout: Label, F., P., R. in %, one row per class and the Mean row."""
    lines = [title] if title else []
    lines.append(f"{'Label':<12}{'F.':>6}{'P.':>6}{'R.':>6}{'Az.':>6}{'Pos mm':>8}")
    for name, m in metrics["per_class"].items():
        az = f"{100 * m['orientation_accuracy']:6.0f}" if m["orientation_accuracy"] is not None else f"{'-':>6}"
        pe = f"{m['position_error_mm_mean']:8.1f}" if m["position_error_mm_mean"] is not None else f"{'-':>8}"
        lines.append(f"{name:<12}{100 * m['f']:6.0f}{100 * m['precision']:6.0f}{100 * m['recall']:6.0f}{az}{pe}")
    mn = metrics["mean"]
    az = metrics.get("orientation_accuracy")
    pe = metrics.get("position_error_mm")
    lines.append(f"{'Mean':<12}{100 * mn['f']:6.0f}{100 * mn['precision']:6.0f}{100 * mn['recall']:6.0f}"
                 + (f"{100 * az:6.0f}" if az is not None else f"{'-':>6}")
                 + (f"{pe['mean']:8.1f}" if pe else f"{'-':>8}"))
    return "\n".join(lines)


def draw(rgb: np.ndarray, dets: list[dict], gt: dict | None = None, classes: list[str] | None = None,
         score_threshold: float = 0.5) -> np.ndarray:
    """BGR picture of the detections (green, label score azimuth) over the ground truth (grey)."""
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if gt is not None:
        for b in np.asarray(gt["boxes"]).reshape(-1, 4):
            cv2.rectangle(img, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), (160, 160, 160), 1)
    for d in dets:
        if d["score"] < score_threshold:
            continue
        x0, y0, x1, y1 = (int(round(v)) for v in d["bbox"])
        cv2.rectangle(img, (x0, y0), (x1, y1), (40, 220, 40), 1)
        az = f" {d['azimuth_deg']:.0f}" if d.get("azimuth_deg") is not None else ""
        cv2.putText(img, f"{d['label']} {d['score']:.2f}{az}", (x0, max(8, y0 - 2)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.3, (40, 255, 40), 1, cv2.LINE_AA)
    return img


def grid(tiles: list[np.ndarray], cols: int = 4, tile: tuple[int, int] = (320, 240)) -> np.ndarray:
    tiles = [cv2.resize(t, tile) for t in tiles] or [np.zeros((tile[1], tile[0], 3), np.uint8)]
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + cols]) for i in range(0, len(tiles), cols)]
    return np.vstack(rows)


def evaluate(detector, dataset, out_dir: str | Path | None = None, score_threshold: float = 0.5,
             iou_threshold: float = 0.5, grid_images: int = 12, max_images: int = 0) -> dict:
    """Run ``detector`` (infer.Detector) over a data.CocoDataset; write metrics.json + detections.png."""
    if list(dataset.classes) != list(detector.classes):
        missing = [c for c in dataset.category_names if c not in detector.classes]
        if missing:
            log.warning("dataset classes %s are not in the checkpoint: counted as misses", missing)
    n = len(dataset) if not max_images else min(max_images, len(dataset))
    preds, gts, tiles = [], [], []
    t_total = 0.0
    for i in range(n):
        s = dataset[i]
        t = time.perf_counter()
        dets = detector.detect(s["rgb"], score_threshold=0.01, orientation_min_score=score_threshold)
        t_total += time.perf_counter() - t
        # map the dataset's class indices to the detector's class list
        gl = np.array([detector.classes.index(dataset.classes[c]) if dataset.classes[c] in detector.classes
                       else -1 for c in s["labels"]], np.int64)
        gts.append({"boxes": s["boxes"], "labels": gl, "azimuth": s["azimuth"], "position": s["position"]})
        preds.append(dets)
        if len(tiles) < grid_images:
            tiles.append(draw(s["rgb"], dets, s, score_threshold=score_threshold))
    metrics = metrics_from_predictions(preds, gts, detector.classes, score_threshold, iou_threshold)
    # COCO AP needs detections in the dataset's class indices
    remap = [{**d, "class_index": dataset.classes.index(d["label"])} for dets in preds for d in dets
             if d["label"] in dataset.classes]
    per_image, k = [], 0
    for dets in preds:
        cnt = sum(1 for d in dets if d["label"] in dataset.classes)
        per_image.append(remap[k:k + cnt])
        k += cnt
    metrics["coco"] = coco_ap(_Subset(dataset, n), per_image)
    metrics["images"] = n
    metrics["ms_per_image"] = 1000.0 * t_total / max(n, 1)
    metrics["checkpoint"] = detector.source
    metrics["dataset"] = str(dataset.json_path)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
        (out / "table.txt").write_text(format_table(metrics) + "\n")
        cv2.imwrite(str(out / "detections.png"), grid(tiles))
    return metrics


class _Subset:
    """The first n images of a dataset, for COCOeval."""

    def __init__(self, ds, n: int):
        self.coco = ds.coco
        self.image_ids = ds.image_ids[:n]
        self.index_to_cat = ds.index_to_cat
