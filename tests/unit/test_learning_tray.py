"""Tray detector (arcell.learning.tray): geometry, classes, cache keyed by product content, a tiny
training run in the cell's renderer, locate() output and its errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arcell.frames import rot_z
from arcell.learning import tray
from arcell.learning.checkpoint import CheckpointError
from arcell.products.registry import builtin_product, copy_product

TINY = dict(budget_s=8.0, render_share=0.5, max_frames=6, min_frames=2, min_steps=2, input_size=96, width=4, batch=2)


@pytest.fixture(scope="module")
def product():
    return builtin_product("motor_plate_bolts")


@pytest.fixture(scope="module")
def tiny(product, tmp_path_factory):
    cache = tmp_path_factory.mktemp("tray")
    cfg = tray.TrayConfig(**TINY)
    path = tray.ensure_tray_detector(product, cache, budget_s=cfg.budget_s, config=cfg)
    return cache, cfg, path


def test_axis_rotations_and_plane_projection():
    Rs = tray.axis_rotations()
    assert len(Rs) == 24 and np.allclose(Rs[0], np.eye(3))
    assert all(np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0) for R in Rs)
    assert len({R.tobytes() for R in Rs}) == 24
    from sim.cameras import look_at

    K = np.array([[554.0, 0, 320], [0, 554.0, 240], [0, 0, 1]])
    T = look_at([0.5, 0.0, 1.3], [0.5, 0.0, 0.0], [1.0, 0, 0])
    for p in ([0.4, 0.4, 0.03], [0.6, -0.2, 0.0]):
        uv = tray.project(K, T, np.array([p]))[0]
        assert np.allclose(tray.pixel_to_plane(K, T, uv, p[2]), p, atol=1e-9)
    # a plane behind the camera has no intersection
    assert tray.pixel_to_plane(K, T, (320, 240), 2.0) is None


def test_pose_at_located_moves_the_footprint_centre(product):
    part = product.parts[0]
    T = np.eye(4)
    T[:3, 3] = [0.4, 0.3, 0.05]
    moved = tray.pose_at_located(T, part.mesh.vertices, [0.41, 0.29])
    assert np.allclose(tray.centre_of(part.mesh.vertices, moved)[:2], [0.41, 0.29])
    assert moved[2, 3] == T[2, 3] and np.allclose(moved[:3, :3], T[:3, :3])


def _washer(od: float = 0.007, t: float = 0.0008, n: int = 32) -> np.ndarray:
    """Vertices (2n, 3) of a washer's outer cylinder, its axis along local z."""
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    ring = np.stack([od / 2 * np.cos(a), od / 2 * np.sin(a)], axis=1)
    return np.concatenate([np.c_[ring, np.full(n, -t / 2)], np.c_[ring, np.full(n, t / 2)]])


def test_a_washer_on_edge_is_turned_to_face_the_camera_and_others_are_not():
    """The overhead camera sees a washer stood on edge (axis along world x) edge-on: the holder turns it about
    the vertical until its face's normal points (horizontally) at the camera, and the silhouette it then shows
    is (nearly) the largest any turn gives. A washer lying flat, or one already facing the camera, is not
    turned."""
    eye, at = np.array([0.5, 0.0, 1.3]), np.array([0.352, 0.31, 0.039])
    v = _washer()
    R_edge = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # local z (the axis) -> world x
    turn = tray.facing_yaw(v, R_edge, at, eye)
    normal = rot_z(turn)[:3, :3] @ R_edge @ [0, 0, 1.0]
    to_eye = (eye - at)[:2] / np.linalg.norm((eye - at)[:2])
    # the face's normal within 20 deg of the camera's bearing (either side of the washer faces it); the 5-deg
    # grid and the 3 % window about the largest silhouette (cos 14 deg = 0.97) bound it
    assert math.degrees(math.acos(abs(float(normal[:2] @ to_eye)))) <= 20.0, math.degrees(turn)
    areas = [tray.seen_area(v, rot_z(math.radians(a))[:3, :3] @ R_edge, at, eye) for a in range(-180, 180)]
    shown = tray.seen_area(v, rot_z(turn)[:3, :3] @ R_edge, at, eye)
    # areas[180]: not turned. The silhouette is ~ OD x (OD |n.d| + t): |n.d| = 0.113 edge-on here, 0.26 facing
    # (the camera is 17 deg off this slot's vertical), so facing shows (7*0.26+0.8)/(7*0.113+0.8) = 1.6 x as much
    assert shown >= 0.97 * max(areas) - 1e-12 and shown >= 1.5 * areas[180]
    assert tray.facing_yaw(v, np.eye(3), at, eye) == 0.0  # lying flat: its face is up
    R_facing = rot_z(math.atan2(to_eye[1], to_eye[0]))[:3, :3] @ R_edge  # on edge, already facing the camera
    assert tray.facing_yaw(v, R_facing, at, eye) == 0.0
    cube = np.array(list(np.ndindex(2, 2, 2)), float) * 0.02
    assert tray.facing_yaw(cube, np.eye(3), at, eye) == 0.0


