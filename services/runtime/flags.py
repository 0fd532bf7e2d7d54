"""The command-line flags every Koi service and tool shares, and the Zenoh session they open.

Zenoh's conventions (`-m/--mode`, `-e/--connect`, `-l/--listen`, `-c/--config`, `--cfg KEY:VALUE`,
the `ZENOH_CONFIG` environment variable, `RUST_LOG` for zenoh's own log) plus Koi's `--prefix`,
`--fish`, `--instance` and `--log-level` (or `KOI_LOG`, any case). Defaults: client mode connecting
to a router on tcp/127.0.0.1:7447, multicast scouting off (nothing leaves the machine unless asked
to). Precedence, lowest first: `ZENOH_CONFIG` < `--config` < `--mode/--connect/--listen` < `--cfg`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import sys
import time

import zenoh

from koi.proto.keys import check_chunk

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
RETRY = {"period_init_ms": 250, "period_max_ms": 500, "period_increase_factor": 2}
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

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


def log_level(value: str) -> str:
    """A log level name in any case (the --log-level flag and KOI_LOG); upper case out."""
    level = str(value).strip().upper()
    if level not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"{value!r} is not a log level (--log-level or KOI_LOG): choose from "
                                         f"{', '.join(LOG_LEVELS)}, in any case")
    return level


def add_logging_flags(ap: argparse.ArgumentParser) -> None:
    """--log-level (default: KOI_LOG or INFO)."""
    # argparse passes a string default through `type` too: a bad KOI_LOG is refused like a bad flag
    ap.add_argument("--log-level", type=log_level, default=os.environ.get("KOI_LOG") or "INFO", metavar="LEVEL",
                    help="log level: debug, info, warning or error, any case (default: $KOI_LOG, else info)")


def add_zenoh_flags(ap: argparse.ArgumentParser, fish: bool = True, mode: str = "client") -> None:
    """Add the shared flags to a parser; `mode` is the default session mode."""
    g = ap.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=("peer", "client", "router"), default=None,
                   help=f"zenoh session mode (default: the config file's, else {mode})")
    g.add_argument("-e", "--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default in client mode without a config file: "
                        f"{DEFAULT_ROUTER})")
    g.add_argument("-l", "--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable (default: none" +
                        (f"; a router listens on {DEFAULT_ROUTER})" if mode == "router" else ")"))
    g.add_argument("-c", "--config", metavar="FILE.json5",
                   help="zenoh configuration file (default: $ZENOH_CONFIG if set; the flags override it)")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="set one zenoh config key to a JSON5 value, e.g. scouting/multicast/enabled:true "
                        "(applied last, repeatable)")
    ap.set_defaults(default_mode=mode)
    k = ap.add_argument_group("koi")
    k.add_argument("--prefix", default="koi", type=_prefix, help="key expression prefix (default: koi)")
    if fish:
        k.add_argument("--fish", default="fish1", type=_chunk("fish"), help="fish name (default: fish1)")
    k.add_argument("--instance", type=_chunk("instance"), default=None,
                   help="instance name in the liveliness token (default: <host>-<pid>)")
    k.add_argument("--identity", metavar="NAME", default=None,
                   help="connect as this lab identity: its user and password from $KOI_SECRETS/credentials.json, its TLS "
                        "certificate from $KOI_SECRETS/tls (koi secrets DIR writes them; default: no credentials)")
    add_logging_flags(k)


def default_instance() -> str:
    host = "".join(c if c.isalnum() or c in "-_." else "_" for c in socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


def config_file(args) -> tuple[str | None, str]:
    """(the zenoh config file to read, where it came from): --config, else ZENOH_CONFIG, else none."""
    if getattr(args, "config", None):
        return args.config, "--config"
    env = os.environ.get("ZENOH_CONFIG")
    if env:
        return env, "ZENOH_CONFIG"
    return None, ""


def session_mode(args, file_conf: zenoh.Config | None) -> str:
    """--mode, else the config file's mode, else the tool's default."""
    if getattr(args, "mode", None):
        return args.mode
    if file_conf is not None:
        try:
            mode = json.loads(file_conf.get_json("mode"))
        except Exception:
            mode = None
        if mode:
            return mode
    return getattr(args, "default_mode", "client")


def zenoh_config(args) -> zenoh.Config:
    """The zenoh configuration for the parsed flags; raises FlagError on a bad file or value."""
    path, origin = config_file(args)
    file_conf = None
    if path:
        try:
            conf = file_conf = zenoh.Config.from_file(path)
        except Exception as exc:
            raise FlagError(f"{origin} {path}: {exc}") from None
        if not _file_sets_multicast(path):
            conf.insert_json5("scouting/multicast/enabled", "false")
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
    if not path:
        # a client that loses its router tries again every 0.25-0.5 s (zenoh's default: 1-4 s)
        conf.insert_json5("connect/retry", json.dumps(RETRY))
    identity = getattr(args, "identity", None)
    if identity:
        _insert_identity(conf, identity)
    mode = session_mode(args, file_conf)
    args.mode = mode
    if mode == "router" and not (path and _file_sets_multicast(path)):
        # zenoh.open waits scouting/delay (0.5 s) for scouted peers; with multicast off a router
        # has none to wait for (a `koi up` then has its router up 0.5 s sooner)
        conf.insert_json5("scouting/delay", "0")
    try:
        conf.insert_json5("mode", json.dumps(mode))
        connect = args.connect or ([DEFAULT_ROUTER] if mode == "client" and not path else None)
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


def read_config_file(path: str) -> dict | None:
    """A zenoh config file's own content as a dict (JSON5), None if it cannot be read as one
    (zenoh's own reading then reports the problem): what the file itself sets, apart from zenoh's
    defaults."""
    import json5

    try:
        d = json5.loads(open(path).read())
    except Exception:
        return None
    return d if isinstance(d, dict) else None


def _file_sets_multicast(path: str) -> bool:
    """Whether the config file itself says scouting/multicast/enabled (zenoh's default is on; Koi's is off)."""
    scouting = (read_config_file(path) or {}).get("scouting")
    return isinstance(scouting, dict) and isinstance(scouting.get("multicast"), dict) and "enabled" in scouting["multicast"]


def _insert_identity(conf: zenoh.Config, name: str) -> None:
    """The identity's user and password for the router's authentication, and its TLS files (used on
    tls/ endpoints: the lab's CA to check the router, its own certificate for mutual TLS)."""
    from koi.services.secrets.identities import IdentityError, load_identity

    try:
        ident = load_identity(name)
    except IdentityError as exc:
        raise FlagError(str(exc)) from None
    conf.insert_json5("transport/auth/usrpwd/user", json.dumps(ident.user))
    conf.insert_json5("transport/auth/usrpwd/password", json.dumps(ident.password))
    if ident.ca.exists():
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ident.ca)))
    if ident.certificate.exists() and ident.key.exists():
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(ident.certificate)))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(ident.key)))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")  # a client sends its certificate only with this


