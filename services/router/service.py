"""`koi router [--listen ENDPOINT]`: a Zenoh session in router mode (listening on
tcp/127.0.0.1:7447 unless --listen or a config file says otherwise), kept open until
SIGINT/SIGTERM. It declares a liveliness token like every service, so `koi status` shows it."""

from __future__ import annotations

import argparse

from koi.services.runtime import Node, add_zenoh_flags
from koi.services.runtime.flags import config_file
from koi.services.helpfmt import HelpFormatter

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi router", description=f"Run a Zenoh router (zenoh-python in router mode), "
                                 f"listening on {DEFAULT_LISTEN} by default.")
    add_zenoh_flags(ap, fish=False, mode="router")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if not args.listen and not config_file(args)[0]:
        args.listen = [DEFAULT_LISTEN]
    node = Node("router", args, {"listen": args.listen, "connect": args.connect or [], "prefix": args.prefix})
    return node.run()
