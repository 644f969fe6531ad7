"""`arcell collect` end to end: the collector publishes, the real recorder node records a readable bag."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.ros.graph import REPO

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_collect_records_a_bag_and_reports_bad_objects(tmp_path):
    from arcell.recording.bag import ReadReport, read_bag, typestore

    bag = tmp_path / "collect"
    r = subprocess.run([sys.executable, "-m", "arcell.cli.main", "collect", "--objects", "C-B,P-A",
                        "--hide-markers", "P-A", "--orientations", "8", "--per-bin", "1", "--viewpoints", "2",
                        "--sectors", "4", "--max-misses", "4", "-o", str(bag),
                        "--dataset", str(tmp_path / "ds")], cwd=REPO, env=os.environ.copy(),
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((tmp_path / "collect.collection.json").read_text())
    cb, pa = summary["objects"]
    assert cb["coverage"] == 1.0 and cb["stopped"] == "full coverage"
    assert pa["annotated"] == 0 and "never seen" in pa["stopped"]
    assert summary["counts"]["objects_without_annotations"] == 1
    report = ReadReport()
    counts: dict[str, int] = {}
    finals, live = [], 0  # per object one final progress status (its 'stopped' reason), live ones meanwhile
    ts = typestore()
    for m in read_bag(bag, report):
        counts[m.topic] = counts.get(m.topic, 0) + 1
        if m.topic == "/recording/progress":
            for st in ts.deserialize_cdr(m.data, m.msgtype).status:
                stopped = {kv.key: kv.value for kv in st.values}.get("stopped", "")
                if stopped:
                    finals.append(stopped)
                else:
                    live += 1
    assert report.closed and report.skipped == 0
    assert counts["/cell/hand_eye/image_raw"] == summary["frames"] == summary["published"]
    for t in ("/cell/hand_eye/camera_info", "/perception/annotations", "/cell/joint_states"):
        assert counts[t] == summary["frames"], t
    assert finals == [cb["stopped"], pa["stopped"]]  # one final status per object, in order
    assert live >= 1 and counts["/recording/progress"] == 2 + live  # the live coverage the dashboard shows
    assert summary["dataset_counts"]["images"] == cb["kept"] == cb["frames"] == 8  # 2 viewpoints x 4 sectors
    assert 4 <= pa["frames"] <= 6  # given up after 4 misses; up to one frame per render worker in flight
