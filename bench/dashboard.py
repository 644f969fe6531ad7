"""`arcell bench dashboard`: what the dashboard costs the cell and what its page gets.

Brings up cell_sim flat out (real_time false: every camera tick rendered, so any CPU the dashboard takes
shows as a lower real-time factor) with both arms moving, and measures in alternating windows:

- ``off``: no dashboard;
- ``node``: the dashboard node up, no page open (it subscribes no camera then);
- ``page``: the dashboard node with a headless chromium page open on it (cameras subscribed, scaled,
  JPEG-encoded and pushed);

the cell's real-time factor (sim seconds of /clock per wall second), the CPU the dashboard node and the
browser take (CPU seconds per wall second; on 2 cores that CPU is the cell's), the camera frames per second the
page shows (data-seq changes seen in the page), and the page's first view (load until the websocket is
live and the nodes table is filled), over several loads. ``--pace scenario`` uses the cell settings
`arcell up --scenario` runs with (cameras at 0.5 Hz of sim time, /clock at 25 Hz). Own ROS_DOMAIN_ID,
localhost discovery. Needs chromium (`make browser`) and playwright.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from arcell.supervision.supervisor import terminate

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Probe:
    """/clock in this process (its own rclpy context, spun in a thread); moves the arms."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rosgraph_msgs.msg import Clock
        from trajectory_msgs.msg import JointTrajectory

        from arcell_msgs_py import names

        self.ctx = rclpy.Context()
        rclpy.init(args=[], context=self.ctx)
        self.node = rclpy.create_node("bench_dashboard", context=self.ctx)
        self.lock = threading.Lock()
        self.clock: list[tuple[float, float]] = []
        self.node.create_subscription(Clock, names.CLOCK, self._on_clock, 10)
        self.traj = {a: self.node.create_publisher(JointTrajectory, names.arm_trajectory_topic(a), names.QOS_COMMAND)
                     for a in names.ARMS}
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        threading.Thread(target=self._spin, daemon=True).start()

    def _spin(self):
        try:
            self.ex.spin()
        except Exception:  # noqa: BLE001 - shut down
            pass

    def _on_clock(self, msg):
        with self.lock:
            self.clock.append((time.monotonic(), msg.clock.sec + msg.clock.nanosec * 1e-9))

    def sim_now(self) -> float | None:
        with self.lock:
            return self.clock[-1][1] if self.clock else None

    def rtf(self, t0: float, t1: float) -> float:
        with self.lock:
            w = [(t, s) for t, s in self.clock if t0 <= t <= t1]
        return (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0]) if len(w) > 1 and w[-1][0] > w[0][0] else float("nan")

    def move_arms(self, sim_s: float) -> None:
        from arcell_msgs_py import names
        from arcell_msgs_py.joints import Trajectory, trajectory_to_msg
        from arcell_msgs_py.stamps import header

        q0 = np.array([0.0, -0.5, 0.0, -2.2, 0.0, 1.7, 0.785])
        t = np.linspace(0.5, sim_s, 80)
        for k, arm in enumerate(names.ARMS):
            qs = q0 + 0.3 * np.sin(t[:, None] * (0.7 + 0.2 * k) + np.arange(7)[None, :]) * np.array([1, .5, 1, .5, 1, .5, 1])
            self.traj[arm].publish(trajectory_to_msg(Trajectory(tuple(names.arm_joint_names(arm)), qs, t),
                                                     header("", 0)))

    def close(self):
        import rclpy

        self.ex.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _start(module: str, log: Path, ros_args: list[str]) -> subprocess.Popen:
    cmd = [sys.executable, "-m", module, "--ros-args", *ros_args]
    return subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT, env=os.environ.copy(), cwd=REPO,
                            start_new_session=True)


