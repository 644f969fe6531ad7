"""End to end: `arcell record` through the real cell_sim + annotator + recorder, then `arcell dataset`."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys

import pytest
import yaml

from tests.ros.graph import REPO

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _arcell(*argv, timeout=240):
    return subprocess.run([sys.executable, "-m", "arcell.cli.main", *argv], cwd=REPO, env=os.environ.copy(),
                          capture_output=True, text=True, timeout=timeout)


def test_record_then_dataset(tmp_path):
    from pycocotools.coco import COCO

    from arcell.recording.bag import ReadReport, read_bag

    bag = tmp_path / "session"
    r = _arcell("record", "--frames", "2", "--objects", "PB-A,P-A", "-o", str(bag))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "2/2 scenes" in r.stdout and "recorded" in r.stdout
    # every progress message reached the bag before the stop (the last one carries its kept frame's stamp)
    assert "progress of 2 scene(s), up to scene 2 of 2" in r.stdout, r.stdout[-2000:]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    report = ReadReport()
    topics = {m.topic for m in read_bag(bag, report)}
    assert report.closed and report.skipped == 0
    assert {"/cell/overhead/image_raw", "/cell/overhead/camera_info", "/cell/joint_states",
            "/perception/annotations", "/cell/ground_truth/part_poses", "/recording/progress"} <= topics
    session = json.loads((tmp_path / "session.session.json").read_text())
    assert session["scenes"] == 2 and session["objects_placed"] == 4
    assert session["kept_frames"] >= 1 and session["objects_annotated"] >= 2
    assert (tmp_path / "session.coverage.png").exists()

    # The same frames the session kept, re-annotated from the bag alone.
    r = _arcell("dataset", str(bag), "-o", str(tmp_path / "ds"), "--session")
    assert r.returncode == 0, r.stderr[-3000:]
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO(str(tmp_path / "ds" / "annotations.json"))
    counts = json.loads((tmp_path / "ds" / "report.json").read_text())["counts"]
    assert len(coco.dataset["images"]) == session["kept_frames"], counts
    anns = coco.dataset["annotations"]
    assert len(anns) >= session["kept_frames"]
    for a in anns:
        assert coco.cats[a["category_id"]]["name"] in ("PB-A", "P-A")
        assert a["position"] is not None and a["azimuth_bin"] in range(8)
    # Default: every frame offered to the A.2 viewpoint filter.
    r = _arcell("dataset", str(bag), "-o", str(tmp_path / "ds_novel"))
    assert r.returncode == 0, r.stderr[-3000:]
    counts = json.loads((tmp_path / "ds_novel" / "report.json").read_text())["counts"]
    assert counts["images"] >= 1 and counts.get("not_novel", 0) >= 1
