"""Koi's MCAP files: the writer the recorder uses and the reader every tool uses.

A Koi recording has one channel per key expression (the channel topic is the full key), the exact
wire bytes as each message (message encoding `msgpack`), one schema per message type (encoding
`jsonschema`, from `koi.proto.schemas`), log time = receive time and publish time = the message's
`stamp`. Session metadata is an MCAP metadata record named `koi.session` (written at the start and
again, complete, at the end; the last one wins). Files and models used are attachments.

Crash safety: the writer closes a chunk when it is 0.5 s old (`chunk_seconds`) as well as when it
is full, and flushes it to the OS, so a recorder killed with SIGKILL loses at most the open chunk.
The reader reads records in order and stops cleanly at the first truncated or corrupt one,
keeping everything before it (`Recording.truncated` and `.problem` say what happened).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import msgpack
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from koi.proto import Keys, decode
from koi.proto.schemas import schema_bytes

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
SESSION_METADATA = "koi.session"
RECORD_SIZE_LIMIT = 256 << 20
"""No record of a Koi file is this large: a larger length field means corruption."""


class RecordingError(ValueError):
    """A file Koi cannot read as a recording; the text names the file and the problem."""


def stamp_and_seq(payload: bytes) -> tuple[float | None, int | None]:
    """The `stamp` and `seq` fields of a msgpack payload, if present (None otherwise)."""
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return None, None
    if not isinstance(body, dict):
        return None, None
    stamp, seq = body.get("stamp"), body.get("seq")
    stamp = float(stamp) if isinstance(stamp, (int, float)) and not isinstance(stamp, bool) else None
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) else None
    return stamp, seq


class McapSink:
    """One MCAP file of Koi messages, opened at construction, closed by close()."""

    def __init__(self, path: Path, keys: Keys, chunk_seconds: float = 0.5, chunk_bytes: int = 1 << 20,
                 compression: str = "zstd", exclusive: bool = False):
        self.path = Path(path)
        self.keys = keys
        self.chunk_seconds = chunk_seconds
        self._f = open(self.path, "xb" if exclusive else "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._f, chunk_size=chunk_bytes, compression=comp)
        self._w.start(profile="koi", library="koi")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._open_since: float | None = None
        self.messages = 0
        self.bytes = 0

    def _channel(self, key: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            topic = self.keys.topic_of(key)
            schema_id = 0
            if topic is not None:
                schema_id = self._schemas.get(topic)
                if schema_id is None:
                    schema_id = self._w.register_schema(f"koi.{topic}", SCHEMA_ENCODING, schema_bytes(topic))
                    self._schemas[topic] = schema_id
            ch = self._w.register_channel(key, MESSAGE_ENCODING, schema_id, {"koi.type": topic or ""})
            self._channels[key] = ch
        return ch

    def add(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int, sequence: int = 0) -> None:
        self._w.add_message(self._channel(key), log_time=log_time_ns, data=payload, publish_time=publish_time_ns,
                            sequence=sequence & 0xFFFFFFFF)
        if self._open_since is None:
            self._open_since = time.monotonic()
        self.messages += 1
        self.bytes += len(payload)
        self.tick()

    def tick(self) -> None:
        """Close the open chunk if it is older than chunk_seconds (and push it to the OS)."""
        if self._open_since is not None and time.monotonic() - self._open_since >= self.chunk_seconds:
            self._w.flush()
            self._open_since = None

    def metadata(self, name: str, data: dict) -> None:
        self._w.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v, default=str) for k, v in data.items()})

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream", log_time_ns: int | None = None) -> None:
        t = log_time_ns if log_time_ns is not None else time.time_ns()
        self._w.add_attachment(t, t, name, media_type, data)

    def close(self) -> None:
        self._w.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()


@dataclass
class RecordedMessage:
    """One message of a recording: its key (topic), type name ("pose", ... or None), receive time
    and publish time (Unix seconds), and the exact wire bytes."""

    topic: str
    type: str | None
    log_time: float
    publish_time: float
    payload: bytes
    sequence: int = 0

    def decode(self):
        """The typed message (proto dataclass); raises koi.proto.DecodeError."""
        return decode(self.type, self.payload)


def _topic_filter(keys):
    """A predicate on topics: does the topic intersect the key expression (or any of a list)?"""
    import zenoh

    try:
        kes = [zenoh.KeyExpr(k) for k in ([keys] if isinstance(keys, str) else keys)]
    except Exception as exc:
        raise RecordingError(f"bad key expression {keys!r}: {exc}") from None
    cache: dict[str, bool] = {}

    def match(topic: str) -> bool:
        if topic not in cache:
            cache[topic] = any(ke.intersects(zenoh.KeyExpr(topic)) for ke in kes)
        return cache[topic]

    return match


class Recording:
    """A Koi recording opened for reading (complete, or truncated by a crash)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            with open(self.path, "rb") as f:
                head = f.read(8)
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot read ({exc.strerror})") from None
        if head != b"\x89MCAP0\r\n":
            raise RecordingError(f"{self.path}: not an MCAP file (bad magic)")
        self.truncated = False
        self.problem: str | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata_records: list[Metadata] = []
        self.attachments: list[Attachment] = []
        self.has_footer = False
        for _ in self._records(collect=True):
            pass

    def _records(self, collect: bool = False) -> Iterator:
        f = open(self.path, "rb")
        try:
            reader = StreamReader(f, validate_crcs=True, record_size_limit=RECORD_SIZE_LIMIT)
            it = reader.records
            while True:
                try:
                    rec = next(it)
                except StopIteration:
                    return
                except (McapError, EOFError, ValueError, OSError, Exception) as exc:  # truncated or corrupt
                    if collect:
                        self.truncated = True
                        self.problem = f"{type(exc).__name__}: {str(exc)[:200] or 'unexpected end of file'}"
                    return
                if isinstance(rec, Schema):
                    if collect:
                        self.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    if collect:
                        self._check_channel(rec)
                        self.channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    if collect:
                        self.metadata_records.append(rec)
                elif isinstance(rec, Attachment):
                    if collect:
                        self.attachments.append(rec)
                elif isinstance(rec, Footer):
                    if collect:
                        self.has_footer = True
                yield rec
        finally:
            f.close()

    def _check_channel(self, ch: Channel) -> None:
        if ch.message_encoding != MESSAGE_ENCODING:
            raise RecordingError(f"{self.path}: channel {ch.topic!r} has message encoding {ch.message_encoding!r}; "
                                 f"Koi recordings carry {MESSAGE_ENCODING!r} (a Foxglove export is not a recording)")

    def session(self) -> dict:
        """The last `koi.session` metadata, its JSON values decoded."""
        for m in reversed(self.metadata_records):
            if m.name == SESSION_METADATA:
                out = {}
                for k, v in m.metadata.items():
                    try:
                        out[k] = json.loads(v)
                    except (json.JSONDecodeError, TypeError):
                        out[k] = v
                return out
        return {}

    def messages(self, keys=None, start: float | None = None, end: float | None = None) -> Iterator[RecordedMessage]:
        """Messages in file order (the receive order), optionally those whose topic intersects the
        key expression `keys` (a string, or a list: any of them) and whose log time lies in
        [start, end] (Unix seconds)."""
        match = _topic_filter(keys) if keys else None
        channels: dict[int, Channel] = {}
        for rec in self._records():
            if isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    continue
                t = rec.log_time / 1e9
                if (start is not None and t < start) or (end is not None and t > end):
                    continue
                if match is not None and not match(ch.topic):
                    continue
                kind = ch.metadata.get("koi.type") or None
                yield RecordedMessage(ch.topic, kind, t, rec.publish_time / 1e9, bytes(rec.data), rec.sequence)

    def time_range(self) -> tuple[float, float] | None:
        first = last = None
        for m in self.messages():
            first = m.log_time if first is None else first
            last = m.log_time
        return None if first is None else (first, last)
