"""Annotator core on synthetic (renderer-free) frames: poses, counts, schema, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arcell.perception import objects
from arcell.perception.annotator import (
    Annotator,
    AnnotatorParams,
    annotate_frame,
    azimuth_bin,
)
from arcell.perception.markers import render_pedestal_plane
from arcell_msgs_py import detections as det_msgs
from sim.cameras import look_at

K = np.array([[615.0, 0, 320.0], [0, 615.0, 240.0], [0, 0, 1]])


@pytest.fixture(scope="module")
def db():
    return objects.load_db()


def _yaw(deg: float, xyz=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = math.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T[:3, 3] = xyz
    return T


def _frame(db, label, T_table_ped, eye=(0.35, 0.25, 0.5), target=(0.0, 0.0, 0.0)):
    """A synthetic frame of one pedestal and the camera pose (table frame = world)."""
    obj = db.get(label)
    T_tc = look_at(np.asarray(eye) + T_table_ped[:3, 3], np.asarray(target) + T_table_ped[:3, 3])
    img = render_pedestal_plane(obj.pedestal, db.dictionary, list(obj.marker_ids), K,
                                np.linalg.inv(T_tc) @ T_table_ped)
    return img, T_tc


def test_database_holds_the_six_objects_of_table_2_1(db):
    assert db.labels == ["PB-A", "PB-B", "P-A", "P-B", "C-A", "C-B"]
    feats = [o.feature for o in db]
    assert feats.count("tall object") == 2 and feats.count("deformable object") == 2
    assert feats.count("small object") == 2
    tall = [o.height for o in db if o.feature == "tall object"]
    small = [o.height for o in db if o.feature == "small object"]
    assert min(tall) > 2 * max(small) / 1.2
    for o in db:
        assert 2 <= len(o.shape) <= 3
        assert o.footprint_radius() < o.pedestal.inner_radius  # markers never under the object
        assert all(db.owner(m)[0] is o for m in o.marker_ids)
    assert db.owner(999) is None


def test_database_rejects_bad_entries(tmp_path):
    bad = [
        "objects:\n  - {label: A, shape: [{type: sphere, height: 0.1, radius: 0.02}]}\n",
        "objects:\n  - {label: A, shape: [{type: box, height: 0.1}]}\n",
        "objects:\n  - {label: A, shape: [{type: cylinder, height: 0.1, radius: 0.02}]}\n"
        "  - {label: B, first_marker_id: 5, shape: [{type: cylinder, height: 0.1, radius: 0.02}]}\n",
        "dictionary: DICT_4X4_50\nobjects:\n  - {label: A, first_marker_id: 45, "
        "shape: [{type: cylinder, height: 0.1, radius: 0.02}]}\n",
        "objects:\n  - {label: A, colour: red, shape: [{type: cylinder, height: 0.1, radius: 0.02}]}\n",
    ]
    for i, text in enumerate(bad):
        f = tmp_path / f"bad{i}.yaml"
        f.write_text(text)
        with pytest.raises(ValueError):
            objects.load_db(f)


def test_product_parts_join_the_database(db):
    from arcell.products import list_products

    name = "motor_plate_bolts" if "motor_plate_bolts" in list_products() else list_products()[0]
    full = db.with_product(name)
    parts = [o for o in full if o.part_id is not None]
    assert parts and len(full) == len(db) + len(parts)
    ids = [m for o in full for m in o.marker_ids]
    assert len(ids) == len(set(ids))
    for o in parts:
        assert o.footprint_radius() < o.pedestal.inner_radius + 1e-9


@pytest.mark.parametrize("yaw", [0.0, 37.0, 135.0, 290.0])
def test_multi_marker_pose_azimuth_and_position(db, yaw):
    T_tp = _yaw(yaw, (0.12, -0.05, 0.0))
    img, T_tc = _frame(db, "C-A", T_tp)
    res = Annotator(db, K, camera_in_table=T_tc).annotate(img)
    assert res.counts["markers"] >= 10 and res.counts["unknown_marker_ids"] == 0
    (a,) = res.objects
    assert a.label == "C-A" and a.method == "multi"
    assert abs((a.azimuth_deg - yaw + 180) % 360 - 180) < 0.5
    assert math.hypot(a.table_position_mm[0] - 120.0, a.table_position_mm[1] + 50.0) < 1.5
    assert a.azimuth_bin == azimuth_bin(yaw)
    assert a.reprojection_px < 1.5


def test_any_visible_subset_of_markers_is_enough(db):
    obj = db.get("PB-B")
    T_tp = _yaw(20.0)
    img, T_tc = _frame(db, "PB-B", T_tp)
    ann = Annotator(db, K, camera_in_table=T_tc)
    full = ann.annotate(img).objects[0]
    # blank out all but 3 markers (in the image, by their projected areas)
    T_cp = np.linalg.inv(T_tc) @ T_tp
    hidden = img.copy()
    for k in range(3, obj.pedestal.n_markers):
        c = obj.pedestal.marker_corners(k) @ T_cp[:3, :3].T + T_cp[:3, 3]
        uv = (c @ K.T)[:, :2] / (c @ K.T)[:, 2:]
        ctr = uv.mean(0)
        import cv2

        cv2.fillConvexPoly(hidden, np.round(ctr + (uv - ctr) * 1.2).astype(np.int32), (110, 110, 110))
    res = ann.annotate(hidden)
    (a,) = res.objects
    assert len(a.marker_ids) == 3
    assert abs((a.azimuth_deg - full.azimuth_deg + 180) % 360 - 180) < 1.0
    assert math.dist(a.table_position_mm, full.table_position_mm) < 3.0


def test_single_marker_variant_uses_one_marker_and_noise(db):
    T_tp = _yaw(60.0)
    img, T_tc = _frame(db, "P-A", T_tp)
    res = Annotator(db, K, AnnotatorParams(method="single"), camera_in_table=T_tc).annotate(img)
    (a,) = res.objects
    assert a.method == "single" and len(a.marker_ids) == 1
    assert abs((a.azimuth_deg - 60.0 + 180) % 360 - 180) < 5.0
    assert res.mask.any() and not np.array_equal(res.masked, img)


def test_frames_without_markers_and_unknown_ids_are_counted(db):
    ann = Annotator(db, K)
    blank = np.full((480, 640, 3), 120, np.uint8)
    res = ann.annotate(blank)
    assert res.objects == [] and res.counts["markers"] == 0
    assert np.array_equal(res.masked, blank)
    # a pedestal whose ids the database does not know
    stranger = objects.ObjectModel("X", "x", tuple(range(900, 912)), db.get("C-A").shape, db.get("C-A").pedestal)
    T_tc = look_at([0.3, 0.2, 0.5], [0, 0, 0])
    img = render_pedestal_plane(stranger.pedestal, db.dictionary, list(stranger.marker_ids), K, np.linalg.inv(T_tc))
    res = ann.annotate(img)
    assert res.objects == [] and res.counts["unknown_marker_ids"] == res.counts["markers"] > 0
    assert ann.totals["frames"] == 2 and ann.totals["frames_without_markers"] == 1
    assert ann.totals["unknown_marker_ids"] == res.counts["unknown_marker_ids"]


def test_bad_frames_never_raise(db):
    ann = Annotator(db, K)
    for bad in (np.zeros((480, 640), np.uint8), np.zeros((480, 640, 3), np.float32), np.zeros((4,), np.uint8)):
        res = ann.annotate(bad)
        assert res.objects == [] and res.counts.get("bad_frames") == 1
    assert ann.totals["bad_frames"] == 3
    with pytest.raises(ValueError):
        Annotator(db, None)
    with pytest.raises(ValueError):
        AnnotatorParams(method="triple")
    with pytest.raises(ValueError):
        AnnotatorParams(camera_in_table=[1.0] * 16)


def test_payload_follows_the_detections_schema(db):
    T_tp = _yaw(90.0, (0.0, 0.1, 0.0))
    img, T_tc = _frame(db, "C-B", T_tp)
    data, masked = annotate_frame(img, K, db, camera_in_table=T_tc, stamp_ns=1_500_000_000, frame_id="hand_eye_optical")
    det_msgs.validate(data)
    assert masked.shape == img.shape
    assert data["header"] == {"stamp": {"sec": 1, "nanosec": 500_000_000}, "frame_id": "hand_eye_optical"}
    d = data["detections"][0]
    assert d["results"][0]["hypothesis"]["class_id"] == "C-B" and d["azimuth_bin"] == 2
    assert set(d["bbox"]) == {"center", "size_x", "size_y"} and d["bbox"]["size_x"] > 0
    assert np.allclose(np.asarray(d["table_pose"])[:3, 3], [0.0, 0.1, 0.0], atol=0.003)
    msg = det_msgs.detections_to_msg(data)
    assert det_msgs.detections_from_msg(msg) == data
    broken = dict(data, detections=[dict(d, azimuth_bin=9)])
    with pytest.raises(det_msgs.schemas.SchemaError):
        det_msgs.validate(broken)


def test_azimuth_bins_are_centred_on_multiples_of_45():
    assert [azimuth_bin(a) for a in (0, 22.4, 22.6, 45, 180, 337.4, 337.6, 359.9, -10)] == [0, 0, 1, 1, 4, 7, 0, 0, 0]


@pytest.mark.parametrize("angle", [0.3, 2.9, -3.1])
def test_detection_orientation_is_the_pose_rotation(angle):
    from arcell.frames import matrix_from_quat
    from arcell.perception.annotator import ObjectAnnotation

    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    T[:3, 3] = [0.1, -0.2, 0.5]
    ann = ObjectAnnotation("PB-A", [3], T, None, (0, 0, 10, 10), 0.0, 0, None, 0.5, "multi")
    o = ann.to_dict()["results"][0]["pose"]["pose"]["orientation"]
    q = np.array([o["x"], o["y"], o["z"], o["w"]])
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    np.testing.assert_allclose(matrix_from_quat(q), T[:3, :3], atol=1e-12)
