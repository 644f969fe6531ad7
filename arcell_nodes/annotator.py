"""Annotator node: pedestal markers in a camera's images -> annotations (arcell.detections/1) + masked image.

Subscribes the camera's ``image_raw`` and ``camera_info`` (parameter ``camera``), and optionally
``/annotator/camera_in_table`` (geometry_msgs/PoseStamped: the camera optical frame in the table frame, for
a moving hand-eye camera) and ``/annotator/background`` (sensor_msgs/Image, latched / transient local: the
empty scene, the mask fill).
Publishes /perception/annotations (std_msgs/String) and /perception/masked_image (rgb8), both
with the image's header. Frames it cannot use (no camera_info yet, wrong encoding, no markers,
unknown ids) are skipped and counted in /diagnostics.
"""

from __future__ import annotations

import sys
import time
from collections import Counter

import cv2
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String

from arcell.perception.annotator import Annotator, AnnotatorParams
from arcell.perception.objects import load_db
from arcell_msgs_py import detections, names
from arcell_msgs_py.diagnostics import OK, WARN, Status, diagnostics_to_msg
from arcell_msgs_py.geometry import pose_stamped_from_msg
from arcell_msgs_py.images import (
    COLOUR_ENCODINGS,
    camera_info_from_msg,
    image_to_msg,
    rgb_from_msg,
)
from arcell_msgs_py.params import ParamBinding
from arcell_msgs_py.stamps import header, time_from_msg
from arcell_nodes._main import run_node

PARAMS_CLASS = AnnotatorParams
ACCEPTED_ENCODINGS = COLOUR_ENCODINGS


