"""`koi info FILE.mcap [--json]`: what a recording holds, as `mcap info` or `ros2 bag info` tell it.

Read from the file's summary where it has one (no scan): `duration_s`, `messages` per key, `runs`
(the distinct (fish, run) of its resets, actions and observations), `services` (those seen alive,
from the session metadata), `attachments` (name, media type, bytes), plus the file's state
(complete or truncated) and the session's start time, prefix and Koi version.
"""

from __future__ import annotations

import argparse
import json
import sys

import msgpack

from koi.services.helpfmt import HelpFormatter
from koi.services.record.mcapfile import Recording, open_recording


def runs_in(rec: Recording) -> list[dict]:
    """The (fish, run) pairs named by the recording's resets, actions and observations, in order."""
    seen: dict[tuple, int] = {}
    keys = [f"{rec.prefix}/*/reset", f"{rec.prefix}/*/action", f"{rec.prefix}/*/obs"]
    for m in rec.messages(keys):
        try:
            body = msgpack.unpackb(m.payload, raw=False)
        except Exception:
            continue
        if isinstance(body, dict) and isinstance(body.get("fish"), str) and isinstance(body.get("run"), int):
            key = (body["fish"], body["run"])
            seen[key] = seen.get(key, 0) + (m.type == "action")
    return [{"fish": f, "run": r, "actions": n} for (f, r), n in seen.items()]


def info(rec: Recording) -> dict:
    rng = rec.time_range()
    sess = rec.session()
    return {
        "file": str(rec.path), "state": "truncated" if rec.truncated else "complete", "indexed": rec.indexed,
        "problem": rec.problem, "prefix": rec.prefix,
        "start_time": rng[0] if rng else None, "end_time": rng[1] if rng else None,
        "duration_s": (rng[1] - rng[0]) if rng else 0.0,
        "messages": dict(sorted(rec.message_counts().items())),
        "runs": runs_in(rec),
        "services": sorted(sess.get("services") or {}),
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data)} for a in rec.attachments],
        "koi_version": sess.get("koi_version"), "complete_session": sess.get("complete"),
        "warnings": rec.warnings,
    }


def text(doc: dict) -> str:
    lines = [f"file:        {doc['file']} ({doc['state']}{', indexed' if doc['indexed'] else ', scanned'})",
             f"duration:    {doc['duration_s']:.3f} s", f"prefix:      {doc['prefix']}",
             f"messages:    {sum(doc['messages'].values())}"]
    width = max((len(k) for k in doc["messages"]), default=0)
    lines += [f"  {k:<{width}}  {n:>8}" for k, n in doc["messages"].items()]
    lines.append(f"runs:        {len(doc['runs'])}" + (" (" + ", ".join(f"{r['fish']}/{r['run']}" for r in doc["runs"][:12])
                                                       + (", ..." if len(doc["runs"]) > 12 else "") + ")" if doc["runs"] else ""))
    lines.append(f"services:    {', '.join(doc['services']) or 'none recorded'}")
    lines.append(f"attachments: {len(doc['attachments'])}")
    lines += [f"  {a['name']} ({a['media_type']}, {a['bytes']} bytes)" for a in doc["attachments"]]
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi info", description=__doc__.split("\n\n")[0])
    ap.add_argument("file", metavar="FILE", help="recording (.mcap)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of text")
    return ap


def main(argv=None) -> int:
    a = parser().parse_args(argv)
    doc = info(open_recording(a.file, "info"))
    print(json.dumps(doc, indent=1) if a.json else text(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
