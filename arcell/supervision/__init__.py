"""Supervision: starting, watching and restarting the cell's node processes (ROS-free core)."""

from arcell.supervision.chaos import Chaos
from arcell.supervision.events import Event, EventLog
from arcell.supervision.spec import (
    NodeSpec,
    Readiness,
    RestartPolicy,
    SupervisorParams,
    default_run_dir,
    load_config,
    missing_modules,
    node_spec,
    specs_from_config,
    with_cell_state,
    with_recorder_standby,
    with_recorder_state,
    with_run_state,
)
from arcell.supervision.supervisor import GraphProbe, StartError, Supervisor, terminate

__all__ = [
    "Chaos", "Event", "EventLog", "GraphProbe", "NodeSpec", "Readiness", "RestartPolicy", "StartError",
    "Supervisor", "SupervisorParams", "default_run_dir", "load_config", "missing_modules", "node_spec", "specs_from_config",
    "terminate", "with_cell_state", "with_recorder_standby", "with_recorder_state", "with_run_state",
]
