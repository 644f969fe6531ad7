"""Jig planner node: assembly plan in (latched), fixing plan out (latched), ~/plan replans on demand.

Every new assembly plan on names.ASSEMBLY_PLAN is planned at once (Algorithm 1, arcell.fixing).
Bad input (unknown parts, empty sequence, a plan for another product, a payload that does not
parse) is logged; the node keeps its last good fixing plan on names.FIXING_PLAN and keeps serving.
Each fixing plan is kept on disk (``plan_cache_dir``) under what it was planned from (product, order,
directions, parameters, the product folder's files): a restarted node, or a replan that gives the
same order again, publishes the kept plan at once instead of planning.
"""

from __future__ import annotations

import sys

from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger

from arcell.fixing.planner import FixingError, FixingPlan
from arcell.fixing.service import (
    JigPlanner,
    JigPlannerParams,
    load_fixing,
    request_from_assembly_plan,
    save_fixing,
)
from arcell_msgs_py import names, schemas
from arcell_msgs_py.fixing import FIXING_PLAN, plan_to_data
from arcell_msgs_py.params import ParamBinding
from arcell_nodes._main import run_node

PARAMS_CLASS = JigPlannerParams


def assembly_plan_data(msg: String) -> dict:
    """The ``data`` of an arcell.assembly_plan/1 message, validated by the sequence planner's module."""
    from arcell_msgs_py.plan import plan_from_msg

    return plan_from_msg(msg)


def summary(plan: FixingPlan) -> str:
    steps = "; ".join(f"{s.index}: {'+'.join(s.moving_parts)} onto {s.bottom_part} ({s.direction}, {s.up} up)"
                      for s in plan.steps)
    tail = "" if plan.complete else f" [stopped: {plan.stop_reason}]"
    return f"{plan.product}: {len(plan.steps)} step(s) {steps}{tail}"


class JigPlannerNode(Node):
    def __init__(self):
        super().__init__(names.JIG_PLANNER)
        self.binding = ParamBinding(self, JigPlannerParams, on_change=self._on_params)
        self.core = JigPlanner(self.binding.params)
        self.assembly: dict | None = None  # the last assembly plan received (may be bad)
        self.assembly_error = ""  # why the last assembly plan message could not be read
        self.fixing: FixingPlan | None = None  # the last good fixing plan (published, latched)
        self._pub = self.create_publisher(String, names.FIXING_PLAN, names.QOS_LATCHED)
        self.create_subscription(String, names.ASSEMBLY_PLAN, self._on_assembly_plan, names.QOS_LATCHED)
        self.create_service(Trigger, "~/plan", self._on_plan)
        self.get_logger().info(f"waiting for assembly plans on {names.ASSEMBLY_PLAN}")

    def _on_params(self, params: JigPlannerParams) -> None:
        self.core = self.core.with_params(params)

    def replan(self) -> tuple[bool, str]:
        """Plan the last assembly plan; publish on success. (ok, message)."""
        kept = f"; keeping the last good fixing plan ({self.fixing.product})" if self.fixing else ""
        if self.assembly_error:
            return False, f"cannot plan fixing: {self.assembly_error}{kept}"
        if self.assembly is None:
            return False, f"no assembly plan received on {names.ASSEMBLY_PLAN} yet"
        try:
            req = request_from_assembly_plan(self.assembly)
            plan = self.core.plan_request(req)
            data = plan_to_data(plan, source={"assembly_plan": {"product": req.product, "order": list(req.sequence)}})
        except (FixingError, schemas.SchemaError) as exc:
            return False, f"cannot plan fixing: {exc}{kept}"
        except Exception as exc:  # a bug must not take the node down; say so loudly
            self.get_logger().error(f"jig planner failed: {type(exc).__name__}: {exc}")
            return False, f"jig planner failed: {type(exc).__name__}: {exc}{kept}"
        self._pub.publish(schemas.to_msg(FIXING_PLAN, data))
        self.fixing = plan
        save_fixing(self.core.params, req, data)
        return True, summary(plan)

    def serve_cached(self) -> tuple[bool, str]:
        """Publish the kept fixing plan of the last assembly plan, if there is one. (served, message)."""
        try:
            data = load_fixing(self.core.params, request_from_assembly_plan(self.assembly))
        except FixingError as exc:  # planning it says why
            return False, str(exc)
        if data is None:
            return False, "no kept fixing plan"
        try:
            plan = FixingPlan.from_dict(data)
            msg = schemas.to_msg(FIXING_PLAN, data)
        except (schemas.SchemaError, FixingError, KeyError, TypeError, ValueError) as exc:
            return False, f"kept fixing plan unusable ({type(exc).__name__}: {exc})"
        self._pub.publish(msg)
        self.fixing = plan
        return True, summary(plan)

    def _on_assembly_plan(self, msg: String) -> None:
        try:
            self.assembly, self.assembly_error = assembly_plan_data(msg), ""
        except schemas.SchemaError as exc:
            self.assembly, self.assembly_error = None, f"bad assembly plan message: {exc}"
        if self.assembly is not None:  # planned before (by this node or the one before a restart)?
            ok, text = self.serve_cached()
            if ok:
                self.get_logger().info(f"kept fixing plan published: {text}")
                return
        ok, text = self.replan()
        if ok:
            self.get_logger().info(f"fixing plan published: {text}")
        else:
            self.get_logger().error(text)

    def _on_plan(self, request, response):
        response.success, response.message = self.replan()
        if not response.success:
            self.get_logger().warning(response.message)
        return response


def main(args=None):
    return run_node(JigPlannerNode, names.JIG_PLANNER, args, start_errors=(ValueError,), exit_code=1)


if __name__ == "__main__":
    sys.exit(main())
