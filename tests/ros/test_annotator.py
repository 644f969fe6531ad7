"""The annotator node in its own process: camera in, annotations + masked image out, bad input skipped."""

from __future__ import annotations

import numpy as np
import pytest

from tests.ros.graph import REPO, start_node, stop, wait_for

pytestmark = pytest.mark.ros

K = np.array([[615.0, 0, 320.0], [0, 615.0, 240.0], [0, 0, 1]])


def _scene():
    """A synthetic hand-eye frame of C-A at table (0.1, 0.05) with azimuth 60°, and the camera pose."""
    import math

    from arcell.perception.markers import render_pedestal_plane
    from arcell.perception.objects import load_db
    from sim.cameras import look_at

    db = load_db()
    obj = db.get("C-A")
    T_tp = np.eye(4)
    a = math.radians(60.0)
    T_tp[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T_tp[:3, 3] = [0.1, 0.05, 0.0]
    T_tc = look_at([0.4, 0.3, 0.5], [0.1, 0.05, 0.0])
    img = render_pedestal_plane(obj.pedestal, db.dictionary, list(obj.marker_ids), K, np.linalg.inv(T_tc) @ T_tp)
    return img, T_tc


def test_annotator_node_annotates_and_skips_bad_frames(ros_node, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import String

    from arcell_msgs_py import detections, geometry, images, names
    from arcell_msgs_py.stamps import header

    proc = start_node("annotator", tmp_path, REPO / "params" / "annotator.yaml", {"camera": "hand_eye"})
    try:
        node = ros_node
        img_pub = node.create_publisher(Image, names.image_topic("hand_eye"), names.QOS_SENSOR)
        info_pub = node.create_publisher(CameraInfo, names.camera_info_topic("hand_eye"), names.QOS_SENSOR)
        pose_pub = node.create_publisher(PoseStamped, names.ANNOTATOR_CAMERA_POSE, names.QOS_STATE)
        got: dict[str, list] = {"ann": [], "masked": [], "diag": []}
        node.create_subscription(String, names.ANNOTATIONS, lambda m: got["ann"].append(m), names.QOS_SENSOR)
        node.create_subscription(Image, names.MASKED_IMAGE, lambda m: got["masked"].append(m), names.QOS_SENSOR)
        node.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS,
                                 lambda m: got["diag"].extend(s for s in m.status if s.name == names.ANNOTATOR), 10)
        assert wait_for(lambda: img_pub.get_subscription_count() > 0 and pose_pub.get_subscription_count() > 0,
                        30.0, node), "annotator never subscribed"

        img, T_tc = _scene()
        h = header(names.camera_frame("hand_eye"), 2_000_000_000)
        intr = images.Intrinsics(640, 480, 615.0, 615.0, 320.0, 240.0)
        def counts():
            if not got["diag"]:
                return {}
            return {kv.key: kv.value for kv in got["diag"][-1].values}

        # bad input first: an image before any camera_info, then a wrong encoding
        img_pub.publish(images.image_to_msg(img, "rgb8", h))
        assert wait_for(lambda: counts().get("no_camera_info") == "1", 10.0, node)
        info_pub.publish(images.camera_info_to_msg(intr, h))
        pose_pub.publish(geometry.pose_stamped_to_msg(T_tc, h))
        wait_for(lambda: False, 0.5, node)
        img_pub.publish(images.image_to_msg(np.zeros((480, 640), np.uint16), "mono16", h))
        img_pub.publish(images.image_to_msg(np.full((480, 640, 3), 90, np.uint8), "rgb8", h))  # no markers
        img_pub.publish(images.image_to_msg(img[:, :, ::-1], "bgr8", h))

        assert wait_for(lambda: any(detections.loads(m.data)["detections"] for m in got["ann"]), 20.0, node), \
            "no annotation arrived"
        data = next(d for d in (detections.loads(m.data) for m in got["ann"]) if d["detections"])
        assert data["header"]["frame_id"] == "hand_eye_optical" and data["header"]["stamp"]["sec"] == 2
        (d,) = data["detections"]
        assert d["results"][0]["hypothesis"]["class_id"] == "C-A"
        assert abs(d["azimuth_deg"] - 60.0) < 1.0 and d["azimuth_bin"] == 1
        assert np.hypot(d["table_position_mm"][0] - 100.0, d["table_position_mm"][1] - 50.0) < 3.0
        assert wait_for(lambda: len(got["masked"]) >= 2, 10.0, node)
        masked = images.image_from_msg(got["masked"][-1])
        assert masked.shape == img.shape and not np.array_equal(masked, img)

        assert wait_for(lambda: counts().get("wrong_encoding") == "1" and counts().get("frames") == "4", 10.0, node)
        c = counts()
        assert c["no_camera_info"] == "1" and c["frames_without_markers"] == "1" and c["annotated_frames"] == "1"
        assert proc.poll() is None  # still serving
    finally:
        rc = stop(proc)
    assert rc == 0, (tmp_path / "annotator.log").read_text()


def test_invalid_parameters_exit_non_zero(tmp_path):
    proc = start_node("annotator", tmp_path, REPO / "params" / "annotator.yaml", {"method": "triple"})
    rc = proc.wait(30)
    assert rc != 0
    assert "method" in (tmp_path / "annotator.log").read_text()
