"""`arcell record` argument errors are reported before any node starts; params of the recorder load."""

from __future__ import annotations

import contextlib
import io

from arcell import params
from arcell.recording.recorder import DEFAULT_TOPICS, RecorderParams


def _run(argv):
    from arcell.cli.main import main

    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, err.getvalue()


def test_record_rejects_bad_arguments(tmp_path):
    rc, err = _run(["record", "-o", str(tmp_path / "b"), "--objects", "PB-A,nope"])
    assert rc == 2 and "unknown object" in err and "nope" in err
    rc, err = _run(["record", "-o", str(tmp_path / "b"), "--frames", "0"])
    assert rc == 2 and "--frames" in err
    (tmp_path / "exists").mkdir()
    rc, err = _run(["record", "-o", str(tmp_path / "exists")])
    assert rc == 2 and "exists" in err


def test_recorder_params_file():
    p = params.load(RecorderParams, "recorder")
    assert p.topics == DEFAULT_TOPICS and p.storage == "mcap" and p.flush_period_s == 1.0


def test_overhead_camera_pose_is_rigid_and_looks_down():
    import numpy as np

    from arcell.cli.record import overhead_in_table

    T = np.asarray(overhead_in_table()).reshape(4, 4)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    assert T[2, 2] < -0.99  # optical z points down at the table