def test_classes_and_content_hash():
    p = builtin_product("belt_drive")
    classes, mapping = tray.part_classes(p, "part")
    assert classes == ["part"] and set(mapping) == set(p.ids)
    classes, mapping = tray.part_classes(p, "shape")
    assert len(classes) < len(p.ids)  # identical washers and screws share a class
    assert mapping["motor_washer_1"] == mapping["motor_washer_2"] == "motor_washer_1"
    assert mapping["motor_pulley"] != mapping["motor_washer_1"]
    cfg = tray.TrayConfig()
    q = copy_product(p)
    assert tray.product_hash(q, cfg) == tray.product_hash(p, cfg)
    q.parts[3].mesh = q.parts[3].mesh.copy()
    q.parts[3].mesh.apply_scale(1.1)
    assert tray.product_hash(q, cfg) != tray.product_hash(p, cfg)
    assert tray.product_hash(p, tray.TrayConfig(seed=1)) != tray.product_hash(p, cfg)
    with pytest.raises(ValueError):
        tray.TrayConfig(grouping="colour")
    with pytest.raises(ValueError):
        tray.TrayConfig(input_size=100)


def test_scene_labels_come_from_the_renderer(product):
    classes, mapping = tray.part_classes(product, "part")
    scene = tray.TrayScene(product, classes, mapping, tray.TrayConfig(), seed=4)
    try:
        s = scene.sample(n_parts=2, arm_jitter=0.0)
        assert s["rgb"].shape == (480, 640, 3)
        assert s["objects"], "no part visible in the tray"
        for o in s["objects"]:
            x0, y0, x1, y1 = o["box"]
            assert x1 > x0 and y1 > y0 and o["pixels"] >= 3
            # the keypoint (projected world centre) lies near the mask box
            assert x0 - 10 <= o["keypoint"][0] <= x1 + 10 and y0 - 10 <= o["keypoint"][1] <= y1 + 10
            slot = scene.cell.tray_slot_pose(o["slot"])
            assert math.hypot(*(o["centre"][:2] - slot[:2, 3])) <= 0.0125  # xy_jitter * sqrt(2) + margin
    finally:
        scene.close()


