"""The sequence planner node in its own process: plan, latched plan, SetParameters swap + replan, bad input."""

from __future__ import annotations

import pytest

from tests.ros.graph import REPO, call, start_node, stop, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _set_product(node, value: str):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    client = node.create_client(SetParameters, "/sequence_planner/set_parameters")
    req = SetParameters.Request(parameters=[Parameter(
        name="product", value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value))])
    return call(node, client, req, timeout=30.0).results[0]


def test_plan_swap_replan_and_bad_product(ros_node, tmp_path):
    from std_msgs.msg import String
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import MarkerArray

    from arcell.planning.recheck import recheck_sequence
    from arcell.products import load_product
    from arcell_msgs_py import names
    from arcell_msgs_py.plan import plan_from_msg

    proc = start_node("sequence_planner", tmp_path, REPO / "params" / "sequence_planner.yaml",
                      {"product": "belt_drive", "iterations": 2, "generations": 15, "replan_generations": 5,
                       "plan_on_start": False, "watch_period_s": 0.0})
    try:
        node = ros_node
        plan_cli = node.create_client(Trigger, "/sequence_planner/plan")
        replan_cli = node.create_client(Trigger, "/sequence_planner/replan")
        res = call(node, plan_cli, Trigger.Request(), timeout=60.0)
        assert res.success, res.message
        assert res.message.startswith("belt_drive: 33 parts, feasible")

        # a late joiner gets the latched plan and its markers
        plans, markers = [], []
        node.create_subscription(String, names.ASSEMBLY_PLAN, lambda m: plans.append(plan_from_msg(m)),
                                 names.QOS_LATCHED)
        node.create_subscription(MarkerArray, names.PLAN_MARKERS, markers.append, names.QOS_LATCHED)
        assert wait_for(lambda: plans and markers, 20.0, node), "no latched plan"
        first = plans[-1]
        assert first["product"] == "belt_drive" and first["feasible"] and len(first["order"]) == 33
        assert len(markers[-1].markers) == 1 + 2 * 33

        # a surprise part: a larger flanged pulley arrives
        assert _set_product(node, "belt_drive_big_pulley").successful
        res = call(node, replan_cli, Trigger.Request(), timeout=60.0)
        assert res.success, res.message
        assert wait_for(lambda: plans[-1]["product"] == "belt_drive_big_pulley", 20.0, node)
        new = plans[-1]
        assert new["feasible"]
        rel = new["relations"]
        assert 0 < rel["pairs_computed"] < rel["pairs"]  # only pairs touching the swapped part
        swapped = load_product("belt_drive_big_pulley")
        assert recheck_sequence(swapped, new["order"], new["directions"], ring_scale=rel["ring_scale"]) == []

        # bad input: success=False naming the problem; the last good plan stays
        n_before = len(plans)
        assert _set_product(node, str(tmp_path / "no_such_product")).successful
        res = call(node, replan_cli, Trigger.Request(), timeout=60.0)
        assert not res.success
        assert "no_such_product" in res.message and "keeping the last good plan" in res.message
        # a corrupt mesh in a product folder: the message names the part
        from arcell.products import save_product

        folder = tmp_path / "corrupt"
        save_product(load_product("motor_plate_bolts"), folder)
        (folder / "meshes" / "plate.stl").write_bytes(b"solid garbage\n not a mesh \x00\x01")
        assert _set_product(node, str(folder)).successful
        res = call(node, replan_cli, Trigger.Request(), timeout=60.0)
        assert not res.success and "plate" in res.message and "keeping the last good plan" in res.message
        wait_for(lambda: False, 1.0, node)
        assert len(plans) == n_before
        late = []
        node.create_subscription(String, names.ASSEMBLY_PLAN, lambda m: late.append(plan_from_msg(m)),
                                 names.QOS_LATCHED)
        assert wait_for(lambda: late, 20.0, node)
        assert late[-1]["product"] == "belt_drive_big_pulley"
        assert proc.poll() is None

        # `arcell replan` (there is no ros2 CLI here): set the product, call ~/replan, print the sequence
        import os
        import subprocess
        import sys

        out = subprocess.run([sys.executable, "-m", "arcell.cli.main", "replan", "--product", "belt_drive_long_shaft"],
                             env=os.environ.copy(), cwd=REPO, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        assert out.stdout.startswith("belt_drive_long_shaft: 33 parts, feasible") and "output_shaft" in out.stdout
        assert wait_for(lambda: plans[-1]["product"] == "belt_drive_long_shaft", 20.0, node)
        # a clean shutdown is part of the test: SIGINT, exit code 0 (run_node returns 0 after Ctrl-C)
        assert stop(proc) == 0, (tmp_path / "sequence_planner.log").read_text()
    finally:
        stop(proc)  # after a failure above: only stop it, so the failure is what the test reports


def _set(node, **values):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    def value(v):
        if isinstance(v, str):
            return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=v)
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=int(v))

    client = node.create_client(SetParameters, "/sequence_planner/set_parameters")
    req = SetParameters.Request(parameters=[Parameter(name=k, value=value(v)) for k, v in values.items()])
    return [r.successful for r in call(node, client, req, timeout=30.0).results]


