"""Render cameras in separate processes that mirror the physics cell, so rendering never stalls physics.

Each worker holds a render-only Cell (same scene, no dynamics). ``submit`` sends the kinematic state of
the physics cell (arm joints, stage yaw, part poses; part meshes only when the set of parts changed);
the worker poses its mirror, renders its camera(s) and sends the images back. PyBullet holds the GIL
while rendering, so threads would not help; processes do.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import dataclass

import numpy as np

from sim.params import CellParams


@dataclass
class Frame:
    """One rendered camera frame: rgb (h, w, 3) uint8, mask (h, w) int32 or None, depth (h, w) float32 or None."""

    camera: str
    stamp_s: float
    rgb: np.ndarray
    mask: np.ndarray | None
    depth: np.ndarray | None
    camera_pose: np.ndarray
    render_s: float


def _serve(conn, params: CellParams, cameras: list[str], threads: int) -> None:
    if threads > 0:
        os.environ["LP_NUM_THREADS"] = str(threads)  # llvmpipe (EGL) threads; before the plugin loads
    import time

    from sim.cell import Cell

    cell = Cell(params, render_only=True)
    conn.send(("ready", os.getpid()))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        if msg[0] == "stop":
            break
        _, stamp, state, specs, with_mask, with_depth = msg
        try:
            cell.apply_kinematic_state(state, specs)
            out = []
            for cam in cameras:
                t0 = time.perf_counter()
                rgb, mask, depth = cell.render(cam, mask=with_mask)
                out.append(Frame(cam, stamp, rgb, mask, depth if with_depth else None, cell.camera_pose(cam),
                                 time.perf_counter() - t0))
            conn.send(("frames", out))
        except Exception as exc:  # report, keep serving
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
    conn.close()


class RenderWorker:
    """A process rendering ``cameras`` of a mirrored cell; one request in flight at a time."""

    def __init__(self, params: CellParams, cameras: list[str], threads: int = 0, start_timeout: float = 60.0):
        ctx = mp.get_context("spawn")  # never fork a process that runs DDS threads
        self._conn, child = ctx.Pipe()
        self.cameras = list(cameras)
        self._proc = ctx.Process(target=_serve, args=(child, params, self.cameras, threads), daemon=True,
                                 name=f"render-{'-'.join(cameras)}")
        self._proc.start()
        child.close()
        if not self._conn.poll(start_timeout):
            self.close()
            raise RuntimeError(f"render worker for {cameras} did not start")
        kind, _ = self._conn.recv()
        if kind != "ready":
            raise RuntimeError(f"render worker for {cameras} failed: {_}")
        self._busy = False
        self._specs_version = None

    @property
    def busy(self) -> bool:
        return self._busy

    def alive(self) -> bool:
        return self._proc.is_alive()

    def submit(self, stamp_s: float, state: dict, specs: dict, specs_version: int, mask: bool = True,
               depth: bool = False) -> None:
        """Start rendering a snapshot; part meshes travel only when specs_version changed."""
        if self._busy:
            raise RuntimeError("render worker busy")
        send_specs = specs if specs_version != self._specs_version else None
        self._conn.send(("render", stamp_s, state, send_specs, mask, depth))
        self._specs_version = specs_version
        self._busy = True

    def poll(self, timeout: float = 0.0) -> list[Frame] | None:
        """Finished frames, or None while still rendering. RuntimeError if the worker reported an error."""
        if not self._busy or not self._conn.poll(timeout):
            return None
        kind, payload = self._conn.recv()
        self._busy = False
        if kind == "error":
            self._specs_version = None  # resend meshes next time
            raise RuntimeError(payload)
        return payload

    def close(self) -> None:
        try:
            self._conn.send(("stop",))
        except (OSError, BrokenPipeError):
            pass
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2)
