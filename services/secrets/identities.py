"""The lab's identities and where a process finds its own secrets (pure: files in, dicts out).

Every service and tool may run as one identity (`--identity NAME`): its user name and password for
the router's user-password authentication come from `$KOI_SECRETS/credentials.json`, its TLS
certificate and key from `$KOI_SECRETS/tls/<NAME>.pem` and `.key`, the lab's CA from
`$KOI_SECRETS/tls/ca.pem` (`koi secrets DIR` writes them all). In compose each container mounts a
credentials file with its own entry only, so a file with one entry is as good as the full one.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

IDENTITIES = ("router", "tracker", "sim", "guidance", "policy", "radio", "record", "task", "trainer", "replay", "viewer")
"""Who may connect to the lab's router; what each may put is `koi.services.router.acl`'s."""

ENV = "KOI_SECRETS"


class IdentityError(ValueError):
    """An identity that cannot be used; the text says why (exit status 2 at the flags)."""


@dataclass(frozen=True)
class Identity:
    name: str
    user: str
    password: str
    ca: Path  # the lab's CA certificate (PEM)
    certificate: Path  # this identity's certificate (PEM), its common name the identity
    key: Path  # its private key (PEM)


def secrets_dir() -> Path | None:
    value = os.environ.get(ENV)
    return Path(value) if value else None


def load_identity(name: str, directory: Path | None = None) -> Identity:
    """The identity `name`'s entry from `<directory or $KOI_SECRETS>/credentials.json`."""
    d = directory or secrets_dir()
    if d is None:
        raise IdentityError(f"--identity {name} needs ${ENV}: the directory `koi secrets DIR` wrote")
    path = d / "credentials.json"
    try:
        creds = json.loads(path.read_text())
    except OSError as exc:
        raise IdentityError(f"--identity {name}: cannot read {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise IdentityError(f"--identity {name}: {path} is not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(creds, dict):
        raise IdentityError(f"--identity {name}: {path} must map identities to {{\"user\", \"password\"}}")
    entry = creds.get(name)
    if entry is None:
        known = ", ".join(sorted(creds)) or "none"
        raise IdentityError(f"--identity {name}: no such identity in {path} (it holds: {known})")
    if not isinstance(entry, dict) or not isinstance(entry.get("user"), str) or not isinstance(entry.get("password"), str):
        raise IdentityError(f"--identity {name}: its entry in {path} needs \"user\" and \"password\" strings")
    tls = d / "tls"
    return Identity(name, entry["user"], entry["password"], tls / "ca.pem", tls / f"{name}.pem", tls / f"{name}.key")
