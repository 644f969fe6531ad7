"""The detector node in its own process: images in, arcell.detections/1 + markers out; bad images and bad
checkpoints (missing, corrupt, other classes) are rejected with a reason and the last good model stays."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from tests.ros.graph import REPO, call, start_node, stop, wait_for

pytestmark = pytest.mark.ros

CLASSES = ["PB-A", "C-A"]


def _set(node, name: str, value: str):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    client = node.create_client(SetParameters, "/detector/set_parameters")
    req = SetParameters.Request(parameters=[Parameter(
        name=name, value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value))])
    return call(node, client, req, timeout=30.0).results[0]


def test_detector_node_detects_rejects_bad_input_and_keeps_the_last_good_model(ros_node, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import Image
    from std_msgs.msg import String
    from visualization_msgs.msg import MarkerArray

    from arcell.learning.train import save_untrained
    from arcell_msgs_py import detections, images, names
    from arcell_msgs_py.stamps import header

    ckpt = tmp_path / "model.pt"  # does not exist yet: the node starts without a model
    proc = start_node("detector", tmp_path, REPO / "params" / "detector.yaml",
                      {"checkpoint": str(ckpt), "score_threshold": 0.0, "watch_period_s": 0.3, "camera": "overhead"})
    try:
        node = ros_node
        pub = node.create_publisher(Image, names.image_topic("overhead"), names.QOS_SENSOR)
        got: dict[str, list] = {"det": [], "markers": [], "diag": []}
        node.create_subscription(String, names.DETECTIONS, lambda m: got["det"].append(m), names.QOS_SENSOR)
        node.create_subscription(MarkerArray, names.DETECTION_MARKERS, lambda m: got["markers"].append(m), 10)
        node.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS,
                                 lambda m: got["diag"].extend(s for s in m.status if s.name == names.DETECTOR), 10)

        def diag() -> dict:
            return {kv.key: kv.value for kv in got["diag"][-1].values} if got["diag"] else {}

        assert wait_for(lambda: pub.get_subscription_count() > 0, 30.0, node), "detector never subscribed"
        h = header(names.camera_frame("overhead"), 2_000_000_000)
        frame = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
        # no model yet: skipped, reported as an error in diagnostics
        pub.publish(images.image_to_msg(frame, "rgb8", h))
        assert wait_for(lambda: diag().get("no_model") == "1", 15.0, node), diag()
        assert got["diag"][-1].level in (b"\x02", 2)  # ERROR
        # the checkpoint file appears: picked up by the file watch
        save_untrained(ckpt, CLASSES, width=4, orientation_width=4)
        assert wait_for(lambda: diag().get("classes") == ",".join(CLASSES), 15.0, node), diag()

        # bad frames: wrong encoding, too small; the node keeps running
        pub.publish(images.image_to_msg(np.zeros((120, 160), np.uint16), "mono16", h))
        pub.publish(images.image_to_msg(np.zeros((8, 8, 3), np.uint8), "rgb8", h))
        assert wait_for(lambda: diag().get("wrong_encoding") == "1" and diag().get("bad_images") == "1",
                        15.0, node), diag()
        # good frames (rgb8 and bgr8) are detected
        pub.publish(images.image_to_msg(frame, "rgb8", h))
        pub.publish(images.image_to_msg(frame[:, :, ::-1].copy(), "bgr8", h))
        assert wait_for(lambda: len(got["det"]) >= 2, 20.0, node), diag()
        data = detections.loads(got["det"][-1].data)
        assert data["header"]["frame_id"] == "overhead_optical" and data["header"]["stamp"]["sec"] == 2
        assert data["detections"], "score_threshold 0 gives the top-k peaks"
        for d in data["detections"]:
            assert d["results"][0]["hypothesis"]["class_id"] in CLASSES
        assert wait_for(lambda: got["markers"], 5.0, node)

        # bad checkpoints: rejected with the reason, the loaded model stays
        res = _set(node, "checkpoint", str(tmp_path / "missing.pt"))
        assert not res.successful and "does not exist" in res.reason
        corrupt = tmp_path / "corrupt.pt"
        corrupt.write_bytes(b"not a checkpoint")
        res = _set(node, "checkpoint", str(corrupt))
        assert not res.successful and "not readable" in res.reason
        other = save_untrained(tmp_path / "other.pt", ["P-A", "P-B", "C-B"], width=4, orientation_width=4)
        assert _set(node, "expected_classes", ",".join(CLASSES)).successful
        res = _set(node, "checkpoint", str(other))
        assert not res.successful and "is for classes" in res.reason
        n = len(got["det"])
        pub.publish(images.image_to_msg(frame, "rgb8", h))
        assert wait_for(lambda: len(got["det"]) > n, 20.0, node), "stopped detecting after rejected checkpoints"
        assert wait_for(lambda: diag().get("rejected_checkpoints") == "3" and diag().get("checkpoint") == str(ckpt),
                        10.0, node), diag()
        # a rewritten file at the same path that no longer fits is refused too; a good one is reloaded
        ckpt.write_bytes(b"truncated")
        os.utime(ckpt, (time.time() + 5, time.time() + 5))  # a newer mtime even on coarse clocks
        assert wait_for(lambda: "not readable" in got["diag"][-1].message if got["diag"] else False, 15.0, node)
        assert diag().get("classes") == ",".join(CLASSES)  # still the last good model
        assert proc.poll() is None, "the detector died"
    finally:
        rc = stop(proc)
    assert rc == 0, (tmp_path / "detector.log").read_text()[-3000:]


def test_detector_node_serves_the_tray_checkpoint_reloads_it_and_the_link_reads_its_detections(ros_node, tmp_path):
    """The cell's tray detector in the node (what the scenario picks from): the file appears, is loaded; its
    detections of an overhead frame are the in-process TrayDetector's; a rewritten file is reloaded; the
    scenario's CellLink gets the detections of a frame stamped after a given sim time; a frame of another
    size is skipped and the node goes on."""
    import shutil

    import torch
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import Image

    from arcell.learning import tray
    from arcell.learning.checkpoint import save_checkpoint
    from arcell.products.registry import builtin_product
    from arcell_msgs_py import images, names
    from arcell_msgs_py.stamps import header
    from arcell_nodes.cell_link import CellLink
    from tests.unit.test_learning_tray import TINY

    cfg = tray.TrayConfig(**TINY)
    trained = tray.ensure_tray_detector(builtin_product("motor_plate_bolts"), tmp_path / "cache",
                                        budget_s=cfg.budget_s, config=cfg)
    ck = torch.load(trained, map_location="cpu", weights_only=True)  # a second model: other heatmap biases
    ck["detector"] = {k: (v + 0.5 if k.endswith("bias") else v) for k, v in ck["detector"].items()}
    other = save_checkpoint(tmp_path / "other.pt", {k: v for k, v in ck.items() if k != "format"})
    ckpt = tmp_path / "tray.pt"  # not there yet: the training has not written it
    proc = start_node("detector", tmp_path, REPO / "params" / "detector.yaml",
                      {"checkpoint": str(ckpt), "score_threshold": 0.0, "watch_period_s": 0.3, "camera": "overhead"})
    link = CellLink("test_detector_link")
    try:
        node = ros_node
        pub = node.create_publisher(Image, names.image_topic("overhead"), names.QOS_SENSOR)
        diag_msgs: list = []
        node.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS,
                                 lambda m: diag_msgs.extend(s for s in m.status if s.name == names.DETECTOR), 10)

        def diag() -> dict:
            return {kv.key: kv.value for kv in diag_msgs[-1].values} if diag_msgs else {}

        link.watch_detections()
        assert wait_for(lambda: pub.get_subscription_count() > 0, 30.0, node), "detector never subscribed"
        rgb, _, _, _ = tray.overhead_frame()
        stamp = [10]

        def publish(frame) -> float:
            stamp[0] += 1
            pub.publish(images.image_to_msg(frame, "rgb8", header(names.camera_frame("overhead"),
                                                                  stamp[0] * 1_000_000_000)))
            return float(stamp[0])

        def detections_of(frame, path) -> tuple[dict, list]:
            """The node's payload for a fresh frame (through the link) and the in-process model's detections."""
            t = publish(frame)
            data = None
            for _ in range(20):  # the sensor QoS may drop one: publish again until the link has a payload
                data = link.detections_after(t, timeout=2.0)
                if data is not None:
                    break
                t = publish(frame)
            assert data is not None, diag()
            return data, tray.TrayDetector.load(path).detect(frame, score_threshold=0.0)

        shutil.copyfile(trained, ckpt)  # the training writes the file: the watch loads it
        assert wait_for(lambda: diag().get("classes") == "part", 15.0, node), diag()
        for path in (trained, other):
            if path == other:
                shutil.copyfile(other, ckpt)
                os.utime(ckpt, (time.time() + 5, time.time() + 5))  # a newer mtime even on coarse clocks
                time.sleep(1.0)  # a few watch periods
            data, ref = detections_of(rgb, path)
            got = data["detections"]
            assert len(got) == len(ref) > 0 and data["source"] == "detector"
            assert all(d["method"] == "tray_centernet" and d["azimuth_deg"] is None for d in got)
            kps = tray.keypoints_from_payload(data)
            ref_c = [((r["bbox"][0] + r["bbox"][2]) / 2, (r["bbox"][1] + r["bbox"][3]) / 2) for r in ref]
            assert np.allclose([k["keypoint"] for k in kps], ref_c, rtol=0, atol=1e-3)  # the same model's output
            assert np.allclose([k["score"] for k in kps], [r["score"] for r in ref], rtol=0, atol=1e-5)
        # another camera's frame size: skipped with a reason, the node keeps detecting
        n_bad = int(diag().get("bad_images", "0"))
        publish(rgb[:240, :320].copy())
        assert wait_for(lambda: int(diag().get("bad_images", "0")) > n_bad, 15.0, node), diag()
        data, _ = detections_of(rgb, other)
        assert data["detections"] and proc.poll() is None, "the detector died"
    finally:
        link.close()
        rc = stop(proc)
    assert rc == 0, (tmp_path / "detector.log").read_text()[-3000:]
