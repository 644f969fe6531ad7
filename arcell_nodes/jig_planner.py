"""Jig planner node: assembly plan in (latched), fixing plan out (latched), ~/plan replans on demand.

Every new assembly plan on names.ASSEMBLY_PLAN is planned at once (Algorithm 1, arcell.fixing).
Bad input (unknown parts, empty sequence, a plan for another product, a payload that does not
parse) is logged; the node keeps its last good fixing plan on names.FIXING_PLAN and keeps serving.
Each fixing plan is kept on disk (``plan_cache_dir``) under what it was planned from (product, order,
directions, parameters, the product folder's files): a restarted node, or a replan that gives the
same order again, publishes the kept plan at once instead of planning.

Planning runs in a worker thread, not in the executor: while it plans (10-20 s for belt_drive on a
2-core machine) the node's parameters, ``~/status`` and the graph's pings answer. Assembly plans
that arrive during a plan are coalesced: the worker plans the newest next. ``~/plan`` hands the
last assembly plan to the worker and answers when that plan is done.
"""

from __future__ import annotations

import sys
import threading
import time

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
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
    PLAN_WAIT_S = 600.0  # the longest ~/plan waits for its plan before it answers "still planning"

    def __init__(self):
        super().__init__(names.JIG_PLANNER)
        self.binding = ParamBinding(self, JigPlannerParams, on_change=self._on_params)
        self.core = JigPlanner(self.binding.params)
        self.assembly: dict | None = None  # the last assembly plan received (may be bad)
        self.assembly_error = ""  # why the last assembly plan message could not be read
        self.fixing: FixingPlan | None = None  # the last good fixing plan (published, latched)
        self._pub = self.create_publisher(String, names.FIXING_PLAN, names.QOS_LATCHED)
        # the assembly plans and ~/plan in one group (a plan request sees the plan published before it);
        # parameters and ~/status in the default group answer while ~/plan waits for the worker
        plans = MutuallyExclusiveCallbackGroup()
        self.create_subscription(String, names.ASSEMBLY_PLAN, self._on_assembly_plan, names.QOS_LATCHED,
                                 callback_group=plans)
        self.create_service(Trigger, "~/plan", self._on_plan, callback_group=plans)
        self.create_service(Trigger, "~/status", self._on_status)
        self._cv = threading.Condition()
        self._pending: tuple[int, dict] | None = None  # (job number, assembly plan) the worker plans next
        self._submitted = self._finished = 0  # job numbers
        self._result: tuple[bool, str] = (False, "nothing planned yet")
        self._busy: tuple[str, float] | None = None  # (product, monotonic start) while the worker plans
        self._stop = False
        self._worker = threading.Thread(target=self._work, name="jig_planner_worker", daemon=True)
        self._worker.start()
        self.get_logger().info(f"waiting for assembly plans on {names.ASSEMBLY_PLAN}")

    def _on_params(self, params: JigPlannerParams) -> None:
        self.core = self.core.with_params(params)

    def replan(self, assembly: dict | None = None) -> tuple[bool, str]:
        """Plan an assembly plan (default: the last received); publish on success. (ok, message)."""
        kept = f"; keeping the last good fixing plan ({self.fixing.product})" if self.fixing else ""
        if assembly is None:
            if self.assembly_error:
                return False, f"cannot plan fixing: {self.assembly_error}{kept}"
            if self.assembly is None:
                return False, f"no assembly plan received on {names.ASSEMBLY_PLAN} yet"
            assembly = self.assembly
        try:
            req = request_from_assembly_plan(assembly)
            core = self.core
            plan = core.plan_request(req)
            data = plan_to_data(plan, source={"assembly_plan": {"product": req.product, "order": list(req.sequence)}})
        except (FixingError, schemas.SchemaError) as exc:
            return False, f"cannot plan fixing: {exc}{kept}"
        except Exception as exc:  # a bug must not take the node down; say so loudly
            self.get_logger().error(f"jig planner failed: {type(exc).__name__}: {exc}")
            return False, f"jig planner failed: {type(exc).__name__}: {exc}{kept}"
        self._pub.publish(schemas.to_msg(FIXING_PLAN, data))
        self.fixing = plan
        save_fixing(core.params, req, data)
        return True, summary(plan)

    # ------------------------------------------------------------------ the worker
    def _submit(self, assembly: dict) -> int:
        """Hand an assembly plan to the worker (replacing one not yet started); its job number."""
        with self._cv:
            self._submitted += 1
            self._pending = (self._submitted, assembly)
            self._cv.notify_all()
            return self._submitted

    def _work(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._pending is not None or self._stop)
                if self._stop:
                    return
                job, assembly = self._pending
                self._pending = None
                self._busy = (str(assembly.get("product", "?")), time.monotonic())
            ok, text = self.replan(assembly)
            if ok:
                self.get_logger().info(f"fixing plan published: {text}")
            else:
                self.get_logger().error(text)
            with self._cv:
                self._busy = None
                self._finished, self._result = job, (ok, text)
                self._cv.notify_all()

    def status(self) -> str:
        with self._cv:
            busy, queued = self._busy, self._pending is not None
        served = f"serving the fixing plan of {self.fixing.product}" if self.fixing else "no fixing plan yet"
        if busy is None:
            return f"idle; {served}"
        return (f"planning the fixing of {busy[0]} for {time.monotonic() - busy[1]:.1f} s"
                f"{' (a newer assembly plan queued)' if queued else ''}; {served}")

    def destroy_node(self):
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        return super().destroy_node()

    # ------------------------------------------------------------------ callbacks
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
            self.get_logger().error(f"cannot plan fixing: {self.assembly_error}")
            return
        ok, text = self.serve_cached()  # planned before (by this node or the one before a restart)?
        if ok:
            self.get_logger().info(f"kept fixing plan published: {text}")
        else:
            self._submit(self.assembly)

    def _on_plan(self, request, response):
        if self.assembly is None:  # nothing to plan: say why at once
            response.success, response.message = self.replan()
        else:
            job = self._submit(self.assembly)
            with self._cv:
                done = self._cv.wait_for(lambda: self._finished >= job or self._stop, self.PLAN_WAIT_S)
                ok, text = self._result
            if done and self._finished >= job:
                response.success, response.message = ok, text
            else:
                response.success, response.message = False, f"still planning: {self.status()}"
        if not response.success:
            self.get_logger().warning(response.message)
        return response

    def _on_status(self, request, response):
        """success: a fixing plan is served; message: what the worker does."""
        response.success, response.message = self.fixing is not None, self.status()
        return response


def main(args=None):
    return run_node(JigPlannerNode, names.JIG_PLANNER, args, start_errors=(ValueError,), exit_code=1,
                    executor=lambda: MultiThreadedExecutor(num_threads=3))


if __name__ == "__main__":
    sys.exit(main())
