"""Run node processes: start in order until each is ready, watch, restart with backoff, stop in reverse.

A node that fails after running ready for ``stable_after_s`` is restarted at once; backoff (growing
per restart) applies to the restarts that follow a short run, i.e. to a crash loop.

Spares (``NodeSpec.spare``): once the whole graph has been up ``SPARE_AFTER_UP_S`` and a node ready ``SPARE_DELAY_S``,
a second process of it is started as a spare, one importing at a time (``python -m arcell_nodes NODE`` with ``ARCELL_SPARE_FD``:
Python started, the node module imported, no DDS participant). The next start of that node hands
the spare its go line (with this start's Fast DDS profile) instead of spawning a process, and a new
spare follows. Measured with ``arcell bench faults``' start trace: Python's start and the node's
imports were 0.6-2 s of a 1.5-3 s restart at load 4-10 (README).

ROS-free: readiness conditions that need the ROS graph are delegated to a ``GraphProbe`` (the rclpy
one lives in ``arcell_nodes.supervisor``). One monitor thread drives every node's state machine::

    PENDING -> STARTING -> READY -(exit)-> BACKOFF -> STARTING -> READY ...
                  |                          (budget spent) -> FAILED
                  +-(exit / not ready in time, first start)-> FAILED
    any -> STOPPING -> STOPPED   (stop(): SIGINT, then SIGTERM, then SIGKILL, reverse start order)
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Protocol

from arcell.supervision import dds
from arcell.supervision import events as ev
from arcell.supervision.spec import REPO, NodeSpec, missing_modules

log = logging.getLogger(__name__)

PENDING, STARTING, READY, BACKOFF, STOPPING, STOPPED, FAILED = (
    "pending", "starting", "ready", "backoff", "stopping", "stopped", "failed")
TERM_WAIT_S = 3.0  # after SIGTERM, before SIGKILL
SPARE_DELAY_S = 1.0  # a node's spare starts this long after it was ready: not beside its start on 2 cores
SPARE_AFTER_UP_S = 15.0  # and not before the whole graph has run this long: the first spares (imports, cell_sim's
# two render scenes) beside a just-started graph slowed its streams (camera frames bunched in a 4 s window at load 5)
SPARE_FAILS_MAX = 3  # spares of a node that died before their go: no more spares for it after this many
SPARE_FD_ENV = "ARCELL_SPARE_FD"  # arcell_nodes.__main__: the fd on which a spare says it is ready


class GraphProbe(Protocol):
    """Checks the ROS-graph part of a node's readiness."""

    def begin(self, spec: NodeSpec) -> None:
        """A new instance of ``spec`` was just spawned (forget what was seen of the last one)."""

    def check(self, spec: NodeSpec) -> list[str]:
        """Unmet conditions of ``spec.readiness`` (topics, services, ping); empty when ready."""

    def heartbeat(self, spec: NodeSpec) -> float | None:
        """Monotonic time the node last answered a ping (keeps pinging); None if never. Optional."""

    def conflict(self, spec: NodeSpec) -> str | None:
        """Why ``spec`` must not be started (a live node of that name exists), or None. Optional."""


class StartError(RuntimeError):
    """A node could not be started; ``node`` names it, ``reason`` says why (with its log tail)."""

    def __init__(self, node: str, reason: str):
        super().__init__(f"node {node!r} could not start: {reason}")
        self.node = node
        self.reason = reason


@dataclass
class _Node:
    spec: NodeSpec
    state: str = PENDING
    proc: subprocess.Popen | None = None
    starts: int = 0
    restarts: int = 0  # in the current budget window
    immediate: bool = False  # the window's first restart had no delay (it followed a healthy run)
    total_restarts: int = 0
    start_failures: int = 0
    spawned_mono: float = 0.0
    ready_mono: float = 0.0
    next_start_mono: float = 0.0
    log_offset: int = 0
    log_matched: bool = False
    initial: bool = True  # has never been ready
    recovering: bool = False
    fault_mono: float = 0.0
    pending_fault_mono: float | None = None
    launch: bool = False  # the monitor should spawn it at next_start_mono
    last_rc: int | None = None
    reason: str = ""
    dds_id: int | None = None  # the Fast DDS participant id this start was given (None: Fast DDS chose)
    shm_ports: list = field(default_factory=list)  # its shared-memory port lock files, noted when ready
    spare: _Spare | None = None  # a process of this node waiting for its go (NodeSpec.spare)
    spare_fails: int = 0
    from_spare: bool = False  # this start is a spare that got its go


