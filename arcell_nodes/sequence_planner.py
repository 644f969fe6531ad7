"""Sequence planner node: assembly sequences from CAD (dissertation ch. 3) as ROS 2 services.

Parameter ``product`` (a built-in name or a product folder) and the GA parameters
(arcell.planning.planner.SequencePlannerParams). Services ``~/plan`` and ``~/replan``
(std_srvs/Trigger, ``message`` = a one-line summary). The plan is published latched on
names.ASSEMBLY_PLAN (schema arcell.assembly_plan/1) with markers on names.PLAN_MARKERS.
A surprise part (``product`` set through SetParameters, or its folder changed on disk)
triggers a replan: only relations touching changed parts are recomputed and the GA is
warm-started from the last Pareto set. Bad input: success=False naming the part and the
problem; the node keeps serving its last good plan. A product with no feasible sequence is
answered the same way, the message naming the parts that cannot leave, a minimal blocking
set for each and the likely cause (arcell.planning.explain). Overlap limits and the mesh
repair limit are parameters (max_fit_overlap_frac, max_overlap_frac, max_repair_volume_pct).
"""

from __future__ import annotations

import sys

from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from arcell.planning.planner import SequencePlanner, SequencePlannerParams
from arcell_msgs_py import names
from arcell_msgs_py.params import ParamBinding
from arcell_msgs_py.plan import plan_markers, plan_to_msg
from arcell_nodes._main import run_node

PARAMS_CLASS = SequencePlannerParams


class SequencePlannerNode(Node):
    def __init__(self):
        super().__init__(names.SEQUENCE_PLANNER)
        self.binding = ParamBinding(self, SequencePlannerParams, on_change=self._on_params)
        self.core = SequencePlanner(self.binding.params)
        self._pub = self.create_publisher(String, names.ASSEMBLY_PLAN, names.QOS_LATCHED)
        self._markers = self.create_publisher(MarkerArray, names.PLAN_MARKERS, names.QOS_LATCHED)
        self.create_service(Trigger, "~/plan", self._on_plan)
        self.create_service(Trigger, "~/replan", self._on_replan)
        self._watch = None
        self._set_watch(self.binding.params.watch_period_s)
        self._pending_start = self.binding.params.plan_on_start
        self._start_timer = self.create_timer(0.05, self._on_start) if self._pending_start else None

    def _set_watch(self, period: float) -> None:
        if self._watch is not None:
            self.destroy_timer(self._watch)
            self._watch = None
        if period > 0:
            self._watch = self.create_timer(period, self._on_watch)

    def _on_params(self, params: SequencePlannerParams) -> None:
        old = self.core.params
        self.core.set_params(params)
        if params.watch_period_s != old.watch_period_s:
            self._set_watch(params.watch_period_s)
        # a new product is replanned by the watch timer (or at once by ~/replan), not inside
        # the SetParameters callback, so the parameter service answers immediately

    def run(self, warm_start: bool) -> tuple[bool, str]:
        ok, text = self.core.plan(warm_start=warm_start)
        if ok:
            self._pub.publish(plan_to_msg(self.core.data))
            self._markers.publish(plan_markers(self.core.data, self.core.positions()))
            self.get_logger().info(f"plan published: {text}")
        else:
            self.get_logger().error(text)
        return ok, text

    def _on_start(self) -> None:
        self.destroy_timer(self._start_timer)
        self._start_timer = None
        self.run(warm_start=False)

    def _on_watch(self) -> None:
        if self.core.data is not None and self.core.stale:
            self.get_logger().info(f"product {self.core.params.product!r} changed: replanning")
            self.run(warm_start=True)

    def _on_plan(self, request, response):
        response.success, response.message = self.run(warm_start=False)
        return response

    def _on_replan(self, request, response):
        response.success, response.message = self.run(warm_start=self.core.data is not None)
        return response


def main(args=None):
    return run_node(SequencePlannerNode, names.SEQUENCE_PLANNER, args, start_errors=(ValueError,), exit_code=1)


if __name__ == "__main__":
    sys.exit(main())
