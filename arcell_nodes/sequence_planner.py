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

Planning runs in a worker thread (arcell.planning.worker) on a multi-threaded executor: while
it plans, parameters and services answer; ``~/plan`` or ``~/replan`` during a plan answers
success=False with "planning ..., N % done"; a new ``product`` cancels the running plan and
plans the new one. SIGINT/SIGTERM cancel the plan and stop the node at once. The last good plan
of each product is cached on disk (``plan_cache_dir``): a restarted node publishes it at start
and replans in the background.
"""

from __future__ import annotations

import sys
import threading
import time

from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from arcell.planning.planner import SequencePlanner, SequencePlannerParams, summarise
from arcell.planning.worker import PlanJob, PlanWorker, load_plan, save_plan
from arcell_msgs_py import names
from arcell_msgs_py.params import ParamBinding
from arcell_msgs_py.plan import plan_markers, plan_to_msg
from arcell_nodes._main import run_node

PARAMS_CLASS = SequencePlannerParams
STOP_WAIT_S = 1.0  # at shutdown: how long a running plan may take to notice it is cancelled


class SequencePlannerNode(Node):
    def __init__(self):
        super().__init__(names.SEQUENCE_PLANNER)
        self.binding = ParamBinding(self, SequencePlannerParams, on_change=self._on_params)
        self.core = SequencePlanner(self.binding.params)
        self.worker = PlanWorker(self.core)
        self._pub = self.create_publisher(String, names.ASSEMBLY_PLAN, names.QOS_LATCHED)
        self._markers = self.create_publisher(MarkerArray, names.PLAN_MARKERS, names.QOS_LATCHED)
        # Reentrant: a service waiting for its plan does not keep the other callbacks waiting.
        group = ReentrantCallbackGroup()
        self.create_service(Trigger, "~/plan", self._on_plan, callback_group=group)
        self.create_service(Trigger, "~/replan", self._on_replan, callback_group=group)
        self.create_service(Trigger, "~/status", self._on_status, callback_group=group)
        self._finish_lock = threading.Lock()
        self._pending: tuple[bool, str] | None = None  # (warm_start, reason) to start once idle
        self._watch = None
        self._set_watch(self.binding.params.watch_period_s)
        self.create_timer(0.1, self._on_tick)
        self._serve_cached()
        if self.binding.params.plan_on_start:
            self._pending = (self.core.data is not None, "start")

    def _serve_cached(self) -> None:
        p = self.binding.params
        data = load_plan(p.plan_cache_dir, p.product)
        if data is None:
            return
        try:
            from arcell.products import load_product

            product = load_product(p.product)
        except Exception as exc:  # the product is gone or broken: the plan would be served for nothing
            self.get_logger().warning(f"cached plan of {p.product!r} not served: {exc}")
            return
        self.core.adopt(data, product)
        self._publish(data)
        self.get_logger().info(f"serving the cached plan: {summarise(data)}")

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
        if params.product != old.product and self.worker.cancel():
            # the running plan is for the old product: stop it and plan the new one
            self.get_logger().info(f"product now {params.product!r}: cancelling the plan of {old.product!r}")
            self._pending = (True, "product changed")

    # --- plans ---
    def _publish(self, data: dict) -> None:
        self._pub.publish(plan_to_msg(data))
        self._markers.publish(plan_markers(data, self.core.positions()))

    def _finish(self, job: PlanJob) -> None:
        """Publish and cache a finished job's plan, once (from whichever callback sees it first)."""
        with self._finish_lock:
            if job.published:
                return
            job.published = True
        if job.ok:
            self._publish(self.core.data)
            save_plan(self.core.params.plan_cache_dir, job.spec, self.core.data)
            self.get_logger().info(f"plan published: {job.text}")
        elif job.cancelled:
            self.get_logger().info(job.text)
        else:
            self.get_logger().error(job.text)

    def _start(self, warm_start: bool, reason: str) -> PlanJob | None:
        job = self.worker.submit(warm_start, reason)
        if job is not None:
            self.get_logger().info(f"planning {job.spec!r} ({reason})")
        return job

    def _on_tick(self) -> None:
        last = self.worker.last
        if last is not None and not last.published:
            self._finish(last)
        if self._pending is not None and not self.worker.busy:
            warm, reason = self._pending
            self._pending = None
            self._start(warm and self.core.data is not None, reason)

    def _on_watch(self) -> None:
        if not self.worker.busy and self._pending is None and self.core.data is not None and self.core.stale:
            self.get_logger().info(f"product {self.core.params.product!r} changed: replanning")
            self._start(True, "product changed on disk")

    def _plan_and_wait(self, warm_start: bool, reason: str) -> tuple[bool, str]:
        job = self._start(warm_start, reason)
        if job is None:
            return False, f"busy: {self.worker.status()}; call again when it is done"
        while not job.done.wait(0.1):
            if not self.context.ok():
                return False, "shutting down"
        self._finish(job)
        return job.ok, job.text

    def _on_plan(self, request, response):
        response.success, response.message = self._plan_and_wait(False, "~/plan")
        return response

    def _on_replan(self, request, response):
        response.success, response.message = self._plan_and_wait(self.core.data is not None, "~/replan")
        return response

    def _on_status(self, request, response):
        """success: a plan is being served; message: what the worker does and the plan served."""
        served = summarise(self.core.data) if self.core.data is not None else "no plan yet"
        response.success = self.core.data is not None
        response.message = f"{self.worker.status()}; serving {served}"
        return response

    def destroy_node(self):
        if self.worker.cancel():
            t0 = time.monotonic()
            stopped = self.worker.join(STOP_WAIT_S)
            self.get_logger().info(f"plan cancelled at shutdown ({'stopped' if stopped else 'still in a step'} "
                                   f"after {time.monotonic() - t0:.2f} s)")
        return super().destroy_node()


def main(args=None):
    return run_node(SequencePlannerNode, names.SEQUENCE_PLANNER, args, start_errors=(ValueError,), exit_code=1,
                    executor=lambda: MultiThreadedExecutor(num_threads=4))


if __name__ == "__main__":
    sys.exit(main())