class AnnotatorNode(Node):
    def __init__(self):
        super().__init__(names.ANNOTATOR)
        self.binding = ParamBinding(self, AnnotatorParams, on_change=self._on_params)
        self.counts: Counter[str] = Counter()
        self._ms: list[float] = []
        self._intrinsics = None
        self._camera_in_table: np.ndarray | None = None
        self._background: np.ndarray | None = None
        self._annotator: Annotator | None = None
        self._db = self._load_db(self.binding.params)
        self._ann_pub = self.create_publisher(String, names.ANNOTATIONS, names.QOS_SENSOR)
        self._mask_pub = self.create_publisher(Image, names.MASKED_IMAGE, names.QOS_SENSOR)
        self._diag_pub = self.create_publisher(DiagnosticArray, names.SIM_DIAGNOSTICS, 10)
        self._subs: list = []
        self._camera = self.binding.params.camera
        self._subscribe(self._camera)
        self.create_subscription(PoseStamped, names.ANNOTATOR_CAMERA_POSE, self._on_camera_pose,
                                 names.QOS_STATE)
        self.create_subscription(Image, names.ANNOTATOR_BACKGROUND, self._on_background, names.QOS_LATCHED)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(
            f"annotating {names.image_topic(self.binding.params.camera)} for {len(self._db)} objects "
            f"({self.binding.params.method}-marker)")

    # --- set-up ---
    def _load_db(self, p: AnnotatorParams):
        db = load_db(p.objects_file or None)
        if p.product:
            db = db.with_product(p.product)
        return db

    def _subscribe(self, camera: str) -> None:
        for s in self._subs:
            self.destroy_subscription(s)
        self._subs = [
            self.create_subscription(Image, names.image_topic(camera), self._on_image, names.QOS_SENSOR),
            self.create_subscription(CameraInfo, names.camera_info_topic(camera), self._on_info, names.QOS_SENSOR),
        ]
        self._intrinsics = None
        self._annotator = None

    def _on_params(self, p: AnnotatorParams) -> None:
        self._db = self._load_db(p)
        self._annotator = None  # rebuilt with the new parameters on the next frame
        if p.camera != self._camera:
            self._camera = p.camera
            self._subscribe(p.camera)

    def _ensure_annotator(self) -> Annotator | None:
        if self._annotator is None and self._intrinsics is not None:
            p = self.binding.params
            bg = self._background
            if bg is None and p.background_path:
                img = cv2.imread(p.background_path, cv2.IMREAD_COLOR)
                if img is None:
                    self.get_logger().warning(f"cannot read background image {p.background_path}: filling instead")
                else:
                    bg = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            self._annotator = Annotator(self._db, self._intrinsics, p, background=bg,
                                        rng=np.random.default_rng(p.seed))
        return self._annotator

    # --- callbacks ---
    def _on_info(self, msg: CameraInfo) -> None:
        try:
            intr = camera_info_from_msg(msg)
        except ValueError as exc:
            self.counts["bad_camera_info"] += 1
            self.get_logger().warning(f"ignoring camera_info: {exc}", throttle_duration_sec=5.0)
            return
        if intr != self._intrinsics:
            self._intrinsics = intr
            if self._annotator is not None:
                self._annotator.set_intrinsics(intr)

    def _on_camera_pose(self, msg: PoseStamped) -> None:
        try:
            self._camera_in_table = pose_stamped_from_msg(msg)
        except ValueError as exc:
            self.counts["bad_camera_pose"] += 1
            self.get_logger().warning(f"ignoring camera pose: {exc}", throttle_duration_sec=5.0)

    def _on_background(self, msg: Image) -> None:
        try:
            img = self._rgb(msg)
        except ValueError as exc:
            self.get_logger().warning(f"ignoring background image: {exc}")
            return
        self._background = img
        if self._annotator is not None:
            self._annotator.set_background(img)
        self.get_logger().info(f"background image set ({img.shape[1]}x{img.shape[0]})")

    @staticmethod
    def _rgb(msg: Image) -> np.ndarray:
        return rgb_from_msg(msg)

    def _on_image(self, msg: Image) -> None:
        self.counts["frames"] += 1
        try:
            rgb = self._rgb(msg)
        except ValueError as exc:
            self.counts["wrong_encoding" if "encoding" in str(exc) else "bad_images"] += 1
            self.get_logger().warning(f"skipping image: {exc}", throttle_duration_sec=5.0)
            return
        ann = self._ensure_annotator()
        if ann is None:
            self.counts["no_camera_info"] += 1
            self.get_logger().warning("skipping image: no camera_info yet", throttle_duration_sec=5.0)
            return
        t0 = time.perf_counter()
        try:
            res = ann.annotate(rgb, camera_in_table=self._camera_in_table)
        except Exception as exc:  # a core bug must not take the node down
            self.counts["errors"] += 1
            self.get_logger().error(f"annotation failed: {exc}", throttle_duration_sec=5.0)
            return
        self._ms.append((time.perf_counter() - t0) * 1000.0)
        self._ms = self._ms[-100:]
        for k in ("markers", "unknown_marker_ids", "objects", "rejected_poses"):
            self.counts[k] += res.counts.get(k, 0)
        if res.counts.get("markers", 0) == 0:
            self.counts["frames_without_markers"] += 1
        if res.objects:
            self.counts["annotated_frames"] += 1
        data = res.payload(time_from_msg(msg.header.stamp), msg.header.frame_id)
        try:
            self._ann_pub.publish(detections.detections_to_msg(data))
        except detections.schemas.SchemaError as exc:
            self.counts["errors"] += 1
            self.get_logger().error(f"annotation does not match its schema: {exc}")
            return
        if self.binding.params.publish_masked:
            self._mask_pub.publish(image_to_msg(res.masked, "rgb8", msg.header))

    def _publish_diagnostics(self) -> None:
        c = self.counts
        skipped = c["wrong_encoding"] + c["bad_images"] + c["no_camera_info"] + c["errors"]
        level = WARN if skipped else OK
        values = {k: str(v) for k, v in sorted(c.items())}
        values["annotate_ms_mean"] = f"{np.mean(self._ms):.2f}" if self._ms else "nan"
        message = f"{c['annotated_frames']}/{c['frames']} frames annotated, {skipped} skipped"
        status = Status(names.ANNOTATOR, level, message, hardware_id=names.ANNOTATOR, values=values)
        self._diag_pub.publish(diagnostics_to_msg([status], header("", self.get_clock().now().nanoseconds)))


def main(args=None):
    return run_node(AnnotatorNode, names.ANNOTATOR, args, start_errors=(ValueError, RuntimeError, OSError), exit_code=1)


if __name__ == "__main__":
    sys.exit(main())