@dataclass
class _Spare:
    proc: subprocess.Popen
    env: dict  # what it was started with: the go line sets what this start needs differently
    key: tuple  # the spec's command and env: a changed spec does not take a spare of the old one
    status_fd: int  # read end: the spare writes "ready" once imported
    ready: bool = False


def describe_returncode(rc: int | None) -> str:
    if rc is None:
        return "still running"
    if rc < 0:
        try:
            return f"signal {signal.Signals(-rc).name}"
        except ValueError:
            return f"signal {-rc}"
    return f"exit code {rc}"


class Supervisor:
    """Supervise ``specs`` (in start order) with logs and events under ``run_dir``.

    ``run_dir/logs/<node>.log`` gets each node's stdout+stderr (appended across restarts, one header
    line per start); ``run_dir/events.jsonl`` every event; ``run_dir/summary.json`` is written by stop().
    Use as a context manager or call start() / stop(). Thread-safe.
    """

    def __init__(self, specs: Sequence[NodeSpec], run_dir: str | Path, graph_probe: GraphProbe | None = None,
                 env: dict[str, str] | None = None, cwd: str | Path = REPO, poll_period_s: float = 0.05,
                 dds_profiles: bool = True):
        names = [s.name for s in specs]
        if not names:
            raise ValueError("no nodes to supervise")
        if len(set(names)) != len(names):
            raise ValueError(f"node names must be unique: {names}")
        needs = [s.name for s in specs if s.readiness.needs_graph or s.liveness_timeout_s > 0]
        if needs and graph_probe is None:
            raise ValueError(f"nodes {needs} have topic/service/ping readiness checks: pass a graph_probe")
        self.run_dir = Path(run_dir)
        self.log_dir = self.run_dir / "logs"
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.events = ev.EventLog(self.run_dir / "events.jsonl")
        self.probe = graph_probe
        self.cwd = Path(cwd)
        self.poll_period_s = float(poll_period_s)
        base = dict(os.environ if env is None else env)  # whole env: the ROS wheels need LD_LIBRARY_PATH
        base.setdefault("PYTHONUNBUFFERED", "1")
        base.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
        self._env = base
        # a fresh Fast DDS participant id per start and fast announcements (arcell.supervision.dds)
        self._dds_ids = dds.ParticipantIds(dds.domain_of(base)) if dds_profiles and dds.applies(base) else None
        self._port_locks = dds.PortLocks() if self._dds_ids is not None else None
        self._nodes = {s.name: _Node(s) for s in specs}
        self._order = names
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._halt = threading.Event()
        self._stop_requested = threading.Event()
        self._stopping = False
        self._stopped = False
        self._monitor: threading.Thread | None = None
        self._graph_up = False  # start() brought every node up: spares may start
        self._graph_up_mono = 0.0
        self.failure: str | None = None
        self._failed_node = ""

    # ----- public API -----
    @property
    def nodes(self) -> list[str]:
        return list(self._order)

    def start(self) -> bool:
        """Start every node in order, each once the previous is ready.

        Returns False if request_stop() interrupted it (everything is stopped again). Raises StartError
        naming the node that could not start (after stopping the ones already up) or whose module is
        missing.
        """
        missing = missing_modules([n.spec for n in self._nodes.values()], self.cwd)
        if missing:
            mods = ", ".join(self._nodes[m].spec.module_name for m in missing)
            raise StartError(missing[0] if len(missing) == 1 else ",".join(missing),
                             f"module(s) not importable: {mods} (node(s) {', '.join(missing)} not written yet?)")
        self._ensure_monitor()
        for name in self._order:
            spec = self._nodes[name].spec
            if spec.readiness.needs_graph and hasattr(self.probe, "conflict"):
                why = self.probe.conflict(spec)
                if why:
                    self.events.add(ev.START_FAILED, name, reason=why)
                    self.stop()
                    raise StartError(name, why)
            with self._lock:
                if self._stop_requested.is_set():
                    break
                self._launch(self._nodes[name])
            state = self._wait_states(name, {READY, FAILED})
            if state == FAILED:
                reason = self._nodes[name].reason
                self.stop()
                raise StartError(name, reason)
            if self.failure is not None:  # an earlier node failed for good meanwhile
                failed, reason = self._failed_node, self.failure
                self.stop()
                raise StartError(failed, reason)
            if state is None:  # stop requested
                break
        if self._stop_requested.is_set():
            self.stop()
            return False
        with self._lock:
            self._graph_up = True
            self._graph_up_mono = time.monotonic()
        return True

    def wait_spare(self, node: str, timeout: float | None = None) -> bool:
        """Block until ``node``'s spare is ready (True); False at ``timeout``, at stop, or if the node
        has no spare to wait for (not ``spec.spare``, or its spares keep dying)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                n = self._node(node)
                if n.spare is not None and n.spare.ready:
                    return True
                if (not (n.spec.spare and n.spec.spare_capable) or n.spare_fails >= SPARE_FAILS_MAX
                        or self._stopping or n.state == FAILED):
                    return False
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(0.2 if left is None else min(left, 0.2))

    def wait_ready(self, node: str, timeout: float | None = None) -> bool:
        """Block until ``node`` is ready (True) or failed / timed out / stop requested (False)."""
        return self._wait_states(node, {READY, FAILED}, timeout) == READY

    def kill(self, node: str, sig: int = signal.SIGKILL, cause: str = "injected", wait_s: float = 5.0) -> None:
        """Inject a fault: send ``sig`` to the node's process group; the supervisor then restores it.

        Waits up to ``wait_s`` for the process to exit, so a following wait_ready() waits for the
        restarted instance. The recovery time is measured from this call.
        """
        sig = signal.Signals(sig)
        with self._lock:
            n = self._node(node)
            if n.proc is None or n.state not in (READY, STARTING):
                raise RuntimeError(f"node {node!r} is not running (state {n.state})")
            fault = self.events.add(ev.FAULT, node, signal=sig.name, cause=cause, pid=n.proc.pid)
            n.pending_fault_mono = fault.mono
            log.warning("fault injected: %s %s (%s)", sig.name, node, cause)
            _signal_group(n.proc, sig)
            try:
                rc = n.proc.wait(wait_s)
            except subprocess.TimeoutExpired:
                return  # the monitor handles the exit when it comes
            self._on_exit(n, rc, time.monotonic())

    def restart(self, node: str, spec: NodeSpec | None = None, timeout: float | None = None) -> bool:
        """Stop ``node`` gracefully and start it again (optionally from a new spec, e.g. new params).

        Not a fault: no restart budget is used. Returns wait_ready().
        """
        with self._lock:
            n = self._node(node)
            if spec is not None and spec.name != node:
                raise ValueError(f"spec is for {spec.name!r}, not {node!r}")
            proc, n.proc = n.proc, None
            self._set(n, STOPPING)
        if proc is not None:
            self.events.add(ev.STOP, node, reason="restart")
            rc, how = terminate(proc, n.spec.grace_s)
            self.events.add(ev.STOPPED, node, returncode=rc, how=how)
        with self._lock:
            if spec is not None:
                n.spec = spec
            n.recovering = False
            self._launch(n)
        return self.wait_ready(node, timeout)

    def request_stop(self) -> None:
        """Ask start()/wait() to return (safe from a signal handler); then call stop()."""
        self._stop_requested.set()
        with self._cond:
            self._cond.notify_all()

    def wait(self, timeout: float | None = None) -> str | None:
        """Serve until request_stop(), a node failing for good, or ``timeout``; returns the failure or None."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._stop_requested.is_set() and self.failure is None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    break
                self._cond.wait(0.5 if left is None else min(left, 0.5))
            return self.failure

    def stop(self) -> dict[str, int | None]:
        """Stop all nodes in reverse start order (SIGINT, grace, SIGTERM, SIGKILL); write summary.json.

        Returns each node's last return code. Idempotent.
        """
        with self._lock:
            if self._stopped:
                return {name: self._nodes[name].last_rc for name in self._order}
            self._stopping = True
        self._stop_requested.set()
        with self._lock:
            for n in self._nodes.values():
                self._discard_spare(n)
        for name in reversed(self._order):
            with self._lock:
                n = self._nodes[name]
                self._discard_spare(n)  # one the monitor started meanwhile
                proc, n.proc = n.proc, None
                was = n.state
                if n.state != FAILED:
                    self._set(n, STOPPING)
            if proc is not None:
                self.events.add(ev.STOP, name, reason="shutdown")
                rc, how = terminate(proc, n.spec.grace_s)
                n.last_rc = rc
                self.events.add(ev.STOPPED, name, returncode=rc, how=how)
                log.info("stopped %s (%s, %s)", name, describe_returncode(rc), how)
            with self._lock:
                if was != FAILED:
                    self._set(n, STOPPED)
        self._halt.set()
        if self._monitor is not None and self._monitor is not threading.current_thread():
            self._monitor.join(5.0)
        with self._lock:
            for n in self._nodes.values():
                self._discard_spare(n)
            self._stopped = True
            if self._port_locks is not None:
                self._port_locks.close()
        self._write_summary()
        return {name: self._nodes[name].last_rc for name in self._order}

    def state(self, node: str) -> str:
        with self._lock:
            return self._node(node).state

    def pid(self, node: str) -> int | None:
        with self._lock:
            p = self._node(node).proc
            return None if p is None else p.pid

    def status(self) -> dict[str, dict]:
        """Per node: state, pid, starts, restarts (total), last return code, last failure reason, spare
        (None, or its pid and whether it is ready)."""
        with self._lock:
            return {name: {"state": n.state, "pid": None if n.proc is None else n.proc.pid,
                           "starts": n.starts, "restarts": n.total_restarts, "last_rc": n.last_rc,
                           "reason": n.reason,
                           "spare": None if n.spare is None else {"pid": n.spare.proc.pid, "ready": n.spare.ready}}
                    for name, n in ((k, self._nodes[k]) for k in self._order)}

    def log_path(self, node: str) -> Path:
        return self.log_dir / f"{node}.log"

    def __enter__(self) -> Supervisor:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ----- internals (called with the lock held unless noted) -----
    def _node(self, name: str) -> _Node:
        try:
            return self._nodes[name]
        except KeyError:
            raise KeyError(f"unknown node {name!r}; supervised: {self._order}") from None

    def _set(self, n: _Node, state: str) -> None:
        n.state = state
        self._cond.notify_all()

    def _ensure_monitor(self) -> None:
        if self._monitor is None:
            self._monitor = threading.Thread(target=self._run_monitor, name="supervisor-monitor", daemon=True)
            self._monitor.start()

    def _wait_states(self, name: str, states: set[str], timeout: float | None = None) -> str | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            n = self._node(name)
            while n.state not in states:
                if self._stop_requested.is_set() or self.failure is not None:
                    return None
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(0.2 if left is None else min(left, 0.2))
            return n.state

    def _launch(self, n: _Node, delay_s: float = 0.0, state: str = PENDING) -> None:
        """Have the monitor thread spawn ``n`` after ``delay_s``.

        Every spawn happens on the monitor thread: children get SIGTERM when the thread that forked
        them ends (PR_SET_PDEATHSIG), and that thread lives exactly as long as the supervision.
        """
        n.launch = True
        n.next_start_mono = time.monotonic() + delay_s
        self._set(n, state)

    def _spawn(self, n: _Node) -> None:
        spec = n.spec
        n.launch = False
        path = self.log_path(spec.name)
        n.starts += 1
        with path.open("ab") as f:
            stamp = datetime.now(timezone.utc).isoformat(timespec="milliseconds")
            f.write(f"=== arcell supervisor: start #{n.starts} of {spec.name} at {stamp}: "
                    f"{' '.join(spec.command())}\n".encode())
            f.flush()
            n.log_offset = f.tell()  # this start's output begins after the header
            env = dict(self._env)
            env.update(spec.env)
            n.dds_id = None
            self._guard_ports(n, time.monotonic())
            if self._dds_ids is not None and dds.applies(env):
                live = {m.dds_id for m in self._nodes.values()
                        if m is not n and m.dds_id is not None and m.proc is not None and m.proc.poll() is None}
                n.dds_id = self._dds_ids.take(time.monotonic(), live)
                env[dds.PROFILE_VARS[0]] = str(dds.write_profile(
                    self.run_dir / "dds", f"{spec.name}.{n.starts}", n.dds_id))
            n.proc = self._go_spare(n, env)
            n.from_spare = n.proc is not None
            if n.proc is None:
                try:
                    n.proc = subprocess.Popen(spec.command(), stdout=f, stderr=subprocess.STDOUT,
                                              stdin=subprocess.DEVNULL, env=env, cwd=self.cwd,
                                              start_new_session=True, preexec_fn=_die_with_parent)
                except OSError as exc:
                    n.proc = None
                    self._on_failure(n, f"could not be spawned: {exc}", time.monotonic())
                    return
        n.spawned_mono = time.monotonic()
        n.log_matched = False
        if self.probe is not None and (spec.readiness.needs_graph or spec.liveness_timeout_s > 0):
            self.probe.begin(spec)
        self.events.add(ev.SPAWN, spec.name, pid=n.proc.pid, start=n.starts, spare=n.from_spare,
                        **({} if n.dds_id is None else {"dds_participant_id": n.dds_id}))
        log.info("started %s (pid %d, start #%d)", spec.name, n.proc.pid, n.starts)
        self._set(n, STARTING)

    def _run_monitor(self) -> None:
        while not self._halt.is_set():
            with self._lock:
                now = time.monotonic()
                if self._port_locks is not None:
                    self._port_locks.release_due(now)
                for name in self._order:
                    try:
                        self._step(self._nodes[name], now)
                    except Exception:  # a probe error must not kill the watchdog
                        log.exception("supervising %s failed", name)
            self._halt.wait(self.poll_period_s)

    def _step(self, n: _Node, now: float) -> None:
        if n.state == STARTING:
            rc = n.proc.poll()
            if rc is not None:
                self._on_exit(n, rc, now)
                return
            unmet = self._unmet(n, now)
            if not unmet:
                n.ready_mono = now
                n.initial = False
                extra = {}
                if self._port_locks is not None:
                    n.shm_ports = dds.listening_port_locks(n.proc.pid)
                    extra["shm_ports"] = [p.name.removeprefix("fastrtps_port").removesuffix("_el") for p in n.shm_ports]
                self.events.add(ev.READY, n.spec.name, startup_s=round(now - n.spawned_mono, 4), **extra)
                log.info("%s ready after %.2f s", n.spec.name, now - n.spawned_mono)
                if n.recovering:
                    n.recovering = False
                    self.events.add(ev.RECOVERED, n.spec.name, recovery_s=round(now - n.fault_mono, 4),
                                    restarts=n.restarts)
                self._set(n, READY)
            elif now - n.spawned_mono > n.spec.readiness.timeout_s:
                _signal_group(n.proc, signal.SIGKILL)
                try:
                    n.proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    pass
                n.proc = None
                self._on_failure(n, f"not ready within {n.spec.readiness.timeout_s:g} s; "
                                    f"missing: {'; '.join(unmet)}", now)
        elif n.state == READY:
            rc = n.proc.poll()
            if rc is not None:
                self._on_exit(n, rc, now)
                return
            self._tend_spare(n, now)
            if n.restarts and now - n.ready_mono >= n.spec.restart.stable_after_s:
                n.restarts = 0  # up long enough: the restart budget is back
            timeout = n.spec.liveness_timeout_s
            if timeout > 0 and self.probe is not None and hasattr(self.probe, "heartbeat"):
                seen = self.probe.heartbeat(n.spec)
                quiet = now - max(n.ready_mono, seen or 0.0)
                if quiet > timeout:
                    _signal_group(n.proc, signal.SIGKILL)
                    try:
                        rc = n.proc.wait(5.0)
                    except subprocess.TimeoutExpired:
                        rc = None
                    n.proc, n.last_rc = None, rc
                    self._on_failure(n, f"hung: no heartbeat answer for {quiet:.1f} s (killed)", now, rc)
        elif n.state in (PENDING, BACKOFF) and n.launch and not self._stopping and now >= n.next_start_mono:
            self._spawn(n)

    # ----- spares (monitor thread, lock held) -----
    def _spare_key(self, spec: NodeSpec) -> tuple:
        return tuple(spec.command()), tuple(sorted(spec.env.items()))

    def _tend_spare(self, n: _Node, now: float) -> None:
        """Start ``n``'s spare when due, note when it is ready, drop one that died."""
        spec = n.spec
        if not (spec.spare and spec.spare_capable) or self._stopping:
            return
        sp = n.spare
        if sp is None:
            # one spare imports at a time: seven at once took both cores from the live graph for ~20 s
            # after bring-up (the cell's streams slowed to a third of their rates at load 14)
            busy = any(m.spare is not None and not m.spare.ready for m in self._nodes.values())
            if (self._graph_up and not busy and n.spare_fails < SPARE_FAILS_MAX
                    and now - n.ready_mono >= SPARE_DELAY_S and now - self._graph_up_mono >= SPARE_AFTER_UP_S):
                self._start_spare(n)
            return
        if sp.proc.poll() is not None:
            n.spare_fails += 1
            log.warning("the spare of %s exited with %s before its go (%d of %d); see %s", spec.name,
                        describe_returncode(sp.proc.returncode), n.spare_fails, SPARE_FAILS_MAX,
                        self.log_path(spec.name))
            self._discard_spare(n)
            return
        if not sp.ready:
            try:
                got = os.read(sp.status_fd, 64)
            except BlockingIOError:
                got = b""
            if b"ready" in got:
                sp.ready = True
                self._cond.notify_all()

    def _start_spare(self, n: _Node) -> None:
        spec = n.spec
        env = dict(self._env)
        env.update(spec.env)
        r, w = os.pipe()
        os.set_blocking(r, False)
        env[SPARE_FD_ENV] = str(w)
        path = self.log_path(spec.name)
        try:
            with path.open("ab") as f:
                stamp = datetime.now(timezone.utc).isoformat(timespec="milliseconds")
                f.write(f"=== arcell supervisor: spare of {spec.name} at {stamp} (waits for the next start)\n".encode())
                f.flush()
                proc = subprocess.Popen(spec.command(), stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.PIPE,
                                        env=env, cwd=self.cwd, start_new_session=True,
                                        preexec_fn=_die_with_parent, pass_fds=(w,))
        except OSError as exc:
            os.close(r)
            n.spare_fails += 1
            log.warning("the spare of %s could not be spawned: %s", spec.name, exc)
            return
        finally:
            os.close(w)
        env.pop(SPARE_FD_ENV)
        n.spare = _Spare(proc, env, self._spare_key(spec), r)

    def _go_spare(self, n: _Node, env: dict) -> subprocess.Popen | None:
        """Hand ``n``'s spare its go with ``env`` (this start's environment); the process, or None where
        there is no live spare of this spec (the caller spawns one). A spare still importing gets the
        line too: it reads it when done, sooner than a new process would be."""
        sp, n.spare = n.spare, None
        if sp is None:
            return None
        if sp.key != self._spare_key(n.spec) or sp.proc.poll() is not None:
            n.spare = sp
            self._discard_spare(n)
            return None
        go = {"env": {k: v for k, v in env.items() if sp.env.get(k) != v}}
        try:
            sp.proc.stdin.write((json.dumps(go) + "\n").encode())
            sp.proc.stdin.close()
        except OSError:  # it died just now
            n.spare = sp
            self._discard_spare(n)
            return None
        os.close(sp.status_fd)
        return sp.proc

    def _discard_spare(self, n: _Node) -> None:
        sp, n.spare = n.spare, None
        if sp is None:
            return
        _signal_group(sp.proc, signal.SIGKILL)  # it has done nothing yet: no state to save
        try:
            sp.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        for close in (sp.proc.stdin.close, lambda: os.close(sp.status_fd)):
            try:
                close()
            except OSError:
                pass

    def _unmet(self, n: _Node, now: float) -> list[str]:
        r = n.spec.readiness
        out = []
        if r.settle_s and now - n.spawned_mono < r.settle_s:
            out.append(f"alive for {r.settle_s:g} s")
        if r.log_pattern and not n.log_matched:
            if re.search(r.log_pattern, self._log_text(n)):
                n.log_matched = True
            else:
                out.append(f"log line matching {r.log_pattern!r}")
        if r.needs_graph and not out:
            out += self.probe.check(n.spec)
        return out

    def _log_text(self, n: _Node) -> str:
        try:
            with self.log_path(n.spec.name).open("rb") as f:
                f.seek(n.log_offset)
                return f.read().decode(errors="replace")
        except OSError:
            return ""

    def _log_tail(self, n: _Node, lines: int = 15) -> str:
        return "\n".join(self._log_text(n).splitlines()[-lines:])

    def _on_exit(self, n: _Node, rc: int, now: float) -> None:
        n.proc = None
        n.last_rc = rc
        if self._stopping:
            self.events.add(ev.STOPPED, n.spec.name, returncode=rc, how="exited")
            self._set(n, STOPPED)
            return
        during = "during start" if n.state == STARTING else "while running"
        self._on_failure(n, f"exited {during} with {describe_returncode(rc)}", now, rc)

    def _on_failure(self, n: _Node, reason: str, now: float, rc: int | None = None) -> None:
        name, policy = n.spec.name, n.spec.restart
        self._guard_ports(n, now)
        tail = self._log_tail(n)
        full = f"{reason}; log {self.log_path(name)}" + (f", last lines:\n{tail}" if tail else "")
        n.reason = full
        if n.initial:
            n.start_failures += 1
            if n.start_failures <= policy.start_retries and not self._stopping:
                delay = policy.delay(n.start_failures)
                self.events.add(ev.RESTART, name, delay_s=delay, restart=n.start_failures, reason=reason)
                self._launch(n, delay, BACKOFF)
            else:
                self.events.add(ev.START_FAILED, name, reason=reason, returncode=rc)
                log.info("%s could not start: %s", name, full)  # the StartError carries it to the user
                self._set(n, FAILED)
            return
        # a node that ran healthy for stable_after_s comes back at once: backoff is for crash loops
        healthy = n.state == READY and now - n.ready_mono >= policy.stable_after_s
        if healthy:
            n.restarts = 0
        n.immediate = healthy or (n.immediate and n.restarts > 0)  # this budget window began at once
        self.events.add(ev.CRASH, name, returncode=rc, reason=reason)
        log.warning("%s %s", name, reason)
        if not n.recovering:
            n.recovering = True
            n.fault_mono = n.pending_fault_mono if n.pending_fault_mono is not None else now
        n.pending_fault_mono = None
        if n.restarts >= policy.max_restarts:
            self.events.add(ev.GAVE_UP, name, reason=reason, restarts=n.restarts)
            self.failure = f"node {name!r} failed for good after {n.restarts} restart(s): {full}"
            self._failed_node = name
            log.error("%s", self.failure)
            self._set(n, FAILED)
            return
        n.restarts += 1
        n.total_restarts += 1
        delay = 0.0 if healthy else policy.delay(n.restarts - (1 if n.immediate else 0))
        self.events.add(ev.RESTART, name, delay_s=delay, restart=n.restarts, reason=reason)
        self._launch(n, delay, BACKOFF)

    def _guard_ports(self, n: _Node, now: float) -> None:
        """The last instance is gone: hold its SHM port locks (dds.PortLocks) at once. Held only at the
        next spawn, a spawn that came late (3.8 s after a kill in one trial) found the locks' files already
        replaced by a peer's port clean-up and its new instance took the dead one's port."""
        if self._port_locks is not None and n.shm_ports:
            self._port_locks.hold(n.shm_ports, now)
        n.shm_ports = []

    def _write_summary(self) -> None:
        summary = {"run_dir": str(self.run_dir), "failure": self.failure, "nodes": self.status(),
                   "faults": self.events.faults()}
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")


