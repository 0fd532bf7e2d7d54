"""`koi status`: the services alive on the bus (from liveliness), with version and counters.

`--require SERVICE` (repeatable) makes it a healthcheck: exit 1, naming what is missing, when any
of those services has no live token (compose's `healthcheck`, scripts)."""

from __future__ import annotations

import argparse
import json
import sys

from koi.proto import Keys
from koi.services.runtime import add_zenoh_flags, open_session, query_info
from koi.services.helpfmt import HelpFormatter


def collect(session, keys, timeout: float = 2.0) -> list[dict]:
    """One dict per live token: service, instance, and its info reply (or an error)."""
    rows = []
    for reply in session.liveliness().get(keys.all_tokens, timeout=timeout):
        if reply.ok is None:
            continue
        parts = str(reply.ok.key_expr).split("/")
        service, instance = parts[-2], parts[-1]
        row = {"service": service, "instance": instance}
        infos = query_info(session, keys.info(service, instance), timeout)
        if infos:
            info = infos[0]
            row.update(version=info.version, counters=info.counters, state=info.state, config=info.config)
        else:
            row["error"] = "no valid info reply"
        rows.append(row)
    rows.sort(key=lambda r: (r["service"], r["instance"]))
    return rows


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi status", description="List the Koi services alive on the bus.")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for replies (default 2)")
    ap.add_argument("--require", action="append", default=[], metavar="SERVICE",
                    help="exit 1 unless this service is alive (repeatable; a healthcheck)")
    add_zenoh_flags(ap, fish=False)
    return ap


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    session = open_session(args)
    try:
        rows = collect(session, Keys(args.prefix), args.timeout)
    finally:
        session.close()
    if args.json:
        print(json.dumps(rows, indent=1))
    elif not rows:
        print(f"no Koi services alive under {args.prefix}/svc")
    else:
        print(f"{'service':<10} {'instance':<28} {'version':<8} counters")
        for r in rows:
            counters = r.get("counters") or {}
            text = " ".join(f"{k}={v}" for k, v in sorted(counters.items())) or r.get("error", "")
            print(f"{r['service']:<10} {r['instance']:<28} {r.get('version', '?'):<8} {text}")
    missing = sorted(set(args.require) - {r["service"] for r in rows})
    if missing:
        print(f"koi status: not alive under {args.prefix}/svc: {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())
