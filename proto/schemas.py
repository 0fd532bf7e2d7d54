"""JSON Schemas of the message types, made from their definitions in `koi.proto.messages`.

Two dialects of the same schema: `wire_schema` describes the msgpack map on the bus (binary
fields are msgpack bin), `json_schema` the JSON form that `koi export --format foxglove` writes
(binary fields as base64 strings). Both are draft 2020-12; neither allows a missing required
field, and both allow extra fields (receivers ignore unknown fields).
"""

from __future__ import annotations

import json

from koi.proto.codec import field_specs
from koi.proto.messages import MESSAGE_TYPES, POLICY_FORMATS, POSE_SOURCES, REASONS, SCHEMA_VERSION

_ENUMS = {("pose", "source"): list(POSE_SOURCES), ("obs", "reason"): list(REASONS),
          ("policy", "format"): list(POLICY_FORMATS)}
_RANGES = {("action", "m"): (0, 6), ("obs", "t_a"): (0, 1), ("obs", "s_left"): (0.0, None)}


def _field_schema(type_name: str, name: str, base: type, json_form: bool) -> dict:
    if base is float:
        s: dict = {"type": "number"}
    elif base is int:
        s = {"type": "integer"}
    elif base is bool:
        s = {"type": "boolean"}
    elif base is str:
        s = {"type": "string"}
    elif base is bytes:
        s = {"type": "string", "contentEncoding": "base64"} if json_form else {"x-msgpack": "bin"}
    elif base is list:
        s = {"type": "array", "items": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
             "minItems": 2}
    elif base is dict:
        s = {"type": "object"}
    else:  # pragma: no cover
        raise AssertionError(base)
    if (type_name, name) in _ENUMS:
        s["enum"] = _ENUMS[(type_name, name)]
    if (type_name, name) in _RANGES:
        lo, hi = _RANGES[(type_name, name)]
        s["minimum"] = lo
        if hi is not None:
            s["maximum"] = hi
    return s


def schema(type_name: str, json_form: bool = False) -> dict:
    """The JSON Schema (a dict) of message type `type_name`."""
    cls = MESSAGE_TYPES[type_name]
    props: dict = {"schema": {"const": SCHEMA_VERSION}}
    required = ["schema"]
    for f in field_specs(type_name):
        s = _field_schema(type_name, f.name, f.base, json_form)
        if f.nullable:
            if "enum" in s:
                s["enum"] = s["enum"] + [None]
            s = {"anyOf": [s, {"type": "null"}]}
        props[f.name] = s
        if f.required:
            required.append(f.name)
    title = cls.__doc__.strip().splitlines()[0] if cls.__doc__ else type_name
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"koi.{type_name}",
            "description": title, "type": "object", "properties": props, "required": required}


def schema_bytes(type_name: str, json_form: bool = False) -> bytes:
    return json.dumps(schema(type_name, json_form), indent=1).encode()
