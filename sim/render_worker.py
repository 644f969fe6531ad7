"""Render cameras in separate processes that mirror the physics cell, so rendering never stalls physics.

Each worker holds a render-only Cell (same scene, no dynamics). ``submit`` sends the kinematic state of
the physics cell (arm joints, stage yaw, part poses; part meshes only when the set of parts changed);
the worker poses its mirror, renders its camera(s) and sends the images back. PyBullet holds the GIL
while rendering, so threads would not help; processes do.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from dataclasses import dataclass

import numpy as np

from sim.params import CellParams


@dataclass
class Frame:
    """One rendered camera frame: rgb (h, w, 3) uint8, mask (h, w) int32 or None, depth (h, w) float32 or None.

    view_jpeg: the frame for viewers (scaled to a view width, JPEG), when asked for. A view-only frame
    (rendered only to keep a viewer's rate) has rgb None: it belongs on the viewer stream alone.
    """

    camera: str
    stamp_s: float
    rgb: np.ndarray | None
    mask: np.ndarray | None
    depth: np.ndarray | None
    camera_pose: np.ndarray
    render_s: float
    view_jpeg: bytes | None = None


@dataclass(frozen=True)
class View:
    """What a viewer stream wants: JPEG frames ``width`` px across; ``only``: render just that (cheaper)."""

    width: int
    quality: int
    only: bool = False


def view_jpeg(rgb: np.ndarray, width: int, quality: int) -> bytes:
    """rgb (h, w, 3) uint8 -> JPEG bytes scaled down to ``width`` px across (never up)."""
    import cv2

    h0, w0 = rgb.shape[:2]
    if width < w0:
        rgb = cv2.resize(rgb, (int(width), max(1, int(round(h0 * width / w0)))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def render_frame(cell, cam: str, stamp: float, with_mask: bool, with_depth: bool, view: View | None) -> Frame:
    """Render one camera of ``cell`` (a Cell) into a Frame, with its viewer JPEG when ``view`` asks."""
    t0 = time.perf_counter()
    if view is not None and view.only:
        rgb, _, _ = cell.render(cam, mask=False, width=view.width)
        return Frame(cam, stamp, None, None, None, cell.camera_pose(cam), time.perf_counter() - t0,
                     view_jpeg(rgb, view.width, view.quality))
    rgb, mask, depth = cell.render(cam, mask=with_mask)
    jpeg = view_jpeg(rgb, view.width, view.quality) if view is not None else None
    return Frame(cam, stamp, rgb, mask, depth if with_depth else None, cell.camera_pose(cam),
                 time.perf_counter() - t0, jpeg)


def _serve(conn, params: CellParams, cameras: list[str], threads: int, warm: bool = False) -> None:
    import signal

    # Ctrl-C of the process group is for the parent; the worker ends when its pipe closes or says stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        _loop(conn, params, cameras, threads, warm)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        pass  # the parent went away
    finally:
        conn.close()


def _loop(conn, params: CellParams, cameras: list[str], threads: int, warm: bool = False) -> None:
    if threads > 0:
        os.environ["LP_NUM_THREADS"] = str(threads)  # llvmpipe (EGL) threads; before the plugin loads
    from sim.cell import Cell

    cell = Cell(params, render_only=True)
    if warm:  # a renderer's first frame costs more (0.5-1.5 s against 0.4-0.9 s at load 10): pay it now
        for cam in cameras:
            cell.render(cam, mask=True)
    conn.send(("ready", os.getpid()))
    while True:
        msg = conn.recv()
        if msg[0] == "stop":
            break
        _, stamp, state, specs, with_mask, with_depth, view = msg
        try:
            cell.apply_kinematic_state(state, specs)
            out = [render_frame(cell, cam, stamp, with_mask, with_depth, view) for cam in cameras]
        except Exception as exc:  # report, keep serving
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
            continue
        conn.send(("frames", out))


class RenderWorker:
    """A process rendering ``cameras`` of a mirrored cell; one request in flight at a time.

    ``warm``: render each camera once before it says ready (for a worker started ahead of need)."""

    def __init__(self, params: CellParams, cameras: list[str], threads: int = 0, wait: bool = True,
                 warm: bool = False):
        ctx = mp.get_context("spawn")  # never fork a process that runs DDS threads
        self._conn, child = ctx.Pipe()
        self.cameras = list(cameras)
        self.params = params
        self._proc = ctx.Process(target=_serve, args=(child, params, self.cameras, threads, warm), daemon=True,
                                 name=f"render-{'-'.join(cameras)}")
        self._proc.start()
        child.close()
        self._busy = False
        self._ready = False
        self._specs_version = None
        if wait:
            self.wait_ready()

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Block until the worker has built its mirror; RuntimeError if it does not come up."""
        if self._ready:
            return
        if not self._conn.poll(timeout):
            self.close()
            raise RuntimeError(f"render worker for {self.cameras} did not start in {timeout:.0f} s")
        try:
            kind, detail = self._conn.recv()
        except EOFError:
            raise RuntimeError(f"render worker for {self.cameras} died while starting") from None
        if kind != "ready":
            raise RuntimeError(f"render worker for {self.cameras} failed: {detail}")
        self._ready = True

    @property
    def busy(self) -> bool:
        return self._busy

    def alive(self) -> bool:
        return self._proc.is_alive()

    def submit(self, stamp_s: float, state: dict, specs: dict, specs_version: int, mask: bool = True,
               depth: bool = False, view: View | None = None) -> None:
        """Start rendering a snapshot; part meshes travel only when specs_version changed.

        view: also encode the viewer JPEG (``view.only``: render only that, scaled down)."""
        if self._busy:
            raise RuntimeError("render worker busy")
        send_specs = specs if specs_version != self._specs_version else None
        self._conn.send(("render", stamp_s, state, send_specs, mask, depth, view))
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

    def request_stop(self) -> None:
        """Ask the worker to end (it finishes the frame in hand first)."""
        try:
            self._conn.send(("stop",))
        except (OSError, BrokenPipeError):
            pass

    def close(self, timeout: float = 3.0) -> None:
        self.request_stop()
        self._finish(time.monotonic() + timeout)

    def _finish(self, deadline: float) -> None:
        """Wait for the worker to end, reading any frame still in flight: a worker blocked sending a
        megabyte frame into a pipe nobody reads would never see the stop."""
        while self._proc.is_alive() and time.monotonic() < deadline:
            try:
                if self._conn.poll(0.05):
                    self._conn.recv()
            except (EOFError, OSError):  # the worker closed its end: it is on its way out
                self._proc.join(max(0.0, deadline - time.monotonic()))
                break
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2)
        self._conn.close()


def close_all(workers, timeout: float = 3.0) -> None:
    """Stop several workers in parallel."""
    workers = list(workers)
    for w in workers:
        w.request_stop()
    deadline = time.monotonic() + timeout
    for w in workers:
        w._finish(deadline)
