"""The dashboard's web server (aiohttp) in its own thread and asyncio loop: the page, a websocket, the controls.

Routes: ``/`` the page, ``/app.js`` and ``/app.css`` its code (public), ``/ws`` the live updates and
controls, ``/state.json`` one snapshot. With a token, ``/``, ``/ws`` and ``/state.json`` need
``?token=...`` (or the ``X-Arcell-Token`` header). The websocket refuses another site's page (its
Origin must be this server), so a page elsewhere in the user's browser cannot press Replan.
"""

from __future__ import annotations

import asyncio
import base64
import hmac
import json
import logging
import threading
from pathlib import Path
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from arcell.dashboard.controls import ControlDesk
from arcell.dashboard.state import DashboardState

log = logging.getLogger(__name__)
STATIC = Path(__file__).resolve().parent / "static"
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
_MAX_CONTROL_BYTES = 4096


def camera_section(view: dict, jpeg: bytes) -> dict:
    """A camera section as the page gets it: the frame's header (:func:`arcell.dashboard.views.camera_view`)
    and its JPEG, base64 (the page shows it as a data: URL, the cheapest way for chromium; README)."""
    return {**view, "jpeg": base64.b64encode(jpeg).decode("ascii")}


def token_ok(expected: str, given: str | None) -> bool:
    """Constant-time token check; no token configured: everything passes."""
    if not expected:
        return True
    return given is not None and hmac.compare_digest(expected.encode(), given.encode())


def same_origin(origin: str | None, host: str | None) -> bool:
    """A websocket's Origin header names this server (absent: not a browser page, allowed)."""
    if origin is None:
        return True
    try:
        return bool(host) and urlsplit(origin).netloc.lower() == host.lower()
    except ValueError:
        return False


