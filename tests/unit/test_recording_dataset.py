"""`arcell dataset`: bag images (rendered pedestal scenes) -> annotator -> COCO; bad input skipped, counted."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import String

from arcell.recording.bag import BagWriter
from arcell_msgs_py.images import Intrinsics, camera_info_to_msg, image_to_msg
from arcell_msgs_py.stamps import header

IMG = "/cell/overhead/image_raw"
INFO = "/cell/overhead/camera_info"


@pytest.fixture(scope="module")
def frames():
    """Two rendered frames with three pedestal objects, and the camera."""
    from arcell.perception.objects import load_db
    from sim.cameras import CameraModel, look_at
    from sim.pedestal import PedestalScene, orbit_camera

    db = load_db()
    cam = CameraModel(640, 480, 615.0, 615.0, 320.0, 240.0)
    scene = PedestalScene(renderer="tiny")
    try:
        for lab, (x, y) in zip(db.labels[:3], [(0.4, -0.1), (0.45, 0.05), (0.5, 0.15)]):
            scene.place(db.get(lab), x, y, 45.0, db.dictionary)
        views = [look_at([0.45, 0.0, 0.9], [0.45, 0.0, 0.0], up=(1.0, 0.0, 0.0)),
                 orbit_camera([0.45, 0.0, 0.0], 0.7, 50, 200)]
        rgbs = [scene.render(cam, T)[0] for T in views]
    finally:
        scene.close()
    return rgbs, Intrinsics(640, 480, cam.fx, cam.fy, cam.cx, cam.cy), db.labels[:3]


def _write_bag(path, frames, storage="mcap"):
    rgbs, intr, _ = frames
    with BagWriter(path, storage) as w:
        t = 1_000

        def put(topic, typ, msg_or_bytes):
            nonlocal t
            t += 1_000_000
            data = msg_or_bytes if isinstance(msg_or_bytes, bytes) else serialize_message(msg_or_bytes)
            w.write(topic, typ, t, data)

        put(IMG, "sensor_msgs/msg/Image", image_to_msg(rgbs[0], "rgb8", header("overhead_optical", 1)))  # no info yet
        put(INFO, "sensor_msgs/msg/CameraInfo", camera_info_to_msg(intr, header("overhead_optical", 2)))
        put(IMG, "sensor_msgs/msg/Image", image_to_msg(rgbs[0], "rgb8", header("overhead_optical", 3)))
        put(IMG, "sensor_msgs/msg/Image", image_to_msg(rgbs[1][:, :, ::-1], "bgr8", header("overhead_optical", 4)))
        put(IMG, "sensor_msgs/msg/Image",
            image_to_msg(np.zeros((480, 640), np.uint16), "mono16", header("overhead_optical", 5)))
        put(IMG, "sensor_msgs/msg/Image", b"\x00\x01\x00\x00garbage")  # does not decode
        put(IMG, "sensor_msgs/msg/Image", image_to_msg(np.full((480, 640, 3), 128, np.uint8), "rgb8",
                                                        header("overhead_optical", 6)))  # no markers
        put("/other", "std_msgs/msg/String", String(data="not replayed"))


def _run_cli(argv):
    from arcell.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def test_dataset_cli_writes_coco_with_counts(tmp_path, frames):
    from pycocotools.coco import COCO

    _write_bag(tmp_path / "bag", frames)
    rc, out, err = _run_cli(["dataset", str(tmp_path / "bag"), "-o", str(tmp_path / "ds"), "--all"])
    assert rc == 0, err
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO(str(tmp_path / "ds" / "annotations.json"))
    assert len(coco.dataset["images"]) == 2
    anns = coco.dataset["annotations"]
    assert len(anns) == 6 and {coco.cats[a["category_id"]]["name"] for a in anns} == set(frames[2])
    assert all(a["azimuth_bin"] is not None and np.asarray(a["pose"]).shape == (4, 4) for a in anns)
    for img in coco.dataset["images"]:
        assert (tmp_path / "ds" / img["file_name"]).exists()
    counts = json.loads((tmp_path / "ds" / "report.json").read_text())["counts"]
    assert counts["no_camera_info"] == 1 and counts["wrong_encoding"] == 1
    assert counts["undecodable"] == 1 and counts["no_annotation"] == 1
    assert "wrong_encoding 1" in out


def test_truncated_bag_still_exports(tmp_path, frames):
    _write_bag(tmp_path / "bag", frames, storage="mcap")
    mcap = tmp_path / "bag" / "bag.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size - 100])  # footer and summary gone
    (tmp_path / "bag" / "metadata.yaml").unlink()
    rc, out, _ = _run_cli(["dataset", str(tmp_path / "bag"), "-o", str(tmp_path / "ds"), "--all"])
    assert rc == 0 and "not closed" in out
    data = json.loads((tmp_path / "ds" / "annotations.json").read_text())
    assert len(data["images"]) == 2


def test_dataset_cli_errors(tmp_path):
    rc, _, err = _run_cli(["dataset", str(tmp_path / "missing"), "-o", str(tmp_path / "ds")])
    assert rc == 2 and "no bag" in err
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 64)
    rc, out, _ = _run_cli(["dataset", str(tmp_path / "junk"), "-o", str(tmp_path / "ds2")])
    assert rc == 0 and "0 image(s)" in out


def test_repeated_viewpoints_are_not_kept(tmp_path, frames):
    rgbs, intr, _ = frames
    with BagWriter(tmp_path / "bag") as w:
        w.write(INFO, "sensor_msgs/msg/CameraInfo", 1,
                serialize_message(camera_info_to_msg(intr, header("overhead_optical", 1))))
        for i in range(3):  # the same view three times, then a new one
            w.write(IMG, "sensor_msgs/msg/Image", 10 + i,
                    serialize_message(image_to_msg(rgbs[0], "rgb8", header("overhead_optical", 10 + i))))
        w.write(IMG, "sensor_msgs/msg/Image", 20,
                serialize_message(image_to_msg(rgbs[1], "rgb8", header("overhead_optical", 20))))
    rc, out, err = _run_cli(["dataset", str(tmp_path / "bag"), "-o", str(tmp_path / "ds")])
    assert rc == 0, err
    report = json.loads((tmp_path / "ds" / "report.json").read_text())
    assert report["counts"]["images"] == 2 and report["counts"]["not_novel"] == 2
    assert report["coverage"]["kept"] == 6
    assert (tmp_path / "ds" / "coverage.png").exists()
