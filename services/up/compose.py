"""deploy/compose.yaml as the lab's one declaration of its processes: read it (PyYAML, anchors and
merge keys, `${VAR:-default}` as compose expands it), pick a profile's services (compose's rule:
those without `profiles` plus those listing the profile), and turn each into a local process:
its command after the image's `koi` entry point, its environment, service names resolved to
127.0.0.1 and `0.0.0.0` listeners to 127.0.0.1 (nothing leaves the machine), and its bind mounts
made real in a sandbox per service (`<root>/<service>/<container path>` a link to the host file),
with every container path in its arguments and environment rewritten to the sandbox's.

Devices and published ports are the host's own when run locally and are left out. `koi up
--compose PROFILE` runs a profile this way; the deploy tests start every service of a profile
with it and run an episode through them. `koi up --sim` runs the sim (or camera) profile the same
way, through two more steps that change no command but their connections: `open_lab` (without
the lab's security) and `connect_to` (to a router that already runs).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml

_VAR = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}|\$([A-Za-z_][A-Za-z0-9_]*)")

SERVICE_OF = {("radio", "emulate"): "emulator"}
"""Commands whose liveliness token names another service than their first word."""


class ComposeError(ValueError):
    """A compose file that cannot be used; the text names the file and the problem."""


def expand(text: str, env: dict[str, str], where: str = "") -> str:
    """Compose's variable interpolation: `${VAR}`, `${VAR:-default}` (unset or empty),
    `${VAR-default}` (unset), `${VAR:?message}` / `${VAR?message}` (required), `$VAR`, `$$`."""

    def one(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group(1) or m.group(4)
        op, arg = m.group(2), m.group(3) or ""
        value = env.get(name)
        if op in (":-", "-"):
            if value is None or (op == ":-" and value == ""):
                return expand(arg, env, where)
            return value
        if op in (":?", "?"):
            if value is None or (op == ":?" and value == ""):
                raise ComposeError(f"{where}: ${{{name}}} is required: {arg or 'set it'}")
            return value
        return value or ""

    return _VAR.sub(one, text)


def _expand_all(node, env, where):
    if isinstance(node, str):
        return expand(node, env, where)
    if isinstance(node, list):
        return [_expand_all(v, env, where) for v in node]
    if isinstance(node, dict):
        return {k: _expand_all(v, env, where) for k, v in node.items()}
    return node


def load(path: Path, env: dict[str, str] | None = None) -> dict:
    """The compose file with its variables expanded (from `env`, default the process's)."""
    env = dict(os.environ if env is None else env)
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise ComposeError(f"{path}: cannot read it: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ComposeError(f"{path}: not YAML: {exc}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("services"), dict):
        raise ComposeError(f"{path}: no services")
    return _expand_all(doc, env, str(path))


def profile_services(doc: dict, profile: str | None) -> list[str]:
    """The services `docker compose --profile PROFILE up` starts, in the file's order."""
    return [name for name, svc in doc["services"].items()
            if not svc.get("profiles") or (profile is not None and profile in svc["profiles"])]


def profiles(doc: dict) -> list[str]:
    seen: list[str] = []
    for svc in doc["services"].values():
        for p in svc.get("profiles") or []:
            if p not in seen:
                seen.append(p)
    return seen


@dataclass
class LocalService:
    name: str  # the compose service
    service: str  # the koi service it runs (its liveliness token's name)
    argv: list[str]  # after `koi`
    env: dict[str, str] = field(default_factory=dict)  # its own environment (on top of the caller's)
    sandbox: Path | None = None

    def listens(self) -> list[int]:
        """The loopback TCP ports it listens on (`--listen tcp|tls/127.0.0.1:P`, `listen://127.0.0.1:P`)."""
        text = " ".join(self.argv)
        return [int(p) for p in re.findall(r"(?:tcp/|tls/|listen://)127\.0\.0\.1:(\d+)", text)
                if f"--connect tcp/127.0.0.1:{p}" not in text and f"--connect tls/127.0.0.1:{p}" not in text]


def _mounts(svc: dict, base: Path) -> list[tuple[Path, str]]:
    out = []
    for v in svc.get("volumes") or []:
        if isinstance(v, dict):  # the long syntax
            if v.get("type", "bind") != "bind":
                continue
            host, target = v["source"], v["target"]
        else:
            parts = str(v).split(":")
            if len(parts) < 2:
                continue  # an anonymous volume
            host, target = parts[0], parts[1]
        if not (host.startswith(("/", ".", "~"))):
            continue  # a named volume
        out.append(((base / Path(host).expanduser()).resolve(), target))
    return out


def local_services(doc: dict, names: list[str], compose_dir: Path, root: Path) -> list[LocalService]:
    """The services `names` of `doc` as local processes; sandboxes under `root`."""
    hosts = set(doc["services"])
    out = []
    for name in names:
        svc = doc["services"][name]
        cmd = svc.get("command")
        if not isinstance(cmd, list) or not cmd:
            raise ComposeError(f"service {name}: needs its command as a list (after the image's `koi` entry point)")
        sandbox = root / name
        rewrites: list[tuple[str, str]] = []
        for host, target in _mounts(svc, compose_dir):
            local = sandbox / target.lstrip("/")
            local.parent.mkdir(parents=True, exist_ok=True)
            if local.is_symlink() or local.exists():
                local.unlink()
            local.symlink_to(host, target_is_directory=host.is_dir())
            rewrites.append((target.rstrip("/"), str(local)))
        # container paths that are directories of mounted files (KOI_SECRETS=/run/koi/secrets)
        rewrites.sort(key=lambda r: -len(r[0]))

        def localize(value: str) -> str:
            if not value:
                return value
            for target, local in rewrites:
                if value == target or value.startswith(target + "/"):
                    return local + value[len(target):]
            for target, local in rewrites:  # a parent directory of a mount
                if value.startswith("/") and target.startswith(value.rstrip("/") + "/"):
                    return str(sandbox / value.lstrip("/"))
            value = value.replace("0.0.0.0", "127.0.0.1")
            for h in hosts:
                value = re.sub(rf"(^|//|/){re.escape(h)}:", r"\g<1>127.0.0.1:", value)
            return value

        argv = [localize(str(a)) for a in cmd]
        env_in = svc.get("environment") or {}
        if isinstance(env_in, list):
            env_in = dict(item.split("=", 1) for item in env_in)
        env = {k: localize(str(v)) for k, v in env_in.items() if v is not None}
        service = SERVICE_OF.get(tuple(argv[:2]), argv[0])
        out.append(LocalService(name, service, argv, env, sandbox))
    return out


def _without(argv: list[str], flag: str, drop=lambda value: True) -> list[str]:
    """argv without the `flag VALUE` pairs whose value `drop` accepts."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] == flag and i + 1 < len(argv) and drop(argv[i + 1]):
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def open_lab(services: list[LocalService], tcp_port: int, tls_port: int) -> list[LocalService]:
    """The services without the lab's security, for an open local run: no `--identity` (so no
    credentials are sent), the router without its access-control `--config` and its TLS
    listener, a connection to 127.0.0.1:`tls_port` over TLS made to 127.0.0.1:`tcp_port` over TCP
    instead, and no KOI_SECRETS. Everything else (the commands, their flags) stays as written."""
    tls, tcp = f"tls/127.0.0.1:{tls_port}", f"tcp/127.0.0.1:{tcp_port}"
    out = []
    for svc in services:
        argv = _without(svc.argv, "--identity")
        if svc.service == "router":
            argv = _without(_without(argv, "--config"), "--listen", lambda v: v.startswith("tls/"))
        argv = [tcp if a == tls else a for a in argv]
        out.append(replace(svc, argv=argv, env={k: v for k, v in svc.env.items() if k != "KOI_SECRETS"}))
    return out


def connect_to(services: list[LocalService], endpoints: list[str]) -> list[LocalService]:
    """The services without the router, each connecting to `endpoints` (a router that already
    runs) instead of the one it names."""
    out = []
    for svc in services:
        if svc.service == "router":
            continue
        argv = _without(svc.argv, "--connect") + [x for e in endpoints for x in ("--connect", e)]
        out.append(replace(svc, argv=argv))
    return out
