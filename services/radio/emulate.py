"""`koi radio emulate --port URL [--key FILE]`: the fish's firmware in software, at the far end of
the serial link from `koi radio` (its logic: services/radio/firmware.py). Publishes what it applies
on `<prefix>/<fish>/applied` ({fish, stamp, seq, frame_seq, k, u rad, mode}) on every change, which
`koi sim --engine physics --radio` swims by. Info state: its state, u, mode, the CPG's joint
angles; counters: frames accepted and rejected per reason."""

from __future__ import annotations

import argparse
import sys
import time

from koi.proto import Applied
from koi.services.helpfmt import HelpFormatter
from koi.services.radio import frames as F
from koi.services.radio.firmware import FirmwareCore
from koi.services.radio.port import Port, PortError, serve
from koi.services.radio.service import add_port_flags, load_key_flag
from koi.services.runtime import Node, add_zenoh_flags


class EmulatorService:
    def __init__(self, node: Node, port: Port, key: bytes | None):
        self.node = node
        self.core = FirmwareCore(key)
        self.published_changes = 0
        self.applied_seq = 0
        self.port = port
        serve(port, node, self.on_chunk)
        node.every(0.01, self.on_tick)

    def state(self) -> dict:
        c = self.core
        return {"state": F.FISH_STATES[c.state], "u": c.u(), "mode": c.mode, "k": c.k,
                "joints": c.joint_angles(), "port": "up" if self.port.up else "down"}

    def _write(self, frames) -> None:
        for w in frames:
            self.port.write(w)

    def _publish_change(self) -> None:
        c = self.core
        if c.changes != self.published_changes:
            self.published_changes = c.changes
            self.applied_seq += 1
            self.node.publish("applied", Applied(self.node.fish, time.time(), self.applied_seq, c.frame_seq, c.k,
                                                 c.u(), c.mode))
        rx = c.rx
        self.node.counters["rx.ok"], self.node.counters["rx.bad"] = rx.rx_ok, rx.rx_bad
        for reason, n in rx.bad.items():
            if n:
                self.node.counters[f"bad.{reason}"] = n

    def on_chunk(self, chunk, t: float) -> None:
        resyncs = self.core.rx.resyncs
        self._write(self.core.on_chunk(chunk, t))
        if self.core.rx.resyncs > resyncs:
            self.node.log.info("seq resync: took the gateway's frames from seq %s", self.core.rx.last_seq)
        self._publish_change()

    def on_tick(self, _t: float) -> None:
        state = self.core.state
        self._write(self.core.tick(time.monotonic()))
        if state == 0 and self.core.state == 2:
            self.node.log.warning("no valid frame for %.1f s: stopped by its own link timeout", 1.0)
        self._publish_change()


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi radio emulate",
                                 description=__doc__.split("\n\n")[0])
    add_port_flags(ap)
    add_zenoh_flags(ap)
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    key = load_key_flag(args.key, "radio emulate")
    try:
        port = Port(args.port, args.baud)
    except PortError as exc:
        print(f"koi radio emulate: error: {exc}", file=sys.stderr)
        return 2
    node = Node("emulator", args, {"port": args.port, "baud": args.baud, "signed": key is not None,
                                   "fish": args.fish, "prefix": args.prefix})
    svc = EmulatorService(node, port, key)
    node.state = svc.state
    return node.run()


if __name__ == "__main__":
    sys.exit(main())
