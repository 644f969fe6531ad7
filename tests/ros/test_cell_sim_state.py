"""A cell_sim SIGKILLed under the supervisor comes back with its scene (sim/state.py), over real ROS."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
import trimesh

from arcell.supervision import load_config, specs_from_config, with_cell_state
from tests.ros.graph import call, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.timeout(300)]


def _command(node, client, **req) -> dict:
    from diagnostic_msgs.srv import AddDiagnostics

    from arcell_msgs_py import schemas

    r = call(node, client, AddDiagnostics.Request(load_namespace=schemas.dumps(schemas.CELL_COMMAND, req)))
    assert r.success, r.message
    return schemas.loads(schemas.CELL_COMMAND_RESULT, r.message)


def _scene_status(msg) -> dict | None:
    for st in msg.status:
        if st.name == "cell_sim: scene state":
            return {"level": st.level, "message": st.message, **{kv.key: kv.value for kv in st.values}}
    return None


def test_a_killed_cell_sim_comes_back_with_its_parts_where_they_were(ros_node, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from diagnostic_msgs.srv import AddDiagnostics
    from std_srvs.srv import SetBool

    from arcell_msgs_py import names, schemas
    from arcell_nodes.supervisor import CellSupervisor

    run = tmp_path / "run"
    specs = with_cell_state(specs_from_config(load_config(), ["cell_sim"]), run)
    sup = CellSupervisor(specs, run)
    diags: list = []
    ros_node.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS, diags.append, 10)
    try:
        assert sup.start()
        spawn = ros_node.create_client(AddDiagnostics, names.SPAWN_PART)
        cmd = ros_node.create_client(AddDiagnostics, names.CELL_COMMAND)
        bar, peg = tmp_path / "bar.stl", tmp_path / "peg.stl"
        m = trimesh.creation.box([0.03, 0.12, 0.03])
        m.apply_translation([0, 0, 0.015])
        m.export(bar)
        trimesh.creation.cylinder(radius=0.006, height=0.04).export(peg)
        pose = np.eye(4)
        pose[:3, 3] = [0.55, 0.0, 0.061]  # on the jig bed
        r = call(ros_node, spawn, AddDiagnostics.Request(load_namespace=schemas.dumps(
            schemas.SPAWN_PART, {"id": "bar", "mesh": str(bar), "pose": pose.tolist(), "mass": 0.2})))
        assert r.success, r.message
        slot = _command(ros_node, cmd, op="tray_slot", index=1)["pose"]
        slot = np.asarray(slot)
        slot[2, 3] += 0.02
        _command(ros_node, cmd, op="spawn", part="peg", mesh=str(peg), pose=slot.tolist(), hold=True)
        wait_for(lambda: False, 1.5, ros_node)  # the bar settles into the vented bed
        r = call(ros_node, ros_node.create_client(SetBool, names.JIG_VACUUM), SetBool.Request(data=True))
        assert r.success and "bar" in r.message
        wait_for(lambda: False, 1.0, ros_node)  # a pose save (5 Hz) after the last change
        before = {k: np.asarray(v) for k, v in _command(ros_node, cmd, op="part_poses")["poses"].items()}  # truth
        assert sorted(before) == ["bar", "peg"]

        pid = sup.pid("cell_sim")
        sup.kill("cell_sim", signal.SIGKILL, cause="test")
        assert sup.wait_ready("cell_sim", 120), sup.status()
        assert sup.pid("cell_sim") != pid
        after = {k: np.asarray(v) for k, v in _command(ros_node, cmd, op="part_poses")["poses"].items()}
        assert sorted(after) == ["bar", "peg"]
        for k in before:  # the 1 mm; the orientation to the same order (1 mrad)
            assert np.linalg.norm(after[k][:3, 3] - before[k][:3, 3]) < 1e-3, (k, after[k], before[k])
            assert np.abs(after[k][:3, :3] - before[k][:3, :3]).max() < 1e-3, k
        assert _command(ros_node, cmd, op="held_parts")["parts"] == ["bar"]
        fault = sup.events.faults()[-1]
        print(f"cell_sim restored its scene and was ready {fault['recovery_s']:.2f} s after SIGKILL")

        # the restore is labelled, in the simulator's diagnostics
        t0 = time.monotonic()
        diags.clear()
        assert wait_for(lambda: any(_scene_status(d) for d in diags), 30, ros_node), time.monotonic() - t0
        st = next(s for d in diags if (s := _scene_status(d)))
        assert st["restored"] == "true" and st["restored_parts"] == "bar,peg" and st["restored_held"] == "bar", st
        assert "scene restored from" in st["message"] and st["state_file"].endswith("cell_sim.state.json")
        print(f"restore {st['restore_s']} s, state age {st['state_age_s']} s, save {st['save_ms']} ms "
              f"(max {st['save_max_ms']} ms), {st['bytes']} bytes")
    finally:
        sup.stop()
