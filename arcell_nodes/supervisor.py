"""The supervisor's ROS side: readiness from the ROS graph, seen by a small rclpy node in the supervisor process.

The supervisor script is ``arcell up`` (arcell.cli.up), which builds :class:`CellSupervisor` from here;
this module does not import the CLI (layers import downward).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from pathlib import Path

import rclpy
from rcl_interfaces.srv import ListParameters
from rclpy.executors import SingleThreadedExecutor

from arcell.supervision import NodeSpec, Supervisor, SupervisorParams, dds

PARAMS_CLASS = SupervisorParams
PING_RESEND_S = 1.0  # liveness: one ping a second, answered or not
# readiness: a request sent before the new server matched is lost: ask again this often (a restarted
# node was seen ready up to 1 s after it answered with 1.0 here); any answer counts, also a late one
READY_PING_S = 0.25
READY_PINGS_KEPT = 40  # outstanding readiness pings kept per node (10 s of them); older ones are cancelled
DISCOVERY_SETTLE_S = 1.0  # a fresh participant has seen the live graph after about this long on a quiet machine
DISCOVERY_STABLE_S = 0.5  # ... and the node names it sees must then stay the same this long
DISCOVERY_MAX_S = 4.0  # on a loaded machine (load 15 on 2 cores) discovery took over 1 s: wait up to this


class GraphProbe:
    """Answers "is this node's instance ready?" from the ROS graph, for ``arcell.supervision.Supervisor``.

    Ready means: every ``readiness.topics`` entry is published or subscribed by the node, every
    ``readiness.services`` entry is served by it, and (``ping``) it answers ``/<node>/list_parameters``.
    The ping matters after a SIGKILL: the dead instance's endpoints linger in the DDS graph until
    their lease runs out, but only a live, spinning instance answers. Uses its own rclpy context,
    spun in a background thread, so it does not disturb rclpy use elsewhere in the process.
    """

    def __init__(self, node_name: str = "supervisor"):
        self._created = time.monotonic()
        dds.announce_fast()  # a restarted node learns of us within ANNOUNCE_S, not Fast DDS's 3 s (dds module doc)
        self._context = rclpy.Context()
        rclpy.init(args=[], context=self._context)
        self.node = rclpy.create_node(node_name, context=self._context, start_parameter_services=False)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="supervisor-graph", daemon=True)
        self._thread.start()
        self._lock = threading.Lock()
        self._clients: dict[str, object] = {}
        self._pings: dict[str, dict] = {}
        self._beats: dict[str, dict] = {}

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:  # context shut down under us at close()
            pass

    def begin(self, spec: NodeSpec) -> None:
        with self._lock:
            if (spec.readiness.ping or spec.liveness_timeout_s > 0) and spec.name not in self._clients:
                self._clients[spec.name] = self.node.create_client(
                    ListParameters, f"/{spec.name}/list_parameters")
            for f in self._pings.get(spec.name, {}).get("futures", []):
                f.cancel()  # asked of the previous instance
            self._pings[spec.name] = {"futures": [], "sent": 0.0, "ok": False}
            self._beats[spec.name] = {"future": None, "sent": 0.0, "last": None}

    def check(self, spec: NodeSpec) -> list[str]:
        r, name = spec.readiness, spec.name
        unmet: list[str] = []
        if r.topics:
            have = self._by_node(self.node.get_publisher_names_and_types_by_node, name)
            have |= self._by_node(self.node.get_subscriber_names_and_types_by_node, name)
            unmet += [f"topic {t}" for t in r.topics if t not in have]
        if r.services:
            have = self._by_node(self.node.get_service_names_and_types_by_node, name)
            unmet += [f"service {s}" for s in r.services if s not in have]
        if r.ping and not self._pinged(name):
            unmet.append(f"answer on /{name}/list_parameters")
        return unmet

    def _by_node(self, query, name: str) -> set[str]:
        try:
            return {topic for topic, _types in query(name, "/")}
        except Exception:  # NodeNameNonExistentError while the node is not in the graph yet
            return set()

    def _pinged(self, name: str) -> bool:
        with self._lock:
            st = self._pings.setdefault(name, {"futures": [], "sent": 0.0, "ok": False})
            if st["ok"]:
                return True
            if any(f.done() and f.exception() is None and f.result() is not None for f in st["futures"]):
                for f in st["futures"]:
                    f.cancel()
                st["futures"] = []
                st["ok"] = True
                return True
            client = self._clients.get(name)
            now = time.monotonic()
            if client is not None and now - st["sent"] >= READY_PING_S and client.service_is_ready():
                st["futures"].append(client.call_async(ListParameters.Request(depth=1)))
                for f in st["futures"][:-READY_PINGS_KEPT]:
                    f.cancel()
                st["futures"] = st["futures"][-READY_PINGS_KEPT:]
                st["sent"] = now
            return False

    def conflict(self, spec: NodeSpec, timeout_s: float = 4.0) -> str | None:
        """Before a first start: is a live node of this name already in the graph (another cell)?

        Readiness goes by node name, so a second live instance would make the new one look ready.
        Stale entries of a killed instance do not count: only a node that answers is live (within
        ``timeout_s``, generous: a live node on a loaded machine may answer late, and a missed conflict
        makes two cells share one node).
        """
        if spec.name not in self._settled_names():
            return None
        with self._lock:
            client = self._clients.get(spec.name)
            if client is None:
                client = self._clients[spec.name] = self.node.create_client(
                    ListParameters, f"/{spec.name}/list_parameters")
        if not client.wait_for_service(timeout_sec=timeout_s):
            return None
        done = threading.Event()
        fut = client.call_async(ListParameters.Request(depth=1))
        fut.add_done_callback(lambda _f: done.set())
        if done.wait(timeout_s) and fut.exception() is None and fut.result() is not None:
            return (f"a node named {spec.name!r} is already running on ROS_DOMAIN_ID="
                    f"{self._context.get_domain_id()} (another cell or a left-over process?)")
        fut.cancel()
        return None

    def _settled_names(self) -> set[str]:
        """Node names in the graph once discovery has settled: at least DISCOVERY_SETTLE_S after this probe
        joined, then unchanged for DISCOVERY_STABLE_S; an empty graph is waited on up to DISCOVERY_MAX_S
        (a loaded machine may not have announced the live nodes yet)."""
        def names() -> set[str]:
            return {n for n, ns in self.node.get_node_names_and_namespaces() if ns == "/" and n != self.node.get_name()}

        settle = DISCOVERY_SETTLE_S - (time.monotonic() - self._created)
        if settle > 0:
            time.sleep(settle)
        seen, since = names(), time.monotonic()
        while time.monotonic() - self._created < DISCOVERY_MAX_S:
            if seen and time.monotonic() - since >= DISCOVERY_STABLE_S:
                break
            time.sleep(0.1)
            now = names()
            if now != seen:
                seen, since = now, time.monotonic()
        return seen

    def heartbeat(self, spec: NodeSpec) -> float | None:
        """Monotonic time ``spec``'s node last answered ``~/list_parameters``; pings about once a second."""
        with self._lock:
            st = self._beats.setdefault(spec.name, {"future": None, "sent": 0.0, "last": None})
            fut, now = st["future"], time.monotonic()
            if fut is not None and fut.done():
                if fut.exception() is None and fut.result() is not None:
                    st["last"] = now
                st["future"] = fut = None
            client = self._clients.get(spec.name)
            if client is not None and now - st["sent"] >= PING_RESEND_S:  # one ping a second, answered or not
                if fut is not None:
                    fut.cancel()
                st["future"] = client.call_async(ListParameters.Request(depth=1))
                st["sent"] = now
            return st["last"]

    def close(self) -> None:
        try:
            self._executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self._context)
            self._thread.join(2.0)


class CellSupervisor(Supervisor):
    """A Supervisor with a GraphProbe when any spec needs the ROS graph; the probe closes on stop()."""

    def __init__(self, specs: Sequence[NodeSpec], run_dir: str | Path, **kw):
        probe = kw.pop("graph_probe", None)
        self._own_probe = probe is None and any(s.readiness.needs_graph or s.liveness_timeout_s > 0 for s in specs)
        if self._own_probe:
            probe = GraphProbe()
        try:
            super().__init__(specs, run_dir, graph_probe=probe, **kw)
        except Exception:
            if self._own_probe:
                probe.close()
            raise

    def stop(self) -> dict[str, int | None]:
        try:
            return super().stop()
        finally:
            if self._own_probe and self.probe is not None:
                self.probe.close()
                self._own_probe = False
