"""Dashboard node: the cell's live web view (dissertation App. A.2's web app), fed only from the graph.

Subscribes the cameras' viewer streams ``/cell/<camera>/view/compressed`` (JPEG, kept at a wall-clock
floor by cell_sim, however slowly the cell's own cameras run) and their camera_info, only while a page is
open; the newest frame is scaled, the detections from /perception/detections and /perception/annotations
drawn (their pixels scaled from the camera's width), and sent as JPEG at ``image_rate_hz``, /recording/progress
(the collection's coverage radar), the latched /planning/assembly_plan, /planning/fixing_plan and
/cell/steps, and /diagnostics; watches which nodes are in the graph (a node that leaves it is shown down,
a fault; coming back, a recovery). Serves the page from arcell.dashboard.server in its own thread on
``host:port`` (127.0.0.1:8765 by default; another address only with a ``token``). The page's controls
call /sequence_planner/replan (std_srvs/Trigger) and set the planner's ``product`` (SetParameters) then
replan; refused with the reason while the cell assembles or another control runs. Bad messages are
counted and skipped; a taken port is retried and reported on /diagnostics, never a crash.

Serve first, load after: the node answers the graph (parameters, subscriptions) as soon as it is
built; the web server (aiohttp, about 1 s to import on the loaded 2-core machine) and the product
list (arcell.products, 1-2 s) load in a thread behind it, so a restarted dashboard is back in the
graph without waiting for them (its page comes when they are done; /diagnostics says "starting").
"""

from __future__ import annotations

import concurrent.futures
import queue
import sys
import threading
import time
from collections import Counter, deque

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage
from std_msgs.msg import String
from std_srvs.srv import Trigger

from arcell.dashboard import views
from arcell.dashboard.controls import ControlDesk
from arcell.dashboard.params import DashboardParams
from arcell.dashboard.state import DashboardState
from arcell_msgs_py import detections, names, schemas
from arcell_msgs_py.diagnostics import ERROR, OK, WARN, Status, diagnostics_from_msg, diagnostics_to_msg
from arcell_msgs_py.fixing import FIXING_PLAN
from arcell_msgs_py.params import ParamBinding
from arcell_msgs_py.plan import plan_from_msg
from arcell_msgs_py.stamps import header, time_from_msg
from arcell_msgs_py.steps import steps_from_msg
from arcell_nodes._main import run_node

PARAMS_CLASS = DashboardParams
# only the newest frame matters to a view
_QOS_VIEW = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)
# camera frames: reliable (best effort lost about half the 1 MB frames' fragments here: 2 Hz instead of 4)
_QOS_FRAMES = _QOS_VIEW


def _products(p: DashboardParams) -> list[str]:
    if p.product_list():
        return p.product_list()
    from arcell.products import list_products

    return sorted(list_products())


class _Starting:
    """Stands in for the web server while it loads (see the module doc)."""

    def __init__(self, p: DashboardParams):
        self.host, self.port, self.token = p.host, p.port, p.token
        self.url = None
        self.error = ""
        self.clients = 0
        self.served: dict[str, int] = {}

    def stop(self, timeout: float = 5.0) -> None:
        pass


