"""JSON files kept across restarts (plan caches): atomic writes; a missing or broken file reads as None."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from pathlib import Path

log = logging.getLogger(__name__)


def key_of(*parts) -> str:
    """A short stable hash of JSON-able ``parts`` (dict keys sorted)."""
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def mesh_content_key(mesh) -> str:
    """A short stable hash of a mesh's content (vertices rounded to 1e-6, faces): the key of every
    per-mesh cache (collection sets, tray detectors, exported shapes)."""
    import numpy as np

    v = np.round(np.asarray(mesh.vertices, np.float64), 6)
    f = np.asarray(mesh.faces, np.int64)
    return hashlib.sha1(v.tobytes() + f.tobytes()).hexdigest()[:16]


def folder_stamp(spec: str) -> tuple | None:
    """A fingerprint of a product folder's files (names, sizes, mtimes); None for built-ins."""
    path = Path(spec)
    if not path.exists():
        return None
    root = path if path.is_dir() else path.parent
    files = sorted(p for p in root.rglob("*") if p.is_file())
    return tuple((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns) for p in files)


def write_json(path: str | Path, doc: dict) -> Path | None:
    """Write ``doc`` to ``path`` atomically (temp file + rename) with a ``saved`` time; None (logged) if it cannot."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")  # two writers never share a temp file
        tmp.write_text(json.dumps({**doc, "saved": time.time()}))
        tmp.replace(path)
        return path
    except (OSError, TypeError, ValueError) as exc:
        log.warning("cannot write %s: %s", path, exc)
        return None


def read_json(path: str | Path) -> dict | None:
    """The object in ``path``, or None (missing, unreadable, not an object)."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None
