"""Fault injection for --chaos runs: SIGKILL chosen nodes once each and wait for the supervisor to restore them."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Sequence

log = logging.getLogger(__name__)


class Chaos:
    """Kills each of ``targets`` once, ``first_after_s`` after start() and ``interval_s`` after each recovery.

    Runs in its own thread beside whatever drives the cell; results land in ``supervisor.events``
    (``fault`` / ``crash`` / ``recovered``, summarised by ``events.faults()``).
    """

    def __init__(self, supervisor, targets: Sequence[str], first_after_s: float = 5.0,
                 interval_s: float = 5.0, recover_timeout_s: float = 120.0, sig: int = signal.SIGKILL):
        unknown = [t for t in targets if t not in supervisor.nodes]
        if unknown:
            raise ValueError(f"chaos targets {unknown} are not supervised; supervised: {supervisor.nodes}")
        self.supervisor = supervisor
        self.targets = list(targets)
        self.first_after_s = float(first_after_s)
        self.interval_s = float(interval_s)
        self.recover_timeout_s = float(recover_timeout_s)
        self.sig = sig
        self.done = threading.Event()
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None
        self.killed: list[str] = []

    def start(self) -> Chaos:
        self._thread = threading.Thread(target=self._run, name="chaos", daemon=True)
        self._thread.start()
        return self

    def cancel(self) -> None:
        self._cancel.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def _run(self) -> None:
        try:
            wait = self.first_after_s
            for node in self.targets:
                if self._cancel.wait(wait):
                    return
                try:
                    self.supervisor.kill(node, self.sig, cause="chaos")
                except RuntimeError as exc:  # not running right now: note it and go on
                    log.warning("chaos: %s", exc)
                    continue
                self.killed.append(node)
                if not self.supervisor.wait_ready(node, self.recover_timeout_s):
                    log.error("chaos: %s did not recover", node)
                    return
                wait = self.interval_s
        finally:
            self.done.set()