def test_tiny_training_locate_and_cache(product, tiny, monkeypatch):
    cache, cfg, path = tiny
    assert path.is_file() and path.parent == cache
    model = tray.load_tray(path)
    assert model.classes == ["part"] and model.meta["frames"] >= 1 and model.meta["steps"] >= 1
    # the second call is a cache hit: no training
    monkeypatch.setattr(tray, "train_tray_detector", lambda *a, **k: pytest.fail("trained again"))
    assert tray.ensure_tray_detector(product, cache, budget_s=cfg.budget_s, config=cfg) == path
    rgb, K, T, z = tray.overhead_frame()
    dets = tray.locate(path, rgb, K, T, z, score_threshold=0.0)
    assert dets and dets == sorted(dets, key=lambda d: -d["score"])
    for d in dets[:5]:
        assert d["label"] == "part" and 0 <= d["score"] <= 1 and len(d["box"]) == 4
        x, y = d["xy_world"]
        assert 0.2 < x < 0.6 and 0.15 < y < 0.65  # on the tray region
    near = tray.nearest(dets, dets[0]["xy_world"])
    assert near is dets[0]
    assert tray.nearest(dets, [5.0, 5.0]) is None
    # the executor's Locate callback: the detection nearest the presented part's footprint centre c, turned back
    # into the part frame's xy. This tiny model is untrained: its detections are noise over the tray's ROI, so
    # what is checked is the geometry, exactly. pose_at_located moves the part by (detection - c), so the
    # returned xy is off the slot by exactly the distance of the nearest detection to c (computed here from
    # locate() here, independently): 1e-9 m is floating-point round-off, not a tolerance on the detector.
    # a part whose frame origin is off its footprint centre (20, -10 mm), so the xy returned (the part frame's)
    # differs from the detection's (the footprint centre's)
    from types import SimpleNamespace

    part = SimpleNamespace(id="off_centre", mesh=SimpleNamespace(vertices=product.parts[0].mesh.vertices + [0.02, -0.01, 0]))
    off_product = SimpleNamespace(part=lambda _pid: part)
    T_tray = np.eye(4)
    T_tray[:3, 3] = cell_slot = [0.4, 0.4, 0.05]
    c3 = tray.centre_of(part.mesh.vertices, T_tray)
    assert math.dist(c3[:2], cell_slot[:2]) == pytest.approx(math.hypot(0.02, 0.01))
    c = c3[:2]
    # the callback takes each keypoint (a box centre) back onto the plane of the part's centre height with the
    # part's parallax (box_centre_to_plane), so the same here
    at_c = tray.locate(path, rgb, K, T, z, score_threshold=0.0, centre_z=float(c3[2]))
    back = [tray.box_centre_to_plane(K, T, d["keypoint"], part.mesh.vertices, T_tray) for d in at_c]
    dists = [math.dist(p[:2], c) for p in back if p is not None]
    nearest_m = min(dists)
    loc = tray.executor_locate(path, lambda: (rgb, K, T), z, off_product, score_threshold=0.0, max_dist=1.0)
    xy, info = loc(part.id, 1, T_tray)  # 1 m: larger than the ROI (about 0.4 m), so some detection is taken
    assert info["slot"] == 1 and info["detections"] == len(dets)
    assert xy is not None and len(xy) == 2
    assert math.dist(info["centre_xy"], c) == pytest.approx(nearest_m, abs=1e-9)  # the nearest one was taken
    assert np.allclose(np.asarray(xy) - cell_slot[:2], np.asarray(info["centre_xy"]) - c, rtol=0, atol=1e-9)
    assert math.dist(xy, cell_slot[:2]) == pytest.approx(nearest_m, abs=1e-9)
    # with the cell's max_dist (the default: half the 0.09 m slot pitch, beyond which a detection is nearer a
    # neighbouring slot than this one) a detection is taken only within it, else None (the nominal slot is used)
    from sim.params import CellParams

    half_pitch = CellParams().tray_pitch / 2
    xy_cell, _ = tray.executor_locate(path, lambda: (rgb, K, T), z, off_product, score_threshold=0.0)(part.id, 1,
                                                                                                   T_tray)
    if nearest_m <= half_pitch:
        assert xy_cell is not None and math.dist(xy_cell, cell_slot[:2]) <= half_pitch + 1e-9
    else:
        assert xy_cell is None
    with pytest.raises(ValueError, match="uint8"):
        tray.locate(path, rgb.astype(np.float32), K, T, z)
    with pytest.raises(ValueError, match="uint8"):
        tray.locate(path, rgb[:, :, 0], K, T, z)
    away = T.copy()
    away[:3, 3] += [5.0, 0, 0]  # the tray is out of view
    with pytest.raises(ValueError, match="not in this image"):
        tray.locate(path, rgb, K, away, z)


def test_bad_checkpoints(tmp_path, product, tiny):
    from arcell.learning.train import save_untrained

    with pytest.raises(CheckpointError, match="does not exist"):
        tray.load_tray(tmp_path / "none.pt")
    plain = save_untrained(tmp_path / "plain.pt", ["a"], width=4, orientation_width=4)
    with pytest.raises(CheckpointError, match="not a tray detector"):
        tray.load_tray(plain)
    # a corrupt cache entry is trained again (here: replaced by a stub training)
    cache, cfg, path = tiny
    other = tmp_path / "cache"
    other.mkdir()
    key_path = other / path.name
    key_path.write_bytes(b"garbage")
    calls = []

    def fake_train(prod, out, config, cell_params=None, progress=None):
        calls.append(out)
        out.write_bytes(path.read_bytes())

    import arcell.learning.tray as mod

    orig = mod.train_tray_detector
    mod.train_tray_detector = fake_train
    try:
        assert tray.ensure_tray_detector(product, other, budget_s=cfg.budget_s, config=cfg) == key_path
    finally:
        mod.train_tray_detector = orig
    assert calls == [key_path]
    assert tray.load_tray(key_path).classes == ["part"]


