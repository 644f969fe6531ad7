"""The simulated arm's controller: runs the compliant insertion skill lock-step with the cell's physics.

A real cell runs a compliant insertion in the robot's controller (Franka's impedance controller at 1 kHz), fed
only by the robot's own sensing, while the task level sends the goal and waits for the outcome: it does not close
a force loop over the network. :class:`SkillController` is that controller for the simulated cell. The task
level (the executor, in another process) starts :func:`arcell.cell.skills.insert` here with the planned entry,
axis and tip offset (``/cell/command`` op ``skill_insert``); the skill's loop then runs between the physics steps
of whoever steps the cell (the cell_sim node's timer), reading what a real controller reads (the hand's forward
kinematics, the wrist wrench, the finger opening: :class:`arcell.cell.skills.CellArm`) and streaming its
end-effector target; the task level polls ``skill_status`` for the result.

Lock-step: the skill runs in a thread of its own, but only while the stepping thread waits for it (a coroutine
hand-off), so the two never touch the physics at once and the run is the same, step for step, as the skill
stepping a ``sim.Cell`` itself (``CellArm``). The parts the watched part touches meanwhile (the contact query,
for the record: what an insertion ran into) are collected every ``touch_every`` control ticks, as
``arcell.cell.executor.PortArm`` does. Part poses are never read.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading

import numpy as np

from arcell.cell.skills import CellArm, InsertParams, InsertResult, insert

log = logging.getLogger(__name__)

HANDOFF_TIMEOUT_S = 60.0  # wall seconds one control tick may take before the controller gives the skill up


class _Cancelled(Exception):
    """Raised in the skill's thread at its next wait when the run is cancelled."""


class _Job:
    def __init__(self, job_id: int, arm: str, watched: str | None):
        self.id, self.arm, self.watched = job_id, arm, watched
        self.resume = threading.Semaphore(0)
        self.yielded = threading.Semaphore(0)
        self.steps_left = 0  # physics steps until the skill's next control tick
        self.ticks = 0
        self.done = False
        self.cancelled = False
        self.result: InsertResult | None = None
        self.error: str | None = None
        self.touched: set[str] = set()
        self.thread: threading.Thread | None = None


class _SteppedArm(CellArm):
    """CellArm whose ``wait`` hands the physics back to the stepping thread instead of stepping it."""

    def __init__(self, cell, arm: str, job: _Job, touch_every: int):
        super().__init__(cell, arm)
        self.job, self.every = job, touch_every

    def wait(self, seconds: float) -> None:
        job = self.job
        job.ticks += 1
        if job.watched is not None and job.ticks % self.every == 0 and job.watched in self.cell.part_ids():
            job.touched.update(self.cell.touching(job.watched))
        job.steps_left = max(1, int(round(seconds * self.cell.params.physics_hz)))
        job.yielded.release()
        job.resume.acquire()
        if job.cancelled:
            raise _Cancelled()


def insert_params_from_dict(d: dict) -> InsertParams:
    """InsertParams from a JSON object (missing fields default); ValueError naming a bad or unknown field."""
    if not isinstance(d, dict):
        raise ValueError("skill_params must be an object of arcell.cell.skills.InsertParams fields")
    fields = {f.name: f.type for f in dataclasses.fields(InsertParams)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"unknown skill_params {unknown} (InsertParams has {sorted(fields)})")
    out = {}
    for k, v in d.items():
        if k == "retries":
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"skill_params retries must be an integer >= 0, got {v!r}")
            out[k] = v
        else:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"skill_params {k} must be a finite number, got {v!r}")
            out[k] = float(v)
    return InsertParams(**out)  # its __post_init__ checks the ranges


def result_to_dict(r: InsertResult) -> dict:
    return {"outcome": r.outcome, "reason": r.reason, "depth": float(r.depth), "peak_force": float(r.peak_force),
            "duration": float(r.duration), "contact_offset": np.asarray(r.contact_offset, float).tolist(),
            "phases": {k: float(v) for k, v in r.phases.items()}}


def result_from_dict(d: dict) -> InsertResult:
    return InsertResult(str(d["outcome"]), str(d["reason"]), float(d["depth"]), float(d["peak_force"]),
                        float(d["duration"]), np.asarray(d.get("contact_offset", [0.0, 0.0, 0.0]), float),
                        {str(k): float(v) for k, v in d.get("phases", {}).items()})