class DashboardNode(Node):
    def __init__(self):
        super().__init__(names.DASHBOARD)
        self._server_lock = threading.Lock()
        self.binding = ParamBinding(self, DashboardParams, on_change=self._on_params)
        p = self.binding.params
        self.counts: Counter[str] = Counter()
        self.state = DashboardState()
        self.health = views.NodeHealth(p.nodes, p.diagnostics_stale_s)
        self.desk = ControlDesk(self.state, self._submit, [])  # the product list comes with the loader
        self._controls: queue.Queue = queue.Queue()
        self._pending: list[tuple[float, concurrent.futures.Future]] = []
        self._plans = 0
        self._latest: dict[str, bytes] = {}  # camera -> newest frame, still serialized
        self._encoded_seq: dict[str, int] = {}
        self._seq: Counter[str] = Counter()
        self._rates: dict[str, deque] = {}
        self._dets: dict[str, dict] = {}  # optical frame id -> latest detections payload
        self._image_subs: dict[str, object] = {}
        self._sent_at: dict[str, float] = {}  # camera -> monotonic time its last frame went to the page
        self._widths: dict[str, int] = {}  # optical frame id -> the camera's image width (camera_info)
        self.create_subscription(String, names.ASSEMBLY_PLAN, self._on_plan, names.QOS_LATCHED)
        self.create_subscription(String, names.FIXING_PLAN, self._on_fixing, names.QOS_LATCHED)
        self.create_subscription(String, names.CELL_STEPS, self._on_steps, names.QOS_LATCHED)
        self.create_subscription(DiagnosticArray, names.SIM_DIAGNOSTICS, self._on_diagnostics, 50)
        self.create_subscription(DiagnosticArray, names.COLLECTION_PROGRESS, self._on_progress, 10)
        for topic in (names.DETECTIONS, names.ANNOTATIONS):
            self.create_subscription(String, topic, self._on_detections, _QOS_VIEW)
        self._replan = self.create_client(Trigger, names.private_service(names.SEQUENCE_PLANNER, "replan"))
        self._set_params = self.create_client(
            SetParameters, names.private_service(names.SEQUENCE_PLANNER, "set_parameters"))
        self._diag_pub = self.create_publisher(DiagnosticArray, names.SIM_DIAGNOSTICS, 10)
        self.server = _Starting(p)
        self._closing = False
        self._loader = threading.Thread(target=self._load, name="dashboard-load", daemon=True)
        self._loader.start()
        self._image_timer = self.create_timer(1.0 / p.image_rate_hz, self._on_image_timer)
        self.create_timer(0.1, self._drain_controls)
        self.create_timer(1.0, self._on_health)
        self._on_health()

    # ------------------------------------------------------------------ server
    def _load(self) -> None:
        """The loader thread: the product list, then the web server (with the parameters of that moment)."""
        try:
            self.desk.set_products(_products(self.binding.params))
        except Exception as exc:  # a broken products folder must not keep the page away
            self.get_logger().error(f"cannot list the products: {exc}")
        srv = self._start_server(self.binding.params)
        with self._server_lock:
            if self._closing:
                srv.stop()
                return
            self.server = srv

    def _start_server(self, p: DashboardParams):
        from arcell.dashboard.server import DashboardServer

        srv = DashboardServer(self.state, self.desk, p.host, p.port, p.token, retry_bind_s=p.retry_bind_s,
                              control_timeout_s=p.service_timeout_s + 5.0).start()
        if srv.url:
            self.get_logger().info(f"dashboard at {srv.url}")
        else:
            self.get_logger().error(f"dashboard not serving yet: {srv.error}")
        return srv

    def _on_params(self, p: DashboardParams) -> None:
        with self._server_lock:
            srv = self.server
            if not isinstance(srv, _Starting) and (p.host, p.port, p.token) != (srv.host, srv.port, srv.token):
                srv.stop()
                self.server = self._start_server(p)
            # still loading: the loader starts the server with the parameters it finds then
        self.destroy_timer(self._image_timer)
        self._image_timer = self.create_timer(1.0 / p.image_rate_hz, self._on_image_timer)
        self.health.stale_s = p.diagnostics_stale_s

    def destroy_node(self):
        with self._server_lock:
            self._closing = True
            srv = self.server
        srv.stop()
        return super().destroy_node()

    def _bad(self, what: str, exc: Exception) -> None:
        self.counts[f"bad_{what}"] += 1
        self.get_logger().warning(f"skipping a bad {what} message: {exc}", throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ plans, steps, collection, health
    def _on_plan(self, msg: String) -> None:
        try:
            data = plan_from_msg(msg)
            self._plans += 1
            self.state.set("plan", views.plan_view(data, time.time(), self._plans))
        except (ValueError, KeyError, TypeError) as exc:
            self._bad("plan", exc)

    def _on_fixing(self, msg: String) -> None:
        try:
            self.state.set("fixing", views.fixing_view(schemas.from_msg(FIXING_PLAN, msg), time.time()))
        except (ValueError, KeyError, TypeError) as exc:
            self._bad("fixing_plan", exc)

    def _on_steps(self, msg: String) -> None:
        try:
            self.state.set("steps", views.steps_view(steps_from_msg(msg), time.time()))
        except (ValueError, KeyError, TypeError) as exc:
            self._bad("steps", exc)
            return
        self.desk.refresh()

    def _on_progress(self, msg: DiagnosticArray) -> None:
        try:
            for s in diagnostics_from_msg(msg):
                if s.name == "collection":
                    self.state.set("collection", views.collection_view(s.values, s.message, s.level, time.time()))
        except (ValueError, KeyError, TypeError) as exc:
            self._bad("progress", exc)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        try:
            self.health.diagnostics(diagnostics_from_msg(msg), time.monotonic())
        except (ValueError, KeyError, TypeError) as exc:
            self._bad("diagnostics", exc)

    def _on_health(self) -> None:
        now = time.monotonic()
        present = {n for n, ns in self.get_node_names_and_namespaces() if ns == "/"}
        self.health.graph(present, now)
        self.state.set("nodes", self.health.view(now))
        self.desk.refresh()
        srv = self.server
        level = ERROR if srv.error else (WARN if sum(v for k, v in self.counts.items() if k.startswith("bad_")) else OK)
        starting = isinstance(srv, _Starting)
        message = srv.error or ("starting the web server" if starting else f"serving {srv.url}, {srv.clients} page(s) open")
        values = {"url": srv.url or "", "pages_open": str(srv.clients), **{k: str(v) for k, v in srv.served.items()},
                  **{k: str(v) for k, v in sorted(self.counts.items())}}
        st = Status(names.DASHBOARD, level, message, hardware_id=names.DASHBOARD, values=values)
        self._diag_pub.publish(diagnostics_to_msg([st], header("", self.get_clock().now().nanoseconds)))

    # ------------------------------------------------------------------ cameras
    def _on_detections(self, msg: String) -> None:
        try:
            data = detections.detections_from_msg(msg)
            self._dets[data["header"]["frame_id"]] = data
        except (ValueError, KeyError, TypeError) as exc:
            self._bad("detections", exc)

    def _watch_cameras(self, on: bool) -> None:
        """Subscribe the cameras only while a page is open: no viewer, no cost to the cell.

        Raw (serialized) subscriptions: only the frames that are shown are deserialized, not every
        frame the camera streams. A camera's ``camera_info`` (its full width, to scale the detections'
        boxes onto the view) is taken once per page session, not at the camera's rate.
        """
        if on and not self._image_subs:
            for cam in self.binding.params.cameras:
                self._image_subs[cam] = self.create_subscription(
                    CompressedImage, names.view_topic(cam), lambda m, c=cam: self._on_image(c, m), _QOS_FRAMES,
                    raw=True)
                self._image_subs[f"{cam}/info"] = self.create_subscription(
                    CameraInfo, names.camera_info_topic(cam), lambda m, c=cam: self._on_info(c, m), names.QOS_SENSOR)
        elif not on and self._image_subs:
            for sub in self._image_subs.values():
                self.destroy_subscription(sub)
            self._image_subs.clear()

    def _on_info(self, cam: str, msg: CameraInfo) -> None:
        if msg.width > 0:
            self._widths[msg.header.frame_id] = int(msg.width)
            sub = self._image_subs.pop(f"{cam}/info", None)
            if sub is not None:  # one is enough: a camera keeps its resolution while the page is open
                self.destroy_subscription(sub)

    def _on_image(self, cam: str, raw: bytes) -> None:
        """A frame is forwarded when it comes, at most ``image_rate_hz`` per camera; one that comes sooner
        waits for the timer (a timer alone beating against the stream's own rate would drop frames)."""
        self._latest[cam] = raw
        self._seq[cam] += 1
        if time.monotonic() - self._sent_at.get(cam, 0.0) >= 0.9 / self.binding.params.image_rate_hz:
            self._forward(cam)

    def _on_image_timer(self) -> None:
        self._watch_cameras(self.server.clients > 0)
        for cam in list(self._latest):
            self._forward(cam)

    def _forward(self, cam: str) -> None:
        p = self.binding.params
        raw, seq = self._latest.get(cam), self._seq[cam]
        if raw is None or self._encoded_seq.get(cam) == seq:
            return
        self._encoded_seq[cam] = seq
        self._sent_at[cam] = time.monotonic()
        try:
            msg = deserialize_message(raw, CompressedImage)
            stamp = time_from_msg(msg.header.stamp) * 1e-9
            frame_id = msg.header.frame_id
            dets = self._dets.get(frame_id)
            if dets is not None and abs(_seconds(dets) - stamp) > p.detection_max_age_s:
                dets = None
            data = bytes(msg.data)
            size = views.jpeg_size(data)
            if size is not None and size[0] <= p.image_width:  # small enough: the camera's JPEG as it came
                jpeg, (w, h) = data, size
            else:
                jpeg, w, h = views.frame_jpeg(views.decode_jpeg(data), p.image_width, p.jpeg_quality)
            # the detections are in the camera's full-image pixels (camera_info's width), the view smaller
            src = self._widths.get(frame_id)
            boxes = views.overlay(dets, w, src) if src else []
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:  # RuntimeError: undecodable bytes
            self._bad("image", exc)
            return
        now = time.monotonic()
        r = self._rates.setdefault(cam, deque(maxlen=20))
        r.append(now)
        rate = (len(r) - 1) / (r[-1] - r[0]) if len(r) > 1 and r[-1] > r[0] else 0.0
        self.state.set(f"camera/{cam}", (views.camera_view(cam, w, h, seq, stamp, rate, boxes), jpeg))
        self.counts["frames_sent"] += 1

    # ------------------------------------------------------------------ controls (asked from the web thread)
    def _submit(self, op: str, args: dict) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._controls.put((op, args, fut))
        return fut

    def _drain_controls(self) -> None:
        now = time.monotonic()
        for deadline, fut in list(self._pending):
            if fut.done():
                self._pending.remove((deadline, fut))
            elif now > deadline:
                self._pending.remove((deadline, fut))
                fut.set_result((False, f"no answer from the sequence planner in "
                                       f"{self.binding.params.service_timeout_s:.0f} s"))
        while True:
            try:
                op, args, fut = self._controls.get_nowait()
            except queue.Empty:
                return
            self._pending.append((now + self.binding.params.service_timeout_s, fut))
            if op == "replan":
                self._call_replan(fut)
            else:
                self._call_product(args["product"], fut)

    def _call_replan(self, fut: concurrent.futures.Future, prefix: str = "") -> None:
        if not self._replan.service_is_ready():
            _set(fut, False, f"{prefix}service {self._replan.srv_name} is not available")
            return

        def done(f):
            if f.exception() is not None or f.result() is None:
                _set(fut, False, f"{prefix}replan failed: {f.exception()}")
            else:
                r = f.result()
                _set(fut, bool(r.success), prefix + r.message)

        self._replan.call_async(Trigger.Request()).add_done_callback(done)

    def _call_product(self, product: str, fut: concurrent.futures.Future) -> None:
        if not self._set_params.service_is_ready():
            _set(fut, False, f"service {self._set_params.srv_name} is not available")
            return

        def done(f):
            if f.exception() is not None or f.result() is None:
                _set(fut, False, f"setting the product failed: {f.exception()}")
                return
            res = f.result().results
            if not res or not res[0].successful:
                _set(fut, False, f"the planner rejected product {product!r}: {res[0].reason if res else '?'}")
                return
            self._call_replan(fut, prefix=f"product {product}: ")

        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=product)
        req = SetParameters.Request(parameters=[Parameter(name="product", value=value)])
        self._set_params.call_async(req).add_done_callback(done)


def _seconds(payload: dict) -> float:
    s = payload["header"]["stamp"]
    return int(s["sec"]) + int(s["nanosec"]) * 1e-9


def _set(fut: concurrent.futures.Future, ok: bool, message: str) -> None:
    if not fut.done():
        fut.set_result((ok, message))


def main(args=None):
    return run_node(DashboardNode, names.DASHBOARD, args, start_errors=(ValueError,), exit_code=2)


if __name__ == "__main__":
    sys.exit(main())