def test_locate_presented_projects_at_the_part_height_and_takes_the_nearest(product):
    """Keypoints made as the centres of the part's silhouette boxes (its projected mesh) at known poses come
    back as the part frame's xy (to 1 um: the fixed point contracts by about the part's size over its range,
    ~0.1, per iteration); a detection below the score or beyond max_dist is not taken. Taken back as the image
    of the part's centre (plain Eq 2.4), the same keypoint is off by the part's parallax."""
    from sim.cameras import look_at

    K = np.array([[554.0, 0, 320], [0, 554.0, 240], [0, 0, 1]])
    T_cam = look_at([0.5, 0.0, 1.3], [0.5, 0.0, 0.0], [1.0, 0, 0])
    verts = product.parts[0].mesh.vertices + [0.02, -0.01, 0]  # frame origin off the footprint centre
    T_tray = np.eye(4)
    T_tray[:3, 3] = [0.4, 0.3, 0.05]
    c = tray.centre_of(verts, T_tray)
    true_c = c + [0.006, -0.004, 0.0]  # where the part's footprint centre really is
    far = c + [0.06, 0.0, 0.0]  # beyond the 45 mm search radius
    uv = np.array([tray.silhouette_box_centre(K, T_cam, verts, tray.pose_at_located(T_tray, verts, q[:2]))
                   for q in (true_c, far, c + [0.001, 0.0, 0.0])])
    dets = [{"keypoint": list(uv[0]), "score": 0.6, "label": "part"},
            {"keypoint": list(uv[1]), "score": 0.9, "label": "part"},
            {"keypoint": list(uv[2]), "score": 0.2, "label": "part"}]  # nearer, but below the score
    xy, info = tray.locate_presented(dets, K, T_cam, verts, T_tray, score_threshold=0.3)
    assert info["detections"] == 3 and info["candidates"] == 2 and info["score"] == 0.6
    assert np.allclose(xy, T_tray[:2, 3] + [0.006, -0.004], rtol=0, atol=1e-6)
    plain = tray.pixel_to_plane(K, T_cam, uv[0], float(c[2]))[:2]
    assert np.linalg.norm(plain - true_c[:2]) > 0.5e-3  # the parallax the box model takes out
    xy2, info2 = tray.locate_presented(dets, K, T_cam, verts, T_tray, score_threshold=0.1)
    assert info2["score"] == 0.2 and np.allclose(xy2, T_tray[:2, 3] + [0.001, 0.0], rtol=0, atol=1e-6)
    assert tray.locate_presented(dets[1:2], K, T_cam, verts, T_tray)[0] is None
    assert tray.locate_presented([], K, T_cam, verts, T_tray) == (None, {"detections": 0, "candidates": 0})


def test_refine_box_cuts_the_part_out_against_the_tray_colour():
    """A detection's box becomes the part's silhouette box: the region unlike the tray's colour (a shaded tray
    is still the tray) holding the box centre; not for small boxes, a region that runs into the window's edge
    (an arm beside the part), or pixels outside ``within`` (the table beside the tray)."""
    img = np.zeros((120, 160, 3), np.uint8)
    img[:] = (30, 60, 140)  # the tray's blue
    img[:, :40] = (15, 30, 70)  # a shaded strip of the tray: the same chromaticity
    img[40:71, 50:91] = (210, 120, 40)  # an orange part: x 50..91, y 40..71 (box [50, 40, 91, 71])
    rg = np.median(tray.chromaticity(img).reshape(-1, 2), axis=0)
    assert tray.refine_box(img, [47.0, 44.0, 86.0, 73.0], rg) == [50.0, 40.0, 91.0, 71.0]
    assert tray.refine_box(img, [60.0, 50.0, 68.0, 58.0], rg) is None  # under 10 px: the net's box stays
    arm = img.copy()
    arm[30:80, 91:150] = (200, 200, 200)  # a white arm touching the part
    assert tray.refine_box(arm, [47.0, 44.0, 86.0, 73.0], rg) is None
    edge = img.copy()
    edge[:, :50] = (190, 180, 160)  # the beige table up to the part's left side
    assert tray.refine_box(edge, [47.0, 44.0, 86.0, 73.0], rg) is None
    within = np.zeros(img.shape[:2], bool)
    within[:, 50:] = True  # the tray's top starts where the table ends
    assert tray.refine_box(edge, [47.0, 44.0, 86.0, 73.0], rg, within=within) == [50.0, 40.0, 91.0, 71.0]


