"""arcell up's console (arcell.cli._console): our own lines, stamped; native and library output to the log file."""

from __future__ import annotations

import re
import subprocess
import sys

from arcell.cell.progress import Progress, eta, fmt_duration

CHILD = r"""
import ctypes, logging, os, sys, warnings
from arcell.cli._console import routed_output, setup_logging
from arcell.cell.progress import Progress

log_dir = sys.argv[1]
with routed_output(log_dir + "/up.log") as console:
    setup_logging(log_dir + "/supervisor.log", console)
    os.write(1, b"argv[0]=\n")                                  # what the EGL plugin writes from C
    libc = ctypes.CDLL(None)
    libc.printf(b"GL_VENDOR=Mesa/X.org\n")                      # C stdio, buffered in a pipe
    print("a library's print")
    warnings.warn("invalid value encountered in divide", RuntimeWarning)
    logging.getLogger("trimesh").warning("a library's warning")
    logging.getLogger("arcell.cell.scenario").warning("our own warning")
    with Progress(None, heartbeat_s=0) as p:
        with p.phase("collect", "parts"):
            p.update("part 1/2 base: 16 kept of 16 frames")
print("after the run")
"""

STAMPED = re.compile(r"^\d\d:\d\d:\d\d (\[[a-z_]+\] |WARNING arcell[\w.]*: )")


def test_only_stamped_lines_of_our_own_reach_the_console(tmp_path):
    proc = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[-1] == "after the run"  # stdout is whole again after the block
    assert all(STAMPED.match(ln) for ln in lines[:-1]), lines
    assert [ln.split(" ", 1)[1] for ln in lines[:-1]] == [
        "WARNING arcell.cell.scenario: our own warning", "[collect] started: parts",
        "[collect] part 1/2 base: 16 kept of 16 frames", "[collect] done in 0.0 s"]
    assert proc.stderr == ""
    native = (tmp_path / "up.log").read_text()
    assert "argv[0]=" in native and "GL_VENDOR=Mesa/X.org" in native and "a library's print" in native
    logged = (tmp_path / "supervisor.log").read_text()
    assert "invalid value encountered in divide" in logged and "a library's warning" in logged
    assert "part 1/2 base" in logged


def test_progress_events_and_heartbeat(tmp_path):
    import json

    t = [0.0]
    p = Progress(tmp_path / "progress.jsonl", heartbeat_s=8.0, clock=lambda: t[0])
    with p.phase("execute", "3 steps"):
        p.status("step 1/3 base: in progress")
        t[0] = 7.0
        assert not p.beat_due()
        t[0] = 8.5
        assert p.beat_due()
        p.beat()
        assert not p.beat_due()
        p.update("step 1/3 base -z: ok", step=1, steps=3)
    ev = [json.loads(ln) for ln in (tmp_path / "progress.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in ev] == ["phase_start", "heartbeat", "progress", "phase_end"]
    assert ev[1]["msg"] == "step 1/3 base: in progress ... (8 s into execute)"
    assert ev[2]["step"] == 1 and all(e["phase"] == "execute" for e in ev)
    assert ev[3]["seconds"] == 8.5 and p.phases["execute"] == 8.5


def test_eta_and_durations():
    assert eta(0, 10, 5.0) is None and eta(2, 10, 20.0) == 80.0 and eta(10, 10, 50.0) == 0.0
    assert fmt_duration(None) == "?" and fmt_duration(42.4) == "42 s" and fmt_duration(185) == "3:05"
    assert fmt_duration(3725) == "1:02:05"


def test_the_detector_training_is_said_as_detector_lines(tmp_path):
    import json
    import time

    from arcell.cell import scenario

    class Job:  # a TrainingJob as the watcher sees it: latest progress dict, done()
        def __init__(self):
            self.last, self.finished = {}, False

        def done(self):
            return self.finished

    job = Job()
    p = Progress(tmp_path / "progress.jsonl", heartbeat_s=0)
    w = scenario._DetectorWatch(job, p, every_s=0.0, period_s=0.01).start()
    job.last = {"phase": "render", "frames": 40, "min_frames": 200, "max_frames": 600, "budget_s": 84.0, "t": 12.0}
    path = tmp_path / "progress.jsonl"
    t_end = time.monotonic() + 10.0
    while "rendering" not in (path.read_text() if path.exists() else "") and time.monotonic() < t_end:
        time.sleep(0.01)
    job.last = {"phase": "train", "step": 350, "min_steps": 300, "loss": 0.8342, "train_s": 61.0, "budget_s": 156.0,
                "t": 140.0}
    job.finished = True
    w._thread.join(timeout=5.0)
    w.stop()
    ev = [json.loads(ln) for ln in (tmp_path / "progress.jsonl").read_text().splitlines()]
    msgs = [e["msg"] for e in ev]
    assert "rendering training frames: 40 (at least 200), 12 s of 1:24" in msgs
    assert msgs[-1] == "trained: step 350 (at least 300), 1:01 of 2:36, loss 0.834"
    assert all(e["phase"] == "detector" for e in ev) and ev[-1]["stage"] == "train" and ev[-1]["step"] == 350
