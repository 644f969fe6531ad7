"""Round trips of every conversion in arcell_msgs_py (no rclpy.init needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from std_msgs.msg import String

from arcell import frames
from arcell_msgs_py import diagnostics, geometry, images, joints, names, schemas, stamps


def _random_pose(rng) -> np.ndarray:
    q = rng.normal(size=4)
    T = np.eye(4)
    T[:3, :3] = frames.matrix_from_quat(q)
    T[:3, 3] = rng.normal(size=3)
    return T


def test_pose_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = _random_pose(rng)
        assert np.allclose(geometry.pose_from_msg(geometry.pose_to_msg(T)), T, atol=1e-12)
        assert np.allclose(geometry.transform_from_msg(geometry.transform_to_msg(T)), T, atol=1e-12)


def test_pose_of_180_degree_rotations():
    for axis in np.eye(3):
        T = np.eye(4)
        T[:3, :3] = 2 * np.outer(axis, axis) - np.eye(3)  # rotation by pi about axis
        assert np.allclose(geometry.pose_from_msg(geometry.pose_to_msg(T)), T, atol=1e-12)


def test_pose_array_and_stamped_round_trip():
    rng = np.random.default_rng(1)
    poses = np.stack([_random_pose(rng) for _ in range(5)])
    h = stamps.header(names.FRAME_WORLD, 1_234_567_890_123)
    msg = geometry.pose_array_to_msg(poses, h)
    assert msg.header.frame_id == "world"
    assert np.allclose(geometry.pose_array_from_msg(msg), poses)
    assert geometry.pose_array_from_msg(geometry.pose_array_to_msg([], h)).shape == (0, 4, 4)
    ps = geometry.pose_stamped_to_msg(poses[0], h)
    assert np.allclose(geometry.pose_stamped_from_msg(ps), poses[0])


def test_wrench_round_trip_and_bad_input():
    w = np.array([1.5, -2.0, 9.81, 0.01, -0.2, 3.0])
    msg = geometry.wrench_to_msg(w, stamps.header(names.hand_frame("left"), 5))
    assert msg.header.frame_id == "left_panda_hand" and msg.wrench.force.z == pytest.approx(9.81)
    assert np.array_equal(geometry.wrench_from_msg(msg), w)
    h = stamps.header("x", 0)
    for bad in (np.zeros(5), [0, 0, math.nan, 0, 0, 0]):
        with pytest.raises(ValueError):
            geometry.wrench_to_msg(bad, h)


def test_pose_rejects_bad_input():
    with pytest.raises(ValueError):
        geometry.pose_to_msg(np.eye(3))
    bad = np.eye(4)
    bad[0, 3] = math.nan
    with pytest.raises(ValueError):
        geometry.pose_to_msg(bad)
    msg = geometry.pose_to_msg(np.eye(4))
    msg.orientation.w = 0.0
    with pytest.raises(ValueError):
        geometry.pose_from_msg(msg)


def test_stamp_round_trip():
    for t in (0, 1, 999_999_999, 1_000_000_000, 1_765_000_000_123_456_789):
        assert stamps.time_from_msg(stamps.time_to_msg(t)) == t


def test_joint_state_round_trip():
    names_ = tuple(names.arm_joint_names("left")) + (names.STAGE_JOINT,)
    s = joints.JointSample(names_, np.arange(8) * 0.1, np.ones(8), np.zeros(8))
    back = joints.joint_state_from_msg(joints.joint_state_to_msg(s, stamps.header("", 5)))
    assert back.names == names_
    assert np.allclose(back.position, s.position) and np.allclose(back.velocity, 1.0)


def test_trajectory_round_trip_and_validation():
    arm = names.arm_joint_names("right")
    traj = joints.Trajectory(tuple(arm), np.linspace(0, 1, 21).reshape(3, 7), np.array([0.5, 1.25, 2.0]))
    msg = joints.trajectory_to_msg(traj, stamps.header("", 0))
    back = joints.trajectory_from_msg(msg, expected_names=arm)
    assert back.names == traj.names
    assert np.allclose(back.positions, traj.positions) and np.allclose(back.times, traj.times)
    msg.joint_names[0] = "elbow_of_someone_else"
    with pytest.raises(ValueError, match="unknown joint"):
        joints.trajectory_from_msg(msg, expected_names=arm)
    msg = joints.trajectory_to_msg(traj, stamps.header("", 0))
    msg.points[1].positions = [0.0] * 6
    with pytest.raises(ValueError, match="positions for 7 joints"):
        joints.trajectory_from_msg(msg)
    msg = joints.trajectory_to_msg(traj, stamps.header("", 0))
    msg.points[2].positions[3] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        joints.trajectory_from_msg(msg)


@pytest.mark.parametrize(
    "encoding,shape,dtype",
    [("rgb8", (48, 64, 3), np.uint8), ("bgr8", (5, 7, 3), np.uint8), ("mono8", (48, 64), np.uint8),
     ("32SC1", (48, 64), np.int32), ("32FC1", (3, 4), np.float32), ("rgba8", (2, 3, 4), np.uint8),
     ("16UC1", (4, 4), np.uint16)],
)
def test_image_round_trip(encoding, shape, dtype):
    rng = np.random.default_rng(2)
    img = (rng.random(shape) * 200).astype(dtype)
    msg = images.image_to_msg(img, encoding, stamps.header("overhead_optical", 7))
    back = images.image_from_msg(msg)
    assert back.dtype == dtype and back.shape == shape and np.array_equal(back, img)


def test_image_rejects_bad_input():
    with pytest.raises(ValueError, match="unsupported encoding"):
        images.image_to_msg(np.zeros((2, 2, 3)), "yuv422", stamps.header("", 0))
    with pytest.raises(ValueError, match="channel"):
        images.image_to_msg(np.zeros((2, 2)), "rgb8", stamps.header("", 0))
    msg = images.image_to_msg(np.zeros((4, 4, 3), np.uint8), "rgb8", stamps.header("", 0))
    msg.data = bytes(msg.data)[:-5]
    with pytest.raises(ValueError, match="too short"):
        images.image_from_msg(msg)
    msg.encoding = "bayer_rggb8"
    with pytest.raises(ValueError, match="unsupported"):
        images.image_from_msg(msg)


def test_camera_info_round_trip():
    intr = images.Intrinsics(640, 480, 600.0, 601.0, 320.5, 240.5, (0.1, 0.0, 0.0, 0.0, 0.0))
    back = images.camera_info_from_msg(images.camera_info_to_msg(intr, stamps.header("hand_eye_optical", 0)))
    assert back == intr


def test_diagnostics_round_trip():
    st = [diagnostics.Status("cell_sim: rate", diagnostics.WARN, "slow", "sim", {"hz": "9.5"}),
          diagnostics.Status("recorder", diagnostics.OK)]
    back = diagnostics.diagnostics_from_msg(diagnostics.diagnostics_to_msg(st, stamps.header("", 0)))
    assert back == st


def test_schema_envelope_round_trip_and_rejection():
    data = {"ids": ["base", "motor"]}
    msg = schemas.to_msg(schemas.PART_IDS, data)
    assert isinstance(msg, String)
    assert schemas.from_msg(schemas.PART_IDS, msg) == data
    with pytest.raises(schemas.SchemaError, match="arcell.part_ids/1"):
        schemas.to_msg(schemas.PART_IDS, {"ids": [1]})
    with pytest.raises(schemas.SchemaError, match="expected schema"):
        schemas.loads(schemas.PART_IDS, schemas.dumps(schemas.REMOVE_PART, {"id": "x"}))
    with pytest.raises(schemas.SchemaError, match="not JSON"):
        schemas.loads(schemas.PART_IDS, "{nope")
    req = {"id": "pulley", "mesh": "/tmp/p.stl", "pose": np.eye(4).tolist(), "mass": 0.1}
    assert schemas.loads(schemas.SPAWN_PART, schemas.dumps(schemas.SPAWN_PART, req)) == req
    with pytest.raises(schemas.SchemaError):
        schemas.dumps(schemas.SPAWN_PART, {"id": "x", "mesh": "m", "colour": 3})


def test_names_are_consistent():
    assert len(set(names.NODES)) == len(names.NODES)
    for arm in names.ARMS:
        assert len(names.arm_joint_names(arm)) == names.ARM_DOF
        assert names.arm_trajectory_topic(arm).startswith("/cell/")
    for cam in names.CAMERAS:
        assert names.image_topic(cam) != names.gt_mask_topic(cam)


def test_rgb_from_msg_normalises_colour_encodings():
    import numpy as np

    from arcell_msgs_py.images import image_to_msg, rgb_from_msg
    from arcell_msgs_py.stamps import header

    rgb = np.random.default_rng(0).integers(0, 255, (4, 6, 3), dtype=np.uint8)
    h = header("cam", 0)
    assert (rgb_from_msg(image_to_msg(rgb, "rgb8", h)) == rgb).all()
    assert (rgb_from_msg(image_to_msg(rgb[:, :, ::-1].copy(), "bgr8", h)) == rgb).all()
    rgba = np.dstack([rgb, np.full((4, 6), 255, np.uint8)])
    assert (rgb_from_msg(image_to_msg(rgba, "rgba8", h)) == rgb).all()
    import pytest

    with pytest.raises(ValueError, match="encoding"):
        rgb_from_msg(image_to_msg(rgb[:, :, 0].copy(), "mono8", h))
    with pytest.raises(ValueError, match="smaller"):
        rgb_from_msg(image_to_msg(rgb, "rgb8", h), min_size=10)