_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` and its waited-for children used so far (0 when gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            x = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return sum(int(v) for v in x[11:15]) / _TCK


def _tree(pid: int) -> list[int]:
    """pid and its descendants."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(c) for c in f.read().split()]
        except OSError:
            pass
    return out


def _wait_http(url: str, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with urllib.request.urlopen(url, timeout=1.0) as r:
                if r.status == 200:
                    return True
        except OSError:
            time.sleep(0.2)
    return False


_WATCH_JS = """() => { window.__seq = {overhead: [], hand_eye: []};
  for (const cam of ['overhead', 'hand_eye']) {
    const img = document.getElementById('cam-' + cam);
    new MutationObserver(() => window.__seq[cam].push(performance.now())).observe(img, {attributes: true,
      attributeFilter: ['data-seq']}); } }"""


def _page_hz(page, seconds: float) -> dict[str, float]:
    page.evaluate(_WATCH_JS)
    time.sleep(seconds)
    seqs = page.evaluate("window.__seq")
    return {cam: round((len(ts) - 1) / ((ts[-1] - ts[0]) / 1000.0), 2) if len(ts) > 1 and ts[-1] > ts[0] else 0.0
            for cam, ts in seqs.items()}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench dashboard")
    ap.add_argument("--seconds", type=float, default=15.0, help="wall seconds per measuring window")
    ap.add_argument("--rounds", type=int, default=2, help="off / page window pairs")
    ap.add_argument("--loads", type=int, default=5, help="page loads timed for the first view")
    ap.add_argument("--pace", choices=("flat", "scenario"), default="flat",
                    help="flat: cameras at 10 Hz sim time; scenario: `arcell up --scenario`'s cell settings")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    exe = shutil.which("chromium") or "/usr/bin/chromium"
    if not os.path.exists(exe):
        print("arcell bench dashboard: no chromium (make browser)", file=sys.stderr)
        return 2
    if "ROS_DOMAIN_ID" not in os.environ:
        os.environ["ROS_DOMAIN_ID"] = str(random.Random().randint(150, 230))
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    from playwright.sync_api import sync_playwright

    from arcell.cell.scenario import ScenarioParams

    tmp = Path(tempfile.mkdtemp(prefix="arcell_bench_dashboard_"))
    sc = ScenarioParams()
    cam_hz, clock_hz = (10.0, 100.0) if args.pace == "flat" else (sc.camera_rate_hz, sc.clock_rate_hz)
    sim = _start("arcell_nodes.cell_sim", tmp / "cell_sim.log",
                 ["--params-file", str(REPO / "params/cell_sim.yaml"), "-p", "real_time:=false",
                  "-p", f"camera_rate_hz:={cam_hz}", "-p", f"clock_rate_hz:={clock_hz}"])
    port = _free_port()
    url = f"http://127.0.0.1:{port}/"
    probe = _Probe()
    dash = None
    fig: dict = {"pace": args.pace, "camera_rate_hz_sim": cam_hz, "windows": []}
    try:
        end = time.monotonic() + 180
        while probe.sim_now() is None and time.monotonic() < end:
            time.sleep(0.2)
        if probe.sim_now() is None:
            print("cell_sim did not come up (see " + str(tmp / "cell_sim.log") + ")", file=sys.stderr)
            return 1
        time.sleep(3.0)  # past the start-up transient
        with sync_playwright() as pw:
            before = set(_tree(os.getpid()))
            browser = pw.chromium.launch(executable_path=exe, headless=True, args=["--no-sandbox"])

            def browser_procs() -> list[int]:
                """chromium's processes (under Playwright's driver, a child of this process)."""
                out = []
                for p in set(_tree(os.getpid())) - before - {os.getpid()}:
                    try:
                        if "chrom" in Path(f"/proc/{p}/comm").read_text():
                            out.append(p)
                    except OSError:
                        pass
                return out

            for r in range(args.rounds):
                for mode in ("off", "node", "page"):
                    page = None
                    if mode != "off":
                        dash = _start("arcell_nodes.dashboard", tmp / f"dashboard_{r}.log",
                                      ["--params-file", str(REPO / "params/dashboard.yaml"), "-p", f"port:={port}"])
                        if not _wait_http(url, 60):
                            print("dashboard did not serve", file=sys.stderr)
                            return 1
                    if mode == "page":
                        page = browser.new_page(bypass_csp=True)
                        page.goto(url)
                        page.wait_for_function("document.getElementById('conn').textContent === 'live'")
                    time.sleep(2.0)
                    probe.move_arms(60.0 + 2 * args.seconds)
                    procs = {"dashboard": [dash.pid] if dash else [], "browser": browser_procs()}
                    c0 = {k: sum(_cpu_s(p) for p in v) for k, v in procs.items()}
                    t0 = time.monotonic()
                    hz = _page_hz(page, args.seconds) if page is not None else None
                    if page is None:
                        time.sleep(args.seconds)
                    t1 = time.monotonic()
                    rtf = probe.rtf(t0, t1)
                    cpu = {k: round((sum(_cpu_s(p) for p in v) - c0[k]) / (t1 - t0), 3) for k, v in procs.items()}
                    w = {"round": r, "mode": mode, "rtf": round(rtf, 3), "page_hz": hz, "cpu_per_wall_s": cpu}
                    if page is not None and r == 0:
                        loads = []
                        for _ in range(args.loads):
                            t = time.monotonic()
                            page.goto(url)
                            page.wait_for_function("document.getElementById('conn').textContent === 'live' && "
                                                   "document.querySelectorAll('#nodes tbody tr').length > 0")
                            loads.append(time.monotonic() - t)
                        fig["first_view_s"] = {"median": round(statistics.median(loads), 3),
                                               "max": round(max(loads), 3), "n": len(loads)}
                    if page is not None:
                        page.close()
                    if dash is not None:
                        terminate(dash, 20.0)
                        dash = None
                    fig["windows"].append(w)
                    print(f"round {r} {mode:4s}: RTF {rtf:.3f}, CPU s/s {cpu}" + (f", page frames {hz}" if hz else ""),
                          flush=True)
            browser.close()
    finally:
        if dash is not None:
            terminate(dash, 20.0)
        probe.close()
        terminate(sim, 20.0)
    for mode in ("off", "node", "page"):
        ws = [w for w in fig["windows"] if w["mode"] == mode]
        fig[f"rtf_{mode}_mean"] = round(float(np.mean([w["rtf"] for w in ws])), 3)
        fig[f"rtf_{mode}_range"] = [min(w["rtf"] for w in ws), max(w["rtf"] for w in ws)]
        for k in ("dashboard", "browser"):
            fig[f"cpu_{k}_{mode}"] = round(float(np.mean([w["cpu_per_wall_s"][k] for w in ws])), 3)
    # per frame shown (both cameras): steadier than the RTF windows on a loaded machine, and it scales with the rate
    frames_s = float(np.mean([sum(w["page_hz"].values()) for w in fig["windows"] if w["page_hz"]]))
    if frames_s > 0:
        fig["page_frames_per_s"] = round(frames_s, 2)
        fig["ms_cpu_per_frame"] = {k: round(1000 * (fig[f"cpu_{k}_page"] - fig[f"cpu_{k}_node"]) / frames_s, 2)
                                   for k in ("dashboard", "browser")}
    for mode in ("node", "page"):
        fig[f"rtf_cost_{mode}_pct"] = round(100 * (1 - fig[f"rtf_{mode}_mean"] / fig["rtf_off_mean"]), 1)
    print(f"RTF without the dashboard {fig['rtf_off_mean']:.3f} (range {fig['rtf_off_range']}), node up "
          f"{fig['rtf_node_mean']:.3f} ({fig['rtf_node_range']}), page open {fig['rtf_page_mean']:.3f} "
          f"({fig['rtf_page_range']}): cost {fig['rtf_cost_node_pct']:.1f} % / {fig['rtf_cost_page_pct']:.1f} %")
    print(f"dashboard node CPU: {fig['cpu_dashboard_node']:.3f} s/s without a page, {fig['cpu_dashboard_page']:.3f} "
          f"s/s with one; the browser {fig['cpu_browser_page']:.3f} s/s")
    if "ms_cpu_per_frame" in fig:
        print(f"per frame on the page ({fig['page_frames_per_s']:.1f} frames/s, both cameras): node "
              f"{fig['ms_cpu_per_frame']['dashboard']:.1f} ms CPU, browser {fig['ms_cpu_per_frame']['browser']:.1f} ms CPU")
    if "first_view_s" in fig:
        fv = fig["first_view_s"]
        print(f"first view: median {fv['median']:.2f} s, max {fv['max']:.2f} s over {fv['n']} loads")
    if args.json:
        args.json.write_text(json.dumps(fig, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
