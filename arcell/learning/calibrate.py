"""Per-class score calibration: the score threshold each class needs, learned from training frames.

The detector's heatmap is trained with a focal loss, which leaves its peak scores under-confident,
and unevenly so across classes: at 580 fp32 steps the smallest object (C-B, about 30 px) was found at
the right place with a score under 0.5 in a quarter of its instances, the others far less often. A
single 0.5 threshold (Table 2.3's confidence) then costs that class its recall.

:func:`learn_thresholds` picks, per class, the raw score threshold ``t_c`` that maximises that
class's F-measure on frames the detector was not trained on (fresh simulator frames of the training
light, never the held-out test scenes). :func:`apply` maps raw scores monotonically per class so that
``t_c`` becomes 0.5: everything downstream (the eval's 0.5, the detector node's ``score_threshold``)
keeps its meaning, and within a class the ranking, hence COCO AP, is unchanged.
"""

from __future__ import annotations

import numpy as np

from arcell.learning.data import to_input
from arcell.learning.eval import match

GRID = tuple(round(0.10 + 0.01 * i, 2) for i in range(81))  # raw thresholds tried: 0.10 .. 0.90


def learn_thresholds(preds: list[list[dict]], gts: list[dict], num_classes: int, iou_threshold: float = 0.5,
                     default: float = 0.5, min_instances: int = 20,
                     grid: tuple[float, ...] = GRID) -> tuple[list[float], list[dict]]:
    """Per class the raw score threshold of the best F-measure on these frames.

    preds[i] : detections of frame i (dicts with class_index, score = the raw score, bbox), decoded at
    a threshold at or below ``min(grid)``; gts[i] : {boxes (n, 4), labels (n,)} in the detector's class
    indices. A class with fewer than ``min_instances`` instances keeps ``default``. Where several
    thresholds give the best F, the median of them is taken (the middle of the plateau, not its edge).
    Returns (thresholds, per-class report dicts).

    Greedy matching best score first (as the eval does) makes the matches above a threshold the same as
    matching only the detections above it, so one matching of all detections gives every threshold's
    counts.
    """
    grid_a = np.asarray(grid, np.float64)
    scores: list[list[float]] = [[] for _ in range(num_classes)]
    hits: list[list[bool]] = [[] for _ in range(num_classes)]
    n_gt = np.zeros(num_classes, int)
    lo = float(grid_a.min())
    for dets, gt in zip(preds, gts):
        dets = [d for d in dets if d["score"] >= lo]
        pb = np.array([d["bbox"] for d in dets], np.float64).reshape(-1, 4)
        ps = np.array([d["score"] for d in dets], np.float64)
        pc = np.array([d["class_index"] for d in dets], np.int64)
        gl = np.asarray(gt["labels"], np.int64).reshape(-1)
        m = match(pb, ps, pc, gt["boxes"], gl, iou_threshold)
        for c in range(num_classes):
            n_gt[c] += int(np.sum(gl == c))
        for i in range(len(dets)):
            if 0 <= pc[i] < num_classes:
                scores[pc[i]].append(float(ps[i]))
                hits[pc[i]].append(bool(m[i] >= 0))
    thresholds, report = [], []
    for c in range(num_classes):
        s, h = np.asarray(scores[c]), np.asarray(hits[c], bool)
        above = s[None, :] >= grid_a[:, None]  # (grid, dets)
        tp = (above & h[None]).sum(1)
        fp = (above & ~h[None]).sum(1)
        fn = n_gt[c] - tp
        denom = 2 * tp + fp + fn
        f = np.where(denom > 0, 2 * tp / np.maximum(denom, 1), 0.0)
        if n_gt[c] < min_instances:
            t = default
        else:
            best = grid_a[np.flatnonzero(f >= f.max() - 1e-12)]
            t = float(np.median(best))
        i_t = int(np.argmin(np.abs(grid_a - t)))
        i_d = int(np.argmin(np.abs(grid_a - default)))
        thresholds.append(round(t, 3))
        report.append({"instances": int(n_gt[c]), "threshold": round(t, 3), "f": float(f[i_t]),
                       "f_at_default": float(f[i_d])})
    return thresholds, report


def apply(scores: np.ndarray, classes: np.ndarray, thresholds: list[float] | np.ndarray | None) -> np.ndarray:
    """Raw scores -> calibrated scores: per class piecewise linear, 0 -> 0, t_c -> 0.5, 1 -> 1."""
    s = np.asarray(scores, np.float64)
    if thresholds is None or not s.size:
        return s.copy()
    t = np.asarray(thresholds, np.float64)[np.asarray(classes, np.int64)]
    return np.where(s < t, 0.5 * s / t, 0.5 + 0.5 * (s - t) / (1.0 - t))


