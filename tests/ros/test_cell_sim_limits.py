"""cell_sim over Fast DDS under abuse: a burst of 200 async service calls is answered in full; commands beyond
the cell's limits are refused with the reason (services: success=False; topics: a warning diagnostic, dropped)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import trimesh

from arcell.params import PARAMS_DIR
from tests.ros.graph import call, start_node, stop, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(300)]

BURST = 200


def test_burst_and_limits(ros_node, tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from diagnostic_msgs.srv import AddDiagnostics
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from std_srvs.srv import SetBool
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from arcell_msgs_py import diagnostics, names, schemas

    proc = start_node("cell_sim", tmp_path / "logs", params_file=PARAMS_DIR / "cell_sim.yaml",
                      params={"camera_rate_hz": 0.0})
    try:
        node = ros_node
        rejected: list[str] = []
        joints = {}

        def on_diag(msg):
            rejected.extend(s.message for s in diagnostics.diagnostics_from_msg(msg)
                            if s.name == "cell_sim: rejected command")

        def on_joints(msg):
            joints.update(zip(msg.name, msg.position))

        node.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS, on_diag, 10)
        node.create_subscription(JointState, names.JOINT_STATES, on_joints, names.QOS_SENSOR)
        grip = node.create_client(SetBool, names.gripper_service("left"), qos_profile=names.QOS_SERVICE)
        assert grip.wait_for_service(timeout_sec=120), "cell_sim did not come up"

        # --- a burst of async calls: every one answered (the queue is 1000 deep, both ends)
        futures = [grip.call_async(SetBool.Request(data=bool(k % 2))) for k in range(BURST)]
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not all(f.done() for f in futures):
            rclpy.spin_once(node, timeout_sec=0.05)
        answered = [f.result() for f in futures if f.done()]
        assert len(answered) == BURST, f"{len(answered)} of {BURST} answered"
        assert all(r.success for r in answered)

        # --- services refuse with the reason
        cmd = node.create_client(AddDiagnostics, names.CELL_COMMAND, qos_profile=names.QOS_SERVICE)
        spawn = node.create_client(AddDiagnostics, names.SPAWN_PART, qos_profile=names.QOS_SERVICE)
        T = np.eye(4)
        T[:3, 3] = [10.0, 0.0, 0.5]
        r = call(node, cmd, AddDiagnostics.Request(load_namespace=schemas.dumps(
            schemas.CELL_COMMAND, {"op": "plan_move", "arm": "left", "pose": T.tolist()})), timeout=60)
        assert not r.success and "beyond its reach" in r.message and "unreachable" in r.message, r.message
        huge = tmp_path / "huge.stl"
        trimesh.creation.box([46.0, 1.0, 1.0]).export(huge)
        flat = tmp_path / "flat.obj"
        flat.write_text("v 0 0 0\nv 0.02 0 0\nv 0 0.02 0\nv 0.02 0.02 0\nf 1 2 3\nf 2 4 3\n")
        for part, mesh, words in (("huge", huge, "46 m across"), ("flat", flat, "zero volume")):
            r = call(node, spawn, AddDiagnostics.Request(load_namespace=schemas.dumps(
                schemas.SPAWN_PART, {"id": part, "mesh": str(mesh)})), timeout=60)
            assert not r.success and words in r.message and f"part {part!r}" in r.message, r.message

        # --- topics: dropped, with a warning diagnostic naming the reason
        assert wait_for(lambda: "stage_yaw" in joints, 60, node)
        pub_stage = node.create_publisher(Float64, names.STAGE_COMMAND, names.QOS_COMMAND)
        pub_traj = node.create_publisher(JointTrajectory, names.arm_trajectory_topic("left"), names.QOS_COMMAND)
        assert wait_for(lambda: pub_stage.get_subscription_count() > 0 and pub_traj.get_subscription_count() > 0,
                        30, node)
        pub_stage.publish(Float64(data=1e308))
        traj = JointTrajectory(joint_names=["left_panda_joint6"])
        traj.points = [JointTrajectoryPoint(positions=[100.0])]
        traj.points[0].time_from_start.sec = 1
        pub_traj.publish(traj)
        assert wait_for(lambda: len(rejected) >= 2, 30, node), rejected
        text = json.dumps(rejected)
        assert "beyond the turntable's range" in text and "outside its URDF limits" in text, text
        wait_for(lambda: False, 1.0, node)
        assert abs(joints["stage_yaw"]) < 1e-3  # the stage did not move
        assert proc.poll() is None
    finally:
        assert stop(proc) is not None
