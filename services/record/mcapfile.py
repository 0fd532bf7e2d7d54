"""Koi's MCAP files: the writer the recorder uses and the reader every tool uses.

A Koi recording has one channel per key expression (the channel topic is the full key), the exact
wire bytes as each message (message encoding `msgpack`), one schema per message type (encoding
`jsonschema`, from `koi.proto.schemas`), log time = receive time and publish time = the message's
`stamp`. Session metadata is an MCAP metadata record named `koi.session` (written at the start and
again, complete, at the end; the last one wins). Files and models used are attachments.

Crash safety: the writer closes a chunk when it is 0.5 s old (`chunk_seconds`) as well as when it
is full, and flushes it to the OS, so a recorder killed with SIGKILL loses at most the open chunk.

Reading: a complete file is read through its summary and index (the `mcap` library's
`iter_messages`, by topic and time range, without scanning the file); a file without a summary (a
crashed recorder) is read record by record up to its last complete chunk, with a warning that names
`koi recover`; either way the reader stops cleanly at a corrupt record, keeping everything before
it (`Recording.truncated`, `.problem` and `.warnings` say what happened).

Files from other recorders that follow proto/README.md (channel topic = the key, msgpack payloads,
with or without schemas, any prefix) read too: a channel without Koi's `koi.type` metadata is typed
by its key (`<prefix>/<fish>/pose` is a pose, ...), and the prefix comes from the session metadata or
from the keys. A file with no Koi keys at all says so in `.warnings`.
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
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from koi.proto import Keys, decode
from koi.proto.keys import FISH_TOPICS, topic_type
from koi.proto.schemas import schema_bytes

MESSAGE_ENCODING = "msgpack"
MESSAGE_ENCODINGS = ("msgpack", "application/msgpack")
"""Message encodings read as Koi's (the second is Zenoh's name for it, which other recorders may use)."""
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


def type_of_key(key: str) -> str | None:
    """The message type a key carries by proto/README.md's key layout, whatever the prefix:
    `<prefix>/<fish>/<topic>`, `<prefix>/svc/<service>/<instance>/info`, `<prefix>/policy/<name>`."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[-1] in FISH_TOPICS:
        return topic_type(parts[-1])
    if len(parts) >= 5 and parts[-1] == "info" and parts[-4] == "svc":
        return "info"
    if len(parts) >= 3 and parts[-2] == "policy":
        return "policy"
    return None


