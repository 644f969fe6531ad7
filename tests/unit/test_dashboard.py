"""The dashboard's ROS-free core: params, state sections, views, controls, the web server (no rclpy)."""

from __future__ import annotations

import asyncio
import base64
import concurrent.futures
import json
from pathlib import Path

import numpy as np
import pytest

from arcell.cell.steps import steps_payload
from arcell.dashboard import views
from arcell.dashboard.controls import ControlDesk
from arcell.dashboard.params import DashboardParams, is_loopback
from arcell.dashboard.server import STATIC, DashboardServer, same_origin, token_ok
from arcell.dashboard.state import DashboardState
from arcell.perception import progress


def _plan(product="case_study_1", order=("p1", "p2")):
    return {"product": product, "order": list(order), "directions": ["-z"] * len(order),
            "sequence": [{"part": p, "direction": "-z", "cstd": 3} for p in order], "feasible": True,
            "fitness": {"A": 9.0, "C": 40.0}, "max_cstd": 3, "cstd": [3] * len(order), "timing_s": {"total": 0.5},
            "pareto": [{"order": list(order), "directions": ["-z"] * len(order), "feasible": True, "A": 9.0,
                        "C": 40.0, "max_cstd": 3},
                       {"order": list(order)[::-1], "directions": ["-z"] * len(order), "feasible": True, "A": 8.0,
                        "C": 44.0, "max_cstd": 2}]}


class _Rec:
    def __init__(self, success, method="arm", shortcuts=(), e=0.1, a=0.2):
        self.success, self.method, self.shortcuts = success, method, list(shortcuts)
        self.position_error_mm, self.angle_error_deg = e, a
        self.arm, self.fixed_part, self.posture, self.note, self.duration_s, self.plan = "left", "p1", "-z", "", 1.0, "initial"


# ---------------------------------------------------------------- params
def test_params_local_by_default_token_elsewhere():
    p = DashboardParams()
    assert p.host == "127.0.0.1" and p.port == 8765 and p.url() == "http://127.0.0.1:8765/"
    with pytest.raises(ValueError, match="token"):
        DashboardParams(host="0.0.0.0")
    assert DashboardParams(host="0.0.0.0", token="s3cret").url().endswith("?token=s3cret")
    assert is_loopback("::1") and is_loopback("localhost") and not is_loopback("10.0.0.1")
    for bad in ({"port": 70000}, {"image_rate_hz": 0}, {"jpeg_quality": 0}, {"image_width": 8}):
        with pytest.raises(ValueError):
            DashboardParams(**bad)
    assert DashboardParams(products="a, b,,").product_list() == ["a", "b"]


# ---------------------------------------------------------------- state
def test_state_sends_only_what_changed():
    s = DashboardState()
    woken = []
    s.add_listener(lambda: woken.append(1))
    s.set("plan", {"n": 1})
    s.set("nodes", {"n": 1})
    seen: dict[str, int] = {}
    assert s.changed_since(seen) == {"plan": {"n": 1}, "nodes": {"n": 1}}
    assert s.changed_since(seen) == {}
    s.set("plan", {"n": 2})
    s.set("plan", {"n": 3})  # a slow client skips n=2
    assert s.changed_since(seen) == {"plan": {"n": 3}}
    assert len(woken) == 4

    def broken():
        raise RuntimeError("listener bug")

    s.add_listener(broken)
    s.set("x", 1)  # the writer (a node callback) is not hurt


# ---------------------------------------------------------------- views
def test_plan_view_marks_the_chosen_pareto_point():
    v = views.plan_view(_plan(), received_s=100.0, count=2)
    assert [s["part"] for s in v["steps"]] == ["p1", "p2"] and v["count"] == 2 and v["received_s"] == 100.0
    assert [q["chosen"] for q in v["pareto"]] == [True, False]
    json.dumps(v)


def test_steps_payload_validates_and_tells_busy():
    from arcell_msgs_py.steps import steps_from_msg, steps_to_msg

    steps = [("p1", "-z"), ("p2", "-z"), ("p3", "+x")]
    data = steps_payload("case_study_1", steps, [_Rec(True), _Rec(False, "scripted", ["placed: p2"])], running=2)
    assert steps_from_msg(steps_to_msg(data)) == data
    assert [s["state"] for s in data["steps"]] == ["ok", "failed", "running"]
    assert data["steps"][1]["method"] == "scripted" and data["steps"][1]["shortcuts"] == ["placed: p2"]
    v = views.steps_view(data, 1.0)
    assert v["running"] == 2 and v["counts"] == {"pending": 0, "running": 1, "ok": 1, "failed": 1}
    assert "step 3/3" in views.assembling(v)
    done = views.steps_view(steps_payload("case_study_1", steps, [_Rec(True)] * 3, phase="done"), 2.0)
    assert views.assembling(done) is None
    with pytest.raises(ValueError):
        steps_payload("x", steps, [], phase="dancing")
    nan = steps_payload("x", steps[:1], [_Rec(True, e=float("nan"))])
    assert nan["steps"][0]["position_error_mm"] is None  # JSON has no NaN