def test_answers_while_planning_cancels_on_new_product_and_serves_its_cache_after_restart(ros_node, tmp_path):
    from rcl_interfaces.srv import GetParameters
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from arcell_msgs_py import names
    from arcell_msgs_py.plan import plan_from_msg

    long_plan = {"product": "belt_drive", "iterations": 10, "generations": 5000, "plan_on_start": True,
                 "replan_generations": 5000, "replan_iterations": 10,
                 "watch_period_s": 0.0, "plan_cache_dir": str(tmp_path / "cache")}
    node = ros_node
    status = node.create_client(Trigger, "/sequence_planner/status")
    replan = node.create_client(Trigger, "/sequence_planner/replan")
    get = node.create_client(GetParameters, "/sequence_planner/get_parameters")
    plans = []
    node.create_subscription(String, names.ASSEMBLY_PLAN, lambda m: plans.append(plan_from_msg(m)),
                             names.QOS_LATCHED)

    def planning():
        return call(node, status, Trigger.Request(), timeout=20.0).message.startswith("planning")

    proc = start_node("sequence_planner", tmp_path, REPO / "params" / "sequence_planner.yaml", long_plan)
    try:
        assert wait_for(planning, 60.0, node), "the start-up plan never ran"
        # the executor is free while the worker plans
        assert call(node, get, GetParameters.Request(names=["product"]), timeout=20.0).values[0].string_value \
            == "belt_drive"
        busy = call(node, replan, Trigger.Request(), timeout=20.0)
        assert not busy.success and "% done" in busy.message and "belt_drive" in busy.message
        # a new product cancels the running plan and is planned instead
        assert all(_set(node, generations=5, iterations=1, product="motor_plate_bolts"))
        assert wait_for(lambda: plans and plans[-1]["product"] == "motor_plate_bolts", 120.0, node)
        assert not any(p["product"] == "belt_drive" for p in plans)
        # a long plan again, then SIGINT: the node stops (cancelling it) with exit code 0
        assert all(_set(node, generations=5000, iterations=10))
        replan.call_async(Trigger.Request())  # starts it; the answer comes when it is done
        assert wait_for(planning, 30.0, node)
    finally:
        rc = stop(proc, timeout=10.0)
    assert rc == 0, (tmp_path / "sequence_planner.log").read_text()[-3000:]

    # Restarted: the cached plan of its product is published at once, a replan runs behind it.
    plans.clear()
    proc = start_node("sequence_planner", tmp_path / "again", REPO / "params" / "sequence_planner.yaml",
                      {**long_plan, "product": "motor_plate_bolts"})
    try:
        assert wait_for(lambda: plans, 60.0, node)
        assert plans[0]["product"] == "motor_plate_bolts"
        assert wait_for(planning, 30.0, node)
        msg = call(node, status, Trigger.Request(), timeout=20.0).message
        assert "serving motor_plate_bolts" in msg, msg
    finally:
        assert stop(proc, timeout=10.0) == 0


def test_cell_feasible_parameter_plans_for_the_hands(ros_node, tmp_path):
    """The node's cell_feasible parameter, set at run time: the next plan is judged for the cell's two-finger
    hands (arcell.planning.cell_feasible) and its payload says what they cannot do."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from arcell_msgs_py import names
    from arcell_msgs_py.plan import plan_from_msg

    proc = start_node("sequence_planner", tmp_path, REPO / "params" / "sequence_planner.yaml",
                      {"product": "case_study_1", "iterations": 3, "generations": 40, "plan_on_start": False,
                       "watch_period_s": 0.0, "plan_cache_dir": str(tmp_path / "cache")})
    try:
        node = ros_node
        plans = []
        node.create_subscription(String, names.ASSEMBLY_PLAN, lambda m: plans.append(plan_from_msg(m)),
                                 names.QOS_LATCHED)
        plan_cli = node.create_client(Trigger, "/sequence_planner/plan")
        res = call(node, plan_cli, Trigger.Request(), timeout=60.0)
        assert res.success and "cell:" not in res.message, res.message
        assert wait_for(lambda: plans, 20.0, node) and "cell" not in plans[-1]
        client = node.create_client(SetParameters, "/sequence_planner/set_parameters")
        req = SetParameters.Request(parameters=[Parameter(name="cell_feasible", value=ParameterValue(
            type=ParameterType.PARAMETER_BOOL, bool_value=True))])
        assert call(node, client, req, timeout=30.0).results[0].successful
        res = call(node, plan_cli, Trigger.Request(), timeout=60.0)
        assert res.success and "cell: 1 step(s) the hands cannot do" in res.message, res.message
        assert wait_for(lambda: len(plans) >= 2, 20.0, node)
        cell = plans[-1]["cell"]
        # one step the hands cannot do (the pin crosses the bolt: a quarter tilt before it), no new base
        assert cell["steps_with_issues"] == 1 and cell["new_bases"] == [] and plans[-1]["order"][-1] == "p4"
        assert plans[-1]["params"]["cell_feasible"] is True
        assert stop(proc) == 0, (tmp_path / "sequence_planner.log").read_text()
    finally:
        stop(proc)
