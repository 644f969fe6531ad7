"""Live progress of a run: a console line per update (through logging) and a JSON event per update.

ROS-free. :class:`Progress` is what the scenario (and ``arcell up`` around it) reports through:

- ``phase(name)``: a context manager that announces the phase, times it and says when it is done;
- ``update(msg, **fields)``: one progress line ("part 3/25 ...", "step 5/33 ..., ETA 2:10");
- ``status(msg)``: what the run is doing right now, without a line; the heartbeat repeats it;
- a heartbeat thread: when nothing was said for ``heartbeat_s`` (7 s), it says the current status and
  how long the phase has run, so the console is never silent for 10 s.

Console lines go to the logger of this module at INFO with the phase in ``record.phase``
(``arcell up`` gives that logger a ``HH:MM:SS [phase] message`` handler on the console); every
line is also an event in ``<run>/progress.jsonl`` (format :data:`FORMAT`), one JSON object a line:
``{"t": UNIX s, "mono": s, "phase": str, "kind": str, "msg": str, ...fields}`` with kind one of
:data:`KINDS`. The supervisor's node events stay in ``events.jsonl``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger(__name__)

FORMAT = "arcell.progress/1"
PHASE_START, PHASE_END, PROGRESS, HEARTBEAT, NOTE = "phase_start", "phase_end", "progress", "heartbeat", "note"
KINDS = (PHASE_START, PHASE_END, PROGRESS, HEARTBEAT, NOTE)
PROGRESS_FILE = "progress.jsonl"


def fmt_duration(seconds: float | None) -> str:
    """'42 s', '3:05' (m:ss) or '1:02:05'; '?' for None or a negative/NaN figure."""
    if seconds is None or not seconds >= 0:
        return "?"
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def eta(done: int, total: int, elapsed_s: float) -> float | None:
    """Seconds left at the mean pace so far (None before the first item is done)."""
    if done <= 0 or total <= done:
        return None if done <= 0 else 0.0
    return elapsed_s / done * (total - done)


class Progress:
    """Progress lines and events of one run (thread-safe). ``path`` None: console only."""

    def __init__(self, path: str | Path | None = None, *, heartbeat_s: float = 7.0, phase: str = "up",
                 clock: Callable[[], float] = time.monotonic):
        self.path = Path(path) if path is not None else None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self.heartbeat_s = float(heartbeat_s)
        self.clock = clock
        self._lock = threading.Lock()
        self._phase = phase
        self._phase_t0 = clock()
        self._status = ""
        self._last_out = clock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.phases: dict[str, float] = {}

    # ----- lifecycle
    def start(self) -> Progress:
        """Start the heartbeat thread (idempotent)."""
        if self.heartbeat_s > 0 and self._thread is None:
            self._thread = threading.Thread(target=self._beat, name="progress-heartbeat", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> Progress:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ----- reporting
    @property
    def current_phase(self) -> str:
        return self._phase

    def event(self, kind: str, msg: str = "", *, phase: str | None = None, console: bool = True, **fields) -> None:
        """One event in progress.jsonl; ``msg`` also on the console unless ``console`` is False."""
        if kind not in KINDS:
            raise ValueError(f"unknown progress event kind {kind!r}")
        with self._lock:
            ph = phase or self._phase
            if console and msg:
                self._last_out = self.clock()
            if self.path is not None:
                rec = {"t": round(time.time(), 3), "mono": round(self.clock(), 3), "phase": ph, "kind": kind,
                       "msg": msg, **fields}
                try:
                    with self.path.open("a") as f:
                        f.write(json.dumps(rec, default=_jsonable) + "\n")
                except OSError as exc:  # a full disk must not stop the run
                    log.debug("progress event not written: %s", exc)
        if console and msg:
            log.info(msg, extra={"phase": ph})

    def update(self, msg: str, *, phase: str | None = None, **fields) -> None:
        """A progress line; it also becomes the status the heartbeat repeats."""
        self._status = msg
        self.event(PROGRESS, msg, phase=phase, **fields)

    def note(self, msg: str, *, phase: str | None = None, **fields) -> None:
        """A line that is not progress (a result, a remark)."""
        self.event(NOTE, msg, phase=phase, **fields)

    def status(self, msg: str) -> None:
        """What the run does now (no line; the heartbeat says it when the console has been quiet)."""
        self._status = msg

    @contextmanager
    def phase(self, name: str, what: str = ""):
        """Announce, time and close phase ``name``; the seconds are added to ``self.phases[name]``."""
        outer, outer_t0, outer_status = self._phase, self._phase_t0, self._status
        t0 = self.clock()
        self._phase, self._phase_t0, self._status = name, t0, what
        self.event(PHASE_START, f"started{': ' + what if what else ''}")
        ok = False
        try:
            yield self
            ok = True
        finally:
            dt = self.clock() - t0
            self.phases[name] = self.phases.get(name, 0.0) + dt
            self.event(PHASE_END, f"done in {dt:.1f} s" if ok else f"stopped after {dt:.1f} s", seconds=round(dt, 1),
                       ok=ok)
            self._phase, self._phase_t0, self._status = outer, outer_t0, outer_status

    # ----- heartbeat
    def beat_due(self) -> bool:
        return self.clock() - self._last_out >= self.heartbeat_s

    def beat(self) -> None:
        """Say the status now (the heartbeat thread calls this after ``heartbeat_s`` of silence)."""
        elapsed = self.clock() - self._phase_t0
        status = self._status or "working"
        self.event(HEARTBEAT, f"{status} ... ({fmt_duration(elapsed)} into {self._phase})", elapsed_s=round(elapsed, 1))

    def _beat(self) -> None:
        period = min(0.5, self.heartbeat_s / 4)
        while not self._stop.wait(period):
            if self.beat_due():
                try:
                    self.beat()
                except Exception as exc:  # noqa: BLE001 - the heartbeat must never take the run down
                    log.debug("heartbeat failed: %s", exc)


def _jsonable(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return str(v)


class PhaseFilter(logging.Filter):
    """Gives records without a ``phase`` one (the logger's last name part), so a phase format never fails."""

    def __init__(self, default: str = "up"):
        super().__init__()
        self.default = default

    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "phase"):
            record.phase = self.default
        return True