def test_collection_progress_round_trip_and_radar_bins():
    h = np.zeros((5, 8), int)
    h[0, :3] = [3, 1, 5]
    vals = progress.live_values("pouch", h, 3, [15, 30, 45, 60, 75], frames=20, annotated=18, kept=9,
                                images_per_s=3.5, objects_done=0, objects=2)
    v = views.collection_view(vals, "pouch: 9 kept", 0, 5.0)
    assert v["histogram"] == h.tolist() and v["bins"] == 40 and v["filled_bins"] == 3
    assert v["kept"] == 9 and v["frames"] == 20 and v["images_per_s"] == 3.5
    assert v["coverage"] == pytest.approx((3 + 1 + 3) / (40 * 3), abs=1e-4)
    # garbage in a progress message: parsed as far as it goes, never an exception
    bad = views.collection_view({"histogram": "[[1, -1]]", "frames": "x", "elevations_deg": "{"}, "", 1, 0.0)
    assert bad["histogram"] is None and bad["frames"] == 0 and bad["filled_bins"] == 0
    # arcell record's scene-wise progress: per label, no radar
    rec = views.collection_view({"kept_frames": "4", "pouch kept": "4", "pouch coverage": "0.5"}, "", 0, 0.0)
    assert rec["kept"] == 4 and rec["labels"] == {"pouch": {"coverage": 0.5, "kept": 4}}
    with pytest.raises(ValueError):
        progress.live_values("x", [1, 2], 3, [], 0, 0, 0, 0.0, 0, 1)


def test_node_health_counts_faults_and_recoveries():
    class S:
        def __init__(self, name, level, message, hw=""):
            self.name, self.level, self.message, self.hardware_id = name, level, message, hw

    h = views.NodeHealth(["cell_sim", "detector"], stale_s=5.0)
    h.graph({"cell_sim"}, 0.0)
    h.diagnostics([S("detector", 2, "no model", "detector"), S("<b>odd</b>", 1, "x")], 0.0)
    v = h.view(1.0)
    assert [n["state"] for n in v["nodes"]] == ["up", "not started"]
    assert v["nodes"][1]["level"] == "error" and v["nodes"][1]["message"] == "no model"
    assert v["statuses"] == [{"name": "<b>odd</b>", "message": "x", "level": "warn"}]  # as data; the page escapes
    h.graph(set(), 2.0)
    h.graph({"cell_sim"}, 3.5)
    n = h.view(10.0)["nodes"][0]
    assert n["faults"] == 1 and n["recoveries"] == [1.5] and n["state"] == "up"
    assert h.view(10.0)["nodes"][1]["level"] == "stale"


