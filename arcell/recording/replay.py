"""Replay a recorded bag's camera images through the annotator into a COCO dataset (ROS-free).

Messages are decoded with the rosbags typestore (no rclpy). Each image is paired with
the latest camera_info of its camera; frames that cannot be used are skipped and
counted, never raised: undecodable messages, unsupported encodings, no camera_info
yet, no annotated object, viewpoints that are not new (when a novelty filter is given).
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from arcell.recording.bag import ReadReport, read_bag, typestore
from arcell.recording.coco import CocoDataset

log = logging.getLogger(__name__)

IMAGE_TYPE = "sensor_msgs/msg/Image"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"

# encoding -> channel order that gives RGB
_COLOUR = {"rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB),
           "bgra8": (4, cv2.COLOR_BGRA2RGB)}


@dataclass
class ExportReport:
    counts: Counter = field(default_factory=Counter)
    bag: ReadReport = field(default_factory=ReadReport)

    def as_dict(self) -> dict:
        return {"counts": dict(self.counts), "bag": {
            "messages": self.bag.messages, "skipped": self.bag.skipped, "truncated": self.bag.truncated,
            "closed": self.bag.closed, "errors": self.bag.errors[:20]}}


def image_rgb(msg) -> np.ndarray:
    """(h, w, 3) uint8 RGB of a decoded sensor_msgs/Image; ValueError on unsupported/short data."""
    if msg.encoding not in _COLOUR:
        raise ValueError(f"unsupported encoding {msg.encoding!r}")
    ch, conv = _COLOUR[msg.encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < w * ch or data.size < step * h:
        raise ValueError(f"image data {data.size} B does not fit {w}x{h} {msg.encoding} step {step}")
    img = data[: step * h].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    return np.ascontiguousarray(img if conv is None else cv2.cvtColor(img, conv))


def intrinsics_of(msg):
    """arcell_msgs_py.images.Intrinsics-like record from a decoded CameraInfo (duck-typed)."""
    from types import SimpleNamespace

    k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError("CameraInfo has no focal length")
    return SimpleNamespace(width=int(msg.width), height=int(msg.height), fx=float(k[0, 0]), fy=float(k[1, 1]),
                           cx=float(k[0, 2]), cy=float(k[1, 2]),
                           distortion=tuple(float(v) for v in np.asarray(msg.d, float)), K=k)


ANNOTATIONS_TOPIC = "/perception/annotations"
PROGRESS_TOPIC = "/recording/progress"


def _string_payload(ts, m) -> dict | None:
    """The data of a schema envelope carried by a recorded std_msgs/String, None when it is not one."""
    try:
        env = json.loads(ts.deserialize_cdr(m.data, "std_msgs/msg/String").data)
        return env["data"] if isinstance(env, dict) and isinstance(env.get("data"), dict) else None
    except Exception:  # not decodable / not JSON: ignored
        return None


def recorded_camera_in_table(bag: str | Path, frame_id: str) -> np.ndarray | None:
    """(4, 4) camera-in-table pose the recording's annotator used (table_pose @ inv(pose)), or None."""
    ts = typestore()
    for m in read_bag(bag, ReadReport(), topics=[ANNOTATIONS_TOPIC]):
        data = _string_payload(ts, m)
        if not data or data.get("header", {}).get("frame_id", frame_id) != frame_id:
            continue
        for d in data.get("detections", []):
            if d.get("pose") is not None and d.get("table_pose") is not None:
                T = np.asarray(d["table_pose"], float) @ np.linalg.inv(np.asarray(d["pose"], float))
                if np.all(np.isfinite(T)):
                    return T
    return None


def session_kept_stamps(bag: str | Path) -> set[int]:
    """Image stamps (ns) of the frames the recording session kept (its /recording/progress messages)."""
    ts = typestore()
    out: set[int] = set()
    for m in read_bag(bag, ReadReport(), topics=[PROGRESS_TOPIC]):
        try:
            msg = ts.deserialize_cdr(m.data, m.msgtype)
            for st in msg.status:
                kv = {v.key: v.value for v in st.values}
                if kv.get("last_kept") == "True" and "last_stamp" in kv:
                    sec, nsec = kv["last_stamp"].split(".")
                    out.add(int(sec) * 1_000_000_000 + int(nsec))
        except Exception:  # a progress message of another shape: ignored
            continue
    return out


