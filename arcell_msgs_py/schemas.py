"""Named, versioned JSON schemas for payloads that travel in std_msgs/String.

A payload on the wire is ``{"schema": "<name>/<version>", "data": {...}}``. Both
ends validate: the sender before publishing, the receiver before using it.
Each message family registers its schema once, in its own module of this package.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import jsonschema
from std_msgs.msg import String


class SchemaError(ValueError):
    """A payload does not match its schema (or names another schema)."""


@dataclass(frozen=True)
class Schema:
    name: str
    version: int
    json_schema: dict = field(hash=False, compare=False)

    @property
    def id(self) -> str:
        return f"{self.name}/{self.version}"


REGISTRY: dict[str, Schema] = {}


def register(name: str, version: int, json_schema: dict) -> Schema:
    """Register (or return the identical existing) schema ``name/version``."""
    jsonschema.Draft202012Validator.check_schema(json_schema)
    schema = Schema(name, version, json_schema)
    existing = REGISTRY.get(schema.id)
    if existing is not None and existing.json_schema != json_schema:
        raise ValueError(f"schema {schema.id} registered twice with different content")
    REGISTRY[schema.id] = schema
    return schema


def validate(schema: Schema, data: Any) -> Any:
    """Return ``data`` if it matches ``schema``; raise SchemaError naming the first problem."""
    try:
        jsonschema.validate(data, schema.json_schema, cls=jsonschema.Draft202012Validator)
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "<root>"
        raise SchemaError(f"{schema.id}: at {where}: {exc.message}") from None
    return data


def dumps(schema: Schema, data: Any) -> str:
    """Validated JSON text of the envelope."""
    validate(schema, data)
    return json.dumps({"schema": schema.id, "data": data}, separators=(",", ":"), allow_nan=False)


def loads(schema: Schema, text: str) -> Any:
    """Parse and validate an envelope; raise SchemaError on any mismatch."""
    try:
        envelope = json.loads(text)
    except (json.JSONDecodeError, TypeError) as exc:
        raise SchemaError(f"{schema.id}: not JSON: {exc}") from None
    if not isinstance(envelope, dict) or "schema" not in envelope or "data" not in envelope:
        raise SchemaError(f"{schema.id}: expected an envelope {{schema, data}}")
    if envelope["schema"] != schema.id:
        raise SchemaError(f"expected schema {schema.id}, got {envelope['schema']!r}")
    return validate(schema, envelope["data"])


def to_msg(schema: Schema, data: Any) -> String:
    return String(data=dumps(schema, data))


def from_msg(schema: Schema, msg: String) -> Any:
    return loads(schema, msg.data)


# --- schemas of the cell simulator ---
PART_IDS = register(
    "arcell.part_ids",
    1,
    {
        "type": "object",
        "required": ["ids"],
        "properties": {"ids": {"type": "array", "items": {"type": "string"}}},
    },
)
"""Order of the poses in the PoseArray topics."""

_MAT4 = {
    "type": "array",
    "minItems": 4,
    "maxItems": 4,
    "items": {"type": "array", "minItems": 4, "maxItems": 4, "items": {"type": "number"}},
}

SPAWN_PART = register(
    "arcell.spawn_part",
    1,
    {
        "type": "object",
        "required": ["id", "mesh"],
        "properties": {
            "id": {"type": "string", "minLength": 1},
            "mesh": {"type": "string", "minLength": 1},
            "pose": _MAT4,
            "scale": {"type": "number", "exclusiveMinimum": 0},
            "mass": {"type": "number", "exclusiveMinimum": 0},
            "fixed": {"type": "boolean"},
            "rgba": {"type": "array", "minItems": 4, "maxItems": 4, "items": {"type": "number"}},
        },
        "additionalProperties": False,
    },
)

REMOVE_PART = register(
    "arcell.remove_part",
    1,
    {
        "type": "object",
        "required": ["id"],
        "properties": {"id": {"type": "string", "minLength": 1}},
        "additionalProperties": False,
    },
)

CELL_COMMAND = register(
    "arcell.cell_command",
    1,
    {
        "type": "object",
        "required": ["op"],
        "properties": {
            "op": {"type": "string", "minLength": 1},
            "part": {"type": "string"},
            "to": {"type": "string"},
            "arm": {"type": "string"},
            "camera": {"type": "string"},
            "index": {"type": "integer"},
            "pose": _MAT4,
            "linear": {"type": "boolean"},
            "speed": {"type": "number"},
            "enabled": {"type": "boolean"},
            "hold": {"type": "boolean"},
            "grip": {"type": "string", "minLength": 1},
            "join": {"type": "boolean"},
            "stop": {"type": "boolean"},  # peak_contact: end the watch as it is read
            "mesh": {"type": "string", "minLength": 1},
            "mass": {"type": "number", "exclusiveMinimum": 0},  # spawn: kg (the physics path gives parts their mass)
            "poses": {"type": "object", "additionalProperties": _MAT4},
            "eye": {"type": "array", "minItems": 3, "maxItems": 3, "items": {"type": "number"}},
            "target": {"type": "array", "minItems": 3, "maxItems": 3, "items": {"type": "number"}},
            # skill_insert (sim.controller): the planned entry point and axis (world), the tip's offset below the
            # end effector (m), arcell.cell.skills.InsertParams fields
            "entry": {"type": "array", "minItems": 3, "maxItems": 3, "items": {"type": "number"}},
            "axis": {"type": "array", "minItems": 3, "maxItems": 3, "items": {"type": "number"}},
            "tip_offset": {"type": "number"},
            "skill_params": {"type": "object", "additionalProperties": {"type": "number"}},
        },
        "additionalProperties": False,
    },
)
"""A request to the cell simulator's command service (sim.commands lists the ops)."""

CELL_COMMAND_RESULT = register("arcell.cell_command_result", 1, {"type": "object"})
"""Its answer (in the AddDiagnostics response message when success is true)."""
