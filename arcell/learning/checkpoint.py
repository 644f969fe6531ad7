"""Detector checkpoints: one torch.save file with state dicts, the class list and the config.

Only tensors and plain Python types are stored, so loading works with ``weights_only=True``.
"""

from __future__ import annotations

import os
from pathlib import Path

FORMAT = "arcell.detector/1"


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, of another format or for other classes."""


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write atomically (temp file + rename) so a reader never sees half a checkpoint."""
    import torch  # here, not at import: the detector node imports CheckpointError before it loads torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save({"format": FORMAT, **payload}, tmp)
    os.replace(tmp, path)
    return path


def require_file(path: str | Path) -> Path:
    """``path`` as a Path; CheckpointError if there is no such file (checked without importing torch)."""
    path = Path(path)
    if not str(path) or not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    return path


def load_checkpoint(path: str | Path, expected_classes: list[str] | None = None) -> dict:
    """Read and check a checkpoint; raise CheckpointError with the reason."""
    path = require_file(path)
    import torch

    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a truncated or foreign file
        raise CheckpointError(f"checkpoint {path} is not readable: {type(exc).__name__}: {exc}") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        got = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
        raise CheckpointError(f"checkpoint {path} is not an {FORMAT} file (format {got!r})")
    for key in ("classes", "detector", "detector_config"):
        if key not in ck:
            raise CheckpointError(f"checkpoint {path} lacks {key!r}")
    classes = list(ck["classes"])
    if not classes or not all(isinstance(c, str) for c in classes):
        raise CheckpointError(f"checkpoint {path} has no class list")
    if expected_classes is not None and list(expected_classes) and list(expected_classes) != classes:
        raise CheckpointError(f"checkpoint {path} is for classes {classes}, expected {list(expected_classes)}")
    return ck
