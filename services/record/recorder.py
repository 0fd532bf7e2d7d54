"""`koi record`: subscribes to `--keys` (default `<prefix>/**`) and writes every sample to MCAP.

The file format is described in `services/record/mcapfile.py`. Reliability: every Koi publisher
is reliable with congestion control BLOCK, and the recorder queues samples and writes them on its
loop; a recorder that is stopped or too slow is not waited for (the router drops its messages,
not the loop's: proto/README.md), and what it misses shows in `lost.seq`. It counts what it received
(`rx.raw`), wrote (`written`) and the gaps in each key's `seq` (`lost.seq`), visible in
`koi status` and in the closing `koi.session` metadata.

Files are never overwritten: given `--out NAME.mcap` the recorder writes NAME.mcap if it is absent,
else `NAME-NNN.mcap` with the next free number after every existing `NAME*.mcap` (so a restarted
recorder keeps the previous recording whole). Rotation: `--rotate-mb` and `--rotate-minutes` start a
new file, numbered the same way, when the current one is that large or old. SIGINT/SIGTERM finish the file with its summary and index; a
SIGKILL leaves a file Koi's reader reads up to the last closed chunk (at most about 0.5 s of data
lost), and `koi recover FILE` rewrites it whole.
"""

from __future__ import annotations

import argparse
import platform
import re
import socket
import sys
import time
from importlib import resources
from pathlib import Path

import msgpack

import koi.services
from koi.services.record.mcapfile import SESSION_METADATA, McapSink, stamp_and_seq
from koi.services.runtime import Node, add_zenoh_flags, query_info
from koi.services.runtime.version import git_revision
from koi.services.helpfmt import HelpFormatter


SERVICES_EVERY = 5.0
"""Seconds between two looks at which services are alive (their info goes into koi.session)."""


def next_free(out: Path) -> Path:
    """`out` if no file of that name exists, else `<stem>-NNN<suffix>` with NNN one more than the
    largest number of any existing `<stem>-NNN<suffix>` (at least 1)."""
    if not out.exists():
        return out
    pattern = re.compile(re.escape(out.stem) + r"-(\d+)" + re.escape(out.suffix) + "$")
    used = [int(m.group(1)) for p in out.parent.iterdir() if (m := pattern.match(p.name))]
    return out.with_name(f"{out.stem}-{max(used, default=0) + 1:03d}{out.suffix}")


