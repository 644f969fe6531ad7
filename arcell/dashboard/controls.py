"""The page's controls (Replan, swap product): refused with a reason while the cell is busy, else handed to the node.

``submit(op, args)`` is the node's: it returns a concurrent.futures.Future of (ok, message) that the
node completes from its own thread once the service answered.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from collections.abc import Callable

from arcell.dashboard.state import DashboardState
from arcell.dashboard.views import assembling

OPS = ("replan", "product")
PLANNER = "sequence_planner"


def _done(ok: bool, message: str) -> concurrent.futures.Future:
    f: concurrent.futures.Future = concurrent.futures.Future()
    f.set_result((ok, message))
    return f


class ControlDesk:
    """One control at a time; the ``control`` section says what runs, what was refused and why."""

    def __init__(self, state: DashboardState, submit: Callable[[str, dict], concurrent.futures.Future],
                 products: list[str]):
        self.state = state
        self.submit = submit
        self.products = list(products)
        self._lock = threading.Lock()
        self._in_flight: str | None = None
        self._last: dict | None = None
        self.refresh()

    def set_products(self, products: list[str]) -> None:
        """The products the page may pick (the node lists them after it is up)."""
        with self._lock:
            self.products = list(products)
        self.refresh()

    def refusal(self, op: str, args: dict) -> str | None:
        """Why ``op`` cannot run now (None: it can)."""
        if op not in OPS:
            return f"unknown control {op!r}"
        if self._in_flight is not None:
            return f"busy: {self._in_flight} is still running"
        why = assembling(self.state.get("steps"))
        if why:
            return f"busy: {why}"
        nodes = (self.state.get("nodes") or {}).get("nodes", [])
        planner = next((n for n in nodes if n["name"] == PLANNER), None)
        if planner is not None and planner["state"] != "up":
            return f"the sequence planner is {planner['state']}"
        if op == "product":
            name = args.get("product")
            if not self.products:
                return "the product list is still loading"
            if not isinstance(name, str) or name not in self.products:
                return f"unknown product {name!r}"
        return None

    def request(self, op: str, args: dict | None = None) -> concurrent.futures.Future:
        """Run a control; a future of (ok, message). A refusal is answered at once with ok=False."""
        args = dict(args or {})
        with self._lock:
            reason = self.refusal(op, args)
            if reason is None:
                self._in_flight = op if op == "replan" else f"swap to {args['product']}"
        if reason is not None:
            self._finish(op, False, f"refused: {reason}")
            return _done(False, f"refused: {reason}")
        self.refresh()
        try:
            fut = self.submit(op, args)
        except Exception as exc:  # noqa: BLE001 - the node could not even queue it
            fut = _done(False, f"failed: {exc}")

        def finished(f: concurrent.futures.Future) -> None:
            try:
                ok, msg = f.result()
            except Exception as exc:  # noqa: BLE001
                ok, msg = False, f"failed: {exc}"
            with self._lock:
                self._in_flight = None
            self._finish(op, ok, msg)

        fut.add_done_callback(finished)
        return fut

    def _finish(self, op: str, ok: bool, message: str) -> None:
        self._last = {"op": op, "ok": bool(ok), "message": str(message), "t": round(time.time(), 3)}
        self.refresh()

    def refresh(self) -> None:
        """Re-publish the control section (call when the steps or the nodes changed)."""
        self.state.set("control", {"in_flight": self._in_flight, "last": self._last, "products": self.products,
                                   "busy": self.refusal("replan", {})})
