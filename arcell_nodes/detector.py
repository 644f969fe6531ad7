"""Detector node: a camera's images -> detections (arcell.detections/1) + visualization markers.

It serves a detector checkpoint of ``arcell train`` or the cell's tray detector (arcell.learning.tray,
the one the whole-cell scenario picks from: ``arcell.learning.infer.load_detector`` tells them apart).

Subscribes the camera's ``image_raw`` (parameter ``camera``); publishes /perception/detections
(std_msgs/String, the image's header) and /perception/detection_markers (visualization_msgs/MarkerArray:
a cylinder and a label at each table position). The checkpoint is a parameter: a new value is loaded
before it is accepted (a missing, corrupt or other-classes checkpoint is rejected with the reason and the
last good model stays); a newer file at the same path is reloaded the same way. Frames with a wrong
encoding or size, or before any model is loaded, are skipped with a warning and counted. The detection
rate and counts go to /diagnostics once a second.

The node serves at once: torch and the start-up checkpoint load in a background thread (frames that come
meanwhile are skipped and counted as ``loading``), so a restarted detector answers within its process
start rather than after torch's import.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from arcell.learning.checkpoint import CheckpointError, require_file
from arcell.learning.serving import DetectorParams, detections_payload
from arcell_msgs_py import detections, names
from arcell_msgs_py.diagnostics import ERROR, OK, WARN, Status, diagnostics_to_msg
from arcell_msgs_py.images import COLOUR_ENCODINGS, rgb_from_msg
from arcell_msgs_py.params import ParamBinding
from arcell_msgs_py.stamps import header, time_from_msg
from arcell_nodes._main import run_node

PARAMS_CLASS = DetectorParams
ACCEPTED_ENCODINGS = COLOUR_ENCODINGS
# Keep only the newest frames: detection is slower than a camera can stream.
_QOS_IMAGES = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE)


def load_detector(path: str, device: str, expected_classes: list[str] | None):
    """arcell.learning.infer.load_detector, imported on first use (it brings torch, ~2 s): not for a
    missing file."""
    require_file(path)
    from arcell.learning.infer import load_detector as load

    return load(path, device=device, expected_classes=expected_classes)


def _mtime(path: str) -> float | None:
    try:
        return Path(path).stat().st_mtime
    except OSError:
        return None


class DetectorNode(Node):
    def __init__(self):
        super().__init__(names.DETECTOR)
        self._pending: tuple[str, object] | None = None  # (path, model) accepted, to install
        self.add_on_set_parameters_callback(self._check_checkpoint)
        self.binding = ParamBinding(self, DetectorParams, on_change=self._on_params)
        p = self.binding.params
        self.counts: Counter[str] = Counter()
        self._stamps: deque[float] = deque(maxlen=200)
        self._ms: deque[float] = deque(maxlen=100)
        self._last_detect = 0.0
        self.detector = None  # arcell.learning.infer.Detector or a TrayDetector, once loaded
        self._loaded_path = ""
        self._loaded_mtime: float | None = None
        self._model_error = ""
        self._failed: tuple[str, float | None] | None = None
        self._loader: threading.Thread | None = None
        self._threads_set = False
        if p.checkpoint and _mtime(p.checkpoint) is not None:
            self._model_error = f"loading {p.checkpoint}"
            self._loader = threading.Thread(target=self._load_at_start, args=(p.checkpoint,),
                                            name="detector-load", daemon=True)
        else:
            self._load(p.checkpoint)  # no file: says so at once, no torch needed
        self._det_pub = self.create_publisher(String, names.DETECTIONS, names.QOS_SENSOR)
        self._marker_pub = self.create_publisher(MarkerArray, names.DETECTION_MARKERS, 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, names.SIM_DIAGNOSTICS, 10)
        self._camera = p.camera
        self._sub = self.create_subscription(Image, names.image_topic(p.camera), self._on_image, _QOS_IMAGES)
        self.create_timer(1.0, self._publish_diagnostics)
        self._watch = self.create_timer(p.watch_period_s, self._watch_file)
        if self._loader is not None:
            self._loader.start()
        self.get_logger().info(f"detecting on {names.image_topic(p.camera)} with "
                               f"{self._loaded_path or self._model_error or 'no model yet'}")

    # --- model loading ---
    @property
    def loading(self) -> bool:
        """The start-up model is still being loaded in the background."""
        return self._loader is not None and self._loader.is_alive()

    def _load_at_start(self, path: str) -> None:
        self._load(path, current_only=True)

    def _try_load(self, path: str, classes: list[str] | None):
        p = self.binding.params
        det = load_detector(path, device=p.device, expected_classes=classes)  # no torch for a missing file
        if p.threads > 0 and not self._threads_set:  # before the first inference
            import torch

            torch.set_num_threads(p.threads)
            self._threads_set = True
        return det

    def _load(self, path: str, current_only: bool = False) -> bool:
        """Load and install ``path``; ``current_only``: not if the parameter was set to another one meanwhile."""
        if not path:
            self._model_error = "no checkpoint configured"
            return False
        try:
            det = self._try_load(path, self.binding.params.classes)
        except (CheckpointError, OSError, RuntimeError) as exc:
            self._model_error = str(exc)
            self._failed = (path, _mtime(path))  # not retried until the file changes
            kept = f"; keeping {self._loaded_path}" if self.detector is not None else ""
            self.get_logger().error(f"checkpoint rejected: {exc}{kept}")
            return False
        if current_only and self.binding.params.checkpoint != path:
            return False
        self._install(path, det)
        return True

    def _install(self, path: str, det) -> None:
        self._loaded_path = path
        self._loaded_mtime = _mtime(path)
        self._model_error = ""
        self.detector = det  # last: the image callback (another thread at start-up) sees a whole model
        self.get_logger().info(f"loaded {path}: classes {det.classes}")

    def _check_checkpoint(self, parameters) -> SetParametersResult:
        """A new checkpoint value is accepted only if it loads (and fits expected_classes)."""
        self._pending = None
        new = {q.name: q.value for q in parameters}
        if "checkpoint" not in new and "expected_classes" not in new:
            return SetParametersResult(successful=True)
        if not hasattr(self, "binding"):  # declaration at start-up: loaded (or not) after the binding
            return SetParametersResult(successful=True)
        path = new.get("checkpoint", self.binding.params.checkpoint)
        if not path:
            return SetParametersResult(successful=True)
        expected = str(new.get("expected_classes", self.binding.params.expected_classes) or "")
        classes = [c.strip() for c in expected.split(",") if c.strip()] or None
        try:
            det = self._try_load(path, classes)
        except (CheckpointError, OSError, RuntimeError) as exc:
            self.counts["rejected_checkpoints"] += 1
            self._model_error = f"rejected {path}: {exc}"
            self.get_logger().error(f"checkpoint {path} rejected: {exc}; keeping {self._loaded_path or 'no model'}")
            return SetParametersResult(successful=False, reason=f"checkpoint rejected: {exc}")
        self._pending = (path, det)
        return SetParametersResult(successful=True)

    def _on_params(self, p: DetectorParams) -> None:
        if self._pending is not None and self._pending[0] == p.checkpoint:
            self._install(*self._pending)
        self._pending = None
        if p.camera != self._camera:
            self.destroy_subscription(self._sub)
            self._camera = p.camera
            self._sub = self.create_subscription(Image, names.image_topic(p.camera), self._on_image, _QOS_IMAGES)
            self.get_logger().info(f"now detecting on {names.image_topic(p.camera)}")

    def _watch_file(self) -> None:
        """Reload when the checkpoint file appears or is rewritten (e.g. by a training run)."""
        if self.loading:
            return
        path = self.binding.params.checkpoint
        m = _mtime(path)
        if m is None or (path == self._loaded_path and m == self._loaded_mtime) or self._failed == (path, m):
            return
        self._load(path)

    # --- images ---
    @staticmethod
    def _rgb(msg: Image, min_size: int) -> np.ndarray:
        return rgb_from_msg(msg, min_size)

    def _on_image(self, msg: Image) -> None:
        p = self.binding.params
        self.counts["frames"] += 1
        now = time.monotonic()
        if p.max_rate_hz > 0 and now - self._last_detect < 1.0 / p.max_rate_hz:
            self.counts["throttled"] += 1
            return
        try:
            rgb = self._rgb(msg, p.min_image_size)
        except ValueError as exc:
            self.counts["wrong_encoding" if "encoding" in str(exc) else "bad_images"] += 1
            self.get_logger().warning(f"skipping image: {exc}", throttle_duration_sec=5.0)
            return
        if self.detector is None and self.loading:
            self.counts["loading"] += 1
            self.get_logger().warning(f"skipping image: {self._model_error}", throttle_duration_sec=5.0)
            return
        if self.detector is None:
            self.counts["no_model"] += 1
            self.get_logger().warning(f"skipping image: no model ({self._model_error})", throttle_duration_sec=5.0)
            return
        self._last_detect = now
        t0 = time.perf_counter()
        try:
            dets = self.detector.detect(rgb, score_threshold=p.score_threshold)
        except ValueError as exc:  # a frame this model cannot take (the tray detector: another camera's size)
            self.counts["bad_images"] += 1
            self.get_logger().warning(f"skipping image: {exc}", throttle_duration_sec=5.0)
            return
        except Exception as exc:  # a core bug must not take the node down
            self.counts["errors"] += 1
            self.get_logger().error(f"detection failed: {exc}", throttle_duration_sec=5.0)
            return
        self._ms.append((time.perf_counter() - t0) * 1000.0)
        self._stamps.append(time.monotonic())
        self.counts["detected_frames"] += 1
        self.counts["detections"] += len(dets)
        data = detections_payload(dets, time_from_msg(msg.header.stamp), msg.header.frame_id)
        try:
            self._det_pub.publish(detections.detections_to_msg(data))
        except detections.schemas.SchemaError as exc:
            self.counts["errors"] += 1
            self.get_logger().error(f"detections do not match their schema: {exc}")
            return
        if p.publish_markers:
            self._marker_pub.publish(self._markers(dets, msg))

    def _markers(self, dets: list[dict], msg: Image) -> MarkerArray:
        frame = self.binding.params.marker_frame
        out = MarkerArray(markers=[Marker(header=msg.header, ns="detections", action=Marker.DELETEALL)])
        for i, d in enumerate(dets):
            if d.get("position_mm") is None:
                continue
            x, y = d["position_mm"][0] / 1000.0, d["position_mm"][1] / 1000.0
            for kind in (Marker.CYLINDER, Marker.TEXT_VIEW_FACING):
                m = Marker(ns="detections", id=2 * i + (kind == Marker.TEXT_VIEW_FACING), type=kind,
                           action=Marker.ADD)
                m.header.frame_id = frame
                m.header.stamp = msg.header.stamp
                m.pose.position.x, m.pose.position.y = x, y
                m.pose.position.z = 0.005 if kind == Marker.CYLINDER else 0.08
                m.pose.orientation.w = 1.0
                if kind == Marker.CYLINDER:
                    m.scale.x = m.scale.y = 0.05
                    m.scale.z = 0.01
                    m.color.r, m.color.g, m.color.b, m.color.a = 0.1, 0.9, 0.2, 0.7
                else:
                    m.scale.z = 0.03
                    m.color.r = m.color.g = m.color.b = m.color.a = 1.0
                    az = f" {d['azimuth_deg']:.0f}deg" if d.get("azimuth_deg") is not None else ""
                    m.text = f"{d['label']} {d['score']:.2f}{az}"
                out.markers.append(m)
        return out

    def _publish_diagnostics(self) -> None:
        c = self.counts
        now = time.monotonic()
        recent = [t for t in self._stamps if now - t <= 5.0]
        rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 and recent[-1] > recent[0] else 0.0
        skipped = c["wrong_encoding"] + c["bad_images"] + c["no_model"] + c["errors"]
        if self.detector is None and self.loading:
            level, message = WARN, self._model_error
        elif self.detector is None:
            level, message = ERROR, f"no model: {self._model_error}"
        else:
            level = WARN if skipped or self._model_error else OK
            message = f"{rate:.1f} Hz, {c['detected_frames']}/{c['frames']} frames, {skipped} skipped"
            if self._model_error:
                message += f"; last checkpoint error: {self._model_error}"
        values = {k: str(v) for k, v in sorted(c.items())}
        values.update({"rate_hz": f"{rate:.2f}", "detect_ms_mean": f"{np.mean(self._ms):.1f}" if self._ms else "nan",
                       "checkpoint": self._loaded_path,
                       "classes": ",".join(self.detector.classes) if self.detector else "",
                       "camera": self._camera})
        status = Status(names.DETECTOR, level, message, hardware_id=names.DETECTOR, values=values)
        self._diag_pub.publish(diagnostics_to_msg([status], header("", self.get_clock().now().nanoseconds)))


def main(args=None):
    return run_node(DetectorNode, names.DETECTOR, args, start_errors=(ValueError,), exit_code=2)


if __name__ == "__main__":
    sys.exit(main())
