"""`koi radio --port URL`: the gateway to the fish's radio (see services/radio/gateway.py for its
logic, services/radio/README.md for the frames). `koi radio emulate --port URL` is the fish's
firmware in software (services/radio/emulate.py); `koi radio arm [--run N]` arms a gateway.

Subscribes `<prefix>/<fish>/action`, `reset`, `obs` (for `done`) and `arm`; writes frames to the
serial port; publishes `<prefix>/<fish>/telemetry` on each TELEMETRY frame from the fish and at
once on every trip or re-arm. Info state: the gateway's state, the armed run, the link; counters:
frames sent, acked, bad per reason, ignored actions, trips.
"""

from __future__ import annotations

import argparse
import sys
import time

from koi.services.helpfmt import HelpFormatter
from koi.services.radio import frames as F
from koi.services.radio.gateway import GatewayCore
from koi.services.radio.port import Port, PortError, serve
from koi.services.runtime import Node, add_zenoh_flags

MODES = {"stop": F.MODE_STOP, "straight": F.MODE_STRAIGHT}


class RadioService:
    def __init__(self, node: Node, port: Port, key: bytes | None, failsafe_s: float, failsafe_mode: int):
        self.node = node
        self.core = GatewayCore(failsafe_s, failsafe_mode, key)
        node.subscribe("action", self.on_action)
        node.subscribe("reset", self.on_reset)
        node.subscribe("obs", self.on_obs)
        node.subscribe("arm", self.on_arm)
        self.port = port
        serve(port, node, self.on_chunk)
        node.every(0.01, self.on_tick)

    def state(self) -> dict:
        c = self.core
        return {"gateway": c.state, "armed_run": c.armed_run, "last_k": c.last_k, "link": c.link(time.monotonic()),
                "port": "up" if self.port.up else "down", "trips": c.trips, "last_ack_seq": c.last_ack_seq,
                "rtt_s": c.rtt_s}

    def _write(self, frames) -> None:
        for w in frames:
            if w is not None and not self.port.write(w):
                self.node.counters["lost.frames"] += 1
        self._sync_counters()

    def _sync_counters(self) -> None:
        for k, v in self.core.counters.items():
            self.node.counters[k] = v

    def _telemetry(self) -> None:
        self.node.publish("telemetry", self.core.telemetry(self.node.fish, time.time(), time.monotonic()))

    def on_action(self, msg, _key) -> None:
        self._write([self.core.on_action(msg.run, msg.k, msg.m, msg.u, time.monotonic())])

    def on_reset(self, msg, _key) -> None:
        if self.core.on_reset(msg.run, time.monotonic()):
            self.node.log.info("armed for run %d (reset)", msg.run)
            self._telemetry()

    def on_arm(self, msg, _key) -> None:
        if self.core.arm(msg.run, time.monotonic()):
            self.node.log.info("armed for %s (arm)", f"run {msg.run}" if msg.run is not None else "the next run")
            self._telemetry()

    def on_obs(self, msg, _key) -> None:
        if msg.done:
            w = self.core.on_done(msg.run, time.monotonic())
            if w is not None:
                self.node.log.info("run %d done: disarmed", msg.run)
                self._write([w])
                self._telemetry()

    def on_tick(self, _t: float) -> None:
        frames, tripped = self.core.tick(time.monotonic())
        self._write(frames)
        if tripped:
            self.node.log.warning("failsafe: no valid action for %.2f s in run %s: stop sent, latched until a reset or "
                                  "an arm", self.core.failsafe_s, self.core.armed_run)
            self._telemetry()

    def on_chunk(self, chunk, t: float) -> None:
        frame = self.core.on_chunk(chunk, t)
        self._sync_counters()
        if frame is not None and isinstance(frame.body, F.Telemetry):
            self._telemetry()
        if self.core.rx.resyncs > self.node.counters.get("seq.resync", 0):
            self.node.counters["seq.resync"] = self.core.rx.resyncs
            self.node.log.info("seq resync: took the fish's frames from seq %s", self.core.rx.last_seq)


def add_port_flags(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--port", required=True, metavar="URL",
                    help="serial port: /dev/ttyUSB0, a pty or a symlink to one, loop://, socket://host:port, rfc2217://")
    ap.add_argument("--baud", type=int, default=57600, help="baud rate")
    ap.add_argument("--key", metavar="FILE", help="sign and check frames with this key (16-64 raw bytes)")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi radio", description=__doc__.split("\n\n")[0])
    add_port_flags(ap)
    ap.add_argument("--failsafe-s", type=float, default=1.0, metavar="S",
                    help="trip after this long without a valid action while armed, s")
    ap.add_argument("--port-wait", type=float, default=10.0, metavar="S",
                    help="socket:// and rfc2217:// ports: keep trying to connect for S seconds at start, since the far "
                         "end (the emulator's container) may start later (default 10; 0: fail at once)")
    ap.add_argument("--failsafe-mode", choices=tuple(MODES), default="stop",
                    help="what the trip commands: stop (amplitudes to 0) or straight (swim with u = 0)")
    add_zenoh_flags(ap)
    return ap


def load_key_flag(path: str | None, tool: str) -> bytes | None:
    if path is None:
        return None
    try:
        return F.load_key(path)
    except F.KeyFileError as exc:
        print(f"koi {tool}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["emulate"]:
        from koi.services.radio.emulate import main as emulate_main

        return emulate_main(argv[1:])
    if argv[:1] == ["arm"]:
        from koi.services.radio.arm import main as arm_main

        return arm_main(argv[1:])
    args = parser().parse_args(argv)
    if not args.failsafe_s > 0:
        parser().error("--failsafe-s must be a positive number of seconds")
    if not args.port_wait >= 0:
        parser().error("--port-wait must be 0 or a positive number of seconds")
    key = load_key_flag(args.key, "radio")
    config = {"port": args.port, "baud": args.baud, "signed": key is not None, "failsafe_s": args.failsafe_s,
              "failsafe_mode": args.failsafe_mode, "fish": args.fish, "prefix": args.prefix}
    try:
        port = Port(args.port, args.baud, start_wait=args.port_wait)
    except PortError as exc:
        print(f"koi radio: error: {exc}", file=sys.stderr)
        return 2
    node = Node("radio", args, config)
    svc = RadioService(node, port, key, args.failsafe_s, MODES[args.failsafe_mode])
    node.state = svc.state
    return node.run()


if __name__ == "__main__":
    sys.exit(main())
