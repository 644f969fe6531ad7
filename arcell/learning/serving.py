"""What the detector node needs before any model is loaded, without torch: its parameters and the
arcell.detections/1 payload of ``Detector.detect`` output (arcell.learning.infer re-exports both)."""

from __future__ import annotations

from dataclasses import dataclass

from arcell.params import doc


@dataclass(frozen=True)
class DetectorParams:
    """Parameters of the ``detector`` node (params/detector.yaml)."""

    camera: str = doc("camera whose image_raw is detected on (hand_eye, overhead)", default="overhead")
    checkpoint: str = doc("checkpoint from `arcell train`; reloaded when it changes (param or file)",
                          default="runs/detector.pt")
    expected_classes: str = doc("comma-separated class list; checkpoints for other classes are refused ('': any)",
                                default="")
    score_threshold: float = doc("confidence threshold of published detections", default=0.5)
    device: str = doc("cpu, cuda or auto", default="cpu")
    threads: int = doc("torch CPU threads (0: torch default)", default=1)
    min_image_size: int = doc("smaller images are skipped with a warning (px)", default=32)
    max_rate_hz: float = doc("detect at most this often (0: every frame)", default=0.0)
    watch_period_s: float = doc("how often the checkpoint file is checked for a newer version", default=2.0)
    marker_frame: str = doc("frame of the table positions in the markers", default="world")
    publish_markers: bool = doc("publish visualization_msgs/MarkerArray", default=True)

    @property
    def classes(self) -> list[str] | None:
        """expected_classes as a list (None: any)."""
        out = [c.strip() for c in self.expected_classes.split(",") if c.strip()]
        return out or None

    def __post_init__(self):
        if not self.camera:
            raise ValueError("camera must not be empty")
        if not 0.0 <= self.score_threshold <= 1.0:
            raise ValueError(f"score_threshold must be in [0, 1], got {self.score_threshold}")
        if self.device not in ("cpu", "cuda", "auto"):
            raise ValueError(f"device must be cpu, cuda or auto, got {self.device!r}")
        if self.threads < 0 or self.min_image_size < 8 or self.max_rate_hz < 0 or self.watch_period_s <= 0:
            raise ValueError("threads >= 0, min_image_size >= 8, max_rate_hz >= 0 and watch_period_s > 0 required")


def detections_payload(dets: list[dict], stamp_ns: int, frame_id: str, counts: dict | None = None) -> dict:
    """arcell.detections/1 data (vision_msgs/Detection2DArray field names) of ``Detector.detect`` output."""
    hdr = {"stamp": {"sec": int(stamp_ns // 1_000_000_000), "nanosec": int(stamp_ns % 1_000_000_000)},
           "frame_id": frame_id}
    out = []
    for i, d in enumerate(dets):
        x0, y0, x1, y1 = d["bbox"]
        az = d.get("azimuth_deg")
        out.append({
            "header": hdr,
            "results": [{"hypothesis": {"class_id": d["label"], "score": float(min(max(d["score"], 0.0), 1.0))}}],
            "bbox": {"center": {"position": {"x": (x0 + x1) / 2, "y": (y0 + y1) / 2}, "theta": 0.0},
                     "size_x": max(x1 - x0, 0.0), "size_y": max(y1 - y0, 0.0)},
            "id": f"{d['label']}#{i}",
            "azimuth_deg": float(az) % 360.0 if az is not None else None,
            "azimuth_bin": int(d["azimuth_bin"]) if d.get("azimuth_bin", -1) >= 0 else None,
            "table_position_mm": list(d["position_mm"]) if d.get("position_mm") is not None else None,
            "method": d.get("method", "centernet"),
        })
        if d.get("silhouette_axis_deg") is not None:  # the tray detector's cut-out: its principal axis (image)
            out[-1]["silhouette_axis_deg"] = float(d["silhouette_axis_deg"]) % 180.0
    data = {"header": hdr, "detections": out, "source": "detector"}
    if counts:
        data["counts"] = {k: int(v) for k, v in counts.items()}
    return data
