"""The cell_sim node in its own process over Fast DDS: streams, commands, services, bad input survived."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from arcell.params import PARAMS_DIR
from tests.ros.graph import call, start_node, stop, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(240)]


class Last:
    """Last message and count of one topic."""

    def __init__(self):
        self.msg, self.n = None, 0

    def __call__(self, msg):
        self.msg, self.n = msg, self.n + 1


def test_cell_sim_streams_obeys_commands_and_survives_bad_input(ros_node, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from diagnostic_msgs.srv import AddDiagnostics
    from geometry_msgs.msg import PoseArray, WrenchStamped
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import CameraInfo, Image, JointState
    from std_msgs.msg import Float64, String
    from std_srvs.srv import SetBool, Trigger
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from arcell_msgs_py import names, schemas
    from arcell_msgs_py.geometry import wrench_from_msg
    from arcell_msgs_py.images import image_from_msg
    from arcell_msgs_py.joints import joint_state_from_msg

    proc = start_node("cell_sim", tmp_path / "logs", params_file=PARAMS_DIR / "cell_sim.yaml")
    try:
        node = ros_node
        subs = {k: Last() for k in ("joints", "clock", "poses", "ids", "jig", "diag")}
        node.create_subscription(JointState, names.JOINT_STATES, subs["joints"], names.QOS_SENSOR)
        node.create_subscription(Clock, names.CLOCK, subs["clock"], 10)
        node.create_subscription(PoseArray, names.GT_PART_POSES, subs["poses"], names.QOS_SENSOR)
        node.create_subscription(String, names.PART_IDS, subs["ids"], names.QOS_LATCHED)
        node.create_subscription(DiagnosticArray, names.JIG_STATE, subs["jig"], names.QOS_SENSOR)
        node.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS, subs["diag"], 10)
        wrenches = {a: Last() for a in names.ARMS}
        for a in names.ARMS:
            node.create_subscription(WrenchStamped, names.wrench_topic(a), wrenches[a], names.QOS_SENSOR)
        cams = {}
        for cam in names.CAMERAS:
            for kind, typ, topic in (("image", Image, names.image_topic(cam)),
                                     ("info", CameraInfo, names.camera_info_topic(cam)),
                                     ("mask", Image, names.gt_mask_topic(cam))):
                cams[cam, kind] = Last()
                node.create_subscription(typ, topic, cams[cam, kind], names.QOS_SENSOR)
        assert wait_for(lambda: all(s.n > 0 for s in cams.values()) and subs["joints"].n > 0
                        and subs["clock"].n > 0 and subs["ids"].n > 0 and all(w.n > 0 for w in wrenches.values()),
                        90, node), \
            {**{k: s.n for k, s in subs.items()}, **{str(k): s.n for k, s in cams.items()},
             **{f"wrench {a}": w.n for a, w in wrenches.items()}}
        for a, w in wrenches.items():  # the wrist wrench: in the hand frame; empty hands touch nothing
            assert w.msg.header.frame_id == names.hand_frame(a)
            assert np.array_equal(wrench_from_msg(w.msg), np.zeros(6)), wrench_from_msg(w.msg)
        img = image_from_msg(cams["overhead", "image"].msg)
        mask = image_from_msg(cams["overhead", "mask"].msg)
        assert img.shape == (480, 640, 3) and mask.shape == (480, 640) and mask.dtype == np.int32
        assert len(np.unique(mask)) >= 4  # table, arms, stage, jig, tray ...
        assert cams["hand_eye", "info"].msg.k[0] == pytest.approx(615.0)
        assert cams["overhead", "image"].msg.header.frame_id == names.camera_frame("overhead")

        def position(name: str) -> float:
            s = joint_state_from_msg(subs["joints"].msg)
            return float(s.position[list(s.names).index(name)])

        # --- commands: arm, stage, vacuum
        arm, jn = "left", names.arm_joint_names("left")
        q0 = [position(j) for j in jn]
        traj_pub = node.create_publisher(JointTrajectory, names.arm_trajectory_topic(arm), names.QOS_COMMAND)
        stage_pub = node.create_publisher(Float64, names.STAGE_COMMAND, names.QOS_COMMAND)

        def traj(joint_names, positions, sec=1):
            msg = JointTrajectory(joint_names=list(joint_names))
            pt = JointTrajectoryPoint(positions=[float(v) for v in positions])
            pt.time_from_start.sec = sec
            msg.points.append(pt)
            return msg

        wait_for(lambda: traj_pub.get_subscription_count() > 0 and stage_pub.get_subscription_count() > 0, 10, node)
        target = list(q0)
        target[0] += 0.4
        traj_pub.publish(traj(jn, target))
        stage_pub.publish(Float64(data=0.5))
        assert wait_for(lambda: abs(position(jn[0]) - target[0]) < 0.02, 30, node), position(jn[0])
        assert wait_for(lambda: abs(position(names.STAGE_JOINT) - 0.5) < 0.02, 30, node)

        # --- bad commands: logged, ignored, the node keeps its state
        traj_pub.publish(traj(["no_such_joint"], [0.0]))
        traj_pub.publish(traj(jn, [0.0] * 6))
        traj_pub.publish(traj(jn, [float("nan")] * 7))
        stage_pub.publish(Float64(data=float("nan")))
        wait_for(lambda: False, 1.5, node)
        assert abs(position(jn[0]) - target[0]) < 0.02 and abs(position(names.STAGE_JOINT) - 0.5) < 0.02

        # --- parts: spawn (good and bad), poses, vacuum holds, remove, reset
        spawn = node.create_client(AddDiagnostics, names.SPAWN_PART)
        remove = node.create_client(AddDiagnostics, names.REMOVE_PART)
        mesh = tmp_path / "bar.stl"
        bar = trimesh.creation.box([0.03, 0.12, 0.03])
        bar.apply_translation([0, 0, 0.015])
        bar.export(mesh)
        pose = np.eye(4)
        pose[:3, 3] = [0.55, 0.0, 0.062]  # just above the jig bed

        def spawn_req(data):
            return AddDiagnostics.Request(load_namespace=schemas.dumps(schemas.SPAWN_PART, data))

        r = call(node, spawn, spawn_req({"id": "bar", "mesh": str(mesh), "pose": pose.tolist(), "mass": 0.2}))
        assert r.success, r.message
        r = call(node, spawn, spawn_req({"id": "ghost", "mesh": str(tmp_path / "missing.stl")}))
        assert not r.success and "not found" in r.message
        corrupt = tmp_path / "corrupt.stl"
        corrupt.write_bytes(b"solid x\n facet garbage \x00\x01")
        r = call(node, spawn, spawn_req({"id": "junk", "mesh": str(corrupt)}))
        assert not r.success and r.message.startswith("cannot spawn part")
        r = call(node, spawn, AddDiagnostics.Request(load_namespace="{not json"))
        assert not r.success and "JSON" in r.message
        r = call(node, spawn, spawn_req({"id": "bar", "mesh": str(mesh)}))
        assert not r.success and "exists" in r.message
        assert wait_for(lambda: subs["ids"].msg is not None
                        and schemas.from_msg(schemas.PART_IDS, subs["ids"].msg)["ids"] == ["bar"], 10, node)
        assert wait_for(lambda: subs["poses"].msg is not None and len(subs["poses"].msg.poses) == 1, 10, node)
        wait_for(lambda: False, 1.0, node)  # settle on the vented bed

        vac = node.create_client(SetBool, names.JIG_VACUUM)
        r = call(node, vac, SetBool.Request(data=True))
        assert r.success and "bar" in r.message
        assert wait_for(lambda: subs["jig"].msg is not None and
                        {kv.key: kv.value for kv in subs["jig"].msg.status[0].values}.get("held") == "bar", 10, node)
        assert call(node, vac, SetBool.Request(data=False)).success
        grip = node.create_client(SetBool, names.gripper_service("right"))
        assert call(node, grip, SetBool.Request(data=True)).success
        assert wait_for(lambda: position("right_panda_finger_joint1") < 0.01, 20, node)

        r = call(node, remove, AddDiagnostics.Request(load_namespace=schemas.dumps(schemas.REMOVE_PART, {"id": "nope"})))
        assert not r.success and "unknown part" in r.message
        r = call(node, remove, AddDiagnostics.Request(load_namespace=schemas.dumps(schemas.REMOVE_PART, {"id": "bar"})))
        assert r.success, r.message

        # --- a parameter set with a wrong type is rejected with a reason
        setp = node.create_client(SetParameters, f"/{names.CELL_SIM}/set_parameters")
        bad = Parameter(name="camera_rate_hz", value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                                    string_value="fast"))
        res = call(node, setp, SetParameters.Request(parameters=[bad]))
        assert not res.results[0].successful

        reset = node.create_client(Trigger, names.RESET_CELL)
        assert call(node, reset, Trigger.Request()).success
        assert wait_for(lambda: abs(position(jn[0]) - q0[0]) < 0.02, 20, node)

        # --- still alive and streaming, sim time running, diagnostics report the real-time factor
        n_img = cams["overhead", "image"].n
        assert wait_for(lambda: cams["overhead", "image"].n > n_img and subs["diag"].msg is not None, 20, node)
        diag = {kv.key: kv.value for kv in subs["diag"].msg.status[0].values}
        print(f"cell_sim diagnostics: {json.dumps(diag)}")
        assert math.isfinite(float(diag["rtf"]))
        assert proc.poll() is None
    finally:
        rc = stop(proc)
    log = (tmp_path / "logs" / "cell_sim.log").read_text()
    assert rc == 0, log[-3000:]
    # each bad command was reported with its reason
    for reason in ("unknown joint names ['no_such_joint']", "point 0 has 6 positions for 7 joints",
                   "point 0 has NaN or inf positions", "stage angle must be finite, got nan"):
        assert reason in log, reason


def test_viewer_stream_keeps_its_wall_clock_floor_when_the_cameras_are_slow(ros_node, tmp_path):
    """With the cell's cameras at 0.1 Hz of sim time (the scenario runs them at 0.5 Hz), a watched viewer
    stream still delivers frames: view-only renders fill in at view_rate_hz (wall clock), scaled to
    view_width, and none of them appears on image_raw (perception and the bag see the camera rate only)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import CompressedImage, Image

    from arcell.dashboard.views import decode_jpeg
    from arcell_msgs_py import names
    from arcell_msgs_py.diagnostics import diagnostics_from_msg

    proc = start_node("cell_sim", tmp_path / "logs", params_file=PARAMS_DIR / "cell_sim.yaml",
                      params={"camera_rate_hz": 0.1, "view_rate_hz": 2.0, "view_width": 160})
    try:
        node = ros_node
        view, raw, diag = Last(), Last(), Last()
        node.create_subscription(CompressedImage, names.view_topic("overhead"), view, names.QOS_SENSOR)
        node.create_subscription(Image, names.image_topic("overhead"), raw, names.QOS_SENSOR)
        node.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS, diag, 10)
        # 0.1 Hz of sim time at real_time: true gives at most one camera frame per 10 s; the floor gives 2 Hz
        assert wait_for(lambda: view.n >= 6, 120, node), (view.n, raw.n)
        img = decode_jpeg(bytes(view.msg.data))
        assert img.shape == (120, 160, 3) and img.std() > 5  # a scene, not a blank
        assert view.msg.format == "rgb8; jpeg compressed bgr8"
        assert view.msg.header.frame_id == names.camera_frame("overhead")
        assert wait_for(lambda: diag.msg is not None and any(
            s.name == "cell_sim: rate" and int(s.values.get("overhead_view_only", 0)) > 0
            for s in diagnostics_from_msg(diag.msg)), 30, node)
        st = next(s for s in diagnostics_from_msg(diag.msg) if s.name == "cell_sim: rate")
        # every view-only frame stayed off image_raw: the camera frames it published are its own ticks
        assert int(st.values["overhead_frames"]) <= 1 + float(st.values["sim_time_s"]) * 0.1
        assert raw.n <= int(st.values["overhead_frames"])
    finally:
        stop(proc)
