"""`arcell bench detect`: detector inference speed on CPU, and the detector studies of issue 7.

Modes (several may be given; the default is --speed):

- ``--speed``: frames per second of ``Detector.detect`` (CenterNet 300x300 + azimuth classifier + Eq 2.4)
  on pre-rendered 320x240 synthetic scenes and on 640x480 frames, with ``--threads`` torch threads
  (default 1); the tray detector's ``locate`` too when ``--tray-ckpt`` is given. Target >= 15 FPS.
- ``--table-2-10``: the Original / BS / BS+HM+EQ / Mixed comparison (dissertation Table 2.10) on
  synthetic frames: an "Original" set rendered on a green collection backdrop, adapted to the work
  scene with arcell.perception.adaptation's kernels (background substitution by alpha matting onto a
  work-scene background, CLAHE + histogram matching in each object box), one model trained per set
  for ``--minutes`` on the fixed set, all evaluated on the same held-out work-scene test set (unseen
  poses, clutter with occlusion, the 'test' light).
- ``--tray PRODUCT``: train (or load from --cache) the tray detector of a product and measure its
  detection rate and location error on held-out presentations as the executor makes them.

Writes JSON to --out (default runs/bench_detect).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ADAPT_SETS = ("Original", "BS", "BS+HM+EQ", "Mixed")
GREEN = (0.2, 0.65, 0.25)  # collection backdrop (chroma-key green of perception.adaptation.ChromaKey)


def _frames(n: int, seed: int, width: int, height: int) -> list[np.ndarray]:
    from arcell.learning.synth import SceneConfig, SynthScene

    scene = SynthScene(SceneConfig(width=width, height=height, light="test"), seed)
    try:
        return [scene.sample()[0] for _ in range(n)]
    finally:
        scene.close()


def speed(ckpt: str | None, frames: int, threads: int, tray_ckpt: str | None) -> dict:
    import torch

    from arcell.learning.infer import Detector
    from arcell.learning.train import save_untrained

    torch.set_num_threads(threads)
    tmp = None
    if ckpt is None or not Path(ckpt).is_file():
        import tempfile

        from arcell.learning.synth import CLASSES

        tmp = Path(tempfile.mkdtemp()) / "untrained.pt"
        save_untrained(tmp, list(CLASSES), width=16, orientation_width=16)
        ckpt = str(tmp)
    det = Detector.load(ckpt)
    out = {"checkpoint": ckpt if tmp is None else "untrained default-size model (no checkpoint given)",
           "threads": threads, "frames": frames}
    for w, h in ((320, 240), (640, 480)):
        imgs = _frames(frames, 7, w, h)
        det.detect(imgs[0])  # warm-up
        n_det = 0
        t, c = time.perf_counter(), time.process_time()
        for img in imgs:
            n_det += len(det.detect(img, score_threshold=0.5))
        dt = (time.perf_counter() - t) / len(imgs)
        dc = (time.process_time() - c) / len(imgs)  # CPU time: what the frame costs on an idle core
        t = time.perf_counter()
        with torch.no_grad():
            from arcell.learning.models import to_tensor

            x = to_tensor(np.zeros((1, 300, 300, 3), np.uint8))
            for _ in range(len(imgs)):
                det.net(x)
        dn = (time.perf_counter() - t) / len(imgs)
        out[f"{w}x{h}"] = {"fps": 1.0 / dt, "ms_per_frame": 1000 * dt, "cpu_ms_per_frame": 1000 * dc,
                           "fps_cpu": 1.0 / max(dc, 1e-9), "detections_per_frame": n_det / len(imgs),
                           "network_only_ms": 1000 * dn}
    if tray_ckpt:
        from arcell.learning import tray
        rgb, K, T, z = tray.overhead_frame()
        tray.locate(tray_ckpt, rgb, K, T, z)
        t, c = time.perf_counter(), time.process_time()
        for _ in range(frames):
            tray.locate(tray_ckpt, rgb, K, T, z, threads=threads)
        dt = (time.perf_counter() - t) / frames
        dc = (time.process_time() - c) / frames
        out["tray_locate_640x480"] = {"fps": 1.0 / dt, "ms_per_frame": 1000 * dt, "cpu_ms_per_frame": 1000 * dc,
                                      "fps_cpu": 1.0 / max(dc, 1e-9)}
    return out


# ----------------------------------------------------------------------------- Table 2.10
def _write_set(out: Path, images: list[np.ndarray], anns: list[list[dict]], classes: list[str]) -> Path:
    import cv2

    (out / "images").mkdir(parents=True, exist_ok=True)
    cat_id = {c: i + 1 for i, c in enumerate(classes)}
    imgs, coco_anns = [], []
    for i, (rgb, objs) in enumerate(zip(images, anns)):
        fn = f"images/{i:06d}.png"
        cv2.imwrite(str(out / fn), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        imgs.append({"id": i + 1, "file_name": fn, "width": rgb.shape[1], "height": rgb.shape[0]})
        for o in objs:
            x0, y0, x1, y1 = o["bbox"]
            coco_anns.append({"id": len(coco_anns) + 1, "image_id": i + 1, "category_id": cat_id[o["label"]],
                              "bbox": [x0, y0, x1 - x0, y1 - y0], "area": float((x1 - x0) * (y1 - y0)), "iscrowd": 0,
                              "azimuth": o["azimuth"], "position": [1000 * o["position"][0], 1000 * o["position"][1]]})
    path = out / "annotations.json"
    path.write_text(json.dumps({"info": {"position_unit": "mm", "azimuth_unit": "deg"}, "images": imgs,
                                "annotations": coco_anns,
                                "categories": [{"id": i + 1, "name": c} for i, c in enumerate(classes)]}))
    return out


def adapted_sets(root: Path, n: int, seed: int) -> dict[str, Path]:
    """Render the Original set (green backdrop, train light) and adapt it to the work scene."""
    from arcell.learning.synth import CLASSES, SceneConfig, SynthScene
    from arcell.perception import adaptation as ad

    classes = list(CLASSES)
    paths = {m: root / m.replace("+", "_") for m in ADAPT_SETS}
    if all((p / "annotations.json").is_file() for p in paths.values()):
        return paths
    work = SynthScene(SceneConfig(light="train"), seed + 1)
    try:
        background = work.background()
        crops: dict[str, list[np.ndarray]] = {}
        for _ in range(8):
            rgb, objs = work.sample()
            for o in objs:
                x0, y0, x1, y1 = (int(v) for v in o["bbox"])
                if (x1 - x0) * (y1 - y0) > 200:
                    crops.setdefault(o["label"], []).append(rgb[y0:y1, x0:x1].reshape(-1, 3))
    finally:
        work.close()
    # HM reference per object: its box crops in the work scene (the same object captured there, Table 2.7)
    refs = {lab: np.concatenate(c)[None] for lab, c in crops.items()}
    pooled = np.concatenate([r[0] for r in refs.values()])[None]
    src = SynthScene(SceneConfig(light="train", table_rgb=GREEN), seed)
    rng = np.random.default_rng(seed)
    sets: dict[str, list] = {m: [] for m in ADAPT_SETS}
    all_anns = []
    try:
        for _ in range(n):
            rgb, objs = src.sample()
            seg = src.last_seg
            region = (seg >= 0) & ~np.isin(seg, list(src.scene_bodies()))
            region &= ad.chroma_foreground(rgb) | ~np.isin(seg, list(src.scene_bodies()))
            alpha = ad.alpha_matte(rgb, ad.trimap(region))
            bs = ad.blend(rgb, alpha, background)
            hm = bs.copy()
            for o in objs:
                x0, y0, x1, y1 = (int(round(v)) for v in o["bbox"])
                if x1 > x0 and y1 > y0:
                    hm[y0:y1, x0:x1] = ad.histogram_match(ad.clahe(hm[y0:y1, x0:x1]),
                                                               refs.get(o["label"], pooled))
            sets["Original"].append(rgb)
            sets["BS"].append(bs)
            sets["BS+HM+EQ"].append(hm)
            sets["Mixed"].append((rgb, bs, hm)[int(rng.integers(3))])
            all_anns.append(objs)
    finally:
        src.close()
    for m in ADAPT_SETS:
        _write_set(paths[m], sets[m], all_anns, classes)
    return paths


def _train_cfg(minutes: float, steps: int, width: int, threads: int, seed: int):
    from arcell.learning.train import TrainConfig

    return TrainConfig(minutes=0.0 if steps else minutes, max_steps=steps, width=width, orientation_width=width,
                       batch=8, orientation_batch=16, threads=threads, device="cpu", seed=seed)


def table_2_10(out: Path, n: int, minutes: float, test: str, threads: int, seed: int, steps: int = 0,
               width: int = 16) -> dict:
    from arcell.learning.data import CocoDataset, resolve_dataset
    from arcell.learning.eval import evaluate
    from arcell.learning.infer import Detector
    from arcell.learning.train import train

    t0 = time.perf_counter()
    paths = adapted_sets(out / "adapt_sets", n, seed)
    gen_s = time.perf_counter() - t0
    test_ds = CocoDataset(resolve_dataset(test))
    res = {"train_images": n, "minutes_per_model": minutes if not steps else None, "steps_per_model": steps or None,
           "width": width, "test": test, "generation_s": gen_s, "sets": {}}
    for m, path in paths.items():
        ck = out / f"table_2_10_{m.replace('+', '_')}.pt"
        if not ck.is_file():
            train(path, ck, _train_cfg(minutes, steps, width, threads, seed))
        met = evaluate(Detector.load(ck), test_ds, out / f"eval_{m.replace('+', '_')}")
        res["sets"][m] = {"f": {c: v["f"] for c, v in met["per_class"].items()}, "mean_f": met["mean"]["f"],
                          "AP": met["coco"]["AP"], "AP50": met["coco"]["AP50"]}
        print(f"{m:10s} mean F {100 * met['mean']['f']:.1f}  AP {100 * met['coco']['AP']:.1f}", flush=True)
    return res


def format_2_10(res: dict) -> str:
    sets = res["sets"]
    classes = list(next(iter(sets.values()))["f"])
    lines = ["F-measure [%] at IoU 0.5 / conf 0.5 (Table 2.10 layout)",
             f"{'set':10s} " + " ".join(f"{c:>6s}" for c in classes) + "   mean    AP"]
    for m, r in sets.items():
        lines.append(f"{m:10s} " + " ".join(f"{100 * r['f'][c]:6.1f}" for c in classes)
                     + f"  {100 * r['mean_f']:5.1f} {100 * r['AP']:5.1f}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- auto vs ground-truth labels
def label_sets(root: Path, n_train: int, n_test: int, seed: int) -> dict[str, Path]:
    """Overhead frames of the six objects on marker pedestals (perception.accuracy's scene), pedestals
    masked by the annotator: one COCO set with the annotator's labels (automatic annotation), one with
    the simulator's labels (mask boxes, true azimuth and position) on the same images, and a test set."""
    import math

    from arcell.perception.accuracy import OVERHEAD_EYE, _spread_cells, mask_box
    from arcell.perception.annotator import Annotator, AnnotatorParams
    from arcell.perception.objects import load_db
    from sim.cameras import CameraModel, look_at
    from sim.pedestal import PedestalScene

    paths = {k: root / k for k in ("auto", "sim_gt", "test")}
    if all((p / "annotations.json").is_file() for p in paths.values()):
        return paths
    db = load_db()
    cam = CameraModel(640, 480, 554.0, 554.0, 320.0, 240.0)
    T_wc = look_at(OVERHEAD_EYE, (OVERHEAD_EYE[0], OVERHEAD_EYE[1], 0.0), up=(1.0, 0.0, 0.0))
    ann = Annotator(db, cam, AnnotatorParams(method="multi", mask_mode="background"))
    scene = PedestalScene(renderer="egl")
    grid = [(0.25 + 0.12 * i, -0.42 + 0.12 * j) for i in range(3) for j in range(8)]
    rng = np.random.default_rng(seed)
    out: dict[str, tuple[list, list]] = {k: ([], []) for k in paths}
    stats = {"objects": 0, "annotated": 0, "iou_sum": 0.0}
    try:
        bg, _, _ = scene.render(cam, T_wc)
        for f in range(n_train + n_test):
            objs = [db.get(lb) for lb in rng.permutation(db.labels)[:6]]
            cells = _spread_cells(rng, grid, len(objs), 2 * max(o.pedestal.radius for o in objs) + 0.005)
            objs = objs[:len(cells)]
            yaws = [float(rng.uniform(0, 360)) for _ in objs]
            placed = [scene.place(o, x, y, yaw, db.dictionary) for o, (x, y), yaw in zip(objs, cells, yaws)]
            rgb, seg, _ = scene.render(cam, T_wc)
            res = ann.annotate(rgb, camera_in_table=T_wc, background=bg)
            found = res.by_label()
            gt, auto = [], []
            for o, b, (x, y), yaw in zip(objs, placed, cells, yaws):
                box = mask_box(seg == b.object)
                if box is None:
                    continue
                gt.append({"label": o.label, "bbox": list(box), "azimuth": yaw % 360.0, "position": [x, y]})
                a = found.get(o.label)
                stats["objects"] += 1
                if a is not None:
                    stats["annotated"] += 1
                    from arcell.perception.accuracy import iou

                    stats["iou_sum"] += iou(a.bbox, box)
                    pos = a.table_position_mm or (math.nan, math.nan)
                    auto.append({"label": o.label, "bbox": list(a.bbox), "azimuth": float(a.azimuth_deg),
                                 "position": [pos[0] / 1000.0, pos[1] / 1000.0]})
            sets = ("auto", "sim_gt") if f < n_train else ("test",)
            for k in sets:
                out[k][0].append(res.masked)
                out[k][1].append(auto if k == "auto" else gt)
            scene.clear()
    finally:
        scene.close()
    for k, (imgs, anns) in out.items():
        _write_set(paths[k], imgs, anns, list(db.labels))
    (root / "annotation_stats.json").write_text(json.dumps(
        {**stats, "mean_iou": stats["iou_sum"] / max(stats["annotated"], 1),
         "annotated_share": stats["annotated"] / max(stats["objects"], 1)}, indent=1))
    return paths


def labels_study(out: Path, n_train: int, n_test: int, minutes: float, threads: int, seed: int, steps: int = 0,
                 width: int = 16) -> dict:
    from arcell.learning.data import CocoDataset
    from arcell.learning.eval import evaluate
    from arcell.learning.infer import Detector
    from arcell.learning.train import train

    t0 = time.perf_counter()
    paths = label_sets(out / "label_sets", n_train, n_test, seed)
    res = {"train_images": n_train, "test_images": n_test, "minutes_per_model": minutes if not steps else None,
           "steps_per_model": steps or None, "width": width,
           "generation_s": time.perf_counter() - t0,
           "annotation": json.loads((out / "label_sets" / "annotation_stats.json").read_text()), "models": {}}
    test = CocoDataset(paths["test"])
    for k in ("auto", "sim_gt"):
        ck = out / f"labels_{k}.pt"
        if not ck.is_file():
            train(paths[k], ck, _train_cfg(minutes, steps, width, threads, seed))
        m = evaluate(Detector.load(ck), test, out / f"eval_labels_{k}")
        res["models"][k] = {"f": {c: v["f"] for c, v in m["per_class"].items()}, "mean_f": m["mean"]["f"],
                            "AP": m["coco"]["AP"], "orientation_accuracy": m["orientation_accuracy"],
                            "position_error_mm": m["position_error_mm"]}
        print(f"labels {k:7s} mean F {100 * m['mean']['f']:.1f}  AP {100 * m['coco']['AP']:.1f}", flush=True)
    return res


# ----------------------------------------------------------------------------- tray
def tray_bench(product_name: str, cache: Path, budget_s: float, n: int) -> dict:
    from arcell.learning import tray
    from arcell.products.registry import builtin_product

    product = builtin_product(product_name)
    t = time.perf_counter()
    ck = tray.ensure_tray_detector(product, cache, budget_s=budget_s)
    took = time.perf_counter() - t
    model = tray.load_tray(ck)
    res = {"product": product_name, "parts": len(product.ids), "checkpoint": str(ck), "wall_s": took,
           "train": {k: model.meta[k] for k in ("frames", "steps", "render_s", "seconds")}}
    res["nominal_centre_height"] = tray.evaluate_tray(ck, product, n=n)
    res["known_centre_z"] = tray.evaluate_tray(ck, product, n=n, use_centre_z=True)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench detect", description=__doc__.split("\n")[0])
    ap.add_argument("--speed", action="store_true", help="inference FPS (the default mode)")
    ap.add_argument("--checkpoint", default="runs/detector.pt", help="detector for --speed (untrained if missing)")
    ap.add_argument("--tray-ckpt", default=None, help="also time tray.locate with this checkpoint")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--table-2-10", action="store_true", help="Original / BS / BS+HM+EQ / Mixed comparison")
    ap.add_argument("--images", type=int, default=300, help="training images per Table 2.10 set")
    ap.add_argument("--minutes", type=float, default=3.0, help="training minutes per study model")
    ap.add_argument("--steps", type=int, default=0, help="training steps per study model (instead of --minutes: "
                                                          "the same work for each model on a contended CPU)")
    ap.add_argument("--width", type=int, default=16, help="detector width of the study models")
    ap.add_argument("--test", default="sim:150:1000:test", help="held-out work-scene test set")
    ap.add_argument("--labels", action="store_true", help="automatic annotation vs sim ground-truth labels")
    ap.add_argument("--label-images", type=int, default=120, help="training frames of the --labels study")
    ap.add_argument("--tray", nargs="*", default=None, metavar="PRODUCT", help="tray detector study of products")
    ap.add_argument("--tray-budget", type=float, default=240.0)
    ap.add_argument("--tray-n", type=int, default=66, help="held-out presentations per product")
    ap.add_argument("--cache", type=Path, default=Path("runs/tray_detectors"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_detect"))
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if not (a.table_2_10 or a.labels or a.tray is not None):
        a.speed = True
    if a.speed:
        r = speed(a.checkpoint, a.frames, a.threads, a.tray_ckpt)
        (a.out / "speed.json").write_text(json.dumps(r, indent=1))
        for k in ("320x240", "640x480"):
            print(f"detect {k}: {r[k]['fps']:.1f} FPS wall ({r[k]['ms_per_frame']:.1f} ms), {r[k]['fps_cpu']:.1f} FPS "
                  f"of CPU time ({r[k]['cpu_ms_per_frame']:.1f} ms), {r[k]['detections_per_frame']:.1f} detections/frame, "
                  f"{a.threads} thread(s)  [target >= 15 FPS]")
        if "tray_locate_640x480" in r:
            t = r["tray_locate_640x480"]
            print(f"tray locate 640x480: {t['fps']:.1f} FPS wall, {t['fps_cpu']:.1f} FPS of CPU time")
    if a.table_2_10:
        r = table_2_10(a.out, a.images, a.minutes, a.test, a.threads, a.seed, a.steps, a.width)
        (a.out / "table_2_10.json").write_text(json.dumps(r, indent=1))
        print(format_2_10(r))
    if a.labels:
        r = labels_study(a.out, a.label_images, max(20, a.label_images // 4), a.minutes, a.threads, a.seed,
                         a.steps, a.width)
        (a.out / "labels.json").write_text(json.dumps(r, indent=1))
        print(f"annotator on the training frames: {100 * r['annotation']['annotated_share']:.1f} % of the objects "
              f"annotated, mean IoU {r['annotation']['mean_iou']:.3f} with the sim's boxes")
    if a.tray is not None:
        for name in a.tray or ["case_study_1", "belt_drive"]:
            r = tray_bench(name, a.cache, a.tray_budget, a.tray_n)
            (a.out / f"tray_{name}.json").write_text(json.dumps(r, indent=1))
            for k in ("nominal_centre_height", "known_centre_z"):
                e = r[k]
                print(f"tray {name} ({r['parts']} parts, trained {r['train']['seconds']:.0f} s) [{k}]: detected "
                      f"{e['found']}/{e['n']}, error mean {e['err_mm_mean']:.1f} mm, median "
                      f"{e['err_mm_median']:.1f}, p95 {e['err_mm_p95']:.1f}")
    return 0
