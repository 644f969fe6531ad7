"""`arcell replan [--product NAME_OR_DIR]`: make the running sequence planner replan and print the new sequence.

Optionally sets the planner's ``product`` parameter first (the standard SetParameters
service), then calls ``/sequence_planner/replan`` (std_srvs/Trigger) and prints the plan it
published on the latched assembly-plan topic. There is no ``ros2`` CLI here; this is it.
"""

from __future__ import annotations

import sys
import time

HELP = "call the running sequence planner's ~/replan service"


def add_arguments(p) -> None:
    p.add_argument("--product", help="set the planner's product parameter first (built-in name or folder)")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the planner (default 120)")


def _wait(node, future, timeout: float):
    import rclpy

    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        raise TimeoutError("no answer")
    return future.result()


def run(args) -> int:
    import rclpy
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from arcell_msgs_py import names
    from arcell_msgs_py.plan import plan_from_msg

    rclpy.init()
    node = rclpy.create_node("arcell_replan")
    try:
        replan = node.create_client(Trigger, names.private_service(names.SEQUENCE_PLANNER, "replan"))
        if not replan.wait_for_service(timeout_sec=min(args.timeout, 20.0)):
            print(f"arcell replan: no {replan.srv_name} service: is the sequence_planner node running?",
                  file=sys.stderr)
            return 2
        if args.product:
            setp = node.create_client(SetParameters, names.private_service(names.SEQUENCE_PLANNER, "set_parameters"))
            if not setp.wait_for_service(timeout_sec=10.0):
                print("arcell replan: the planner's set_parameters service is not there", file=sys.stderr)
                return 2
            value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=args.product)
            res = _wait(node, setp.call_async(SetParameters.Request(
                parameters=[Parameter(name="product", value=value)])), 20.0).results[0]
            if not res.successful:
                print(f"arcell replan: product {args.product!r} rejected: {res.reason}", file=sys.stderr)
                return 1
        plans: list[dict] = []
        node.create_subscription(String, names.ASSEMBLY_PLAN, lambda m: plans.append(plan_from_msg(m)),
                                 names.QOS_LATCHED)
        t0 = time.perf_counter()
        res = _wait(node, replan.call_async(Trigger.Request()), args.timeout)
        if not res.success:
            print(f"arcell replan: {res.message}", file=sys.stderr)
            return 1
        print(res.message)
        # the latched plan from before the replan may arrive first: wait for the one just made
        product = res.message.split(":", 1)[0]
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (plans and plans[-1]["product"] == product):
            rclpy.spin_once(node, timeout_sec=0.1)
        if plans:
            data = plans[-1]
            print(f"{'step':>4}  {'part':<28} {'direction':<9} {'CSTD':>4}")
            for k, s in enumerate(data["sequence"], 1):
                print(f"{k:>4}  {s['part']:<28} {s['direction']:<9} {s.get('cstd', 0):>4}")
            print(f"replanned in {time.perf_counter() - t0:.2f} s (planner: {data['timing_s'].get('total', 0):.2f} s)")
        return 0
    except TimeoutError:
        print("arcell replan: the planner did not answer in time", file=sys.stderr)
        return 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