class DashboardServer:
    """Serves ``state`` and ``desk`` on host:port from a background thread; binding is retried while the port is taken."""

    def __init__(self, state: DashboardState, desk: ControlDesk, host: str, port: int, token: str = "",
                 retry_bind_s: float = 5.0, control_timeout_s: float = 120.0):
        self.state, self.desk = state, desk
        self.host, self.port, self.token = host, int(port), token
        self.retry_bind_s, self.control_timeout_s = retry_bind_s, control_timeout_s
        self.bound_port: int | None = None
        self.error = ""
        self.clients = 0
        self.served = {"pages": 0, "updates": 0, "controls": 0, "refused_token": 0, "refused_origin": 0}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="dashboard-web", daemon=True)
        self._ready = threading.Event()

    # ------------------------------------------------------------------ lifecycle
    def start(self, wait_s: float = 5.0) -> DashboardServer:
        self._thread.start()
        self._ready.wait(wait_s)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        if self._loop is not None and self._stop is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # loop already closed
                pass
        self._thread.join(timeout)

    @property
    def url(self) -> str | None:
        if self.bound_port is None:
            return None
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.bound_port}/" + (f"?token={self.token}" if self.token else "")

    def _run(self) -> None:
        self._loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._serve())
        finally:
            self._loop.close()

    async def _serve(self) -> None:
        self._stop = asyncio.Event()
        app = web.Application(client_max_size=64 * 1024)
        app.add_routes([web.get("/", self._page), web.get("/app.js", self._static), web.get("/app.css", self._static),
                        web.get("/ws", self._ws), web.get("/state.json", self._state_json)])
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        try:
            while not self._stop.is_set():
                try:
                    site = web.TCPSite(runner, self.host, self.port)
                    await site.start()
                    self.bound_port = site._server.sockets[0].getsockname()[1]
                    self.error = ""
                    break
                except OSError as exc:
                    self.error = f"cannot bind {self.host}:{self.port}: {exc.strerror or exc}"
                    log.error("%s; trying again in %.0f s", self.error, self.retry_bind_s)
                    self._ready.set()
                    try:
                        await asyncio.wait_for(self._stop.wait(), self.retry_bind_s)
                    except asyncio.TimeoutError:
                        pass
            self._ready.set()
            await self._stop.wait()
        finally:
            await runner.cleanup()

    # ------------------------------------------------------------------ handlers
    def _authorised(self, request: web.Request) -> bool:
        ok = token_ok(self.token, request.query.get("token") or request.headers.get("X-Arcell-Token"))
        if not ok:
            self.served["refused_token"] += 1
        return ok

    @staticmethod
    def _headers(ctype: str) -> dict[str, str]:
        return {"Content-Type": ctype, "Content-Security-Policy": _CSP, "X-Content-Type-Options": "nosniff",
                "Cache-Control": "no-store", "Referrer-Policy": "no-referrer"}

    async def _page(self, request: web.Request) -> web.Response:
        if not self._authorised(request):
            return web.Response(status=403, text="forbidden: this dashboard needs its token (?token=...)\n")
        self.served["pages"] += 1
        return web.Response(body=(STATIC / "index.html").read_bytes(), headers=self._headers("text/html; charset=utf-8"))

    async def _static(self, request: web.Request) -> web.Response:
        name = request.path.lstrip("/")
        ctype = "text/javascript; charset=utf-8" if name.endswith(".js") else "text/css; charset=utf-8"
        return web.Response(body=(STATIC / name).read_bytes(), headers=self._headers(ctype))

    async def _state_json(self, request: web.Request) -> web.Response:
        if not self._authorised(request):
            return web.Response(status=403, text="forbidden\n")
        snap = {k: v for k, v in self.state.snapshot().items() if not k.startswith("camera/")}
        return web.Response(text=json.dumps(snap), headers=self._headers("application/json"))

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        if not self._authorised(request):
            return web.Response(status=403, text="forbidden\n")
        if not same_origin(request.headers.get("Origin"), request.headers.get("Host")):
            self.served["refused_origin"] += 1
            return web.Response(status=403, text="forbidden: cross-origin websocket\n")
        # no per-message deflate: the frames are JPEG already, and inflating them cost the page's CPU
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=_MAX_CONTROL_BYTES, compress=False)
        await ws.prepare(request)
        loop = asyncio.get_running_loop()
        wake = asyncio.Event()
        send_lock = asyncio.Lock()

        def on_change() -> None:  # called from the node's thread
            loop.call_soon_threadsafe(wake.set)

        self.state.add_listener(on_change)
        self.clients += 1
        writer = asyncio.create_task(self._push(ws, wake, send_lock))
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                asyncio.create_task(self._control(ws, msg.data, send_lock))
        finally:
            self.clients -= 1
            self.state.remove_listener(on_change)
            writer.cancel()
        return ws

    async def _push(self, ws: web.WebSocketResponse, wake: asyncio.Event, lock: asyncio.Lock) -> None:
        seen: dict[str, int] = {}
        try:
            while not ws.closed:
                wake.clear()
                changed = self.state.changed_since(seen)
                for k in [k for k in changed if k.startswith("camera/")]:  # (header, JPEG bytes)
                    changed[k] = camera_section(*changed[k])
                if changed:
                    async with lock:
                        await ws.send_str(json.dumps({"type": "update", "sections": changed}))
                    self.served["updates"] += 1
                await wake.wait()
        except (ConnectionError, RuntimeError, asyncio.CancelledError):
            pass

    async def _control(self, ws: web.WebSocketResponse, text: str, lock: asyncio.Lock) -> None:
        try:
            req = json.loads(text)
            op, rid = str(req.get("op", "")), req.get("id")
            args = {"product": req.get("product")} if op == "product" else {}
        except (ValueError, AttributeError):
            return
        self.served["controls"] += 1
        try:
            ok, message = await asyncio.wait_for(asyncio.wrap_future(self.desk.request(op, args)),
                                                 self.control_timeout_s)
        except asyncio.TimeoutError:
            ok, message = False, f"no answer in {self.control_timeout_s:.0f} s"
        try:
            async with lock:
                await ws.send_str(json.dumps({"type": "control", "id": rid, "op": op, "ok": bool(ok),
                                              "message": str(message)}))
        except (ConnectionError, RuntimeError):
            pass
