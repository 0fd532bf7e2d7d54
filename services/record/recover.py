"""`koi recover FILE`: rewrite a recording cut short (a recorder killed with SIGKILL, a full disk)
with everything that is still readable, and a full summary and index.

Writes FILE in place (through a temporary file and an atomic rename) unless `--out` is given.

It does what `mcap recover` (the MCAP command-line tool) does for any MCAP file, without needing that
Go binary, and adds what Koi's tools need: every channel is written again with Koi's JSON Schema
and `koi.type` for its key (so a foreign recorder's file, or one typed only by its keys, becomes a
typed Koi recording), the last `koi.session` metadata and the attachments are kept, and the copy
stops at the first corrupt record instead of skipping on past it."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from koi.proto import Keys
from koi.services.record.mcapfile import McapSink, Recording, RecordingError
from koi.services.helpfmt import HelpFormatter


def recover(src: Path, dst: Path) -> tuple[int, Recording]:
    """Copy every readable message, metadata record and attachment of src into a complete dst."""
    rec = Recording(src)
    tmp = dst.with_name(dst.name + ".tmp")
    sink = McapSink(tmp, Keys(rec.prefix))
    n = 0
    for m in rec.messages():
        sink.add(m.topic, m.payload, int(m.log_time * 1e9), int(m.publish_time * 1e9), m.sequence)
        n += 1
    for md in rec.metadata_records:
        sink.metadata(md.name, dict(md.metadata))
    for a in rec.attachments:
        sink.attach(a.name, bytes(a.data), a.media_type, a.log_time)
    sink.close()
    os.replace(tmp, dst)
    return n, rec


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi recover", description=__doc__)
    ap.add_argument("file", metavar="FILE", help="the recording to recover")
    ap.add_argument("--out", metavar="FILE", help="write here instead of replacing FILE")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    src = Path(a.file)
    try:
        n, rec = recover(src, Path(a.out) if a.out else src)
    except RecordingError as exc:
        print(f"koi recover: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"koi recover: error: cannot write {exc.filename or a.out or src} ({exc.strerror})", file=sys.stderr)
        return 2
    state = f"truncated ({rec.problem})" if rec.truncated else "complete"
    print(f"{src}: {state}; wrote {n} messages, {len(rec.metadata_records)} metadata, "
          f"{len(rec.attachments)} attachments to {a.out or src}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
