"""Planning off the caller's thread: one plan at a time in a worker thread, cancellable, with progress.

The sequence planner node keeps its executor free with this (services and parameters answer
while a plan runs); the plan cache lets a restarted planner serve its last plan from disk at once.
ROS-free: the node only translates.
"""

from __future__ import annotations

import ctypes
import gc
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from arcell.cache import key_of, read_json, write_json

if TYPE_CHECKING:  # not imported here: the node serves the plan cache before it loads the planner
    from arcell.planning.planner import SequencePlanner

log = logging.getLogger(__name__)

# Overall progress: relation extraction (rays, then pairs) takes the first 40 %, the optimiser the rest.
_STAGE_SPAN = {"rays": (0.0, 0.1), "pairs": (0.1, 0.4), "optimise": (0.4, 1.0)}


class PlanCancelled(BaseException):
    """Raised inside a plan from its progress callback once it is cancelled.

    A BaseException, so the planner's bad-input handlers (``except Exception``) let it through and
    a cancelled plan is not mistaken for a product that cannot be planned.
    """


@dataclass
class PlanJob:
    """One plan request: what it plans, how far it is, how it ended."""

    spec: str
    warm_start: bool
    reason: str = ""
    started: float = field(default_factory=time.monotonic)
    stage: str = "load"
    fraction: float = 0.0  # overall, 0..1
    done: threading.Event = field(default_factory=threading.Event)
    ok: bool = False
    text: str = ""
    cancelled: bool = False
    published: bool = False  # set by the caller once it has published the result

    def status(self) -> str:
        return (f"planning {self.spec!r}, {100 * self.fraction:.0f} % done ({self.stage}, "
                f"{time.monotonic() - self.started:.0f} s)")


def release_memory() -> None:
    """Give freed heap back to the OS after a plan (large relation grids otherwise stay resident)."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


class PlanWorker:
    """Runs ``planner.plan()`` in a daemon thread, one job at a time; thread-safe."""

    def __init__(self, planner: SequencePlanner):
        self.planner = planner
        self._lock = threading.Lock()
        self._job: PlanJob | None = None  # running
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self.last: PlanJob | None = None  # the last finished job

    @property
    def busy(self) -> bool:
        with self._lock:
            return self._job is not None

    def status(self) -> str:
        with self._lock:
            job = self._job
        return job.status() if job is not None else "idle"

    def submit(self, warm_start: bool, reason: str = "") -> PlanJob | None:
        """Start planning ``planner.params.product``; None while another plan runs."""
        with self._lock:
            if self._job is not None:
                return None
            job = self._job = PlanJob(self.planner.params.product, warm_start, reason)
            self._cancel.clear()
            self._thread = threading.Thread(target=self._run, args=(job,), name="plan-worker", daemon=True)
            self._thread.start()
            return job

    def cancel(self) -> bool:
        """Ask the running plan to stop at its next progress step; whether one was running."""
        with self._lock:
            if self._job is None:
                return False
            self._cancel.set()
            return True

    def join(self, timeout: float) -> bool:
        """Wait up to ``timeout`` for the running plan to end; whether none runs now."""
        t = self._thread
        if t is not None:
            t.join(timeout)
        return not self.busy

    def _progress(self, job: PlanJob):
        def on_progress(stage: str, fraction: float) -> None:
            if self._cancel.is_set():
                raise PlanCancelled()
            lo, hi = _STAGE_SPAN.get(stage, (0.0, 1.0))
            job.stage, job.fraction = stage, lo + (hi - lo) * max(0.0, min(1.0, float(fraction)))

        return on_progress

    def _run(self, job: PlanJob) -> None:
        try:
            ok, text = self.planner.plan(warm_start=job.warm_start, progress=self._progress(job))
            job.ok, job.text = ok, text
        except PlanCancelled:
            job.cancelled, job.text = True, f"plan of {job.spec!r} cancelled"
        except BaseException as exc:  # never let the thread die silently
            job.ok, job.text = False, f"cannot plan {job.spec!r}: {type(exc).__name__}: {exc}"
            log.exception("plan worker failed")
        finally:
            release_memory()
            job.fraction = 1.0 if job.ok else job.fraction
            with self._lock:
                self._job = None
                self.last = job
            job.done.set()


# ---------------------------------------------------------------------------------------------
# the plan cache: the last good plan per product, on disk


def cache_file(cache_dir: str | Path, spec: str) -> Path:
    """Where the last good plan of product ``spec`` (a built-in name or a folder) is kept."""
    name = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(str(spec)).name)[:40]
    return Path(cache_dir) / f"{name}-{key_of(str(spec))}.json"


def save_plan(cache_dir: str | Path, spec: str, data: dict, positions: dict | None = None) -> Path | None:
    """Write ``data`` (a plan payload) for ``spec``, atomically, with the parts' assembled ``positions``
    (part id -> (3,) metres, for the plan's markers) if given; None (logged) if it cannot."""
    if not cache_dir:
        return None
    doc = {"spec": spec, "plan": data}
    if positions is not None:
        doc["positions"] = {str(k): [float(x) for x in v] for k, v in positions.items()}
    return write_json(cache_file(cache_dir, spec), doc)


def load_cached(cache_dir: str | Path, spec: str) -> tuple[dict | None, dict[str, list[float]] | None]:
    """(the cached plan payload of ``spec``, its parts' positions): (None, None) if missing, unreadable or
    for another product; positions None if the cache has none."""
    if not cache_dir:
        return None, None
    doc = read_json(cache_file(cache_dir, spec)) or {}
    plan = doc.get("plan")
    if doc.get("spec") != spec or not isinstance(plan, dict) or not {"order", "sequence", "pareto"} <= set(plan):
        return None, None
    pos = doc.get("positions")
    ok = isinstance(pos, dict) and all(isinstance(v, list) and len(v) == 3 for v in pos.values())
    return plan, (pos if ok else None)


def load_plan(cache_dir: str | Path, spec: str) -> dict | None:
    """The cached plan payload of ``spec``, or None (missing, unreadable, or for another product)."""
    return load_cached(cache_dir, spec)[0]
