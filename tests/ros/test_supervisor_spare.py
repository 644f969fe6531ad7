"""Spares: a restart hands a waiting, imported process of the node its go, over real ROS (the recorder)."""

from __future__ import annotations

import os
import signal

import pytest

from arcell.supervision import events as ev
from arcell.supervision import load_config, node_spec
from arcell.supervision.spec import replace
from arcell_nodes.supervisor import CellSupervisor

pytestmark = [pytest.mark.ros, pytest.mark.timeout(240)]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_killed_node_restarts_from_its_spare_and_a_new_spare_follows(tmp_path):
    spec = replace(node_spec(load_config(), "recorder"), spare=True,
                   ros_args=("-p", f"state_file:={tmp_path / 'recorder.state'}"))
    sup = CellSupervisor([spec], tmp_path / "run")
    try:
        sup.start()
        assert sup.wait_spare("recorder", 90), sup.status()
        first = sup.pid("recorder")
        spare = sup.status()["recorder"]["spare"]
        assert spare["ready"] and spare["pid"] != first

        sup.kill("recorder", signal.SIGKILL, cause="test")
        assert sup.wait_ready("recorder", 60), sup.status()  # ready: it answered ~/list_parameters
        spawn = sup.events.of(ev.SPAWN, "recorder")[-1]
        assert spawn.detail["spare"] is True and spawn.detail["pid"] == spare["pid"] == sup.pid("recorder")
        assert not _alive(first)

        assert sup.wait_spare("recorder", 90)  # the next spare, for the next fault
        second = sup.status()["recorder"]["spare"]["pid"]
        assert second not in (first, spare["pid"])

        # a changed spec does not take the old spec's spare: a new process, and that spare is gone
        assert sup.restart("recorder", replace(spec, ros_args=(*spec.ros_args, "-p", "flush_period_s:=0.4")), 60)
        spawn = sup.events.of(ev.SPAWN, "recorder")[-1]
        assert spawn.detail["spare"] is False and spawn.detail["pid"] != second
        assert not _alive(second)
        assert sup.wait_spare("recorder", 90)
        last = sup.status()["recorder"]["spare"]["pid"]
    finally:
        sup.stop()
    assert sup.status()["recorder"]["spare"] is None and not _alive(last)
    log = sup.log_path("recorder").read_text()
    assert log.count("=== arcell supervisor: spare of recorder") == 3
