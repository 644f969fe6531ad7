"""The console of a long CLI run: our own lines only, each with a time and a phase; the rest to a log file.

PyBullet and its EGL plugin print banners from C straight to file descriptors 1 and 2 ('argv[0]=',
'GL_VENDOR=...', 'Destroy EGL OpenGL window.'), libraries print or warn. :func:`routed_output`
points fds 1 and 2 (and so ``sys.stdout``, C stdio and any child process that inherits them) at a
log file, and hands back a stream on the terminal for the command's own lines. Python warnings are
captured into logging (``py.warnings``); :func:`setup_logging` sends every record to the run's log
file and, on the console, our progress lines (``HH:MM:SS [phase] message``) plus warnings of our own
packages, never a library's.
"""

from __future__ import annotations

import ctypes
import io
import logging
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TextIO

OWN_LOGGERS = ("arcell", "arcell_nodes", "sim", "__main__")
PROGRESS_LOGGER = "arcell.cell.progress"
TIME_FORMAT = "%H:%M:%S"


def stamp(phase: str, msg: str) -> str:
    """One console line: 'HH:MM:SS [phase] msg'."""
    return f"{time.strftime(TIME_FORMAT)} [{phase}] {msg}"


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)  # C stdio buffers (pybullet's printf) go out before fds move
    except (OSError, AttributeError):
        pass


@contextmanager
def routed_output(log_file: str | Path):
    """Within: fds 1 and 2 write to ``log_file`` (appended); yields a line-buffered text stream on the
    terminal's stdout for the command's own lines. ``sys.stderr`` is the terminal's stderr too, so a
    crash's traceback is still seen. Restores everything on exit."""
    log_file = Path(log_file)
    log_file.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    _flush_c_stdio()
    saved = os.dup(1), os.dup(2)
    console = io.TextIOWrapper(os.fdopen(os.dup(saved[0]), "wb", buffering=0), line_buffering=True,
                               write_through=True, errors="replace")
    console_err = io.TextIOWrapper(os.fdopen(os.dup(saved[1]), "wb", buffering=0), line_buffering=True,
                                   write_through=True, errors="replace")
    old_stdout, old_stderr = sys.stdout, sys.stderr
    fd = os.open(log_file, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        sys.stderr = console_err
        yield console
    finally:
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
        _flush_c_stdio()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for f in (fd, *saved):
            os.close(f)
        sys.stdout, sys.stderr = old_stdout, old_stderr
        console.close()
        console_err.close()


class _OwnWarnings(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.name.split(".")[0] in OWN_LOGGERS and record.name != PROGRESS_LOGGER


def setup_logging(log_file: str | Path, console: TextIO, verbose: bool = False) -> None:
    """Root logger -> ``log_file`` (everything, INFO; DEBUG with verbose); the console gets progress lines
    at INFO as 'HH:MM:SS [phase] message' and warnings of our own packages ('HH:MM:SS WARNING name: ...')."""
    from arcell.cell.progress import PhaseFilter

    logging.captureWarnings(True)  # library warnings become log records (file only: not our packages)
    root = logging.getLogger()
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    fh = logging.FileHandler(log_file)
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(fh)
    warn = logging.StreamHandler(console)
    warn.setLevel(logging.DEBUG if verbose else logging.WARNING)
    warn.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", TIME_FORMAT))
    warn.addFilter(_OwnWarnings())
    root.addHandler(warn)
    prog = logging.StreamHandler(console)
    prog.setLevel(logging.INFO)
    prog.addFilter(PhaseFilter())
    prog.setFormatter(logging.Formatter("%(asctime)s [%(phase)s] %(message)s", TIME_FORMAT))
    plog = logging.getLogger(PROGRESS_LOGGER)
    plog.setLevel(logging.INFO)  # progress is said whatever the root level
    plog.addHandler(prog)