def export_dataset(bag: str | Path, out: str | Path, make_annotator: Callable, *,
                   image_topic: str, info_topic: str, categories=(),
                   is_novel: Callable[[dict], bool] | None = None, only_stamps: set[int] | None = None,
                   keep_empty: bool = False, progress: Callable[[int], None] | None = None) -> ExportReport:
    """Write ``out/annotations.json`` (COCO) and ``out/images/*.png`` (masked training images).

    make_annotator(intrinsics) -> object with ``annotate(rgb) -> AnnotationResult`` (built again when
    the intrinsics change). is_novel(detection) -> bool keeps only new viewpoints; only_stamps keeps
    only the images with these header stamps (ns).
    """
    out = Path(out)
    images_dir = out / "images"
    images_dir.mkdir(parents=True, exist_ok=True)
    ds = CocoDataset(categories, description=f"arcell dataset from bag {Path(bag).name}")
    report = ExportReport()
    c = report.counts
    ts = typestore()
    annotator, intr_key = None, None
    seen: set[int] = set()
    for m in read_bag(bag, report.bag, topics=[image_topic, info_topic]):
        try:
            if m.msgtype not in (IMAGE_TYPE, INFO_TYPE):
                c["wrong_type"] += 1
                continue
            msg = ts.deserialize_cdr(m.data, m.msgtype)
        except Exception:  # bytes that do not decode as their type
            c["undecodable"] += 1
            continue
        if m.msgtype == INFO_TYPE:
            try:
                intr = intrinsics_of(msg)
            except ValueError:
                c["bad_camera_info"] += 1
                continue
            key = (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, intr.distortion)
            if key != intr_key:
                annotator, intr_key = make_annotator(intr), key
            continue
        c["frames"] += 1
        if progress is not None:
            progress(c["frames"])
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        if only_stamps is not None and stamp not in only_stamps:
            c["not_selected"] += 1
            continue
        if only_stamps is not None:
            seen.add(stamp)
        if annotator is None:
            c["no_camera_info"] += 1
            continue
        try:
            rgb = image_rgb(msg)
        except ValueError as exc:
            c["wrong_encoding" if "encoding" in str(exc) else "bad_image"] += 1
            continue
        if intr_key and (rgb.shape[1], rgb.shape[0]) != intr_key[:2]:
            c["size_mismatch"] += 1
            continue
        result = annotator.annotate(rgb)
        for k, v in result.counts.items():
            c[f"annotator_{k}"] += int(v)
        dets = result.detections()
        if is_novel is not None:
            dets = [d for d in dets if is_novel(d)]
        if not dets and not keep_empty:
            c["no_annotation" if not result.objects else "not_novel"] += 1
            continue
        name = f"images/{len(ds.images) + 1:06d}.png"
        cv2.imwrite(str(out / name), cv2.cvtColor(result.masked, cv2.COLOR_RGB2BGR))
        image_id = ds.add_image(name, rgb.shape[1], rgb.shape[0], stamp_ns=stamp, frame_id=msg.header.frame_id,
                                bag_time_ns=m.t_ns)
        for d in dets:
            try:
                ds.add_detection(image_id, d)
                c["annotations"] += 1
            except (ValueError, KeyError) as exc:
                log.warning("annotation skipped: %s", exc)
                c["bad_annotation"] += 1
        c["images"] += 1
    if only_stamps is not None and only_stamps - seen:
        # Kept by the session, yet not in the bag (the recorder lost the image): said, not hidden.
        c["selected_not_in_bag"] += len(only_stamps - seen)
        log.warning("%d of %d selected frame(s) are not in the bag", len(only_stamps - seen), len(only_stamps))
    ds.write(out / "annotations.json")
    return report
