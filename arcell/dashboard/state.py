"""What the page shows, as versioned JSON sections; written by the node's callbacks, read by the web server.

Each section (``plan``, ``fixing``, ``steps``, ``collection``, ``nodes``, ``control``, ``camera/<name>``)
is a JSON-able value with a version (a ``camera/<name>`` section is a (header dict, JPEG bytes) pair; the
server puts the JPEG in base64 for the page). A page client keeps the versions it has seen and is sent only
the sections that changed since, so a slow page skips intermediate frames instead of queueing them
(the node never waits for a page, nor a page for the node).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


class DashboardState:
    """Thread-safe sections with versions; listeners are told (from the writer's thread) after each change."""

    def __init__(self):
        self._lock = threading.Lock()
        self._sections: dict[str, tuple[int, Any]] = {}
        self._version = 0
        self._listeners: list[Callable[[], None]] = []

    def set(self, section: str, value: Any) -> int:
        """Replace one section; returns its new version."""
        with self._lock:
            self._version += 1
            self._sections[section] = (self._version, value)
            v = self._version
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn()
            except Exception as exc:  # a broken listener must not break the writer (a node callback)
                log.warning("dashboard listener failed: %s", exc)
        return v

    def get(self, section: str, default: Any = None) -> Any:
        with self._lock:
            item = self._sections.get(section)
        return default if item is None else item[1]

    def changed_since(self, seen: dict[str, int]) -> dict[str, Any]:
        """Sections whose version is newer than ``seen`` (updated in place to the versions returned)."""
        with self._lock:
            out = {k: v for k, (ver, v) in self._sections.items() if ver > seen.get(k, 0)}
            seen.update({k: ver for k, (ver, _v) in self._sections.items() if k in out})
        return out

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {k: v for k, (_ver, v) in self._sections.items()}

    def add_listener(self, fn: Callable[[], None]) -> None:
        with self._lock:
            self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[], None]) -> None:
        with self._lock:
            if fn in self._listeners:
                self._listeners.remove(fn)