def test_frame_jpeg_scales_and_overlay_maps_boxes():
    import cv2

    from arcell.dashboard.server import camera_section

    rgb = np.full((480, 640, 3), 30, np.uint8)
    rgb[200:280, 300:340] = 200
    det = {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "overhead_optical"},
           "detections": [{"id": "0", "bbox": {"center": {"position": {"x": 320, "y": 240}, "theta": 0},
                                               "size_x": 200, "size_y": 100},
                           "results": [{"hypothesis": {"class_id": "<b>part</b>", "score": 0.9}}]},
                          {"id": "bad", "bbox": {}, "results": []}]}
    jpeg, w, h = views.frame_jpeg(rgb, 320, 80)
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert (w, h) == (320, 240) and img.shape == (240, 320, 3)
    assert img[120, 160, 1] > 150 and img[20, 20, 1] < 60  # scaled, not cropped: the bright patch is at the centre
    with pytest.raises(ValueError):
        views.frame_jpeg(np.zeros((4, 4), np.uint8), 320, 80)
    # boxes in the camera's 640 px pixels land at half scale on a 320 px view; the malformed one is skipped;
    # the label is data for canvas text, kept as it came (the page never renders it as markup)
    assert views.overlay(det, 320, 640) == [[110.0, 95.0, 100.0, 50.0, "<b>part</b> 0.90"]]
    assert views.overlay(det, 640) == [[220.0, 190.0, 200.0, 100.0, "<b>part</b> 0.90"]]
    assert views.overlay(None, 320, 640) == []
    with pytest.raises(ValueError, match="undecodable"):
        views.decode_jpeg(b"not a jpeg")
    # a frame that needs no scaling is passed on as it came: its size read from the JPEG header
    for quality, shape in ((80, (240, 320)), (30, (7, 13)), (95, (481, 641))):
        ok, buf = cv2.imencode(".jpg", np.zeros((*shape, 3), np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert views.jpeg_size(buf.tobytes()) == (shape[1], shape[0])
    ok, png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    assert views.jpeg_size(png.tobytes()) is None and views.jpeg_size(b"\xff\xd8\xff") is None
    assert views.jpeg_size(jpeg[:20]) is None  # cut off before its frame header
    cam = views.camera_view("overhead", w, h, 3, 1.5, 4.0, views.overlay(det, w, 640))
    assert cam["seq"] == 3 and cam["detections"] == 1 and json.dumps(cam)
    # the page's section: the header and the JPEG, base64, bytes untouched
    sec = camera_section(cam, jpeg)
    assert {k: v for k, v in sec.items() if k != "jpeg"} == cam and base64.b64decode(sec["jpeg"]) == jpeg


# ---------------------------------------------------------------- controls
def _nodes(planner_state="up"):
    return {"nodes": [{"name": "sequence_planner", "state": planner_state}]}


def test_controls_refused_with_a_reason_when_busy():
    s = DashboardState()
    calls = []
    pending: concurrent.futures.Future = concurrent.futures.Future()

    def submit(op, args):
        calls.append((op, args))
        return pending

    desk = ControlDesk(s, submit, ["case_study_1", "belt_drive"])
    s.set("nodes", _nodes("down"))
    assert desk.request("replan").result() == (False, "refused: the sequence planner is down")
    s.set("nodes", _nodes())
    s.set("steps", views.steps_view(steps_payload("belt_drive", [("a", "-z"), ("b", "-z")], [], running=0), 0.0))
    ok, msg = desk.request("product", {"product": "case_study_1"}).result()
    assert not ok and msg.startswith("refused: busy: the cell is assembling belt_drive (step 1/2)")
    s.set("steps", views.steps_view(steps_payload("belt_drive", [("a", "-z")], [_Rec(True)], phase="done"), 0.0))
    assert desk.request("product", {"product": "<script>"}).result() == (False, "refused: unknown product '<script>'")
    assert desk.request("dance").result()[0] is False
    assert calls == []
    fut = desk.request("replan")
    assert calls == [("replan", {})] and s.get("control")["in_flight"] == "replan"
    assert desk.request("replan").result() == (False, "refused: busy: replan is still running")
    pending.set_result((True, "case_study_1: 5 parts, feasible"))
    assert fut.result()[0] and s.get("control")["in_flight"] is None
    assert s.get("control")["last"]["message"] == "case_study_1: 5 parts, feasible"


# ---------------------------------------------------------------- server
def test_token_and_origin_checks():
    assert token_ok("", None) and token_ok("abc", "abc") and not token_ok("abc", "abd") and not token_ok("abc", None)
    assert same_origin(None, "127.0.0.1:8765") and same_origin("http://127.0.0.1:8765", "127.0.0.1:8765")
    assert not same_origin("http://evil.example", "127.0.0.1:8765")


def test_page_sets_strings_as_text_only():
    js = (STATIC / "app.js").read_text()
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function"):
        assert sink not in js, sink
    html = (STATIC / "index.html").read_text()
    assert "<script>" not in html and 'src="app.js"' in html  # no inline script: the CSP forbids it


def _serve(token=""):
    s = DashboardState()
    done: concurrent.futures.Future = concurrent.futures.Future()
    done.set_result((True, "replanned"))
    desk = ControlDesk(s, lambda op, args: done, ["case_study_1"])
    s.set("nodes", _nodes())
    s.set("plan", views.plan_view(_plan(), 1.0, 1))
    return s, DashboardServer(s, desk, "127.0.0.1", 0, token=token).start()


def test_server_pushes_sections_and_answers_controls():
    import aiohttp

    state, srv = _serve()
    try:
        assert srv.bound_port and srv.url == f"http://127.0.0.1:{srv.bound_port}/"

        async def go():
            async with aiohttp.ClientSession() as http:
                async with http.get(srv.url) as r:
                    assert r.status == 200 and "default-src 'none'" in r.headers["Content-Security-Policy"]
                    assert "img-src 'self' data:;" in r.headers["Content-Security-Policy"]  # the frames' data: URLs
                    assert "arcell cell" in await r.text()
                async with http.get(srv.url + "app.js") as r:
                    assert r.status == 200 and r.headers["Content-Type"].startswith("text/javascript")
                bad = {"Origin": "http://evil.example"}
                async with http.get(srv.url + "ws", headers=bad) as r:
                    assert r.status == 403
                async with http.ws_connect(srv.url + "ws", compress=15) as ws:  # asks for deflate, as browsers do
                    first = json.loads((await ws.receive(timeout=5)).data)
                    assert first["type"] == "update" and first["sections"]["plan"]["count"] == 1
                    state.set("plan", views.plan_view(_plan(), 2.0, 2))
                    nxt = json.loads((await ws.receive(timeout=5)).data)
                    assert set(nxt["sections"]) == {"plan"} and nxt["sections"]["plan"]["count"] == 2
                    # no per-message deflate (the frames are JPEG already); a frame's JPEG comes base64, untouched
                    assert ws.compress == 0  # the server declined the deflate the client asked for
                    cam = views.camera_view("overhead", 320, 240, 5, 1.0, 4.0, [])
                    state.set("camera/overhead", (cam, b"\xff\xd8jpeg"))
                    got = json.loads((await ws.receive(timeout=5)).data)["sections"]["camera/overhead"]
                    assert got["seq"] == 5 and base64.b64decode(got["jpeg"]) == b"\xff\xd8jpeg"
                    await ws.send_str(json.dumps({"op": "replan", "id": 7}))
                    await ws.send_str("not json")
                    while True:
                        m = json.loads((await ws.receive(timeout=5)).data)
                        if m["type"] == "control":
                            break
                    assert m == {"type": "control", "id": 7, "op": "replan", "ok": True, "message": "replanned"}

        asyncio.run(go())
    finally:
        srv.stop()


def test_server_needs_its_token():
    import aiohttp

    _state, srv = _serve(token="s3cret")
    try:
        base = f"http://127.0.0.1:{srv.bound_port}/"

        async def go():
            async with aiohttp.ClientSession() as http:
                for path in ("", "state.json", "ws"):
                    async with http.get(base + path) as r:
                        assert r.status == 403, path
                async with http.get(base + "?token=s3cret") as r:
                    assert r.status == 200
                async with http.get(base + "state.json", headers={"X-Arcell-Token": "s3cret"}) as r:
                    assert r.status == 200 and "plan" in await r.json()

        asyncio.run(go())
        assert srv.served["refused_token"] == 3
    finally:
        srv.stop()


def test_a_taken_port_is_reported_not_fatal():
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    try:
        s = DashboardState()
        srv = DashboardServer(s, ControlDesk(s, lambda o, a: None, []), "127.0.0.1", sock.getsockname()[1],
                              retry_bind_s=0.2).start()
        try:
            assert srv.url is None and "cannot bind" in srv.error
        finally:
            srv.stop()
    finally:
        sock.close()


def test_static_files_exist():
    assert {p.name for p in Path(STATIC).iterdir()} >= {"index.html", "app.js", "app.css"}


def test_served_url_follows_params_file_and_overrides(tmp_path):
    from arcell.dashboard.params import served_url
    from arcell.params import PARAMS_DIR

    assert served_url(str(PARAMS_DIR / "dashboard.yaml")) == "http://127.0.0.1:8765/"
    assert served_url(str(PARAMS_DIR / "dashboard.yaml"), ["-p", "port:=9001", "-r", "__node:=x"]) == \
        "http://127.0.0.1:9001/"
    f = tmp_path / "dashboard.yaml"
    f.write_text("dashboard:\n  ros__parameters:\n    host: 0.0.0.0\n    token: abc\n")
    assert served_url(str(f)) == "http://0.0.0.0:8765/?token=abc"


def test_the_product_list_may_come_after_the_desk_and_is_published_when_it_does():
    s = DashboardState()
    done: concurrent.futures.Future = concurrent.futures.Future()
    done.set_result((True, "ok"))
    desk = ControlDesk(s, lambda op, args: done, [])  # the node lists the products behind its start
    s.set("nodes", _nodes())
    assert desk.request("product", {"product": "belt_drive"}).result() == (
        False, "refused: the product list is still loading")
    assert s.get("control")["products"] == []
    desk.set_products(["belt_drive", "case_study_1"])
    assert s.get("control")["products"] == ["belt_drive", "case_study_1"]
    assert desk.request("product", {"product": "belt_drive"}).result() == (True, "ok")
