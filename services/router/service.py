"""`koi router --listen tcp/127.0.0.1:PORT`: a Zenoh session in router mode, kept open until
SIGINT/SIGTERM. It declares a liveliness token like every service, so `koi status` shows it."""

from __future__ import annotations

import argparse

from koi.services.runtime import Node, add_zenoh_flags

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="koi router", description="Run a Zenoh router (zenoh-python in router mode).")
    add_zenoh_flags(ap, fish=False)
    ap.set_defaults(mode="router")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if not args.listen and not args.config:
        args.listen = [DEFAULT_LISTEN]
    node = Node("router", args, {"listen": args.listen, "connect": args.connect or [], "prefix": args.prefix})
    return node.run()
