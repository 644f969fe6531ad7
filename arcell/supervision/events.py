"""The supervisor's event log: starts, readiness, faults, restarts, recoveries, stops, with timestamps."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

# Event kinds, in the order a node's life usually produces them.
SPAWN = "spawn"  # process started: pid, attempt
READY = "ready"  # readiness probe passed: startup_s
FAULT = "fault"  # a fault was injected (kill): signal, cause
CRASH = "crash"  # process exited while it should run: returncode
RESTART = "restart_scheduled"  # delay_s, restart (1-based)
RECOVERED = "recovered"  # ready again after a crash: recovery_s, restarts
START_FAILED = "start_failed"  # could not start: reason
GAVE_UP = "gave_up"  # restart budget spent: reason
STOP = "stop"  # graceful stop begun
STOPPED = "stopped"  # process gone at shutdown: returncode, how
KINDS = (SPAWN, READY, FAULT, CRASH, RESTART, RECOVERED, START_FAILED, GAVE_UP, STOP, STOPPED)


@dataclass(frozen=True)
class Event:
    """One entry: wall-clock ``t`` (UNIX s), monotonic ``mono`` (s), kind, node, details."""

    t: float
    mono: float
    kind: str
    node: str
    detail: dict = field(default_factory=dict)


class EventLog:
    """Thread-safe, append-only; mirrored line by line to ``events.jsonl`` when given a path."""

    def __init__(self, path: str | Path | None = None):
        self._events: list[Event] = []
        self._cond = threading.Condition()
        self._path = Path(path) if path is not None else None
        if self._path is not None:
            self._path.parent.mkdir(parents=True, exist_ok=True)
            self._path.write_text("")

    def add(self, kind: str, node: str, **detail) -> Event:
        if kind not in KINDS:
            raise ValueError(f"unknown event kind {kind!r}")
        ev = Event(time.time(), time.monotonic(), kind, node, detail)
        with self._cond:
            self._events.append(ev)
            if self._path is not None:
                with self._path.open("a") as f:
                    f.write(json.dumps(asdict(ev), default=str) + "\n")
            self._cond.notify_all()
        return ev

    def __iter__(self):
        return iter(self.snapshot())

    def __len__(self) -> int:
        with self._cond:
            return len(self._events)

    def snapshot(self) -> list[Event]:
        with self._cond:
            return list(self._events)

    def of(self, kind: str | None = None, node: str | None = None) -> list[Event]:
        return [e for e in self.snapshot() if (kind is None or e.kind == kind)
                and (node is None or e.node == node)]

    def wait_for(self, predicate, timeout: float) -> Event | None:
        """Block until an event satisfying ``predicate(event)`` is logged (or already was)."""
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                for ev in self._events[seen:]:
                    if predicate(ev):
                        return ev
                seen = len(self._events)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def faults(self) -> list[dict]:
        """Each fault (injected kill or observed crash) with its recovery, for run reports.

        ``recovery_s`` runs from the fault (the kill, or the crash seen if none was injected) to the
        node being ready again; None if it never recovered.
        """
        out: list[dict] = []
        open_by_node: dict[str, dict] = {}
        for ev in self.snapshot():
            if ev.kind == FAULT:
                rec = {"node": ev.node, "cause": ev.detail.get("cause", "injected"),
                       "signal": ev.detail.get("signal"), "t": ev.t, "returncode": None,
                       "recovered_t": None, "recovery_s": None, "restarts": None, "_mono": ev.mono}
                out.append(rec)
                open_by_node[ev.node] = rec
            elif ev.kind == CRASH:
                rec = open_by_node.get(ev.node)
                if rec is None or rec["returncode"] is not None:
                    rec = {"node": ev.node, "cause": "crash", "signal": None, "t": ev.t,
                           "returncode": None, "recovered_t": None, "recovery_s": None,
                           "restarts": None, "_mono": ev.mono}
                    out.append(rec)
                    open_by_node[ev.node] = rec
                rec["returncode"] = ev.detail.get("returncode")
            elif ev.kind == RECOVERED and ev.node in open_by_node:
                rec = open_by_node.pop(ev.node)
                rec["recovered_t"] = ev.t
                rec["recovery_s"] = round(ev.mono - rec["_mono"], 4)
                rec["restarts"] = ev.detail.get("restarts")
            elif ev.kind == GAVE_UP and ev.node in open_by_node:
                open_by_node.pop(ev.node)
        for rec in out:
            rec.pop("_mono", None)
        return out