class SkillController:
    """Runs one insertion skill at a time on a ``sim.Cell``, between the physics steps of its stepping loop.

    The loop calls :meth:`before_step` before each ``cell.step(1)``; :meth:`start`, :meth:`status` and
    :meth:`cancel` are the task level's (the cell's command service)."""

    def __init__(self, cell, touch_every: int = 5):
        self.cell = cell
        self.touch_every = touch_every
        self._job: _Job | None = None
        self._next_id = 1

    @property
    def busy(self) -> bool:
        return self._job is not None and not self._job.done

    def start(self, arm: str, entry, axis, tip_offset: float, params: InsertParams,
              watched: str | None = None) -> int:
        """Begin ``skills.insert`` on ``arm`` (it runs from the next :meth:`before_step` on); the run's id.
        ValueError when one is running, or on a bad argument (checked here, before anything moves)."""
        if self.busy:
            raise ValueError(f"an insertion is running on the {self._job.arm} arm (id {self._job.id})")
        if arm not in self.cell.arms:
            raise ValueError(f"unknown arm {arm!r} (have {sorted(self.cell.arms)})")
        entry, axis = np.asarray(entry, float), np.asarray(axis, float)
        if entry.shape != (3,) or axis.shape != (3,) or not (np.all(np.isfinite(entry)) and np.all(np.isfinite(axis))):
            raise ValueError("entry and axis must be 3 finite numbers each")
        if not np.linalg.norm(axis) > 1e-9:
            raise ValueError("axis must not be zero")
        if not (isinstance(tip_offset, (int, float)) and math.isfinite(tip_offset)):
            raise ValueError(f"tip_offset must be a finite number, got {tip_offset!r}")
        if watched is not None and watched not in self.cell.part_ids():
            raise ValueError(f"unknown part {watched!r}")
        job = _Job(self._next_id, arm, watched)
        self._next_id += 1
        ctl = _SteppedArm(self.cell, arm, job, self.touch_every)

        def run():
            job.resume.acquire()  # the first tick: at the stepping loop's first before_step
            try:
                if job.cancelled:
                    raise _Cancelled()
                job.result = insert(ctl, entry, axis, float(tip_offset), params)
            except _Cancelled:
                job.error = "cancelled"
            except Exception as exc:  # noqa: BLE001 - reported to the task level, the cell goes on
                log.exception("insertion skill failed")
                job.error = f"{type(exc).__name__}: {exc}"
            finally:
                job.done = True
                job.yielded.release()

        job.thread = threading.Thread(target=run, name=f"skill-{job.id}", daemon=True)
        self._job = job
        job.thread.start()
        return job.id

    def before_step(self) -> None:
        """Run the skill's control tick when it is due (then it has set its target for the next steps)."""
        job = self._job
        if job is None or job.done:
            return
        if job.steps_left == 0:
            job.resume.release()
            if not job.yielded.acquire(timeout=HANDOFF_TIMEOUT_S):  # a tick that never ends: give the skill up
                job.cancelled = True
                job.error = f"a control tick took over {HANDOFF_TIMEOUT_S:g} s: the skill was given up"
                job.done = True
                return
            if job.done:
                return
        job.steps_left -= 1

    def status(self) -> dict:
        """{'state': 'idle' | 'running' | 'done', 'id', 'arm', 'result' (skills.InsertResult fields) | None,
        'error' | None, 'touched': [...]} of the last run."""
        job = self._job
        if job is None:
            return {"state": "idle", "id": None, "arm": None, "result": None, "error": None, "touched": []}
        return {"state": "done" if job.done else "running", "id": job.id, "arm": job.arm,
                "result": result_to_dict(job.result) if job.result is not None else None, "error": job.error,
                "touched": sorted(job.touched)}

    def cancel(self) -> bool:
        """End a running skill where it is (its arm holds its last target); True if one was running."""
        job = self._job
        if job is None or job.done:
            return False
        job.cancelled = True
        job.resume.release()  # it raises at its wait, or ends before its first tick
        job.yielded.acquire(timeout=HANDOFF_TIMEOUT_S)
        job.done = True
        return True
