"""COCO-format detection datasets with the annotator's pose, azimuth and table position per annotation.

Standard fields (``images``, ``annotations`` with ``bbox`` [x, y, w, h], ``area``,
``iscrowd``, ``category_id``; ``categories``) so pycocotools loads and evaluates it;
extra per annotation: ``pose`` (4x4 object in camera), ``table_pose`` (4x4 object in
table or null), ``azimuth`` (degrees), ``azimuth_bin`` (0..7, 45° each),
``position`` ([x, y] mm of the bottom centre on the table or null), ``marker_ids``, ``method``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np


def _finite(v: float, name: str) -> float:
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _matrix(T, name: str) -> list[list[float]] | None:
    if T is None:
        return None
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite (4, 4) matrix, got shape {T.shape}")
    return T.tolist()


class CocoDataset:
    """An in-memory COCO dataset; ``write(path)`` saves it as JSON.

    categories : labels in id order (ids 1..n); labels met later are appended.
    """

    def __init__(self, categories: Iterable[str] = (), description: str = "arcell collection session"):
        self.info = {"description": description, "version": "1.0"}
        self.images: list[dict] = []
        self.annotations: list[dict] = []
        self.categories: list[dict] = []
        self._cat_ids: dict[str, int] = {}
        for label in categories:
            self.category_id(label)

    def category_id(self, label: str) -> int:
        if not isinstance(label, str) or not label:
            raise ValueError(f"category label must be a non-empty string, got {label!r}")
        if label not in self._cat_ids:
            self._cat_ids[label] = len(self.categories) + 1
            self.categories.append({"id": self._cat_ids[label], "name": label, "supercategory": "object"})
        return self._cat_ids[label]

    def add_image(self, file_name: str, width: int, height: int, **extra) -> int:
        """Register an image; its id. ``extra`` (e.g. stamp_ns, camera, bag) is stored with it."""
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        image_id = len(self.images) + 1
        self.images.append({"id": image_id, "file_name": str(file_name), "width": int(width),
                            "height": int(height), **extra})
        return image_id

    def add_annotation(self, image_id: int, label: str, bbox_xyxy, *, pose=None, table_pose=None,
                       azimuth_deg: float | None = None, azimuth_bin: int | None = None,
                       position_mm=None, **extra) -> int:
        """One object: ``bbox_xyxy`` (x0, y0, x1, y1) pixels; its annotation id."""
        if not 1 <= image_id <= len(self.images):
            raise ValueError(f"unknown image id {image_id}")
        x0, y0, x1, y1 = (_finite(v, "bbox") for v in bbox_xyxy)
        if x1 <= x0 or y1 <= y0:
            raise ValueError(f"empty bbox {bbox_xyxy}")
        w, h = x1 - x0, y1 - y0
        ann = {
            "id": len(self.annotations) + 1, "image_id": int(image_id), "category_id": self.category_id(label),
            "bbox": [x0, y0, w, h], "area": w * h, "iscrowd": 0,
            # The box as a polygon, so tools that expect a segmentation find one.
            "segmentation": [[x0, y0, x1, y0, x1, y1, x0, y1]],
            "pose": _matrix(pose, "pose"), "table_pose": _matrix(table_pose, "table_pose"),
            "azimuth": None if azimuth_deg is None else _finite(azimuth_deg, "azimuth"),
            "azimuth_bin": None if azimuth_bin is None else int(azimuth_bin),
            "position": None if position_mm is None else [_finite(v, "position") for v in position_mm],
            **extra,
        }
        self.annotations.append(ann)
        return ann["id"]

    def add_detection(self, image_id: int, det: dict) -> int:
        """Add one detection of schema arcell.detections/1 (vision_msgs/Detection2D names + extras)."""
        box = det["bbox"]
        cx, cy = box["center"]["position"]["x"], box["center"]["position"]["y"]
        sx, sy = box["size_x"], box["size_y"]
        label = det["results"][0]["hypothesis"]["class_id"] if det.get("results") else det["id"]
        extra = {k: det[k] for k in ("marker_ids", "method", "reprojection_px", "truncated") if k in det}
        return self.add_annotation(
            image_id, label, (cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2),
            pose=det.get("pose"), table_pose=det.get("table_pose"), azimuth_deg=det.get("azimuth_deg"),
            azimuth_bin=det.get("azimuth_bin"), position_mm=det.get("table_position_mm"), **extra)

    def to_dict(self) -> dict:
        return {"info": self.info, "licenses": [], "images": self.images, "annotations": self.annotations,
                "categories": self.categories}

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path
