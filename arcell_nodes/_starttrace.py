"""Timestamps of a node process's start phases, for ``arcell bench faults -- --trace``; off unless asked.

With ``ARCELL_START_TRACE=FILE`` in the environment, each :func:`mark` appends one JSON line
``{"pid", "phase", "mono"}`` to FILE (``mono``: CLOCK_MONOTONIC seconds, the same clock in every
process of the machine, so the bench can set them beside the kill and the spawn it timed). Imports
nothing but the standard library: the first mark is taken before rclpy is imported.
"""

from __future__ import annotations

import json
import os
import time

ENV = "ARCELL_START_TRACE"
_first = True


def process_start_mono() -> float | None:
    """When this process was forked (its exec()s keep the time), on the monotonic clock, to 10 ms."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22: start time, ticks after boot
        return time.monotonic() - (time.clock_gettime(time.CLOCK_BOOTTIME) - started)
    except (OSError, ValueError, IndexError):
        return None


def mark(phase: str) -> None:
    """Note that this process reached ``phase`` now (the first mark also notes the fork, as "forked")."""
    path = os.environ.get(ENV)
    if not path:
        return
    global _first
    line = ""
    if _first:
        _first = False
        forked = process_start_mono()
        if forked is not None:
            line = json.dumps({"pid": os.getpid(), "phase": "forked", "mono": forked}) + "\n"
    line += json.dumps({"pid": os.getpid(), "phase": phase, "mono": time.monotonic()}) + "\n"
    try:
        with open(path, "a") as f:  # one short write per line: lines of several processes do not mix
            f.write(line)
    except OSError:
        pass  # a trace must never stop a node
