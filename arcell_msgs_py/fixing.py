"""The fixing plan on the wire: schema arcell.fixing_plan/1 in std_msgs/String, and its conversions.

Payload ``data`` (lengths in metres, directions as '+x', '-x', '+y', '-y', '+z', '-z' in the product frame):

    product, sequence (part ids in assembly order), complete, stop_reason, source (optional:
    what it was planned from), steps: one per iteration i = 2..η of Algorithm 1, each with kind
    ('assemble', or 'new': the part touches nothing before it and starts a subassembly alone),
    fixed_part (P̂, the part lying on the jig), posture (Â, Table 4.2), fixed_parts (all parts on
    the jig), moving_parts (lowered onto them from above), up / down (product axes pointing up / into
    the jig), cog_height, reachable (A(P_t, P_i), Eq 4.2), rotation (3x3 product -> jig frame),
    candidates (the postures compared).
"""

from __future__ import annotations

from std_msgs.msg import String

from arcell.fixing.planner import FixingPlan
from arcell.frames import DIRECTIONS
from arcell_msgs_py import schemas

_DIR = {"type": "string", "enum": list(DIRECTIONS)}
_IDS = {"type": "array", "items": {"type": "string", "minLength": 1}}
_MAT3 = {
    "type": "array", "minItems": 3, "maxItems": 3,
    "items": {"type": "array", "minItems": 3, "maxItems": 3, "items": {"type": "number"}},
}

FIXING_PLAN = schemas.register(
    "arcell.fixing_plan",
    1,
    {
        "type": "object",
        "required": ["product", "sequence", "steps"],
        "properties": {
            "product": {"type": "string"},
            "sequence": {**_IDS, "minItems": 1},
            "complete": {"type": "boolean"},
            "stop_reason": {"type": "string"},
            "source": {"type": "object"},
            "steps": {
                "type": "array",
                "items": {
                    "type": "object",
                    "required": ["fixed_part", "posture", "fixed_parts", "moving_parts", "up"],
                    "properties": {
                        "index": {"type": "integer", "minimum": 2},
                        "kind": {"enum": ["assemble", "new"]},
                        "added_part": {"type": "string"},
                        "fixed_part": {"type": "string", "minLength": 1},
                        "posture": _DIR,
                        "fixed_parts": {**_IDS, "minItems": 1},
                        "moving_parts": _IDS,
                        "up": _DIR,
                        "down": _DIR,
                        "cog_height": {"type": "number"},
                        "reachable": {
                            "type": "object",
                            "properties": {d: {"enum": [0, 1]} for d in DIRECTIONS},
                            "additionalProperties": False,
                        },
                        "rotation": _MAT3,
                        "candidates": {
                            "type": "array",
                            "items": {
                                "type": "object",
                                "required": ["posture", "fixed_part", "fixed_parts", "up", "cog_height"],
                                "properties": {
                                    "posture": _DIR,
                                    "fixed_part": {"type": "string"},
                                    "fixed_parts": _IDS,
                                    "up": _DIR,
                                    "cog_height": {"type": "number"},
                                },
                            },
                        },
                    },
                },
            },
        },
    },
)


def plan_to_data(plan: FixingPlan, source: dict | None = None) -> dict:
    """The validated payload ``data`` of a plan."""
    data = plan.to_dict()
    if source is not None:
        data["source"] = dict(source)
    return schemas.validate(FIXING_PLAN, data)


def plan_to_msg(plan: FixingPlan, source: dict | None = None) -> String:
    return schemas.to_msg(FIXING_PLAN, plan_to_data(plan, source))


def plan_from_msg(msg: String) -> FixingPlan:
    """Raises schemas.SchemaError on a payload that does not match."""
    return FixingPlan.from_dict(schemas.from_msg(FIXING_PLAN, msg))
