"""The jig_planner node in its own process: assembly plan in, fixing plan out (latched), ~/plan, bad input."""

from __future__ import annotations

import json

import pytest

from tests.ros.graph import REPO, call, start_node, stop, wait_for

pytestmark = pytest.mark.ros


def _assembly_plan(order, directions, product="motor_plate_bolts") -> dict:
    n = len(order)
    return {"product": product, "order": list(order), "directions": list(directions),
            "sequence": [{"part": p, "direction": d} for p, d in zip(order, directions)],
            "feasible": True, "fitness": {"A": 0.0, "C": 0.0}, "max_cstd": 0, "cstd": [0] * n,
            "pareto": [], "timing_s": {}}


def test_jig_planner_node(ros_node, tmp_path):
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from arcell_msgs_py import names
    from arcell_msgs_py.fixing import plan_from_msg
    from arcell_msgs_py.plan import plan_to_msg

    proc = start_node("jig_planner", tmp_path, REPO / "params" / "jig_planner.yaml",
                      params={"product": "motor_plate_bolts", "plan_cache_dir": str(tmp_path / "cache")})
    try:
        got = []
        ros_node.create_subscription(String, names.FIXING_PLAN, lambda m: got.append(plan_from_msg(m)),
                                     names.QOS_LATCHED)
        pub = ros_node.create_publisher(String, names.ASSEMBLY_PLAN, names.QOS_LATCHED)
        client = ros_node.create_client(Trigger, names.private_service(names.JIG_PLANNER, "plan"))
        assert client.wait_for_service(timeout_sec=30.0), "jig_planner did not come up"
        r = call(ros_node, client, Trigger.Request())
        assert not r.success and "no assembly plan" in r.message

        # Table 4.2 Case 2: the bolts come down onto the plate, the motor up into them (the
        # sequence planner's directions are the parts' motions while they are assembled)
        pub.publish(plan_to_msg(_assembly_plan(["plate", "bolts", "motor"], ["-z", "-z", "+z"])))
        assert wait_for(lambda: len(got) >= 1, 30.0, ros_node), "no fixing plan"
        assert [(s.direction, s.bottom_part) for s in got[-1].steps] == [("+z", "plate"), ("-z", "motor")]

        # a new assembly plan (a replan) gives a new fixing plan by itself: Case 1
        pub.publish(plan_to_msg(_assembly_plan(["motor", "plate", "bolts"], ["+z", "-z", "-z"])))
        assert wait_for(lambda: len(got) >= 2, 30.0, ros_node), "no fixing plan after the new assembly plan"
        assert [(s.direction, s.bottom_part) for s in got[-1].steps] == [("+z", "motor"), ("+z", "motor")]
        r = call(ros_node, client, Trigger.Request())
        assert r.success, r.message
        assert wait_for(lambda: len(got) >= 3, 10.0, ros_node)

        # bad input: unknown part, empty sequence (bypassing the sender's validation), another product
        bad = [
            (plan_to_msg(_assembly_plan(["motor", "gear"], ["+z", "-z"])), "unknown"),
            (String(data=json.dumps({"schema": "arcell.assembly_plan/1",
                                     "data": _assembly_plan([], [])})), "order"),
            (plan_to_msg(_assembly_plan(["p5", "p3"], ["+y", "-y"], product="case_study_1")), "case_study_1"),
            (String(data="not json"), "JSON"),
        ]
        for msg, why in bad:
            n = len(got)
            pub.publish(msg)
            wait_for(lambda: False, 0.5, ros_node)
            r = call(ros_node, client, Trigger.Request())
            assert not r.success and why in r.message and "keeping the last good" in r.message, r.message
            assert len(got) == n and proc.poll() is None
        # the last good fixing plan is still the latched one: a late joiner gets Case 1
        late = []
        ros_node.create_subscription(String, names.FIXING_PLAN, lambda m: late.append(plan_from_msg(m)),
                                     names.QOS_LATCHED)
        assert wait_for(lambda: late, 10.0, ros_node)
        assert late[-1].sequence == ("motor", "plate", "bolts")
        # a clean shutdown is part of the test: SIGINT, exit code 0 (run_node returns 0 after Ctrl-C)
        assert stop(proc) == 0, (tmp_path / "jig_planner.log").read_text()
    finally:
        stop(proc)  # after a failure above: only stop it, so the failure is what the test reports


