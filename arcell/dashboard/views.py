"""Pure functions from the graph's payloads (plain dicts, arrays) to what the page shows.

Every function takes what a message carried (already schema-validated, or a DiagnosticStatus as a
plain record) and returns a JSON-able dict. Strings are passed as data: the page sets them as text,
never as markup.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from arcell.perception import progress as collection_progress

LEVELS = {0: "ok", 1: "warn", 2: "error", 3: "stale"}


def _num(v, nd: int = 4):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return round(f, nd) if math.isfinite(f) else None


# ---------------------------------------------------------------- plans
def plan_view(data: dict, received_s: float, count: int) -> dict:
    """An arcell.assembly_plan/1 payload: the sequence, fitness, timing and the Pareto front (A vs C)."""
    seq = data.get("sequence") or [{"part": p, "direction": d} for p, d in zip(data["order"], data["directions"])]
    fit = data.get("fitness") or {}
    return {
        "product": str(data.get("product", "")), "product_name": str(data.get("product_name", "")),
        "received_s": round(float(received_s), 3), "count": int(count),
        "feasible": bool(data.get("feasible")),
        "fitness": {k: _num(fit.get(k)) for k in ("A", "B", "C")}, "max_cstd": data.get("max_cstd"),
        "steps": [{"part": str(s.get("part", "")), "direction": str(s.get("direction", "")),
                   "cstd": s.get("cstd")} for s in seq],
        "timing_s": {str(k): _num(v, 3) for k, v in (data.get("timing_s") or {}).items()},
        "pareto": [{"A": _num(s.get("A")), "C": _num(s.get("C")), "feasible": bool(s.get("feasible")),
                    "max_cstd": s.get("max_cstd"), "order": [str(p) for p in s.get("order", [])],
                    "chosen": list(s.get("order", [])) == list(data["order"])}
                   for s in data.get("pareto") or []],
    }


def fixing_view(data: dict, received_s: float) -> dict:
    """An arcell.fixing_plan/1 payload: per iteration the part on the jig, its posture and what comes down on it."""
    return {
        "product": str(data.get("product", "")), "received_s": round(float(received_s), 3),
        "sequence": [str(p) for p in data.get("sequence", [])], "complete": data.get("complete"),
        "stop_reason": str(data.get("stop_reason", "") or ""),
        "steps": [{"index": s.get("index"), "kind": str(s.get("kind", "")), "added_part": str(s.get("added_part", "")),
                   "fixed_part": str(s.get("fixed_part", "")), "posture": str(s.get("posture", "")),
                   "up": str(s.get("up", "")), "moving_parts": [str(p) for p in s.get("moving_parts", [])]}
                  for s in data.get("steps", [])],
    }


def steps_view(data: dict, received_s: float) -> dict:
    """An arcell.cell_steps/1 payload, with counts per state and the step running now."""
    steps = list(data.get("steps", []))
    counts = {k: sum(s.get("state") == k for s in steps) for k in ("pending", "running", "ok", "failed")}
    running = next((s for s in steps if s.get("state") == "running"), None)
    return {"product": str(data.get("product", "")), "plan": str(data.get("plan", "")),
            "phase": str(data.get("phase", "")), "received_s": round(float(received_s), 3),
            "counts": counts, "running": None if running is None else int(running["index"]), "steps": steps}


def assembling(steps: dict | None) -> str | None:
    """Why the cell counts as busy from its step states (a scenario executing), or None."""
    if not steps or steps.get("phase") != "execute":
        return None
    k, n = steps.get("running"), len(steps.get("steps", []))
    where = f"step {k + 1}/{n}" if isinstance(k, int) else f"{n} steps"
    return f"the cell is assembling {steps.get('product') or 'a product'} ({where})"


# ---------------------------------------------------------------- collection
def collection_view(values: dict[str, str], message: str, level: int, received_s: float) -> dict:
    """A /recording/progress status (arcell.perception.progress keys) with the radar's filled-bin count."""
    v = collection_progress.parse(values, message)
    h = v["histogram"]
    v["bins"] = 0 if h is None else int(sum(len(r) for r in h))
    v["filled_bins"] = 0 if h is None else int(sum(min(c, v["per_bin"]) > 0 for r in h for c in r))
    v["level"] = LEVELS.get(level, "stale")
    v["received_s"] = round(float(received_s), 3)
    return v


# ---------------------------------------------------------------- node health
@dataclass
class _Node:
    up: bool = False
    since: float = 0.0
    seen: bool = False
    faults: int = 0
    recoveries: list[float] = field(default_factory=list)
    down_at: float | None = None


