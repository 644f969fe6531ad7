"""`arcell bench annotate`: annotation accuracy against the sim's ground truth, and speed per 640x480 frame.

Accuracy (dissertation Table 2.4 layout, multi-marker vs single-marker, full vs half the markers
occluded) on hand-eye-like views (one object per frame) and on the cell's overhead camera (six
objects per frame). Speed: the annotator alone on pre-rendered frames (rendering excluded),
wall-clock and CPU time per frame. Targets: IoU >= 0.90, azimuth error < 2°, position error < 3 mm,
no marker pixel left, <= 10 ms per frame.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

TABLE_2_4 = {"single": {"position_mm": 32.0, "orientation_deg": 2.7, "detection_rate": 0.80},
             "multi": {"position_mm": 55.0, "orientation_deg": 2.9, "detection_rate": 1.00}}


def _accuracy(db, views: str, frames: int, seed: int, renderer: str, labels=None, meshes=None) -> dict:
    from arcell.perception.accuracy import evaluate

    t0 = time.perf_counter()
    rep = evaluate(db, n_frames=frames, seed=seed, renderer=renderer, views=views, labels=labels, meshes=meshes,
                   methods=("multi", "single") if meshes is None else ("multi",))
    took = time.perf_counter() - t0
    out = {f"{m}/{c}": rep.summary(m, c) for m in ("multi", "single") for c in ("full", "half_occluded")
           if rep.select(m, c)}
    out["_wall_s"] = took
    return out


def _speed(db, repeats: int, renderer: str) -> dict:
    """ms per frame of Annotator.annotate on pre-rendered 640x480 frames (median, p95, CPU)."""
    from arcell.perception.accuracy import OVERHEAD_EYE
    from arcell.perception.annotator import Annotator, AnnotatorParams
    from sim.cameras import CameraModel, look_at
    from sim.pedestal import PedestalScene, orbit_camera

    scene = PedestalScene(renderer=renderer)
    try:
        he = CameraModel(640, 480, 615.0, 615.0, 320.0, 240.0)
        T_he = orbit_camera([0.3, 0.0, 0.08], 0.55, 60.0, 200.0)
        oh = CameraModel(640, 480, 554.0, 554.0, 320.0, 240.0)
        T_oh = look_at(OVERHEAD_EYE, (OVERHEAD_EYE[0], OVERHEAD_EYE[1], 0.0), up=(1.0, 0.0, 0.0))
        bg_he, _, _ = scene.render(he, T_he)
        bg_oh, _, _ = scene.render(oh, T_oh)
        empty = bg_he.copy()
        scene.place(db.get("PB-A"), 0.3, 0.0, 30.0, db.dictionary)
        rgb_he, _, _ = scene.render(he, T_he)
        scene.clear()
        for i, lb in enumerate(db.labels):
            scene.place(db.get(lb), 0.35 + 0.27 * (i % 2), -0.35 + 0.27 * (i // 2), 30.0 * i, db.dictionary)
        rgb_oh, _, _ = scene.render(oh, T_oh)
    finally:
        scene.close()
    cases = {
        "hand_eye, 1 object": (he, T_he, rgb_he, bg_he, "multi"),
        "overhead, 6 objects": (oh, T_oh, rgb_oh, bg_oh, "multi"),
        "hand_eye, 1 object, single-marker": (he, T_he, rgb_he, bg_he, "single"),
        "no markers": (he, T_he, empty, bg_he, "multi"),
    }
    out = {}
    for name, (cam, T, rgb, bg, method) in cases.items():
        ann = Annotator(db, cam, AnnotatorParams(method=method), camera_in_table=T, background=bg)
        ann.annotate(rgb)  # warm-up
        wall, cpu = [], []
        for _ in range(repeats):
            w0, c0 = time.perf_counter(), time.process_time()
            res = ann.annotate(rgb)
            wall.append((time.perf_counter() - w0) * 1000)
            cpu.append((time.process_time() - c0) * 1000)
        out[name] = {"objects": len(res.objects), "markers": res.counts["markers"],
                     "wall_ms_median": float(np.median(wall)), "wall_ms_p95": float(np.percentile(wall, 95)),
                     "cpu_ms_mean": float(np.mean(cpu))}
    return out


def _fmt(v, nd=2):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def _print_accuracy(title: str, acc: dict) -> None:
    print(f"\n{title}  ({acc['_wall_s']:.1f} s incl. rendering)")
    print(f"{'method/condition':26s} {'n':>4s} {'det.rate':>8s} {'IoU mean':>8s} {'IoU min':>7s} "
          f"{'azim err':>8s} {'(var)':>6s} {'bin acc':>7s} {'pos err mm':>10s} {'(var)':>6s} {'max':>6s} "
          f"{'marker px left':>14s}")
    for key, s in acc.items():
        if key.startswith("_"):
            continue
        print(f"{key:26s} {s['objects']:4d} {_fmt(s['detection_rate']):>8s} {_fmt(s['iou_mean'], 3):>8s} "
              f"{_fmt(s['iou_min'], 3):>7s} {_fmt(s['azimuth_error_mean_deg']):>8s} "
              f"{_fmt(s['azimuth_error_var_deg']):>6s} {_fmt(s['azimuth_bin_accuracy']):>7s} "
              f"{_fmt(s['position_error_mean_mm']):>10s} {_fmt(s['position_error_var_mm']):>6s} "
              f"{_fmt(s['position_error_max_mm']):>6s} {_fmt(s['marker_px_left_total'], 0):>14s}")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench annotate", description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48, help="hand-eye frames (one object each)")
    ap.add_argument("--overhead-frames", type=int, default=8, help="overhead frames (six objects each)")
    ap.add_argument("--repeats", type=int, default=100, help="timed annotations per speed case")
    ap.add_argument("--renderer", choices=("egl", "tiny"), default="egl")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--product", default="belt_drive", help="also measure this built-in product's parts ('' = skip)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)

    from arcell.perception.objects import load_db

    db = load_db()
    results = {"hand_eye": _accuracy(db, "hand_eye", args.frames, args.seed, args.renderer)}
    _print_accuracy(f"accuracy, hand-eye views ({args.frames} frames, 1 object each)", results["hand_eye"])
    if args.overhead_frames > 0:
        results["overhead"] = _accuracy(db, "overhead", args.overhead_frames, args.seed + 1, args.renderer)
        _print_accuracy(f"accuracy, overhead camera ({args.overhead_frames} frames, up to 6 objects each)",
                        results["overhead"])
    if args.product:
        from arcell.products import load_product

        prod = load_product(args.product)
        pdb = db.with_product(prod)
        labels = [f"{prod.name}/{p.id}" for p in prod.parts]
        meshes = {f"{prod.name}/{p.id}": p.mesh for p in prod.parts}
        results["product"] = _accuracy(pdb, "hand_eye", len(labels), args.seed + 2, args.renderer, labels, meshes)
        _print_accuracy(f"accuracy, {args.product} parts (one frame each, approximate shapes from the meshes)",
                        results["product"])
    print("\ndissertation Table 2.4 (real camera, motion capture truth): "
          + "; ".join(f"{m}: position {v['position_mm']} mm, orientation {v['orientation_deg']}°, "
                      f"detection {100 * v['detection_rate']:.0f} %" for m, v in TABLE_2_4.items()))

    results["speed"] = _speed(db, args.repeats, args.renderer)
    print("\nannotation speed per 640x480 frame (rendering excluded; shared 2-core machine, other load present)")
    for name, s in results["speed"].items():
        print(f"  {name:36s} {s['objects']} obj {s['markers']:3d} markers  median {s['wall_ms_median']:6.2f} ms  "
              f"p95 {s['wall_ms_p95']:6.2f} ms  cpu {s['cpu_ms_mean']:6.2f} ms")

    he = results["hand_eye"]["multi/full"]
    occ = results["hand_eye"]["multi/half_occluded"]
    checks = {
        "IoU mean >= 0.90 (multi, masked)": he["iou_mean"] >= 0.90,
        "azimuth error mean < 2 deg": he["azimuth_error_mean_deg"] < 2.0,
        "position error mean < 3 mm": he["position_error_mean_mm"] < 3.0,
        "half the markers occluded: all annotated": occ["detection_rate"] == 1.0,
        "no marker pixel left in the training image": he["marker_px_left_total"] == 0,
        "<= 10 ms per frame (hand-eye, median)": results["speed"]["hand_eye, 1 object"]["wall_ms_median"] <= 10.0,
    }
    print("\ntargets:")
    for k, ok in checks.items():
        print(f"  {'PASS' if ok else 'MISS'}  {k}")
    results["targets"] = checks
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0
