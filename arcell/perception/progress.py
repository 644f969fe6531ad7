"""A collection session's progress as DiagnosticStatus key-values (/recording/progress): the one place the keys are spelled.

The collector (``arcell collect``) publishes one status named ``collection`` per frame (throttled) with
the live coverage of the object being collected; live views (the dashboard) parse it back. Keys:

    label, viewpoints, sectors, per_bin, elevations_deg (JSON list), histogram (JSON: viewpoints x
    sectors kept-frame counts), frames, annotated, kept, coverage (0..1), images_per_s,
    objects_done, objects, stopped (empty while collecting).

``arcell record``'s scene-wise progress (``<label> kept``, ``<label> coverage``) parses too, without
a histogram.
"""

from __future__ import annotations

import json
import math

import numpy as np

STATUS_NAME = "collection"


def live_values(label: str, histogram, per_bin: int, elevations_deg, frames: int, annotated: int, kept: int,
                images_per_s: float, objects_done: int, objects: int, stopped: str = "") -> dict[str, str]:
    """The key-values of one live progress status.

    histogram : (viewpoints, sectors) int, kept frames per coverage bin of the current object
    """
    h = np.asarray(histogram, dtype=int)
    if h.ndim != 2:
        raise ValueError(f"histogram must be (viewpoints, sectors), got shape {h.shape}")
    cov = float(np.mean(np.minimum(h, per_bin)) / per_bin) if h.size and per_bin > 0 else 0.0
    return {"label": str(label), "viewpoints": str(h.shape[0]), "sectors": str(h.shape[1]), "per_bin": str(int(per_bin)),
            "elevations_deg": json.dumps([round(float(e), 2) for e in elevations_deg]),
            "histogram": json.dumps(h.tolist()), "frames": str(int(frames)), "annotated": str(int(annotated)),
            "kept": str(int(kept)), "coverage": f"{cov:.4f}", "images_per_s": f"{float(images_per_s):.2f}",
            "objects_done": str(int(objects_done)), "objects": str(int(objects)), "stopped": str(stopped)}


def _int(v, default=0) -> int:
    try:
        return int(v)
    except (TypeError, ValueError):
        return default


def _float(v, default=None):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return default
    return f if math.isfinite(f) else default


def parse(values: dict[str, str], message: str = "") -> dict:
    """What a live view shows of one progress status; tolerant: a missing or bad key is left out.

    Returns {label, message, frames, kept, annotated, coverage, images_per_s, objects_done, objects,
    stopped, per_bin, elevations_deg, histogram (list of lists or None), labels {label: {kept, coverage}}}.
    """
    out = {"label": str(values.get("label", "")), "message": str(message),
           "frames": _int(values.get("frames")), "kept": _int(values.get("kept", values.get("kept_frames"))),
           "annotated": _int(values.get("annotated", values.get("annotated_frames"))),
           "coverage": _float(values.get("coverage"), 0.0), "images_per_s": _float(values.get("images_per_s")),
           "objects_done": _int(values.get("objects_done")), "objects": _int(values.get("objects")),
           "stopped": str(values.get("stopped", "")), "per_bin": max(1, _int(values.get("per_bin"), 1)),
           "elevations_deg": [], "histogram": None, "labels": {}}
    try:
        h = json.loads(values["histogram"])
        arr = np.asarray(h, dtype=float)
        if arr.ndim == 2 and arr.size and np.all(np.isfinite(arr)) and np.all(arr >= 0):
            out["histogram"] = arr.astype(int).tolist()
    except (KeyError, TypeError, ValueError):
        pass
    try:
        el = json.loads(values["elevations_deg"])
        if isinstance(el, list):
            out["elevations_deg"] = [float(e) for e in el if isinstance(e, (int, float))]
    except (KeyError, TypeError, ValueError):
        pass
    for k, v in values.items():  # arcell record's per-label keys
        if k.endswith(" coverage") and k != "coverage":
            lab = k[: -len(" coverage")]
            out["labels"][lab] = {"coverage": _float(v, 0.0), "kept": _int(values.get(f"{lab} kept"))}
    return out
