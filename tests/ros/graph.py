"""Helpers for tests that run real nodes in their own processes and talk to them over Fast DDS."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def start_node(module: str, log_dir: Path, params_file: str | Path | None = None,
               params: dict | None = None, name: str | None = None) -> subprocess.Popen:
    """Start ``python -m arcell_nodes.<module>`` with the test session's environment.

    The parent's environment is passed through whole: the ROS wheels need LD_LIBRARY_PATH.
    """
    cmd = [sys.executable, "-m", f"arcell_nodes.{module}", "--ros-args"]
    if params_file is not None:
        cmd += ["--params-file", str(params_file)]
    for k, v in (params or {}).items():
        cmd += ["-p", f"{k}:={v}"]
    if name:
        cmd += ["-r", f"__node:={name}"]
    log_dir.mkdir(parents=True, exist_ok=True)
    log = open(log_dir / f"{name or module}.log", "w")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy(), cwd=REPO,
                            start_new_session=True)


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def wait_for(predicate, timeout: float, node=None, period: float = 0.05) -> bool:
    """Spin ``node`` (if given) until ``predicate()`` is true or ``timeout`` seconds pass."""
    import rclpy

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        if node is not None:
            rclpy.spin_once(node, timeout_sec=period)
        else:
            time.sleep(period)
    return bool(predicate())


def call(node, client, request, timeout: float = 20.0):
    """Call a service synchronously from a test (spinning ``node``); raise on timeout."""
    import rclpy

    if not client.wait_for_service(timeout_sec=timeout):
        raise TimeoutError(f"service {client.srv_name} not available")
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        raise TimeoutError(f"service {client.srv_name} did not answer")
    return future.result()