try:
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux
    _prctl = None
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the forked child: get SIGTERM if the supervisor dies, so no node outlives a killed `arcell up`."""
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    """Signal the node's process group (its own session), so helpers it forked go too."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            pass


def terminate(proc: subprocess.Popen, grace_s: float) -> tuple[int | None, str]:
    """SIGINT, wait ``grace_s``; SIGTERM, wait; SIGKILL. Returns (return code, what ended it). Unlocked.

    SIGINT and SIGTERM go to the node process only (as Ctrl-C would to a node run by hand): it shuts
    its own helpers down. SIGKILL, and the sweep once the node is gone, hit its whole process group.
    """
    rc, how = proc.poll(), "exited"
    if rc is None:
        for sig, wait_s, name in ((signal.SIGINT, grace_s, "sigint"), (signal.SIGTERM, TERM_WAIT_S, "sigterm"),
                                  (signal.SIGKILL, 10.0, "sigkill")):
            if sig == signal.SIGKILL:
                _signal_group(proc, sig)
            else:
                proc.send_signal(sig)
            try:
                rc, how = proc.wait(wait_s), name
                break
            except subprocess.TimeoutExpired:
                continue
        else:
            return proc.poll(), "unkillable"
    try:  # helpers the node left behind
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    return rc, how
