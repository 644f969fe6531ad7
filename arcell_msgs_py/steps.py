"""The running scenario's step states on the wire: schema arcell.cell_steps/1 in std_msgs/String (latched).

Payload ``data`` (arcell.cell.steps builds it from the scenario's StepRecords):

    product, plan ('initial' / 'after_surprise'), phase ('plan', 'execute', 'verify', 'done', 'aborted'),
    updated (wall clock, s since the epoch), steps: one per part of the executed order, each with index,
    part, direction, state ('pending', 'running', 'ok', 'failed'), method ('arm': every motion by the arms
    under physics, 'scripted': the simulator did some of it, see shortcuts; null while not done),
    shortcuts, position_error_mm / angle_error_deg (null until measured), and optional arm, fixed_part,
    posture, note, duration_s.
"""

from __future__ import annotations

from std_msgs.msg import String

from arcell.cell.steps import METHODS, PHASES, STATES
from arcell_msgs_py import schemas

_OPT_NUM = {"type": ["number", "null"]}
_OPT_STR = {"type": ["string", "null"]}

CELL_STEPS = schemas.register(
    "arcell.cell_steps",
    1,
    {
        "type": "object",
        "required": ["product", "phase", "steps"],
        "properties": {
            "product": {"type": "string"},
            "plan": {"type": "string"},
            "phase": {"enum": list(PHASES)},
            "updated": {"type": "number"},
            "steps": {
                "type": "array",
                "items": {
                    "type": "object",
                    "required": ["index", "part", "state"],
                    "properties": {
                        "index": {"type": "integer", "minimum": 0},
                        "part": {"type": "string", "minLength": 1},
                        "direction": _OPT_STR,
                        "state": {"enum": list(STATES)},
                        "method": {"enum": [*METHODS, None]},
                        "shortcuts": {"type": "array", "items": {"type": "string"}},
                        "position_error_mm": _OPT_NUM,
                        "angle_error_deg": _OPT_NUM,
                        "arm": _OPT_STR,
                        "fixed_part": _OPT_STR,
                        "posture": _OPT_STR,
                        "note": {"type": "string"},
                        "duration_s": _OPT_NUM,
                        "plan": {"type": "string"},
                    },
                },
            },
        },
    },
)


def steps_to_msg(data: dict) -> String:
    """Validated std_msgs/String of a steps payload."""
    return schemas.to_msg(CELL_STEPS, data)


def steps_from_msg(msg: String) -> dict:
    """The payload; schemas.SchemaError when it does not match."""
    return schemas.from_msg(CELL_STEPS, msg)
