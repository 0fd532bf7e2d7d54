"""Koi's wire contract: key expressions, message types and the msgpack codec.

`proto/README.md` is the one place where a message's fields, units and frames are defined;
this package implements exactly that document.
"""

from koi.proto.codec import ENCODING, MAX_PAYLOAD_BYTES, DecodeError, EncodeError, decode, decode_any, encode
from koi.proto.keys import Keys
from koi.proto.messages import (
    MESSAGE_TYPES,
    Applied,
    Arm,
    Telemetry,
    POSE_SOURCES,
    REASONS,
    SCHEMA_VERSION,
    Action,
    Info,
    Obs,
    Path,
    PolicyUpdate,
    Pose,
    Reset,
    Task,
)

__all__ = [
    "Applied",
    "Arm",
    "Telemetry",
    "ENCODING",
    "MAX_PAYLOAD_BYTES",
    "MESSAGE_TYPES",
    "POSE_SOURCES",
    "REASONS",
    "SCHEMA_VERSION",
    "Action",
    "DecodeError",
    "EncodeError",
    "Info",
    "Keys",
    "Obs",
    "Path",
    "PolicyUpdate",
    "Pose",
    "Reset",
    "Task",
    "decode",
    "decode_any",
    "encode",
]