class Recorder:
    def __init__(self, node: Node, out: Path, key_expr: str, rotate_bytes: int = 0, rotate_seconds: float = 0.0,
                 attach: list[Path] | None = None, chunk_seconds: float = 0.5):
        self.node, self.out, self.key_expr = node, out, key_expr
        self.rotate_bytes, self.rotate_seconds = rotate_bytes, rotate_seconds
        self.attach_files = list(attach or [])
        self.chunk_seconds = chunk_seconds
        self.files: list[Path] = []
        self.last_seq: dict[str, int] = {}
        self.paths: dict[str, list] = {}
        self.policies: set[str] = set()
        self.started = time.time()
        self.git_revision = git_revision() or ""
        self.services: dict = {}
        self._refresh_services()
        self.sink: McapSink | None = None
        self._open()
        node.subscribe_raw(key_expr, self.on_sample)
        node.every(0.1, self.on_tick)
        node.at_close(self.finish)

    def _services(self) -> dict:
        infos = query_info(self.node.session, self.node.keys.all_infos, timeout=0.5)
        return {f"{i.service}/{i.instance}": {"version": i.version, "config": i.config} for i in infos}

    def _refresh_services(self) -> None:
        """Services seen alive: those answering now, added to those seen before."""
        self.services.update(self._services())
        self.refreshed = time.monotonic()

    def _models(self) -> list[str]:
        """The surrogate tables the services seen use ("embedded" or a file path), each once."""
        return sorted({str(s["config"]["model"]) for s in self.services.values() if s["config"].get("model")})

    def _session(self, final: bool) -> dict:
        return {
            "prefix": self.node.keys.prefix, "keys": self.key_expr, "host": socket.gethostname(),
            "platform": platform.platform(), "start_time": self.started, "koi_version": koi.services.__version__,
            "git_revision": self.git_revision, "services": self.services, "models": self._models(),
            "paths": self.paths, "policies": sorted(self.policies), "files": [p.name for p in self.files],
            "complete": final, "counters": dict(self.node.counters),
        }

    def _open(self) -> None:
        while True:
            path = next_free(self.out)
            try:  # exclusive create: a file that appeared meanwhile is skipped, never truncated
                self.sink = McapSink(path, self.node.keys, chunk_seconds=self.chunk_seconds, exclusive=True)
                break
            except FileExistsError:
                continue
        self.files.append(path)
        self.opened = time.monotonic()
        self.sink.metadata(SESSION_METADATA, self._session(final=False))
        for f in self.attach_files:
            self.sink.attach(f.name, f.read_bytes())
        for model in self._models():  # each table once, however many services use it
            if model == "embedded":
                self.sink.attach("surrogate.json (embedded)",
                                 resources.files("koi.services.sim").joinpath("surrogate.json").read_bytes(), "application/json")
            elif Path(model).is_file():
                self.sink.attach(Path(model).name, Path(model).read_bytes(), "application/json")
        self.node.log.info("recording %s to %s", self.key_expr, path)

    def on_sample(self, key: str, payload: bytes, t_ns: int) -> None:
        stamp, seq = stamp_and_seq(payload)
        if seq is not None:
            last = self.last_seq.get(key)
            if last is not None and seq > last + 1:
                self.node.counters["lost.seq"] += seq - last - 1
            self.last_seq[key] = seq
        topic = self.node.keys.topic_of(key)
        if topic in ("path", "action"):
            self._note(topic, payload)
        self.sink.add(key, payload, t_ns, int(stamp * 1e9) if stamp is not None else t_ns, seq or 0)
        self.node.counters["written"] += 1
        if self.rotate_bytes and self.sink.bytes >= self.rotate_bytes:
            self._rotate()

    def _note(self, topic: str, payload: bytes) -> None:
        try:
            body = msgpack.unpackb(payload, raw=False)
        except Exception:
            return
        if not isinstance(body, dict):
            return
        if topic == "path" and isinstance(body.get("id"), str):
            self.paths[body["id"]] = body.get("control_points")
        elif topic == "action" and isinstance(body.get("policy"), str):
            self.policies.add(body["policy"])

    def on_tick(self, _t: float) -> None:
        self.sink.tick()
        if time.monotonic() - self.refreshed >= SERVICES_EVERY:
            self._refresh_services()
        if self.rotate_seconds and time.monotonic() - self.opened >= self.rotate_seconds:
            self._rotate()

    def _rotate(self) -> None:
        self._close_sink()
        self._open()

    def _close_sink(self) -> None:
        self._refresh_services()
        self.sink.metadata(SESSION_METADATA, self._session(final=True))
        self.sink.close()
        self.node.log.info("closed %s: %d messages", self.sink.path, self.sink.messages)

    def finish(self) -> None:
        if self.sink is not None:
            self._close_sink()
            self.sink = None

    def state(self) -> dict:
        return {"files": [str(p) for p in self.files], "messages": self.sink.messages if self.sink else 0}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi record", description="Record the bus to MCAP (see services/record/mcapfile.py).")
    ap.add_argument("--keys", metavar="KEY_EXPR", help="what to record (default: <prefix>/**)")
    ap.add_argument("--out", metavar="FILE.mcap", help="output file (default: koi-<time>.mcap)")
    ap.add_argument("--attach", action="append", default=[], metavar="FILE", help="attach a file (repeatable)")
    ap.add_argument("--rotate-mb", type=float, default=0.0, help="start a new file at this size, MB (0: never)")
    ap.add_argument("--rotate-minutes", type=float, default=0.0, help="start a new file at this age (0: never)")
    ap.add_argument("--chunk-seconds", type=float, default=0.5, help="close chunks at this age, s (default 0.5)")
    add_zenoh_flags(ap, fish=False)
    return ap


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    attach = [Path(p) for p in args.attach]
    for p in attach:
        if not p.is_file():
            ap.error(f"--attach {p}: no such file")
    out = Path(args.out or f"koi-{time.strftime('%Y%m%d-%H%M%S')}.mcap")
    if out.parent and not out.parent.exists():
        ap.error(f"--out {out}: folder {out.parent} does not exist")
    key_expr = args.keys or f"{args.prefix}/**"
    node = Node("record", args, {"keys": key_expr, "out": str(out), "rotate_mb": args.rotate_mb,
                                 "rotate_minutes": args.rotate_minutes, "prefix": args.prefix})
    rec = Recorder(node, out, key_expr, int(args.rotate_mb * 1e6), args.rotate_minutes * 60, attach, args.chunk_seconds)
    node.state = rec.state
    return node.run()


if __name__ == "__main__":
    sys.exit(main())
