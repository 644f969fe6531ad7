"""Detections (annotator and detector): schema arcell.detections/1 in std_msgs/String.

Field names mirror vision_msgs/Detection2DArray (header, detections[{header, results[{hypothesis
{class_id, score}, pose {pose, covariance}}], bbox {center {position {x, y}, theta}, size_x,
size_y}, id}]) so a later switch to vision_msgs is mechanical. Extras per detection:
``pose`` (object in the camera optical frame, 4x4 row-major), ``table_pose`` (4x4 or null),
``azimuth_deg``, ``azimuth_bin`` (0..7, 45° bins centred on 0°), ``table_position_mm`` ([x, y] or
null), ``silhouette_axis_deg`` (optional: the tray detector's cut-out's principal axis in the image, 0..180), and what made it (``marker_ids``, ``reprojection_px``, ``method``). Top level extras:
``source`` ('annotator' or 'detector') and ``counts`` (what the frame skipped).
Bounding boxes are in pixels of the image named by the header.
"""

from __future__ import annotations

from std_msgs.msg import String

from arcell_msgs_py import schemas

_NUM = {"type": "number"}
_HEADER = {
    "type": "object",
    "required": ["stamp", "frame_id"],
    "properties": {
        "stamp": {"type": "object", "required": ["sec", "nanosec"],
                  "properties": {"sec": {"type": "integer"}, "nanosec": {"type": "integer", "minimum": 0}}},
        "frame_id": {"type": "string"},
    },
}
_MAT4 = {
    "type": "array", "minItems": 4, "maxItems": 4,
    "items": {"type": "array", "minItems": 4, "maxItems": 4, "items": _NUM},
}
_POSE = {
    "type": "object",
    "required": ["position", "orientation"],
    "properties": {
        "position": {"type": "object", "required": ["x", "y", "z"],
                     "properties": {"x": _NUM, "y": _NUM, "z": _NUM}},
        "orientation": {"type": "object", "required": ["x", "y", "z", "w"],
                        "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}},
    },
}
_RESULT = {
    "type": "object",
    "required": ["hypothesis"],
    "properties": {
        "hypothesis": {"type": "object", "required": ["class_id", "score"],
                       "properties": {"class_id": {"type": "string", "minLength": 1},
                                      "score": {"type": "number", "minimum": 0, "maximum": 1}}},
        "pose": {"type": "object", "required": ["pose"],
                 "properties": {"pose": _POSE,
                                "covariance": {"type": "array", "minItems": 36, "maxItems": 36, "items": _NUM}}},
    },
}
_BBOX = {
    "type": "object",
    "required": ["center", "size_x", "size_y"],
    "properties": {
        "center": {"type": "object", "required": ["position", "theta"],
                   "properties": {"position": {"type": "object", "required": ["x", "y"],
                                               "properties": {"x": _NUM, "y": _NUM}},
                                  "theta": _NUM}},
        "size_x": {"type": "number", "minimum": 0},
        "size_y": {"type": "number", "minimum": 0},
    },
}
_DETECTION = {
    "type": "object",
    "required": ["results", "bbox", "id"],
    "properties": {
        "header": _HEADER,
        "results": {"type": "array", "minItems": 1, "items": _RESULT},
        "bbox": _BBOX,
        "id": {"type": "string"},
        "pose": {"oneOf": [_MAT4, {"type": "null"}]},
        "table_pose": {"oneOf": [_MAT4, {"type": "null"}]},
        "azimuth_deg": {"oneOf": [{"type": "number", "minimum": 0, "maximum": 360}, {"type": "null"}]},
        "silhouette_axis_deg": {"type": "number", "minimum": 0, "maximum": 180},
        "azimuth_bin": {"oneOf": [{"type": "integer", "minimum": 0, "maximum": 7}, {"type": "null"}]},
        "table_position_mm": {"oneOf": [{"type": "array", "minItems": 2, "maxItems": 2, "items": _NUM},
                                        {"type": "null"}]},
        "marker_ids": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "reprojection_px": {"type": "number", "minimum": 0},
        "method": {"type": "string"},
        "truncated": {"type": "boolean"},
    },
}

DETECTIONS = schemas.register(
    "arcell.detections",
    1,
    {
        "type": "object",
        "required": ["header", "detections"],
        "properties": {
            "header": _HEADER,
            "detections": {"type": "array", "items": _DETECTION},
            "source": {"type": "string"},
            "counts": {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}},
        },
    },
)


def validate(data: dict) -> dict:
    """Return ``data`` if it is a valid arcell.detections/1 payload; raise schemas.SchemaError otherwise."""
    return schemas.validate(DETECTIONS, data)


def detections_to_msg(data: dict) -> String:
    """std_msgs/String carrying the validated envelope."""
    return schemas.to_msg(DETECTIONS, data)


def detections_from_msg(msg: String) -> dict:
    """The payload of a std_msgs/String; schemas.SchemaError when it does not match."""
    return schemas.from_msg(DETECTIONS, msg)


def dumps(data: dict) -> str:
    return schemas.dumps(DETECTIONS, data)


def loads(text: str) -> dict:
    return schemas.loads(DETECTIONS, text)