def open_session(args) -> zenoh.Session:
    """Open the zenoh session for the parsed flags, or exit with a clear message that says what to
    start when no router answers."""
    conf = zenoh_config(args)
    zenoh.try_init_log_from_env()  # RUST_LOG, as zenoh's own tools: zenoh logs only when it is set
    try:
        return zenoh.open(conf)
    except Exception as exc:
        where = ", ".join(args.connect or ([DEFAULT_ROUTER] if args.mode == "client" and not config_file(args)[0] else []))
        hint = ""
        if args.mode == "client":
            listen = (args.connect or [DEFAULT_ROUTER])[0]
            hint = (f"; is a router running there? start one with `koi router --listen {listen}` "
                    f"(or `koi up --sim` for the whole lab), or pass --connect ENDPOINT")
        raise FlagError(f"cannot open a zenoh session ({args.mode}{' to ' + where if where else ''}): {exc}{hint}") from None


_CONTROL = {c: f"\\x{c:02x}" for c in range(32) if c not in (9,)}
_CONTROL.update({10: "\\n", 13: "\\r", 127: "\\x7f"})


def escape_text(text: str) -> str:
    """Control characters (a newline in a name from the bus, say) as escapes: one event, one line."""
    return str(text).translate(_CONTROL)


class _IsoFormatter(logging.Formatter):
    """ISO 8601 UTC time with milliseconds (lines up with MCAP's nanosecond times); the message is
    escaped so that text from the bus cannot forge or split log lines (a traceback, added after it,
    keeps its lines)."""

    converter = time.gmtime

    def formatMessage(self, record):  # noqa: N802 (logging's name)
        record.message = escape_text(record.message)
        return super().formatMessage(record)

    def formatTime(self, record, datefmt=None):  # noqa: N802 (logging's name)
        return time.strftime("%Y-%m-%dT%H:%M:%S", self.converter(record.created)) + f".{int(record.msecs):03d}Z"


def setup_logging(name: str, level: str = "INFO") -> logging.Logger:
    """One line per event on stderr: ISO time (UTC, ms), service, level, message."""
    level = log_level(level)
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_IsoFormatter(f"%(asctime)s {name} %(levelname)s %(message)s"))
        root.addHandler(handler)
    root.setLevel(getattr(logging, level))
    return logging.getLogger(name)