def raw_threshold(calibrated: float, thresholds: list[float] | np.ndarray | None) -> float:
    """The lowest raw score any class needs to reach the calibrated score ``calibrated``."""
    if thresholds is None:
        return calibrated
    t = np.asarray(thresholds, np.float64)
    raw = np.where(calibrated <= 0.5, 2.0 * calibrated * t, t + (calibrated - 0.5) * 2.0 * (1.0 - t))
    return float(raw.min())


def check_thresholds(thresholds, num_classes: int) -> list[float] | None:
    """A checkpoint's ``score_thresholds`` as a list, or None; ValueError when malformed."""
    if thresholds is None:
        return None
    t = [float(v) for v in thresholds]
    if len(t) != num_classes or not all(0.0 < v < 1.0 for v in t):
        raise ValueError(f"score_thresholds must be {num_classes} values in (0, 1), got {t}")
    return t


def jittered(frames: list[dict], rng: np.random.Generator) -> list[dict]:
    """Frames as the trainer sees them (its random crop / zoom and colour jitter, ``data.to_input``):
    the thresholds are learned on the training distribution, not only on its clean frames."""
    out = []
    for f in frames:
        img, b, lab = to_input(f, rng)
        out.append({"rgb": img, "boxes": b, "labels": lab})
    return out


def fit(detector, samples, iou_threshold: float = 0.5, min_instances: int = 20) -> tuple[list[float], list[dict]]:
    """Learn ``detector``'s per-class thresholds on ``samples`` (dicts with rgb, boxes, labels in the
    detector's class indices), from its raw scores; the detector itself is left as it was."""
    saved = detector.score_thresholds
    detector.score_thresholds = None
    try:
        preds = [detector.detect(s["rgb"], score_threshold=min(GRID), orientation_min_score=2.0) for s in samples]
    finally:
        detector.score_thresholds = saved
    gts = [{"boxes": s["boxes"], "labels": s["labels"]} for s in samples]
    return learn_thresholds(preds, gts, len(detector.classes), iou_threshold, min_instances=min_instances)


def fit_position(detector, frames: list[dict], iou_threshold: float = 0.5, score_threshold: float = 0.5,
                 min_rows: int = 60):
    """Eq 2.4's regressor refitted on the detector's own boxes (arcell.learning.models.PositionRegressor).

    Fitted on ground-truth boxes, the regressor meets at inference boxes with a few pixels of error in
    their size and centre that it never saw, and on a 580-step fp32 model that cost 3 mm (4.8 mm mean on
    the held-out scenes' true boxes, 8.2 mm on its own). Fitted on the boxes the detector gives (matched
    to the truth by IoU, the truth's table position as the target), least squares weighs the size terms
    by how far they can be trusted. ``frames`` : clean frames (rgb, boxes, labels in the detector's class
    indices, position (n, 2) mm; NaN rows unused), never the held-out scenes. Returns (regressor or None
    when fewer than ``min_rows`` boxes matched, report dict).
    """
    from arcell.learning.models import PositionRegressor

    boxes, labels, target = [], [], []
    for f in frames:
        dets = detector.detect(f["rgb"], score_threshold=score_threshold, orientation_min_score=2.0)
        if not dets:
            continue
        pb = np.array([d["bbox"] for d in dets], np.float64).reshape(-1, 4)
        if detector.position_image_size is not None:  # the regressor's pixels, as Detector._describe scales them
            pw, ph = detector.position_image_size
            h, w = f["rgb"].shape[:2]
            pb = pb * np.array([pw / w, ph / h, pw / w, ph / h])
        m = match(pb, np.array([d["score"] for d in dets]), np.array([d["class_index"] for d in dets]),
                  f["boxes"], np.asarray(f["labels"], np.int64).reshape(-1), iou_threshold)
        pos = np.asarray(f.get("position", np.full((len(f["boxes"]), 2), np.nan)), np.float64).reshape(-1, 2)
        for i, j in enumerate(m):
            if j >= 0 and np.all(np.isfinite(pos[j])):
                boxes.append(pb[i])
                labels.append(detector.classes[dets[i]["class_index"]])
                target.append(pos[j])
    report = {"source": "detections", "frames": len(frames), "rows": len(boxes)}
    if len(boxes) < min_rows:
        report["source"] = "truth"
        report["why"] = f"only {len(boxes)} detections matched (< {min_rows}): kept the fit on true boxes"
        return None, report
    B, Y = np.asarray(boxes), np.asarray(target)
    reg = PositionRegressor().fit(B, labels, Y)
    report["residual_mm_mean"] = round(float(np.hypot(*(reg.predict(B, labels) - Y).T).mean()), 2)
    return reg, report
