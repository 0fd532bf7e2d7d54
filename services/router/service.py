"""`koi router [--listen ENDPOINT] [--config deploy/router.json5]`: a Zenoh session in router mode
(listening on tcp/127.0.0.1:7447 unless --listen or a config file says otherwise), kept open until
SIGINT/SIGTERM. It declares a liveliness token like every service, so `koi status` shows it.

With `$KOI_SECRETS` set (`koi secrets DIR`) it adds to its configuration the user-password
dictionary (`transport/auth/usrpwd/dictionary_file` = `$KOI_SECRETS/usrpwd.txt`: every client
must then authenticate) and its TLS material (`$KOI_SECRETS/tls/router.pem` and `.key` for its
TLS listeners, `ca.pem` to check client certificates). A config that enables access control
(deploy/router.json5: `koi.services.router.acl`) without `$KOI_SECRETS` is refused: every client
would be denied everything."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from koi.services.runtime import Node, add_zenoh_flags
from koi.services.runtime.flags import FlagError, config_file, read_config_file
from koi.services.secrets.identities import ENV, secrets_dir
from koi.services.helpfmt import HelpFormatter

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi router", description=f"Run a Zenoh router (zenoh-python in router mode), "
                                 f"listening on {DEFAULT_LISTEN} by default.")
    add_zenoh_flags(ap, fish=False, mode="router")
    return ap


def secret_settings(directory: Path) -> list[str]:
    """--cfg items for the router's secrets in `directory`."""
    tls = directory / "tls"
    items = {"transport/auth/usrpwd/dictionary_file": directory / "usrpwd.txt",
             "transport/link/tls/listen_certificate": tls / "router.pem",
             "transport/link/tls/listen_private_key": tls / "router.key",
             "transport/link/tls/root_ca_certificate": tls / "ca.pem"}
    missing = [str(p) for p in items.values() if not p.is_file()]
    if missing:
        raise FlagError(f"${ENV} {directory}: missing {', '.join(missing)} (koi secrets DIR writes them)")
    return [f"{k}:{json.dumps(str(v))}" for k, v in items.items()]


def _access_control_on(path: str | None) -> bool:
    acl = (read_config_file(path) or {}).get("access_control") if path else None
    return isinstance(acl, dict) and bool(acl.get("enabled"))


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    path = config_file(args)[0]
    if not args.listen and not path:
        args.listen = [DEFAULT_LISTEN]
    directory = secrets_dir()
    if directory is not None:
        args.cfg = secret_settings(directory) + list(args.cfg)
    elif _access_control_on(path):
        raise FlagError(f"{path} enables access control by user name: set ${ENV} to the directory `koi secrets DIR` "
                        "wrote (the router reads its usrpwd.txt and TLS files from there)")
    node = Node("router", args, {"listen": args.listen, "connect": args.connect or [], "prefix": args.prefix})
    return node.run()
