"""msgpack codec for the message types in `koi.proto.messages`.

A payload is a msgpack map with string keys and an integer `schema` field. Decoding ignores
unknown fields and rejects a missing or mistyped required field with a `DecodeError` that names
the field, so a service can count and drop a bad message instead of crashing.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import types
import typing
from typing import Any

import msgpack

from koi.proto.messages import (FISH_STATES, GATEWAY_STATES, LINK_STATES, MESSAGE_TYPES, MODES, POLICY_FORMATS,
                                POSE_SOURCES, REASONS, SCHEMA_VERSION)

MAX_PAYLOAD_BYTES = 1 << 20
"""Largest payload the decoder accepts (1 MiB); anything larger is rejected unread."""

N_ACTIONS = 7


ENCODING = "application/msgpack"
"""The Zenoh encoding Koi's publishers put on every payload (receivers also accept none)."""


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type; the text names the problem."""


class EncodeError(ValueError):
    """A message that must not go on the bus (a non-finite real); the text names the field."""


def _finite(where: str, value: Any) -> None:
    if isinstance(value, float):
        if not math.isfinite(value):
            raise EncodeError(f"{where}: {value} is not a finite real (the wire carries finite reals only)")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _finite(f"{where}[{i}]", v)


@dataclasses.dataclass(frozen=True)
class _FieldSpec:
    name: str
    base: type
    nullable: bool
    required: bool


def _specs(cls: type) -> tuple[_FieldSpec, ...]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        nullable = False
        base = hint
        if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
            args = [a for a in typing.get_args(hint) if a is not type(None)]
            nullable = len(args) < len(typing.get_args(hint))
            (base,) = args
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        out.append(_FieldSpec(f.name, base, nullable, required))
    return tuple(out)


_SPECS = {name: _specs(cls) for name, cls in MESSAGE_TYPES.items()}


def field_specs(type_name: str) -> tuple[_FieldSpec, ...]:
    """Each field of a message type: name, base type, nullable, required (from its dataclass)."""
    return _SPECS[type_name]
_NAME_OF = {cls: name for name, cls in MESSAGE_TYPES.items()}


def encode(msg: Any) -> bytes:
    """Serialise a message dataclass to msgpack bytes (adds `schema`). Raises EncodeError for a
    non-finite real (in a real field or a list of reals), as the decoder refuses one on the way in."""
    try:
        name = _NAME_OF[type(msg)]
    except KeyError:
        raise TypeError(f"not a proto message: {type(msg).__name__}") from None
    body = _ENCODERS[name](msg)
    try:
        packer = _PACKERS.packer
    except AttributeError:
        packer = _PACKERS.packer = msgpack.Packer(use_bin_type=True)
    return packer.pack(body)


_PACKERS = threading.local()
"""One msgpack Packer per thread, kept (packb makes one per call: a third of a small message's
packing time); a packer starts afresh after a failed pack."""


def _encoder(name: str):
    """The function msg -> msgpack map of message type `name`, generated from its field specs:
    reals made float and checked finite, integers made int, lists of reals checked; in field order.
    Generated straight-line code, because a service encodes every message it sends."""
    lines = ["def encode_body(msg):", "    body = {'schema': SCHEMA_VERSION}"]
    for spec in _SPECS[name]:
        where = f"{name}.{spec.name}"
        lines.append(f"    v = msg.{spec.name}")
        if spec.base is float:
            lines += ["    if v is not None:",
                      "        v = float(v)",
                      "        if not isfinite(v):",
                      f"            raise EncodeError(f'{where}: {{v}} is not a finite real (the wire carries finite reals only)')"]
        elif spec.base is int:
            lines.append("    if type(v) is not int and v is not None and not isinstance(v, bool): v = int(v)")
        if spec.base is list or typing.get_origin(spec.base) is list:
            lines.append(f"    _finite({where!r}, v)")
        lines.append(f"    body[{spec.name!r}] = v")
    lines.append("    return body")
    scope = {"SCHEMA_VERSION": SCHEMA_VERSION, "isfinite": math.isfinite, "EncodeError": EncodeError, "_finite": _finite}
    exec("\n".join(lines), scope)
    return scope["encode_body"]


def _check_value(type_name: str, spec: _FieldSpec, value: Any) -> Any:
    where = f"{type_name}.{spec.name}"
    if value is None:
        if spec.nullable:
            return None
        raise DecodeError(f"{where}: must not be nil")
    if spec.base is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise DecodeError(f"{where}: expected a number, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise DecodeError(f"{where}: must be finite, got {value}")
        return value
    if spec.base is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise DecodeError(f"{where}: expected an integer, got {type(value).__name__}")
        return value
    if spec.base is bool:
        if not isinstance(value, bool):
            raise DecodeError(f"{where}: expected a boolean, got {type(value).__name__}")
        return value
    if spec.base is str:
        if not isinstance(value, str):
            raise DecodeError(f"{where}: expected a string, got {type(value).__name__}")
        return value
    if spec.base is list:
        if not isinstance(value, (list, tuple)):
            raise DecodeError(f"{where}: expected an array, got {type(value).__name__}")
        return list(value)
    if spec.base is bytes:
        if not isinstance(value, (bytes, bytearray)):
            raise DecodeError(f"{where}: expected binary data, got {type(value).__name__}")
        return bytes(value)
    if spec.base is dict:
        if not isinstance(value, dict):
            raise DecodeError(f"{where}: expected a map, got {type(value).__name__}")
        return value
    raise AssertionError(f"unsupported field type {spec.base}")  # pragma: no cover


def _pose_semantics(msg) -> None:
    if msg.source not in POSE_SOURCES:
        raise DecodeError(f"pose.source: {msg.source!r} is not one of {', '.join(POSE_SOURCES)}")
    if msg.joints is not None:
        j = msg.joints
        if len(j) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in j):
            raise DecodeError("pose.joints: must be three finite numbers (rad)")
        msg.joints = [float(v) for v in j]
    if msg.quality is not None and not 0.0 <= msg.quality <= 1.0:
        raise DecodeError(f"pose.quality: must be in [0, 1], got {msg.quality}")


def _obs_semantics(msg) -> None:
    if msg.t_a not in (0, 1):
        raise DecodeError(f"obs.t_a: must be 0 or 1, got {msg.t_a}")
    if msg.reason is not None and msg.reason not in REASONS:
        raise DecodeError(f"obs.reason: {msg.reason!r} is not one of {', '.join(REASONS)}")
    if msg.s_left is not None and msg.s_left < 0:
        raise DecodeError(f"obs.s_left: must be >= 0 m, got {msg.s_left}")


def _action_semantics(msg) -> None:
    if not 0 <= msg.m < N_ACTIONS:
        raise DecodeError(f"action.m: must be in 0..{N_ACTIONS - 1}, got {msg.m}")


def _telemetry_semantics(msg) -> None:
    for name, allowed in (("state", FISH_STATES), ("link", LINK_STATES), ("gateway", GATEWAY_STATES)):
        if getattr(msg, name) not in allowed:
            raise DecodeError(f"telemetry.{name}: {getattr(msg, name)!r} is not one of {', '.join(allowed)}")


def _applied_semantics(msg) -> None:
    if msg.mode not in MODES:
        raise DecodeError(f"applied.mode: must be 0, 1 or 2, got {msg.mode}")


def _policy_semantics(msg) -> None:
    if msg.format not in POLICY_FORMATS:
        raise DecodeError(f"policy.format: {msg.format!r} is not one of {', '.join(POLICY_FORMATS)}")


def _path_semantics(msg) -> None:
    msg.control_points = _control_points(msg, "path")


def _task_semantics(msg) -> None:
    msg.control_points = _control_points(msg, "task")


_SEMANTICS = {"pose": _pose_semantics, "obs": _obs_semantics, "action": _action_semantics,
              "path": _path_semantics, "task": _task_semantics, "telemetry": _telemetry_semantics,
              "applied": _applied_semantics, "policy": _policy_semantics}
"""The checks beyond the field types, by message type: values outside their documented sets."""


def _control_points(msg, type_name: str = "path") -> list[list[float]]:
    pts = msg.control_points
    if len(pts) < 2:
        raise DecodeError(f"{type_name}.control_points: need at least 2 points, got {len(pts)}")
    out = []
    for i, p in enumerate(pts):
        ok = isinstance(p, (list, tuple)) and len(p) == 2
        ok = ok and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in p)
        if not ok or not all(math.isfinite(c) for c in p):
            raise DecodeError(f"{type_name}.control_points[{i}]: expected [x, y] with finite numbers")
        out.append([float(p[0]), float(p[1])])
    return out


def decode(type_name: str, payload: bytes) -> Any:
    """Decode msgpack bytes into the message dataclass called `type_name` ("pose", "obs", ...).

    Raises DecodeError naming the problem: oversize payload, not msgpack, not a map, wrong or
    missing schema, a missing or mistyped field, or a value outside its documented set.
    """
    decode_body = _DECODERS.get(type_name)
    if decode_body is None:
        raise DecodeError(f"unknown message type {type_name!r}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"{type_name}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise DecodeError(f"{type_name}: not msgpack ({type(exc).__name__}: {exc})") from None
    if type(body) is not dict:
        raise DecodeError(f"{type_name}: expected a msgpack map, got {type(body).__name__}")
    schema = body.get("schema")
    if type(schema) is not int or schema != SCHEMA_VERSION:
        if isinstance(schema, bool) or not isinstance(schema, int):
            raise DecodeError(f"{type_name}.schema: missing or not an integer")
        raise DecodeError(f"{type_name}.schema: version {schema} is not supported (expected {SCHEMA_VERSION})")
    msg = decode_body(body)
    semantics = _SEMANTICS.get(type_name)
    if semantics is not None:
        semantics(msg)
    return msg


_FAST_CHECK = {float: "type({v}) is float and isfinite({v})", int: "type({v}) is int", str: "type({v}) is str",
               bool: "type({v}) is bool"}


def _decoder(name: str):
    """The function msgpack map -> message of type `name`, generated from its field specs: each
    field in order, missing -> DecodeError if required (else the dataclass default); a value of
    exactly the field's type, or nil in a nullable field, passes at once, anything else goes through
    `_check_value` (which converts an integer real, or raises naming the field). Generated
    straight-line code, because a service decodes every message it receives."""
    specs = _SPECS[name]
    fields = {f.name: f for f in dataclasses.fields(MESSAGE_TYPES[name])}
    lines = ["def decode_body(body):"]
    scope = {"_MISSING": _MISSING, "DecodeError": DecodeError, "_check_value": _check_value, "_S": specs,
             "_cls": MESSAGE_TYPES[name], "isfinite": math.isfinite}
    for i, spec in enumerate(specs):
        lines.append(f"    v{i} = body.get({spec.name!r}, _MISSING)")
        if spec.required:
            lines.append(f"    if v{i} is _MISSING: raise DecodeError({f'{name}.{spec.name}: missing'!r})")
            pad = "    "
        else:  # missing: the dataclass's default (its factory's value, made anew)
            f = fields[spec.name]
            if f.default_factory is not dataclasses.MISSING:
                scope[f"_default{i}"] = f.default_factory
                lines.append(f"    if v{i} is _MISSING: v{i} = _default{i}()")
            else:
                scope[f"_default{i}"] = f.default
                lines.append(f"    if v{i} is _MISSING: v{i} = _default{i}")
            lines.append("    else:")
            pad = "        "
        fast = _FAST_CHECK.get(spec.base)
        if fast and spec.nullable:  # nil, what such a field mostly carries, passes at once too
            fast = "{v} is None or " + fast
        check = f"v{i} = _check_value({name!r}, _S[{i}], v{i})"
        lines.append(f"{pad}if not ({fast.format(v=f'v{i}')}): {check}" if fast else f"{pad}{check}")
    lines.append(f"    return _cls({', '.join(f'v{i}' for i in range(len(specs)))})")
    exec("\n".join(lines), scope)
    return scope["decode_body"]


_MISSING = object()
_ENCODERS = {name: _encoder(name) for name in MESSAGE_TYPES}
_DECODERS = {name: _decoder(name) for name in MESSAGE_TYPES}


def decode_any(payload: bytes) -> dict:
    """Decode msgpack bytes into a plain dict without checking a type (for `koi echo`)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:
        raise DecodeError(f"not msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(body, dict):
        raise DecodeError(f"expected a msgpack map, got {type(body).__name__}")
    return body
