"""The command-line flags every Koi service and tool shares, and the Zenoh session they open.

Zenoh's conventions (`--mode`, `--connect`, `--listen`, `--config`, `--cfg KEY:VALUE`) plus
Koi's `--prefix` and `--fish`. Defaults: client mode connecting to a router on
tcp/127.0.0.1:7447, multicast scouting off (nothing leaves the machine unless asked to).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import sys

import zenoh

from koi.proto.keys import check_chunk

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"

log = logging.getLogger("koi")


class FlagError(SystemExit):
    """A bad flag or an unusable setting: exits with status 2 and a one-line message."""

    def __init__(self, msg: str):
        print(f"koi: error: {msg}", file=sys.stderr)
        super().__init__(2)


def _chunk(what):
    def parse(value: str) -> str:
        try:
            return check_chunk(what, value)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


def _prefix(value: str) -> str:
    for part in value.split("/"):
        _chunk("prefix")(part)
    return value


def add_zenoh_flags(ap: argparse.ArgumentParser, fish: bool = True) -> None:
    """Add the shared flags to a parser."""
    g = ap.add_argument_group("zenoh")
    g.add_argument("--mode", choices=("peer", "client", "router"), default="client",
                   help="zenoh session mode (default: client)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default in client mode: {DEFAULT_ROUTER})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, repeatable")
    g.add_argument("--config", metavar="FILE.json5", help="zenoh configuration file (flags override it)")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="set one zenoh config key to a JSON5 value, e.g. scouting/multicast/enabled:true")
    k = ap.add_argument_group("koi")
    k.add_argument("--prefix", default="koi", type=_prefix, help="key expression prefix (default: koi)")
    if fish:
        k.add_argument("--fish", default="fish1", type=_chunk("fish"), help="fish name (default: fish1)")
    k.add_argument("--instance", type=_chunk("instance"), default=None,
                   help="instance name in the liveliness token (default: <host>-<pid>)")
    k.add_argument("--log-level", default=os.environ.get("KOI_LOG", "INFO"),
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="log level (default: INFO)")


def default_instance() -> str:
    host = "".join(c if c.isalnum() or c in "-_." else "_" for c in socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


def zenoh_config(args) -> zenoh.Config:
    """The zenoh configuration for the parsed flags; raises FlagError on a bad file or value."""
    if args.config:
        try:
            conf = zenoh.Config.from_file(args.config)
        except Exception as exc:
            raise FlagError(f"--config {args.config}: {exc}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    try:
        conf.insert_json5("mode", json.dumps(args.mode))
        connect = args.connect or ([DEFAULT_ROUTER] if args.mode == "client" and not args.config else None)
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if args.listen:
            conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    except Exception as exc:
        raise FlagError(f"bad endpoint in --connect/--listen: {exc}") from None
    for item in args.cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise FlagError(f"--cfg {item!r}: expected KEY:VALUE")
        try:
            conf.insert_json5(key, value)
        except Exception as exc:
            raise FlagError(f"--cfg {item!r}: {exc}") from None
    return conf


def open_session(args) -> zenoh.Session:
    """Open the zenoh session for the parsed flags, or exit with a clear message."""
    conf = zenoh_config(args)
    try:
        return zenoh.open(conf)
    except Exception as exc:
        where = ", ".join(args.connect or ([DEFAULT_ROUTER] if args.mode == "client" else []))
        raise FlagError(f"cannot open a zenoh session ({args.mode}{' to ' + where if where else ''}): {exc}") from None


def setup_logging(name: str, level: str = "INFO") -> logging.Logger:
    """One line per event on stderr: time, service, level, message."""
    logging.basicConfig(stream=sys.stderr, level=getattr(logging, level),
                        format=f"%(asctime)s {name} %(levelname)s %(message)s", datefmt="%H:%M:%S")
    return logging.getLogger(name)
