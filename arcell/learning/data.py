"""Training data: COCO datasets (pycocotools), augmentation, and an on-line simulator sample source.

A sample is a dict: rgb (h, w, 3) uint8; boxes (n, 4) x0, y0, x1, y1 px; labels (n,) int class index;
azimuth (n,) deg (nan where unknown); position (n, 2) table position in mm (nan where unknown).
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing as mp
import os
import queue
import threading
from pathlib import Path

import cv2
import numpy as np

from arcell.learning.models import CROP_SIZE, INPUT_SIZE, crop_square

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- COCO
def find_annotations(path: str | Path) -> Path:
    """The COCO json of a dataset folder (annotations.json, instances*.json or the only *.json), or the file."""
    p = Path(path)
    if p.is_file():
        return p
    if not p.is_dir():
        raise FileNotFoundError(f"dataset {p} does not exist")
    for name in ("annotations.json", "coco.json", "instances.json"):
        for cand in (p / name, p / "annotations" / name):
            if cand.is_file():
                return cand
    found = sorted(p.glob("*.json")) + sorted(p.glob("annotations/*.json"))
    found = [f for f in found if not f.name.startswith(("eval", "metrics"))]
    if len(found) == 1:
        return found[0]
    raise FileNotFoundError(f"no COCO annotations json in {p} (found {[f.name for f in found]})")


def _position_mm(ann: dict, unit_mm: float) -> tuple[float, float]:
    """Table position of an annotation in mm: 'position_mm', 'position' (dataset unit) or pose[:2, 3]."""
    if "position_mm" in ann:
        v = ann["position_mm"]
        return float(v[0]), float(v[1])
    v = ann.get("position")
    if isinstance(v, dict):
        v = [v.get("x"), v.get("y")]
    if isinstance(v, (list, tuple)) and len(v) >= 2 and v[0] is not None:
        return float(v[0]) * unit_mm, float(v[1]) * unit_mm
    pose = ann.get("pose")
    if isinstance(pose, (list, tuple)) and len(pose) == 4:
        return float(pose[0][3]) * 1000.0, float(pose[1][3]) * 1000.0  # poses are in metres
    return math.nan, math.nan


def _azimuth_deg(ann: dict) -> float:
    """Azimuth in degrees: 'azimuth_deg', 'azimuth' (deg, or a dict with deg/bin) or 'azimuth_bin' (x 45)."""
    for key in ("azimuth_deg", "azimuth"):
        v = ann.get(key)
        if isinstance(v, dict):
            if "deg" in v:
                return float(v["deg"])
            if "bin" in v:
                return float(v["bin"]) * 45.0
        elif v is not None:
            return float(v)
    if ann.get("azimuth_bin") is not None:
        return float(ann["azimuth_bin"]) * 45.0
    return math.nan


class CocoDataset:
    """A COCO detection dataset read with pycocotools; classes are the category names in id order.

    Extra per-annotation fields (position, azimuth, pose) are read when present.
    """

    def __init__(self, path: str | Path, classes: list[str] | None = None):
        from pycocotools.coco import COCO

        self.json_path = find_annotations(path)
        self.root = self.json_path.parent
        try:
            import contextlib
            import io

            with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints progress
                self.coco = COCO(str(self.json_path))
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"{self.json_path}: not a COCO detection file: {exc}") from None
        cats = sorted(self.coco.loadCats(self.coco.getCatIds()), key=lambda c: c["id"])
        self.category_names = [c["name"] for c in cats]
        self.classes = list(classes) if classes is not None else self.category_names
        self.cat_to_index = {c["id"]: self.classes.index(c["name"]) for c in cats if c["name"] in self.classes}
        self.index_to_cat = {v: k for k, v in self.cat_to_index.items()}
        info = self.coco.dataset.get("info") or {}
        # arcell.recording.coco writes 'position' in mm; a dataset may say otherwise in info.
        unit = str(info.get("position_unit", "mm")).lower()
        self.unit_mm = {"m": 1000.0, "mm": 1.0, "cm": 10.0}.get(unit, 1.0)
        self.image_ids = sorted(self.coco.getImgIds())
        if not self.image_ids:
            raise ValueError(f"{self.json_path}: dataset has no images")

    def __len__(self) -> int:
        return len(self.image_ids)

    def image_path(self, image_id: int) -> Path:
        fn = self.coco.loadImgs([image_id])[0]["file_name"]
        for cand in (self.root / fn, self.root / "images" / fn, self.root.parent / fn):
            if cand.is_file():
                return cand
        raise FileNotFoundError(f"image {fn} of {self.json_path} not found")

    def annotations(self, image_id: int) -> dict:
        anns = self.coco.loadAnns(self.coco.getAnnIds(imgIds=[image_id], iscrowd=None))
        anns = [a for a in anns if a["category_id"] in self.cat_to_index and not a.get("iscrowd", 0)]
        boxes = np.array([[a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]]
                          for a in anns], np.float64).reshape(-1, 4)
        return {
            "boxes": boxes,
            "labels": np.array([self.cat_to_index[a["category_id"]] for a in anns], np.int64),
            "azimuth": np.array([_azimuth_deg(a) for a in anns], np.float64),
            "position": np.array([_position_mm(a, self.unit_mm) for a in anns], np.float64).reshape(-1, 2),
        }

    def __getitem__(self, i: int) -> dict:
        image_id = self.image_ids[i]
        bgr = cv2.imread(str(self.image_path(image_id)), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot read image {self.image_path(image_id)}")
        return {"rgb": cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), "image_id": image_id, **self.annotations(image_id)}


def sim_sample(rgb: np.ndarray, anns: list[dict], classes: list[str]) -> dict:
    """A synth.SynthScene sample -> the sample dict (classes not trained are dropped)."""
    keep = [a for a in anns if a["label"] in classes]
    return {
        "rgb": rgb,
        "boxes": np.array([a["bbox"] for a in keep], np.float64).reshape(-1, 4),
        "labels": np.array([classes.index(a["label"]) for a in keep], np.int64),
        "azimuth": np.array([a["azimuth"] for a in keep], np.float64),
        "position": np.array([[a["position"][0] * 1000.0, a["position"][1] * 1000.0] for a in keep],
                             np.float64).reshape(-1, 2),
    }


# ----------------------------------------------------------------------------- augmentation
def color_jitter(rgb: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """Brightness, contrast, per-channel gain (white balance), saturation, noise, sometimes blur."""
    img = rgb.astype(np.float32)
    gain = 1.0 + strength * rng.uniform(-0.15, 0.15, size=3)
    img *= gain * (1.0 + strength * rng.uniform(-0.3, 0.3))
    mean = img.mean()
    img = (img - mean) * (1.0 + strength * rng.uniform(-0.3, 0.3)) + mean
    gray = img.mean(axis=2, keepdims=True)
    img = gray + (img - gray) * (1.0 + strength * rng.uniform(-0.4, 0.4))
    if rng.random() < 0.5:
        img += rng.normal(0, strength * rng.uniform(0, 6), size=img.shape).astype(np.float32)
    out = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.2 * strength:
        out = cv2.GaussianBlur(out, (3, 3), 0)
    return out


def to_input(sample: dict, rng: np.random.Generator | None = None, size: int = INPUT_SIZE,
             min_keep: float = 0.4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize (squash, as SSD300 does) to size x size; with rng also a random crop/zoom-out and colour jitter.

    Returns image (size, size, 3) uint8, boxes (m, 4) in input px, labels (m,).
    """
    rgb, boxes, labels = sample["rgb"], np.asarray(sample["boxes"], np.float64).reshape(-1, 4), sample["labels"]
    h, w = rgb.shape[:2]
    x0, y0, cw, ch = 0.0, 0.0, float(w), float(h)
    if rng is not None:
        s = rng.uniform(0.6, 1.15)
        cw, ch = w * s * rng.uniform(0.9, 1.1), h * s * rng.uniform(0.9, 1.1)
        x0, y0 = rng.uniform(min(0.0, w - cw), max(0.0, w - cw)), rng.uniform(min(0.0, h - ch), max(0.0, h - ch))
    sx, sy = size / cw, size / ch
    M = np.array([[sx, 0, -x0 * sx], [0, sy, -y0 * sy]], np.float32)
    fill = tuple(int(v) for v in rgb.reshape(-1, 3).mean(0)) if rng is not None else (0, 0, 0)
    img = cv2.warpAffine(rgb, M, (size, size), flags=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
    b = boxes.copy()
    b[:, [0, 2]] = (b[:, [0, 2]] - x0) * sx
    b[:, [1, 3]] = (b[:, [1, 3]] - y0) * sy
    area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    b = np.clip(b, 0, size)
    kept = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    ok = (kept >= min_keep * np.maximum(area, 1e-9)) & (b[:, 2] - b[:, 0] >= 2) & (b[:, 3] - b[:, 1] >= 2)
    if rng is not None:
        img = color_jitter(img, rng)
    return img, b[ok], np.asarray(labels)[ok]


def orientation_crops(sample: dict, rng: np.random.Generator | None = None, size: int = CROP_SIZE,
                      box_jitter: float = 0.08) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crops of the annotated objects with known azimuth: (k, size, size, 3) uint8, labels (k,), azimuths (k,) deg.

    With rng the box is jittered by ``box_jitter`` of its size (a detector's box is not exact) and the
    crop colour-jittered.
    """
    rgb = sample["rgb"]
    crops, labels, azimuths = [], [], []
    for box, lab, az in zip(np.asarray(sample["boxes"]).reshape(-1, 4), sample["labels"], sample["azimuth"]):
        if not np.isfinite(az):
            continue
        b = np.array(box, np.float64)
        if rng is not None:
            bw, bh = b[2] - b[0], b[3] - b[1]
            b += rng.uniform(-box_jitter, box_jitter, 4) * np.array([bw, bh, bw, bh])
        c = crop_square(rgb, b, size)
        if rng is not None:
            c = color_jitter(c, rng)
        crops.append(c)
        labels.append(int(lab))
        azimuths.append(float(az) % 360.0)
    if not crops:
        return np.zeros((0, size, size, 3), np.uint8), np.zeros(0, np.int64), np.zeros(0)
    return np.stack(crops), np.array(labels, np.int64), np.array(azimuths)


# ----------------------------------------------------------------------------- on-line simulator source
def _take(allowance) -> bool:
    """One frame off the shared allowance (-1: unlimited)."""
    with allowance.get_lock():
        if allowance.value < 0:
            return True
        if allowance.value > 0:
            allowance.value -= 1
            return True
        return False


def _sim_worker(out_q, stop, scene_kwargs: dict, seed: int, parent: int, allowance=None) -> None:
    """Render scenes forever into out_q (runs in its own process so rendering overlaps training).

    With ``allowance`` (a shared int) each frame takes one off it and the worker waits while it is 0."""
    from arcell.learning.synth import SceneConfig, SynthScene

    try:
        os.nice(5)  # training comes first when the cores are contended
    except OSError:
        pass
    scene = SynthScene(SceneConfig(**scene_kwargs), seed)
    try:
        # A parent killed without cleanup must not leave its renderer running.
        while not stop.is_set() and os.getppid() == parent:
            if allowance is not None and not _take(allowance):
                stop.wait(0.05)
                continue
            item = scene.sample()
            while not stop.is_set() and os.getppid() == parent:
                try:
                    out_q.put(item, timeout=0.2)
                    break
                except queue.Full:
                    continue
    finally:
        out_q.cancel_join_thread()  # exit without flushing unread frames into the pipe
        scene.close()


class SimSource:
    """Fresh simulator frames from background worker processes, kept in a replay buffer.

    ``sample(rng)`` returns a random buffered frame; ``refresh()`` moves whatever the workers rendered
    into the buffer (oldest frames are replaced first). Use as a context manager.

    The workers render flat out until ``throttle(n)`` is called: from then on they render only the frames
    ``allow(k)`` grants (a trainer grants a few per step, so a contended CPU goes to training, not to
    frames that would be overwritten unseen); ``throttle(None)`` lifts the limit.
    """

    def __init__(self, classes: list[str], workers: int = 1, capacity: int = 256, seed: int = 0,
                 scene: dict | None = None, warm: int = 16, warm_timeout: float = 120.0):
        self.classes = list(classes)
        self.capacity = capacity
        ctx = mp.get_context("spawn")  # torch + fork do not mix; the worker never imports torch
        self._q = ctx.Queue(maxsize=64)
        self._stop = ctx.Event()
        self._allowance = ctx.Value("i", -1)
        self.per_step: int | None = None  # frames granted per training step (None: unlimited)
        kwargs = dict(scene or {})
        kwargs.setdefault("classes", tuple(c for c in self.classes))
        self._procs = [ctx.Process(target=_sim_worker, args=(self._q, self._stop, kwargs, seed * 1000 + i, os.getpid(),
                                                             self._allowance),
                                   daemon=True) for i in range(workers)]
        for p in self._procs:
            p.start()
        self.buffer: list[dict] = []
        self.records: list[tuple[np.ndarray, list[str], np.ndarray]] = []  # every fresh frame's truth
        self.image_size: tuple[int, int] | None = None  # (w, h)
        self._next = 0
        self.fresh = 0
        # A frame is larger than the pipe's buffer, so the worker's feeder thread can only hand one over
        # while this process reads. Reading only at refresh() (once per training step) held the workers to
        # about 2 frames a step (3 fps instead of 25); this thread reads all the time.
        self._inbox: queue.Queue = queue.Queue(maxsize=64)
        self._reader = threading.Thread(target=self._read, name="sim-source-reader", daemon=True)
        self._reader.start()
        deadline = warm_timeout
        import time

        t0 = time.monotonic()
        while len(self.buffer) < warm:
            if time.monotonic() - t0 > deadline or not any(p.is_alive() for p in self._procs):
                self.close()
                raise RuntimeError("simulator sample workers produced no frames")
            self.refresh(block=0.5)

    def refresh(self, block: float = 0.0) -> int:
        n = 0
        while True:
            try:
                rgb, anns = self._inbox.get(timeout=block) if (block and n == 0) else self._inbox.get_nowait()
            except queue.Empty:
                break
            s = sim_sample(rgb, anns, self.classes)
            self.records.append((s["boxes"], [self.classes[k] for k in s["labels"]], s["position"]))
            self.image_size = (rgb.shape[1], rgb.shape[0])
            if len(self.buffer) < self.capacity:
                self.buffer.append(s)
            else:
                self.buffer[self._next] = s
                self._next = (self._next + 1) % self.capacity
            n += 1
        self.fresh += n
        del self.records[:-20000]
        return n

    def throttle(self, per_step: int | None) -> None:
        """Render only ``per_step`` frames per ``allow()`` call from now on (None: flat out again)."""
        self.per_step = None if per_step is None else max(0, int(per_step))
        with self._allowance.get_lock():
            self._allowance.value = -1 if per_step is None else 0

    def allow(self, n: int | None = None) -> None:
        """Grant ``n`` (default ``per_step``) more frames while throttled; no-op when not throttled.
        Unused grants do not pile up beyond two steps' worth."""
        if self.per_step is None:
            return
        n = self.per_step if n is None else n
        with self._allowance.get_lock():
            self._allowance.value = min(self._allowance.value + n, 2 * max(n, 1))

    def take(self, n: int, timeout: float = 300.0) -> list[dict]:
        """The next ``n`` frames the workers render, outside the replay buffer (so never trained on);
        lifts a throttle. Fewer when ``timeout`` s pass first."""
        import time

        self.throttle(None)
        out: list[dict] = []
        t0 = time.monotonic()
        while len(out) < n and time.monotonic() - t0 < timeout:
            try:
                rgb, anns = self._inbox.get(timeout=0.5)
            except queue.Empty:
                if not any(p.is_alive() for p in self._procs):
                    break
                continue
            out.append(sim_sample(rgb, anns, self.classes))
        return out

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            except (EOFError, OSError, ValueError):  # the queue was closed under us
                return
            while not self._stop.is_set():
                try:
                    self._inbox.put(item, timeout=0.2)
                    break
                except queue.Full:
                    continue

    def sample(self, rng: np.random.Generator) -> dict:
        return self.buffer[int(rng.integers(len(self.buffer)))]

    def close(self) -> None:
        self._stop.set()
        self._reader.join(timeout=2)
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=2)
        # Never read after a terminate (a half-written item would block); just let the queue go.
        self._q.cancel_join_thread()
        self._q.close()

    def __enter__(self) -> SimSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def resolve_dataset(spec: str, cache_dir: str | Path = "runs/sim_sets") -> Path:
    """A dataset path, or ``sim:N[:SEED[:LIGHT]]``: N synthetic held-out scenes (light 'test' by default),
    written once into ``cache_dir`` and reused."""
    if not spec.startswith("sim:"):
        return Path(spec)
    from arcell.learning.synth import SceneConfig, objects_hash, write_coco

    parts = spec.split(":")
    try:
        n = int(parts[1])
        seed = int(parts[2]) if len(parts) > 2 and parts[2] else 1000
    except (IndexError, ValueError):
        raise ValueError(f"dataset spec {spec!r}: expected sim:N[:SEED[:LIGHT]]") from None
    light = parts[3] if len(parts) > 3 else "test"
    out = Path(cache_dir) / f"sim_{n}_{seed}_{light}_{objects_hash()}"
    if not (out / "annotations.json").is_file():
        write_coco(out, n, seed, SceneConfig(light=light))
    return out