def prefix_of_key(key: str) -> str | None:
    """The prefix of a fish key `<prefix>/<fish>/<topic>` (None for other keys)."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[-1] in FISH_TOPICS:
        return "/".join(parts[:-2])
    return None


def topic_filter(keys):
    """A predicate on topics: does the topic intersect the key expression (or any of a list)?"""
    import zenoh

    try:
        kes = [zenoh.KeyExpr(k) for k in ([keys] if isinstance(keys, str) else keys)]
    except Exception as exc:
        raise RecordingError(f"bad key expression {keys!r}: {exc}") from None
    cache: dict[str, bool] = {}

    def match(topic: str) -> bool:
        if topic not in cache:
            try:
                cache[topic] = any(ke.intersects(zenoh.KeyExpr(topic)) for ke in kes)
            except Exception:  # a topic that is no key expression (a foreign file) matches nothing
                cache[topic] = False
        return cache[topic]

    return match


def _problem(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {str(exc)[:200] or 'unexpected end of file'}"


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
            raise RecordingError(f"{self.path}: not an MCAP file ({'bad magic' if head else 'empty file'})")
        self.truncated = False
        self.problem: str | None = None
        self.warnings: list[str] = []
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata_records: list[Metadata] = []
        self.attachments: list[Attachment] = []
        self.has_footer = False
        self.summary = None
        self.indexed = self._open_indexed()
        if not self.indexed:
            for _ in self._records(collect=True):
                pass
        if self.truncated:
            self.warnings.append(f"{self.path} is truncated ({self.problem}): read up to its last complete chunk; "
                                 f"`koi recover {self.path}` rewrites it whole")
        self._types = {cid: (ch.metadata.get("koi.type") or type_of_key(ch.topic)) for cid, ch in self.channels.items()}
        self._check_channels()
        self.prefix = self._prefix()

    # --- opening ----------------------------------------------------------------------------
    def _open_indexed(self) -> bool:
        """Read schemas, channels, metadata and attachments from the summary; False if the file
        has no usable summary (then it is scanned)."""
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f, validate_crcs=True)
                summary = reader.get_summary()
                if summary is None or not summary.chunk_indexes and summary.statistics is None:
                    return False
                metadata = list(reader.iter_metadata())
                attachments = list(reader.iter_attachments())
        except Exception:
            return False
        self.summary = summary
        self.schemas = dict(summary.schemas)
        self.channels = dict(summary.channels)
        self.metadata_records = metadata
        self.attachments = attachments
        self.has_footer = True
        return True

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
                except Exception as exc:  # truncated or corrupt (McapError, EOFError, ValueError, ...)
                    if collect:
                        self.truncated = True
                        self.problem = _problem(exc)
                    return
                if collect:
                    if isinstance(rec, Schema):
                        self.schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        self.channels[rec.id] = rec
                    elif isinstance(rec, Metadata):
                        self.metadata_records.append(rec)
                    elif isinstance(rec, Attachment):
                        self.attachments.append(rec)
                    elif isinstance(rec, Footer):
                        self.has_footer = True
                yield rec
        finally:
            f.close()

    def _check_channels(self) -> None:
        ours = [ch for ch in self.channels.values() if ch.message_encoding in MESSAGE_ENCODINGS]
        others = [ch for ch in self.channels.values() if ch.message_encoding not in MESSAGE_ENCODINGS]
        if others and not ours:
            ch = others[0]
            raise RecordingError(f"{self.path}: channel {ch.topic!r} has message encoding {ch.message_encoding!r}; "
                                 f"Koi recordings carry {MESSAGE_ENCODING!r} (a Foxglove export is not a recording)")
        if others:
            self.warnings.append(f"{self.path}: {len(others)} channels with other message encodings are skipped "
                                 f"(e.g. {others[0].topic!r}: {others[0].message_encoding!r})")
        for cid in [c.id for c in others]:
            self.channels.pop(cid, None)
            self._types.pop(cid, None)
        if self.channels and not any(self._types.values()):
            self.warnings.append(f"{self.path}: no Koi keys (<prefix>/<fish>/pose|obs|action|path|reset, ...) in "
                                 f"its {len(self.channels)} channels: nothing here is a Koi message")

    def _prefix(self) -> str:
        sess = self.session().get("prefix")
        if isinstance(sess, str) and sess:
            return sess
        seen: dict[str, int] = {}
        for ch in self.channels.values():
            p = prefix_of_key(ch.topic)
            if p:
                seen[p] = seen.get(p, 0) + 1
        return max(seen, key=seen.get) if seen else "koi"

    # --- reading ----------------------------------------------------------------------------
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

    def messages(self, keys=None, start: float | None = None, end: float | None = None,
                 topics=None) -> Iterator[RecordedMessage]:
        """Messages in receive order (log time), optionally those whose topic intersects the key
        expression `keys` (a string, or a list: any of them), or is one of `topics` (exact
        channel topics), and whose log time lies in [start, end] (Unix seconds)."""
        match = topic_filter(keys) if keys else None
        if topics is not None:
            chosen, by_key = set(topics), match
            match = (lambda t: t in chosen and (by_key is None or by_key(t)))
        if self.indexed:
            yield from self._indexed_messages(match, start, end)
            return
        channels: dict[int, Channel] = {}
        for rec in self._records():
            if isinstance(rec, Channel):
                if rec.id in self.channels:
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
                yield RecordedMessage(ch.topic, self._types.get(ch.id), t, rec.publish_time / 1e9, bytes(rec.data),
                                      rec.sequence)

    def _indexed_messages(self, match, start, end) -> Iterator[RecordedMessage]:
        topics = [ch.topic for ch in self.channels.values() if match is None or match(ch.topic)]
        if not topics:
            return
        t0 = None if start is None else int(round(start * 1e9))
        t1 = None if end is None else int(round(end * 1e9))
        with open(self.path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            it = reader.iter_messages(topics=topics, starting_at=t0, ending_at=t1, log_time_order=True)
            while True:
                try:
                    _, ch, msg = next(it)
                except StopIteration:
                    return
                except Exception as exc:  # a corrupt chunk: keep what came before it
                    self.truncated = True
                    self.problem = _problem(exc)
                    return
                if ch.id not in self.channels:
                    continue
                yield RecordedMessage(ch.topic, self._types.get(ch.id), msg.log_time / 1e9, msg.publish_time / 1e9,
                                      bytes(msg.data), msg.sequence)

    def message_counts(self) -> dict[str, int]:
        """Messages per key (from the summary's statistics when indexed, else counted)."""
        if self.indexed and self.summary.statistics is not None:
            counts = self.summary.statistics.channel_message_counts
            return {ch.topic: int(counts.get(cid, 0)) for cid, ch in self.channels.items()}
        out: dict[str, int] = {}
        for m in self.messages():
            out[m.topic] = out.get(m.topic, 0) + 1
        return out

    def time_range(self) -> tuple[float, float] | None:
        """(first, last) log time in Unix seconds, or None for a file without messages."""
        if self.indexed and self.summary.statistics is not None:
            st = self.summary.statistics
            if st.message_count == 0:
                return None
            return st.message_start_time / 1e9, st.message_end_time / 1e9
        first = last = None
        for m in self.messages():
            first = m.log_time if first is None else first
            last = m.log_time
        return None if first is None else (first, last)


def open_recording(path: str | Path, tool: str) -> Recording:
    """Open a recording for a command-line tool: its warnings (truncated, foreign, no Koi keys) go to
    stderr with the tool's name; a file that is no recording exits 2 with one line."""
    import sys

    try:
        rec = Recording(path)
    except RecordingError as exc:
        print(f"koi {tool}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    for w in rec.warnings:
        print(f"koi {tool}: warning: {w}", file=sys.stderr)
    return rec
