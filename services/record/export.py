"""`koi export FILE --format foxglove -o OUT.mcap` or `--format csv -o DIR`.

foxglove: the same session with JSON messages (message encoding `json`) and JSON schemas (encoding
`jsonschema`, `koi.proto.schemas` in its JSON form: binary fields as base64 strings), which Foxglove
and similar viewers decode (they do not decode msgpack). Times, channels, metadata and
attachments are kept. csv: one CSV per key (file name = the key with '/' as '.'), a row per
message: log_time, publish_time, then the message's fields (arrays as JSON).
"""

from __future__ import annotations

import argparse
import base64
import csv
import json
import sys
from pathlib import Path

import msgpack
from mcap.writer import Writer

from koi.services.record.mcapfile import Recording, RecordingError, open_recording
from koi.proto.schemas import schema_bytes
from koi.services.helpfmt import HelpFormatter


def to_json_value(v):
    if isinstance(v, (bytes, bytearray)):
        return base64.b64encode(bytes(v)).decode()
    if isinstance(v, dict):
        return {str(k): to_json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_json_value(x) for x in v]
    return v


def body_of(payload: bytes) -> dict | None:
    try:
        b = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return None
    return b if isinstance(b, dict) else None


def export_foxglove(rec: Recording, out: Path) -> int:
    n = 0
    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="koi export")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for m in rec.messages():
            body = body_of(m.payload)
            if body is None:
                continue  # not a map: nothing a JSON viewer could show
            ch = channels.get(m.topic)
            if ch is None:
                sid = 0
                if m.type:
                    sid = schemas.get(m.type)
                    if sid is None:
                        sid = w.register_schema(f"koi.{m.type}", "jsonschema", schema_bytes(m.type, json_form=True))
                        schemas[m.type] = sid
                ch = channels[m.topic] = w.register_channel(m.topic, "json", sid)
            w.add_message(ch, log_time=int(m.log_time * 1e9), data=json.dumps(to_json_value(body)).encode(),
                          publish_time=int(m.publish_time * 1e9), sequence=m.sequence)
            n += 1
        for md in rec.metadata_records:
            w.add_metadata(md.name, dict(md.metadata))
        for a in rec.attachments:
            w.add_attachment(a.log_time, a.create_time, a.name, a.media_type, bytes(a.data))
        w.finish()
    return n


def export_csv(rec: Recording, out: Path) -> dict[str, int]:
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[dict]] = {}
    for m in rec.messages():
        body = body_of(m.payload)
        if body is None:
            continue
        row = {"log_time": m.log_time, "publish_time": m.publish_time}
        for k, v in body.items():
            v = to_json_value(v)
            row[str(k)] = json.dumps(v) if isinstance(v, (list, dict)) else v
        rows.setdefault(m.topic, []).append(row)
    counts = {}
    for topic, rs in rows.items():
        fields: list[str] = []
        for r in rs:
            for k in r:
                if k not in fields:
                    fields.append(k)
        with open(out / (topic.replace("/", ".") + ".csv"), "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=fields)
            wr.writeheader()
            wr.writerows(rs)
        counts[topic] = len(rs)
    return counts


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi export", description=__doc__.split("\n\n")[0])
    ap.add_argument("file", metavar="FILE", help="recording (.mcap)")
    ap.add_argument("--format", choices=("foxglove", "csv"), required=True,
                    help="foxglove: an MCAP of JSON messages and Foxglove's schemas; csv: one CSV file per key")
    ap.add_argument("-o", "--out", required=True, metavar="OUT", help="OUT.mcap (foxglove) or a folder (csv)")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    rec = open_recording(a.file, "export")
    try:
        if a.format == "foxglove":
            n = export_foxglove(rec, Path(a.out))
            print(f"wrote {n} JSON messages to {a.out}")
        else:
            counts = export_csv(rec, Path(a.out))
            print(f"wrote {len(counts)} CSV files ({sum(counts.values())} rows) to {a.out}/")
    except RecordingError as exc:
        print(f"koi export: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