def test_the_azimuth_comes_from_the_silhouettes_axis():
    """axis_of gives a polygon's principal axis; azimuth_from_axis recovers the turn of a plate from the axis its
    silhouette shows (to the 0.5-deg search step: interpolated, the hull's axis is smooth in the turn), and
    gives None where the axis cannot say: a cylinder seen down its axis, an axis no turn in the search gives."""
    from sim.cameras import look_at

    t = np.linspace(0, 2 * math.pi, 64, endpoint=False)
    for deg in (10.0, 95.0, 170.0):
        a = math.radians(deg)
        pts = np.c_[30 * np.cos(t), 10 * np.sin(t)] @ np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
        ang, el = tray.axis_of((pts + 100).astype(np.float32))
        assert abs(math.degrees(ang) - deg) < 0.01 and el == pytest.approx(3.0, rel=0.01)
    K = np.array([[554.0, 0, 320], [0, 554.0, 240], [0, 0, 1]])
    T_cam = look_at([0.5, 0.0, 1.3], [0.5, 0.0, 0.0], [1.0, 0, 0])
    plate = np.array(list(np.ndindex(2, 2, 2)), float) * [0.07, 0.035, 0.006]
    T_nom = np.eye(4)
    T_nom[:3, 3] = [0.40, 0.35, 0.02]
    for turn in (-0.12, 0.0, 0.07):
        T = np.array(T_nom)
        T[:3, :3] = rot_z(turn)[:3, :3]
        T[:2, 3] += tray.centre_of(plate, T_nom)[:2] - tray.centre_of(plate, T)[:2]
        axis, _ = tray.predicted_axis(K, T_cam, plate, T)
        got = tray.azimuth_from_axis(axis, K, T_cam, plate, T_nom)
        assert got is not None and abs(got - turn) < math.radians(0.5), (turn, got)
    assert tray.azimuth_from_axis(axis + math.pi / 2, K, T_cam, plate, T_nom) is None  # 90 deg off: no turn gives it
    a = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    disc = np.concatenate([np.c_[0.01 * np.cos(a), 0.01 * np.sin(a), np.zeros(24)],
                           np.c_[0.01 * np.cos(a), 0.01 * np.sin(a), np.full(24, 0.003)]])
    assert tray.azimuth_from_axis(0.3, K, T_cam, disc, T_nom) is None  # a disc lying flat: no axis to see


def test_the_detector_node_core_serves_a_tray_checkpoint(product, tiny, tmp_path):
    """load_detector tells a tray checkpoint from a plain one; TrayDetector.detect gives locate()'s detections
    in the node's format, and its payload's box centres are the keypoints (what the scenario projects)."""
    from arcell.learning.infer import Detector, detections_payload, load_detector
    from arcell.learning.train import save_untrained
    from arcell_msgs_py import detections

    _, _, path = tiny
    det = load_detector(path)
    assert isinstance(det, tray.TrayDetector) and det.classes == ["part"]
    plain = save_untrained(tmp_path / "plain.pt", ["a"], width=4, orientation_width=4)
    assert isinstance(load_detector(plain), Detector)
    with pytest.raises(CheckpointError, match="is for classes"):
        load_detector(path, expected_classes=["bolt"])
    rgb, K, T, z = tray.overhead_frame()
    got = det.detect(rgb, score_threshold=0.0)
    ref = tray.locate(path, rgb, K, T, z, score_threshold=0.0)
    assert len(got) == len(ref) > 0
    for g, r in zip(got, ref):
        assert g["bbox"] == r["box"] and g["score"] == r["score"] and g["azimuth_deg"] is None
        assert np.allclose(g["position_mm"], np.asarray(r["xy_world"]) * 1000, rtol=0, atol=1e-9)
    data = detections.loads(detections.dumps(detections_payload(got, 2_000_000_000, "overhead_optical")))
    assert all(d["method"] == "tray_centernet" for d in data["detections"])
    kps = tray.keypoints_from_payload(data)
    assert np.allclose([k["keypoint"] for k in kps], [r["keypoint"] for r in ref], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="trained on 640x480"):
        det.detect(rgb[:240, :320].copy())
