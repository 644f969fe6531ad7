"""Assembly plans on the wire: schema arcell.assembly_plan/1 (std_msgs/String) and plan markers (MarkerArray).

Payload ``data`` fields: product (what the planner loaded: a built-in name or a folder path),
product_name, parts, order, directions (one per step; '-z' = the part comes down from
above), sequence [{part, direction, cstd}], feasible, fitness {A, B, C} (Eq 3.3, 3.4, 3.5),
max_cstd (H, Eq 3.2), cstd (per step), pareto [{order, directions, feasible, A, B, C,
max_cstd}], timing_s {relations, optimise, total}, and optional relations / params / history.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA, String
from visualization_msgs.msg import Marker, MarkerArray

from arcell.frames import DIRECTIONS
from arcell_msgs_py import names, schemas

_DIRS = list(DIRECTIONS)
_NUM = {"type": "number"}
_STR_LIST = {"type": "array", "items": {"type": "string"}}
_DIR_LIST = {"type": "array", "items": {"enum": _DIRS}}
_SOLUTION = {
    "type": "object",
    "required": ["order", "directions", "feasible", "A", "C", "max_cstd"],
    "properties": {"order": _STR_LIST, "directions": _DIR_LIST, "feasible": {"type": "boolean"},
                   "A": _NUM, "B": _NUM, "C": _NUM, "max_cstd": {"type": "integer"}},
}

ASSEMBLY_PLAN = schemas.register(
    "arcell.assembly_plan",
    1,
    {
        "type": "object",
        "required": ["product", "order", "directions", "sequence", "feasible", "fitness", "max_cstd", "cstd",
                     "pareto", "timing_s"],
        "properties": {
            "product": {"type": "string", "minLength": 1},
            "product_name": {"type": "string"},
            "parts": _STR_LIST,
            "order": {**_STR_LIST, "minItems": 1},
            "directions": _DIR_LIST,
            "sequence": {
                "type": "array",
                "items": {"type": "object", "required": ["part", "direction"],
                          "properties": {"part": {"type": "string"}, "direction": {"enum": _DIRS},
                                         "cstd": {"type": "integer"}}},
            },
            "feasible": {"type": "boolean"},
            "fitness": {"type": "object", "required": ["A", "C"], "properties": {"A": _NUM, "B": _NUM, "C": _NUM}},
            "max_cstd": {"type": "integer"},
            "cstd": {"type": "array", "items": {"type": "integer"}},
            "pareto": {"type": "array", "items": _SOLUTION},
            "timing_s": {"type": "object", "additionalProperties": _NUM},
            "relations": {"type": "object"},
            "params": {"type": "object"},
            "history": {"type": "object"},
        },
    },
)


def plan_to_msg(data: dict) -> String:
    """Validated std_msgs/String of an assembly plan payload."""
    if len(data.get("directions", [])) != len(data.get("order", [])):
        raise schemas.SchemaError("arcell.assembly_plan/1: one direction per step required")
    return schemas.to_msg(ASSEMBLY_PLAN, data)


def plan_from_msg(msg: String) -> dict:
    data = schemas.from_msg(ASSEMBLY_PLAN, msg)
    if len(data["directions"]) != len(data["order"]):
        raise schemas.SchemaError("arcell.assembly_plan/1: one direction per step required")
    return data


def _vec(d: str) -> np.ndarray:
    v = np.zeros(3)
    v["xyz".index(d[1])] = 1.0 if d[0] == "+" else -1.0
    return v


def plan_markers(data: dict, positions: dict[str, np.ndarray], frame: str = names.FRAME_PRODUCT,
                 arrow_length: float = 0.03) -> MarkerArray:
    """Markers of a plan: per step a text 'k: part' at the part's assembled position and an arrow
    along its assembly direction, ending at the part (coloured from early blue to late red).

    positions : part id -> (3,) float, assembled position in ``frame`` (metres)
    """
    out = MarkerArray()
    out.markers.append(Marker(action=Marker.DELETEALL, ns="assembly_plan"))
    n = len(data["order"])
    for k, (pid, d) in enumerate(zip(data["order"], data["directions"])):
        p = np.asarray(positions.get(pid, np.zeros(3)), dtype=float).reshape(3)
        t = k / max(n - 1, 1)
        color = ColorRGBA(r=float(t), g=0.2, b=float(1 - t), a=1.0)
        text = Marker(ns="assembly_plan", id=2 * k, type=Marker.TEXT_VIEW_FACING, action=Marker.ADD,
                      text=f"{k + 1}: {pid} ({d})", color=color, lifetime=Duration())
        text.header.frame_id = frame
        text.pose.position = Point(x=float(p[0]), y=float(p[1]), z=float(p[2]) + 0.01)
        text.pose.orientation.w = 1.0
        text.scale.z = 0.006
        arrow = Marker(ns="assembly_plan", id=2 * k + 1, type=Marker.ARROW, action=Marker.ADD, color=color,
                       lifetime=Duration())
        arrow.header.frame_id = frame
        arrow.pose.orientation.w = 1.0
        start = p - _vec(d) * arrow_length
        arrow.points = [Point(x=float(start[0]), y=float(start[1]), z=float(start[2])),
                        Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))]
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.002, 0.004, 0.006
        out.markers.append(text)
        out.markers.append(arrow)
    return out
