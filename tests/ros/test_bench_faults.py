"""`arcell bench faults` over real ROS: one SIGKILL of the recorder, the JSON's shape, and that it served again."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.ros.graph import REPO

pytestmark = pytest.mark.ros


def test_bench_faults_one_recorder_kill_writes_the_json(tmp_path):
    out = tmp_path / "faults.json"
    proc = subprocess.run([sys.executable, "-m", "arcell.cli.main", "bench", "faults", "--", "--nodes", "recorder",
                           "--trials", "1", "--timeout", "90", "--json", str(out)],
                          cwd=REPO, env=os.environ.copy(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert set(doc) == {"nodes", "recorder_kill"}
    rec = doc["nodes"]["recorder"]
    assert rec["trials"] == 1
    assert isinstance(rec["serving_again_s"], float) and rec["serving_again_s"] > 0  # it answered again
    kill = doc["recorder_kill"]
    assert kill["readable"] is True
    assert len(kill["lost_each_s"]) == 1 and kill["lost_s"] == kill["lost_each_s"][0] >= 0
    # checked after the kill and after the stop; the bag holds the ticks recorded on both sides of the kill
    assert [c["after_kill_of"] for c in kill["checks"]] == ["recorder", "(stopped)"]
    assert "2 gap" not in kill["stop"] and "1 gap(s) from recorder restarts" in kill["stop"]
