"""The dashboard in a real browser: `arcell up` brings up cell_sim, the planners and the dashboard; Debian's
chromium, driven by Playwright, loads the page while the cell runs.

It sees a camera frame change and the coverage radar fill (a small collection progress stream published
from this test process on the real /recording/progress topic: a real collection is minutes), the step
states of a run (/cell/steps) make a product swap refused with its reason, Replan changes the plan's
timestamp, a hostile string from /diagnostics is shown as text, and the page is saved as a screenshot.
Nothing is mocked: every node is its own process on this test session's ROS domain.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from tests.ros.graph import REPO, stop

pytestmark = [pytest.mark.ros, pytest.mark.timeout(420)]

NODES = "cell_sim,sequence_planner,jig_planner,dashboard"
HOSTILE = '<img src=x onerror="document.title=\'pwned\'">'


def _chromium() -> str:
    path = shutil.which(os.environ.get("CHROMIUM", "chromium")) or ("/usr/bin/chromium" if os.path.exists(
        "/usr/bin/chromium") else None)
    if path is None:
        why = "no chromium (`make browser` installs Debian's: apt-get install chromium)"
        if os.environ.get("ARCELL_REQUIRE_BROWSER") == "1":
            pytest.fail(why + "; ARCELL_REQUIRE_BROWSER=1 says this machine must run the browser test")
        pytest.skip(why)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """`arcell up --nodes cell_sim,sequence_planner,jig_planner,dashboard` until the test ends; its URL line."""
    tmp = tmp_path_factory.mktemp("dashboard")
    params = tmp / "params"
    shutil.copytree(REPO / "params", params)
    for name, values in (("dashboard", {"port": _free_port()}), ("sequence_planner", {"product": "case_study_1"})):
        f = params / f"{name}.yaml"
        body = yaml.safe_load(f.read_text())
        body[name]["ros__parameters"].update(values)
        f.write_text(yaml.safe_dump(body))
    run_dir = tmp / "run"
    proc = subprocess.Popen([sys.executable, "-m", "arcell.cli.main", "up", "--nodes", NODES, "--params-dir",
                             str(params), "--run-dir", str(run_dir)], cwd=REPO, env=os.environ.copy(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    threading.Thread(target=lambda: [lines.append(x) for x in proc.stdout], daemon=True).start()
    t_end = time.monotonic() + 240
    url = None
    while url is None and time.monotonic() < t_end and proc.poll() is None:
        url = next((x.split("dashboard at ", 1)[1].strip() for x in lines if "dashboard at " in x), None)
        time.sleep(0.2)
    try:
        assert url, "".join(lines)[-3000:]
        yield url, run_dir, lines
    finally:
        stop(proc, 60.0)


class _Feed:
    """This process's publishers of the collection progress, the run's steps and a hostile diagnostic."""

    def __init__(self, node):
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import String

        from arcell_msgs_py import names

        self.node = node
        self.progress = node.create_publisher(DiagnosticArray, names.COLLECTION_PROGRESS, 10)
        self.diag = node.create_publisher(DiagnosticArray, names.SIM_DIAGNOSTICS, 10)
        self.steps = node.create_publisher(String, names.CELL_STEPS, names.QOS_LATCHED)
        self.hist = np.zeros((5, 8), int)
        self.frames = 0

    def collect_one(self) -> None:
        """One more kept frame in the next empty coverage bin, as `arcell collect` reports it."""
        from arcell.perception.progress import live_values
        from arcell_msgs_py.diagnostics import OK, Status, diagnostics_to_msg
        from arcell_msgs_py.stamps import header

        self.frames += 2
        empty = np.argwhere(self.hist == 0)
        if len(empty):
            self.hist[tuple(empty[0])] += 1
        v = live_values("pouch", self.hist, 3, [15, 30, 45, 60, 75], self.frames, self.frames, int(self.hist.sum()),
                        3.0, 0, 1)
        st = Status("collection", OK, "pouch: collecting", hardware_id="arcell collect", values=v)
        self.progress.publish(diagnostics_to_msg([st], header("", 0)))
        hostile = Status(HOSTILE, 1, HOSTILE, hardware_id="test")
        self.diag.publish(diagnostics_to_msg([hostile], header("", 0)))

    def run_steps(self, phase: str, done: int) -> None:
        from arcell.cell.steps import steps_payload
        from arcell_msgs_py.steps import steps_to_msg

        class Rec:
            success, method, shortcuts, position_error_mm, angle_error_deg = True, "arm", [], 0.12, 0.3

        steps = [(p, "-z") for p in ("p1", "p2", "p3", "p4", "p5")]
        self.steps.publish(steps_to_msg(steps_payload("case_study_1", steps, [Rec()] * done,
                                                      running=done if phase == "execute" else None, phase=phase)))


def test_dashboard_in_a_real_browser(cell, ros_node, tmp_path):
    exe = _chromium()
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (pip, the test extra) is missing")
    url, run_dir, lines = cell
    feed = _Feed(ros_node)
    stop = threading.Event()

    def stream():
        while not stop.is_set():
            feed.collect_one()
            stop.wait(0.4)

    pump = threading.Thread(target=stream, daemon=True)
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, headless=True, args=["--no-sandbox"])
        try:
            # bypass_csp: Playwright's waits evaluate strings, which the page's CSP forbids; it also makes the
            # hostile-string check below test the page's escaping itself, without the CSP's second line
            page = browser.new_page(viewport={"width": 1400, "height": 1000}, bypass_csp=True)
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            t0 = time.monotonic()
            resp = page.goto(url)
            assert "script-src 'self'" in resp.headers["content-security-policy"]
            page.wait_for_function("document.getElementById('conn').textContent === 'live'", timeout=20_000)
            page.wait_for_function("document.getElementById('plan-stamp').textContent !== 'never'", timeout=120_000)
            print(f"first view (connected, plan shown) {time.monotonic() - t0:.2f} s after load")
            # a camera frame arrives, then a newer one replaces it
            page.wait_for_function("+document.getElementById('cam-overhead').dataset.seq > 0", timeout=60_000)
            seq0 = int(page.get_attribute("#cam-overhead", "data-seq"))
            page.wait_for_function(f"+document.getElementById('cam-overhead').dataset.seq > {seq0}", timeout=30_000)
            assert page.evaluate("document.getElementById('cam-overhead').naturalWidth") == 320
            # the same frames under the page's own CSP (no bypass): its img-src lets the data: JPEGs load
            strict = browser.new_page()
            strict.goto(url)
            strict.wait_for_selector("#cam-overhead:not([data-seq='0'])", state="attached", timeout=30_000)
            assert strict.evaluate("document.getElementById('cam-overhead').naturalWidth") == 320
            strict.close()
            # the coverage radar fills as the collection's progress comes in
            pump.start()
            page.wait_for_function("+document.getElementById('radar').dataset.filled >= 2", timeout=30_000)
            f0 = int(page.get_attribute("#radar", "data-filled"))
            page.wait_for_function(f"+document.getElementById('radar').dataset.filled > {f0}", timeout=30_000)
            assert "pouch:" in page.text_content("#collection-text")
            # the nodes' health; a hostile diagnostic string is shown as text, never run
            page.wait_for_function("document.getElementById('statuses').textContent.includes('onerror')",
                                   timeout=30_000)
            assert HOSTILE in page.text_content("#statuses")
            assert page.title() == "arcell cell" and page.locator("#statuses img").count() == 0
            nodes = page.text_content("#nodes")
            assert "cell_sim" in nodes and "sequence_planner" in nodes
            # while a run assembles, a product swap is refused with the reason, visibly
            feed.run_steps("execute", 2)
            page.wait_for_function("document.getElementById('steps-phase').textContent.includes('execute')",
                                   timeout=20_000)
            page.select_option("#product", "case_study_1_long_pin")
            page.click("#swap")
            page.wait_for_function("document.getElementById('control-msg').textContent.startsWith('refused')",
                                   timeout=20_000)
            msg = page.text_content("#control-msg")
            assert "busy: the cell is assembling case_study_1 (step 3/5)" in msg, msg
            assert page.get_attribute("#control-msg", "class") == "refused"
            assert page.locator("#plan-steps .badge.running").count() == 1
            # the run is done: Replan goes to the planner and the plan's timestamp changes
            feed.run_steps("done", 5)
            page.wait_for_function("document.getElementById('steps-phase').textContent.includes('done')",
                                   timeout=20_000)
            stamp0 = page.text_content("#plan-stamp")
            page.click("#replan")
            page.wait_for_function(f"document.getElementById('plan-stamp').textContent !== {stamp0!r}",
                                   timeout=120_000)
            page.wait_for_function("document.getElementById('control-msg').textContent.includes('feasible')",
                                   timeout=30_000)
            assert page.text_content("#plan-count").startswith("(#2")
            assert page.locator("#plan-steps tbody tr").count() == 5
            assert page.evaluate("document.getElementById('pareto').getContext('2d') !== null")
            # a surprise part from the page: the planner's product parameter, then its replan
            page.select_option("#product", "case_study_1_long_pin")
            page.click("#swap")
            page.wait_for_function("document.getElementById('plan-product').textContent === 'case_study_1_long_pin'",
                                   timeout=120_000)
            page.wait_for_function("document.getElementById('control-msg').textContent.startsWith("
                                   "'product case_study_1_long_pin: ')", timeout=30_000)
            shot = tmp_path / "dashboard.png"
            page.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 20_000
            if os.environ.get("ARCELL_DASHBOARD_SCREENSHOT"):
                shutil.copy(shot, os.environ["ARCELL_DASHBOARD_SCREENSHOT"])
            assert not errors, errors
        finally:
            stop.set()
            browser.close()
    assert any("dashboard at http://127.0.0.1:" in x for x in lines)
