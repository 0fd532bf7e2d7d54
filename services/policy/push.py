"""`koi policy push PATH`: send a policy file to the policy services serving `--name`.

PATH is a Koi checkpoint (policy.pt) or an ONNX model (policy.onnx). It is checked here first (it
loads, maps [batch, 5] observations to [batch, 7] logits), then sent as a PolicyUpdate on
`<prefix>/policy/<name>` with its sha256; each receiving service checks it again before it
switches (see services/policy/service.py).
"""

from __future__ import annotations

import argparse
import hashlib
import socket
import sys
import time
from pathlib import Path

from koi.proto import Keys, PolicyUpdate, encode
from koi.services.policy.learned import PolicyLoadError, load_policy_bytes
from koi.services.runtime import add_zenoh_flags, open_session
from koi.services.runtime.bus import declare_publisher, wait_matched
from koi.services.helpfmt import HelpFormatter


def policy_update(path: Path, name: str) -> PolicyUpdate:
    """A checked PolicyUpdate for the file at path; raises PolicyLoadError naming the problem."""
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise PolicyLoadError(f"{path}: cannot read ({exc.strerror})") from None
    fmt = "onnx" if path.suffix == ".onnx" else "koi-checkpoint"
    policy = load_policy_bytes(blob, fmt)
    return PolicyUpdate(name, policy.version, fmt, hashlib.sha256(blob).hexdigest(), blob, time.time(),
                        f"{socket.gethostname()}:{path.name}")


def push(args, path: str | Path, name: str) -> PolicyUpdate:
    """Publish the policy at path (flags in args give the Zenoh session) and return what was sent."""
    msg = policy_update(Path(path), name)
    session = open_session(args)
    try:
        key = Keys(args.prefix).policy(name)
        pub = declare_publisher(session, key)
        if not wait_matched([pub], 2.0):  # the subscribers' interest reaches this session first
            print(f"koi policy push: warning: no policy service subscribes to {key} (is one running with "
                  f"--name {name}?); sending anyway", file=sys.stderr)
        pub.put(encode(msg))
        time.sleep(0.2)  # a reliable put is flushed before the session closes
        pub.undeclare()
    finally:
        session.close()
    print(f"pushed {msg.format} policy version {msg.version} ({len(msg.blob)} bytes) to {key}", file=sys.stderr)
    return msg


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi policy push", description=__doc__.split("\n\n")[0])
    ap.add_argument("path", metavar="PATH", help="policy.pt or policy.onnx")
    ap.add_argument("--name", default="fish1", help="policy name (default fish1)")
    add_zenoh_flags(ap, fish=False)
    return ap


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    try:
        push(args, args.path, args.name)
    except PolicyLoadError as exc:
        print(f"koi policy push: error: {exc}", file=sys.stderr)
        return 2
    return 0