def test_a_restarted_jig_planner_serves_the_kept_fixing_plan_of_the_same_assembly_plan(ros_node, tmp_path):
    from std_msgs.msg import String

    from arcell_msgs_py import names
    from arcell_msgs_py.fixing import plan_from_msg
    from arcell_msgs_py.plan import plan_to_msg

    params = {"product": "motor_plate_bolts", "plan_cache_dir": str(tmp_path / "cache")}
    got = []
    ros_node.create_subscription(String, names.FIXING_PLAN, lambda m: got.append(plan_from_msg(m)), names.QOS_LATCHED)
    pub = ros_node.create_publisher(String, names.ASSEMBLY_PLAN, names.QOS_LATCHED)
    pub.publish(plan_to_msg(_assembly_plan(["plate", "bolts", "motor"], ["-z", "-z", "+z"])))  # latched
    logs = []
    for run in ("first", "restarted"):
        proc = start_node("jig_planner", tmp_path / run, REPO / "params" / "jig_planner.yaml", params=params)
        try:
            n = len(got)
            assert wait_for(lambda n=n: len(got) > n, 60.0, ros_node), f"{run}: no fixing plan"
        finally:
            stop(proc)
        logs.append((tmp_path / run / "jig_planner.log").read_text())
    assert got[0].to_dict() == got[-1].to_dict()
    assert [(s.direction, s.bottom_part) for s in got[-1].steps] == [("+z", "plate"), ("-z", "motor")]
    assert "kept fixing plan published" not in logs[0] and "fixing plan published" in logs[0]
    assert "kept fixing plan published" in logs[1], logs[1]


def test_the_jig_planner_answers_while_it_plans(ros_node, tmp_path):
    """belt_drive's fixing plan takes seconds (10-20 s on 2 cores): the worker plans it while ~/status and
    the parameter services answer, and ~/plan, asked meanwhile, answers when its plan is done."""
    from rcl_interfaces.srv import GetParameters
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from arcell.fixing import service
    from arcell.planning.nsga import GAParams
    from arcell.products import load_product
    from arcell_msgs_py import names
    from arcell_msgs_py.fixing import plan_from_msg
    from arcell_msgs_py.plan import plan_to_msg

    seq, removal = service.planned_sequence(load_product("belt_drive"), GAParams(generations=5, iterations=1, seed=0))
    proc = start_node("jig_planner", tmp_path, REPO / "params" / "jig_planner.yaml",
                      params={"product": "belt_drive", "plan_cache_dir": str(tmp_path / "cache")})
    try:
        got = []
        ros_node.create_subscription(String, names.FIXING_PLAN, lambda m: got.append(plan_from_msg(m)),
                                     names.QOS_LATCHED)
        status = ros_node.create_client(Trigger, names.private_service(names.JIG_PLANNER, "status"))
        params = ros_node.create_client(GetParameters, f"/{names.JIG_PLANNER}/get_parameters")
        plan = ros_node.create_client(Trigger, names.private_service(names.JIG_PLANNER, "plan"))
        r = call(ros_node, status, Trigger.Request(), timeout=60.0)
        assert not r.success and r.message.startswith("idle; no fixing plan"), r.message
        pub = ros_node.create_publisher(String, names.ASSEMBLY_PLAN, names.QOS_LATCHED)
        pub.publish(plan_to_msg(_assembly_plan(seq, removal, product="belt_drive")))
        assert wait_for(lambda: "planning the fixing of belt_drive" in call(ros_node, status, Trigger.Request()).message
                        or got, 60.0, ros_node)
        assert not got, "planned before it could be asked: the test needs a slower plan"
        answer = call(ros_node, params, GetParameters.Request(names=["product"]))  # answered mid-plan
        assert answer.values[0].string_value == "belt_drive"
        r = call(ros_node, plan, Trigger.Request(), timeout=300.0)  # waits for its own plan, then answers
        assert r.success and r.message.startswith("belt_drive:"), r.message
        assert wait_for(lambda: len(got) >= 2, 30.0, ros_node)
        assert len(got[-1].steps) == len(seq) - 1
        assert call(ros_node, status, Trigger.Request()).message.startswith("idle; serving the fixing plan of belt_drive")
    finally:
        stop(proc)


def test_jig_planner_rejects_bad_params(tmp_path):
    proc = start_node("jig_planner", tmp_path, REPO / "params" / "jig_planner.yaml",
                      params={"natural_up": "up"})
    assert proc.wait(30) != 0
    assert "natural_up" in (tmp_path / "jig_planner.log").read_text()
