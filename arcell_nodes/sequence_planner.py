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
of each product is cached on disk (``plan_cache_dir``, with its parts' positions for the markers): a
restarted node publishes it and its markers as it starts, before it has even imported the planner
(trimesh, pymoo: 1-2 s), which it loads in a background thread; meanwhile ``~/status`` and the
parameters answer at once ("loading the planner"), and ``~/plan`` / ``~/replan`` wait for the load
before they plan (their answer comes after a plan anyway). Then it replans in the background.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from arcell.planning.params import SequencePlannerParams
from arcell.planning.worker import PlanJob, PlanWorker, load_cached, save_plan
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
        self.core = None  # arcell.planning.planner.SequencePlanner, once the loader has built it
        self.worker: PlanWorker | None = None
        self._loaded: tuple | BaseException | None = None  # the loader thread's result, installed by _on_tick
        self._load_error = ""
        self._started = time.monotonic()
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
        self.create_timer(0.1, self._on_tick)
        self._cached = self._serve_cached()
        threading.Thread(target=self._load_planner, args=(self.binding.params, self._cached is not None),
                         name="planner-load", daemon=True).start()

    # --- start-up: the cached plan at once, the planner in the background ---
    def _serve_cached(self) -> tuple[str, dict, bool] | None:
        """Publish the cached plan of ``product`` and its markers from disk; (product, plan, markers
        published) or None."""
        p = self.binding.params
        data, positions = load_cached(p.plan_cache_dir, p.product)
        if data is None:
            return None
        if positions is not None:
            self._publish(data, {k: np.asarray(v, dtype=float) for k, v in positions.items()})
        else:  # a cache from before positions were kept: the markers follow once the product is loaded
            self._pub.publish(plan_to_msg(data))
        self.get_logger().info(f"serving the cached plan of {p.product!r}: {len(data['order'])} parts")
        return p.product, data, positions is not None

    def _load_planner(self, params: SequencePlannerParams, with_product: bool) -> None:
        """In a thread: import and build the planner (and load the cached plan's product)."""
        try:
            from arcell.planning.planner import SequencePlanner

            core = SequencePlanner(params)
            product = None
            if with_product:
                from arcell.products import load_product

                try:
                    product = load_product(params.product)
                except Exception as exc:  # the product is gone or broken: the cached plan is not adopted
                    product = exc
            self._loaded = (core, product)
        except BaseException as exc:  # handed to the executor, which logs it
            self._loaded = exc

    def _install(self, loaded) -> None:
        """On the executor: take over the loader's planner, adopt the cached plan, plan if asked to."""
        if isinstance(loaded, BaseException):
            self._load_error = f"{type(loaded).__name__}: {loaded}"
            self.get_logger().error(f"the planner could not be loaded: {self._load_error}")
            return
        core, product = loaded
        if core.params != self.binding.params:  # parameters set while it loaded
            core.set_params(self.binding.params)
        if self._cached is not None and self._cached[0] == core.params.product:
            if isinstance(product, BaseException):
                self.get_logger().warning(f"cached plan of {core.params.product!r} not kept: {product}")
            elif product is not None:
                core.adopt(self._cached[1], product)
                if not self._cached[2]:  # its markers wanted the product's positions
                    self._publish(core.data, core.positions())
                from arcell.planning.planner import summarise

                self.get_logger().info(f"planner loaded, serving the cached plan: {summarise(core.data)}")
        self.core, self.worker = core, PlanWorker(core)
        self._set_watch(core.params.watch_period_s)
        if self._pending is None and core.params.plan_on_start:
            self._pending = (core.data is not None, "start")

    def _loading(self) -> str:
        if self._load_error:
            return f"the planner could not be loaded ({self._load_error})"
        return f"loading the planner ({time.monotonic() - self._started:.1f} s so far)"

    def _set_watch(self, period: float) -> None:
        if self._watch is not None:
            self.destroy_timer(self._watch)
            self._watch = None
        if period > 0:
            self._watch = self.create_timer(period, self._on_watch)

    def _on_params(self, params: SequencePlannerParams) -> None:
        if self.core is None:  # the loader's planner takes these when it is installed
            if self._cached is not None and params.product != self._cached[0]:
                self._pending = (False, "product changed")
            return
        old = self.core.params
        self.core.set_params(params)
        if params.watch_period_s != old.watch_period_s:
            self._set_watch(params.watch_period_s)
        if params.product != old.product and self.worker.cancel():
            # the running plan is for the old product: stop it and plan the new one
            self.get_logger().info(f"product now {params.product!r}: cancelling the plan of {old.product!r}")
            self._pending = (True, "product changed")

    # --- plans ---
    def _publish(self, data: dict, positions: dict | None = None) -> None:
        self._pub.publish(plan_to_msg(data))
        self._markers.publish(plan_markers(data, self.core.positions() if positions is None else positions))

    def _finish(self, job: PlanJob) -> None:
        """Publish and cache a finished job's plan, once (from whichever callback sees it first)."""
        with self._finish_lock:
            if job.published:
                return
            job.published = True
        if job.ok:
            positions = self.core.positions()
            self._publish(self.core.data, positions)
            save_plan(self.core.params.plan_cache_dir, job.spec, self.core.data, positions)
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
        if self.core is None:
            loaded = self._loaded  # written once by the loader thread
            if loaded is not None:
                self._loaded = None
                self._install(loaded)
            return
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
        while self.core is None and not self._load_error:  # the executor's other threads install it
            if not self.context.ok():
                return False, "shutting down"
            time.sleep(0.05)
        if self.core is None:
            return False, self._loading()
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
        warm = self.core is not None and self.core.data is not None
        response.success, response.message = self._plan_and_wait(warm, "~/replan")
        return response

    def _on_status(self, request, response):
        """success: a plan is being served; message: what the worker does and the plan served."""
        if self.core is None:
            response.success = self._cached is not None
            served = f"the cached plan of {self._cached[0]!r}" if self._cached else "no plan yet"
            response.message = f"{self._loading()}; serving {served}"
            return response
        from arcell.planning.planner import summarise

        served = summarise(self.core.data) if self.core.data is not None else "no plan yet"
        response.success = self.core.data is not None
        response.message = f"{self.worker.status()}; serving {served}"
        return response

    def destroy_node(self):
        if self.worker is not None and self.worker.cancel():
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
