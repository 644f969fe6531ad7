"""Annotation accuracy against the simulator's ground truth (dissertation Table 2.4, issue targets).

Metrics per annotated object: IoU of the annotated box with the box of the object's true visible
mask, azimuth error, 2-D table position error, and for the masked image the pedestal and marker
pixels left unmasked. ``evaluate`` renders scenes in ``sim.pedestal.PedestalScene`` and compares
the multi-marker method with the single-marker one on the same frames.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

log = logging.getLogger(__name__)


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    """(x0, y0, x1, y1) pixel box (exclusive max) of a boolean mask, None when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def iou(a, b) -> float:
    """IoU of two (x0, y0, x1, y1) boxes."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / ua) if ua > 0 else 0.0


def angle_error_deg(a: float, b: float) -> float:
    """Smallest absolute difference of two angles in degrees."""
    d = (a - b + 180.0) % 360.0 - 180.0
    return abs(d)


@dataclass
class Sample:
    """One object in one frame, compared with the truth (None fields: not annotated)."""

    label: str
    method: str
    condition: str
    found: bool
    iou: float | None = None
    azimuth_error_deg: float | None = None
    position_error_mm: float | None = None
    bin_correct: bool | None = None
    pedestal_px_left: int | None = None
    marker_px_left: int | None = None
    markers_after_mask: int | None = None
    ms: float | None = None


@dataclass
class Report:
    samples: list[Sample] = field(default_factory=list)
    frame_ms: list[float] = field(default_factory=list)

    def select(self, method: str, condition: str = "full") -> list[Sample]:
        return [s for s in self.samples if s.method == method and s.condition == condition]

    def summary(self, method: str, condition: str = "full") -> dict:
        ss = self.select(method, condition)
        found = [s for s in ss if s.found]

        def stat(name, fn=np.mean):
            vals = [getattr(s, name) for s in found if getattr(s, name) is not None]
            return float(fn(vals)) if vals else float("nan")

        return {
            "method": method, "condition": condition, "objects": len(ss),
            "detection_rate": len(found) / len(ss) if ss else float("nan"),
            "iou_mean": stat("iou"), "iou_min": stat("iou", np.min),
            "azimuth_error_mean_deg": stat("azimuth_error_deg"),
            "azimuth_error_var_deg": stat("azimuth_error_deg", np.var),
            "azimuth_bin_accuracy": stat("bin_correct"),
            "position_error_mean_mm": stat("position_error_mm"),
            "position_error_var_mm": stat("position_error_mm", np.var),
            "position_error_max_mm": stat("position_error_mm", np.max),
            "pedestal_px_left_max": stat("pedestal_px_left", np.max),
            "marker_px_left_total": stat("marker_px_left", np.sum),
            "markers_detected_after_mask": stat("markers_after_mask", np.sum),
            "annotate_ms_mean": stat("ms"),
        }


def occlude_markers(rgb: np.ndarray, quads_px: list[np.ndarray], colour=(110, 115, 120)) -> np.ndarray:
    """A copy of ``rgb`` with the given marker quads ((4, 2) px each, grown a little) painted over."""
    out = rgb.copy()
    for q in quads_px:
        c = q.mean(0)
        cv2.fillConvexPoly(out, np.round(c + (q - c) * 1.15).astype(np.int32), colour)
    return out


def default_views(rng: np.random.Generator, n: int) -> list[tuple[float, float, float]]:
    """(distance m, elevation deg, azimuth deg) of hand-eye-like viewpoints around an object."""
    return [(float(rng.uniform(0.45, 0.70)), float(rng.uniform(40.0, 85.0)), float(rng.uniform(0, 360)))
            for _ in range(n)]


OVERHEAD_EYE = (0.5, 0.0, 1.3)  # the cell's default overhead camera (sim/params.py)


def _spread_cells(rng, grid, k: int, min_dist: float) -> list[tuple[float, float]]:
    """k grid cells at least ``min_dist`` apart (pedestals must not overlap), random order."""
    order = rng.permutation(len(grid))
    out: list[tuple[float, float]] = []
    for i in order:
        c = grid[int(i)]
        if all(math.dist(c, o) >= min_dist for o in out):
            out.append(c)
        if len(out) == k:
            break
    return out


def evaluate(db, n_frames: int = 24, seed: int = 0, labels: list[str] | None = None, renderer: str = "egl",
             intrinsics=None, occlude_half: bool = True, methods=("multi", "single"),
             cache_dir=None, debug_dir=None, views: str = "hand_eye", meshes: dict | None = None) -> Report:
    """Render ``n_frames`` frames, annotate them and compare with the truth.

    views : 'hand_eye' (one object per frame, a camera 0.45-0.70 m away at 40-85° elevation) or
        'overhead' (the cell's fixed overhead camera 1.3 m above the table, up to six objects per frame)
    meshes : label -> trimesh of the true object (product parts); others render their approximate shape
    Objects stand on the table's 3 x 8 grid at 8 azimuths (±10°). Conditions: 'full' and
    'half_occluded' (every other visible marker of each object painted over in the image).
    """
    from arcell.perception.annotator import Annotator, AnnotatorParams
    from sim.cameras import CameraModel, look_at
    from sim.pedestal import PedestalScene, orbit_camera

    if views not in ("hand_eye", "overhead"):
        raise ValueError("views must be 'hand_eye' or 'overhead'")
    rng = np.random.default_rng(seed)
    if intrinsics is None:
        intrinsics = CameraModel(640, 480, 615.0, 615.0, 320.0, 240.0) if views == "hand_eye" else \
            CameraModel(640, 480, 554.0, 554.0, 320.0, 240.0)
    cam = intrinsics
    labels = labels or db.labels
    scene = PedestalScene(renderer=renderer, cache_dir=cache_dir)
    annotators = {m: Annotator(db, cam, AnnotatorParams(method=m, mask_mode="background")) for m in methods}
    detector = annotators[methods[0]]._detector
    report = Report()
    grid = [(0.25 + 0.12 * i, -0.42 + 0.12 * j) for i in range(3) for j in range(8)]
    try:
        for f in range(n_frames):
            if views == "hand_eye":
                objs = [db.get(labels[f % len(labels)])]
                cells = [grid[int(rng.integers(len(grid)))]]
            else:
                objs = [db.get(lb) for lb in rng.permutation(labels)[:6]]
                min_d = 2 * max(o.pedestal.radius for o in objs) + 0.005
                cells = _spread_cells(rng, grid, len(objs), min_d)
                objs = objs[:len(cells)]
            yaws = [45.0 * int(rng.integers(8)) + float(rng.uniform(-10, 10)) for _ in objs]
            if views == "hand_eye":
                dist, elev, azim = default_views(rng, 1)[0]
                T_wc = orbit_camera([cells[0][0], cells[0][1], objs[0].height * 0.4], dist, elev, azim)
            else:
                T_wc = look_at(OVERHEAD_EYE, (OVERHEAD_EYE[0], OVERHEAD_EYE[1], 0.0), up=(1.0, 0.0, 0.0))
            bg, _, _ = scene.render(cam, T_wc)
            placed = [scene.place(o, x, y, yaw, db.dictionary, mesh=(meshes or {}).get(o.label))
                      for o, (x, y), yaw in zip(objs, cells, yaws)]
            rgb, seg, _ = scene.render(cam, T_wc)
            dark = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) < 110
            conditions = {"full": rgb}
            if occlude_half:
                det = detector.detectMarkers(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))[1]
                seen_all = {int(i) for i in (det.ravel() if det is not None else [])}
                hide = []
                for o, b in zip(objs, placed):
                    T_wp = b.pose @ o.pedestal_in_object()
                    corners_w = o.pedestal.all_corners() @ T_wp[:3, :3].T + T_wp[:3, 3]
                    seen = sorted(seen_all & set(o.marker_ids))
                    hide += [cam.project(T_wc, corners_w[o.marker_ids.index(m)]) for m in seen[::2]]
                conditions["half_occluded"] = occlude_markers(rgb, hide)
            for cond, img in conditions.items():
                for m, ann in annotators.items():
                    t0 = time.perf_counter()
                    res = ann.annotate(img, camera_in_table=T_wc, background=bg)
                    ms = (time.perf_counter() - t0) * 1000
                    report.frame_ms.append(ms)
                    after = detector.detectMarkers(cv2.cvtColor(res.masked, cv2.COLOR_RGB2GRAY))[1]
                    after_ids = [] if after is None else [int(i) for i in after.ravel()]
                    found = res.by_label()
                    for o, b, (x, y), yaw in zip(objs, placed, cells, yaws):
                        a = found.get(o.label)
                        truth_box = mask_box(seg == b.object)
                        if a is None or truth_box is None:
                            report.samples.append(Sample(o.label, m, cond, False, ms=ms))
                            continue
                        pos_err = math.hypot(a.table_position_mm[0] - x * 1000, a.table_position_mm[1] - y * 1000)
                        left = (seg == b.pedestal) & ~res.mask
                        if debug_dir is not None and (left & dark).any() and m == "multi":
                            vis = img.copy()
                            vis[res.mask] //= 2
                            vis[left] = (255, 0, 0)
                            cv2.imwrite(f"{debug_dir}/left_{f:03d}_{cond}_{o.label}.png", vis[:, :, ::-1])
                        report.samples.append(Sample(
                            o.label, m, cond, True, iou(a.bbox, truth_box),
                            angle_error_deg(a.azimuth_deg, yaw % 360), pos_err,
                            a.azimuth_bin == int(round((yaw % 360) / 45.0)) % 8,
                            int(left.sum()), int((left & dark).sum()),
                            sum(1 for i in after_ids if i in o.marker_ids), ms))
            scene.clear()
    finally:
        scene.close()
    return report
