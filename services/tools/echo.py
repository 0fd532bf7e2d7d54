"""`koi echo KEY_EXPR`: print the messages passing on a key expression, decoded, one JSON line each."""

from __future__ import annotations

import argparse
import dataclasses
import json
import queue
import signal
import sys
import time

from koi.proto import DecodeError, Keys, decode, decode_any
from koi.services.runtime import add_zenoh_flags, open_session
from koi.services.helpfmt import HelpFormatter


def render(keys: Keys, key: str, payload: bytes) -> dict:
    """{"key", "type", "msg"} for a payload, typed where the key names a message type;
    {"key", "error"} where it does not decode."""
    topic = keys.topic_of(key)
    try:
        if topic is not None:
            return {"key": key, "type": topic, "msg": dataclasses.asdict(decode(topic, payload))}
        return {"key": key, "type": None, "msg": decode_any(payload)}
    except DecodeError as exc:
        return {"key": key, "error": str(exc)}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi echo", description="Print decoded messages on KEY_EXPR as JSON lines.")
    ap.add_argument("key_expr", metavar="KEY_EXPR", help="key expression, e.g. koi/fish1/pose or koi/**")
    ap.add_argument("--count", type=int, default=0, help="exit after this many messages (default: run until ^C)")
    ap.add_argument("--timeout", type=float, default=0.0, help="exit after this many seconds (default: never)")
    add_zenoh_flags(ap, fish=False)
    return ap


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    keys = Keys(args.prefix)
    session = open_session(args)
    q: queue.Queue = queue.Queue()
    try:
        sub = session.declare_subscriber(args.key_expr, lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
    except Exception as exc:
        session.close()
        print(f"koi echo: error: bad key expression {args.key_expr!r}: {exc}", file=sys.stderr)
        return 2
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    deadline = time.monotonic() + args.timeout if args.timeout > 0 else None
    n = 0
    try:
        while not stop and (args.count <= 0 or n < args.count):
            if deadline is not None and time.monotonic() >= deadline:
                break
            try:
                key, payload = q.get(timeout=0.1)
            except queue.Empty:
                continue
            print(json.dumps(render(keys, key, payload), default=str), flush=True)
            n += 1
    finally:
        sub.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