class NodeHealth:
    """Nodes' presence in the graph and their /diagnostics statuses; faults (up -> down) and recoveries.

    A node that was up and left the graph is a fault; coming back is a recovery (with its time).
    """

    def __init__(self, expected: list[str], stale_s: float):
        self.expected = list(expected)
        self.stale_s = float(stale_s)
        self._nodes: dict[str, _Node] = {n: _Node() for n in self.expected}
        self._statuses: dict[str, dict] = {}

    def graph(self, present: set[str], now: float) -> None:
        """The node names in the graph now (root namespace)."""
        for name in self.expected:
            st = self._nodes[name]
            up = name in present
            if up == st.up:
                continue
            if up and st.seen and st.down_at is not None:
                st.recoveries.append(round(now - st.down_at, 3))
            if not up and st.up:
                st.faults += 1
                st.down_at = now
            st.up, st.since, st.seen = up, now, st.seen or up

    def diagnostics(self, statuses: list, now: float) -> None:
        """DiagnosticStatus records (name, level, message, hardware_id, values)."""
        for s in statuses:
            self._statuses[str(s.name)] = {"name": str(s.name), "level": int(s.level), "message": str(s.message),
                                           "hardware_id": str(s.hardware_id), "t": now}

    def view(self, now: float) -> dict:
        nodes = []
        for name in self.expected:
            st = self._nodes[name]
            diag = [d for d in self._statuses.values() if d["hardware_id"] == name or d["name"] == name]
            d = max(diag, key=lambda x: x["t"]) if diag else None
            stale = d is not None and now - d["t"] > self.stale_s
            nodes.append({
                "name": name, "state": "up" if st.up else ("down" if st.seen else "not started"),
                "since_s": round(now - st.since, 1) if st.since else None,
                "level": None if d is None else ("stale" if stale else LEVELS.get(d["level"], "stale")),
                "message": "" if d is None else d["message"],
                "faults": st.faults, "recoveries": list(st.recoveries)})
        others = sorted((d for d in self._statuses.values()
                         if d["hardware_id"] not in self.expected and d["name"] not in self.expected),
                        key=lambda d: d["name"])
        return {"nodes": nodes, "statuses": [{"name": d["name"], "message": d["message"],
                                              "level": "stale" if now - d["t"] > self.stale_s
                                              else LEVELS.get(d["level"], "stale")} for d in others],
                "t": round(now, 3)}


# ---------------------------------------------------------------- camera frames
def _boxes(detections: dict | None) -> list[tuple[float, float, float, float, str]]:
    out = []
    for d in (detections or {}).get("detections", []):
        try:
            c = d["bbox"]["center"]["position"]
            w, h = float(d["bbox"]["size_x"]), float(d["bbox"]["size_y"])
            hyp = d["results"][0]["hypothesis"]
            label = f"{hyp['class_id']} {float(hyp['score']):.2f}"
            out.append((float(c["x"]) - w / 2, float(c["y"]) - h / 2, w, h, label))
        except (KeyError, IndexError, TypeError, ValueError):
            continue
    return out


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG (or PNG) bytes -> (h, w, 3) uint8 rgb; ValueError if they do not decode."""
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"undecodable image ({len(data)} bytes)")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame header, without decoding it; None if ``data`` is
    not a JPEG or has no frame header."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOFn: P, height, width
            h, w = int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
            return (w, h) if w > 0 and h > 0 else None
        if marker == 0xDA or seg < 2:  # scan data before any frame header: not a valid JPEG
            return None
        i += 2 + seg
    return None


def frame_jpeg(rgb: np.ndarray, width: int, quality: int) -> tuple[bytes, int, int]:
    """A frame scaled down to ``width`` px, as JPEG; (bytes, w, h). rgb : (h, w, 3) uint8.

    The detections are not drawn into it: the page draws them over the frame (:func:`overlay`), so a
    frame that needs no scaling goes to the page as the camera's own JPEG, never decoded here.
    """
    import cv2

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an (h, w, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    h0, w0 = rgb.shape[:2]
    s = min(1.0, width / w0)
    w, h = max(1, int(round(w0 * s))), max(1, int(round(h0 * s)))
    img = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA) if s < 1.0 else rgb
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes(), w, h


def overlay(detections: dict | None, view_width: int, source_width: int | None = None) -> list[list]:
    """The detections' boxes in the pixels of a frame ``view_width`` px across: [[x, y, w, h, label], ...].

    detections : an arcell.detections/1 payload in the pixels of the camera's image, ``source_width``
    px across (None: the frame is the camera's full image). The page draws them over the frame (as
    canvas text, never as markup).
    """
    s = view_width / float(source_width or view_width)
    return [[round(x * s, 1), round(y * s, 1), round(bw * s, 1), round(bh * s, 1), label[:64]]
            for x, y, bw, bh, label in _boxes(detections)]


def camera_view(name: str, w: int, h: int, seq: int, stamp_s: float, rate_hz: float,
                boxes: list[list]) -> dict:
    """A camera frame's header for the page; its JPEG travels beside it (see ``server.camera_message``)."""
    return {"camera": name, "seq": int(seq), "stamp_s": round(float(stamp_s), 3), "w": int(w), "h": int(h),
            "rate_hz": round(float(rate_hz), 2), "detections": len(boxes), "boxes": boxes,
            "t": round(time.time(), 3)}
