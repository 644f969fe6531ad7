"""The scenario's step states as a plain payload: what it publishes on /cell/steps after every step.

ROS-free; arcell_msgs_py.steps validates it against schema arcell.cell_steps/1.
"""

from __future__ import annotations

import math
import time

STATES = ("pending", "running", "ok", "failed")
METHODS = ("arm", "scripted")
PHASES = ("plan", "execute", "verify", "done", "aborted")


def _num(v, digits: int = 2) -> float | None:
    """At the precision the cell measures: 0.01 mm, 0.01 deg (digits=2), 0.1 s (digits=1), as the report."""
    if v is None:
        return None
    v = float(v)
    return round(v, digits) if math.isfinite(v) else None


def step_entry(index: int, part: str, direction: str | None, record=None, running: bool = False) -> dict:
    """One step: pending, running, or (with its StepRecord) ok / failed with method, shortcuts and pose errors."""
    if record is None:
        return {"index": int(index), "part": str(part), "direction": direction,
                "state": "running" if running else "pending", "method": None, "shortcuts": [],
                "position_error_mm": None, "angle_error_deg": None}
    method = getattr(record, "method", None)
    return {
        "index": int(index), "part": str(part), "direction": direction,
        "state": "ok" if record.success else "failed",
        "method": method if method in METHODS else None,
        "shortcuts": [str(s) for s in (getattr(record, "shortcuts", None) or [])],
        "position_error_mm": _num(record.position_error_mm), "angle_error_deg": _num(record.angle_error_deg),
        "arm": getattr(record, "arm", None), "fixed_part": getattr(record, "fixed_part", None),
        "posture": getattr(record, "posture", None), "note": str(getattr(record, "note", "") or ""),
        "duration_s": _num(getattr(record, "duration_s", None), 1), "plan": str(getattr(record, "plan", "") or ""),
    }


def steps_payload(product: str, steps: list[tuple[str, str]], records: list, running: int | None = None,
                  phase: str = "execute", plan: str = "initial") -> dict:
    """The /cell/steps payload of a run.

    steps : (part, direction) of every step in executed order (done ones first)
    records : the StepRecords of the steps done so far, in the same order
    running : index of the step being executed now (None: none)
    """
    if phase not in PHASES:
        raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
    out = []
    for k, (part, d) in enumerate(steps):
        rec = records[k] if k < len(records) else None
        out.append(step_entry(k, part, d, rec, running=(k == running and rec is None)))
    return {"product": str(product), "plan": str(plan), "phase": phase, "updated": round(time.time(), 3),
            "steps": out}
