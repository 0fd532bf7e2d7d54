"""Benchmark of the radio link, over a pty pair (services/radio/link.py), real processes.

1. Round trip: the benchmark writes COMMAND frames on the gateway's end of the link and the
   firmware emulator (`koi radio emulate`, its own process) ACKs them; per frame, the time from the
   write to the ACK's arrival (p50, p99; goal p99 < 5 ms), and the frames per second acknowledged
   when written back to back.
2. Failsafe: `koi radio` (its own process) is armed by a reset and given one action; the benchmark
   reads the far end of the link and times from publishing that action to the last byte of the
   stop COMMAND (the trip) arriving there; --trials times (goal: all within 0.9-1.1 s).
3. Unplug: the gateway's device is pulled out for a second and put back; the time from the replug
   until the firmware accepts frames again.

    python bench/radio_bench.py [--frames 2000] [--trials 100]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.proto import Action, Keys, Reset, encode  # noqa: E402
from koi.services.radio import frames as F  # noqa: E402
from koi.services.radio.link import Link  # noqa: E402
from koi.services.radio.port import Port  # noqa: E402
from koi.services.runtime import query_info  # noqa: E402
from koi.services.runtime.bus import declare_publisher  # noqa: E402
from koi.services.runtime.flags import open_session  # noqa: E402
from koi.services.up import procs  # noqa: E402

KEYS = Keys()


def session(endpoint):
    return open_session(argparse.Namespace(config=None, mode="client", connect=[endpoint], listen=None, cfg=[]))


def accepted(types, handler):
    """A port's on_chunk that hands each frame a Receiver accepts to handler(frame)."""
    rx = F.Receiver(types)

    def on_chunk(chunk, t):
        if chunk is None:
            return
        try:
            frame = rx.accept(chunk, t)
        except F.FrameError:
            return
        handler(frame)

    return on_chunk


def round_trip(link: Link, n: int) -> tuple[np.ndarray, float]:
    acks: dict[int, float] = {}
    got = threading.Event()

    def on_frame(frame):
        if isinstance(frame.body, F.Ack):
            acks[frame.body.acked_seq] = time.perf_counter()
            got.set()

    port = Port(link.paths[0], 57600, accepted(F.TO_GATEWAY, on_frame))
    seq = F.SeqCounter(1)
    rtts = []
    try:
        time.sleep(0.5)
        for k in range(n):  # one at a time: the round trip
            s = seq.take()
            got.clear()
            t0 = time.perf_counter()
            port.write(F.to_wire(F.encode(F.Command(k % 65536, 3, 0, 0), s)))
            got.wait(0.5)
            if s in acks:
                rtts.append(acks[s] - t0)
        acks.clear()
        t0 = time.perf_counter()
        first = seq.next
        for k in range(n):  # back to back: the rate
            port.write(F.to_wire(F.encode(F.Command(k % 65536, 3, 0, 0), seq.take())))
        deadline = time.perf_counter() + 10
        while len(acks) < n and time.perf_counter() < deadline:
            time.sleep(0.01)
        rate = len([s for s in acks if (s - first) % 65536 < n]) / (max(acks.values()) - t0) if acks else 0.0
    finally:
        port.close()
    return np.array(rtts), rate


def failsafe(link: Link, endpoint: str, trials: int) -> np.ndarray:
    stops: list[float] = []
    arrived = threading.Event()
    waiting = threading.Event()

    def on_frame(frame):
        if isinstance(frame.body, F.Command) and frame.body.mode == F.MODE_STOP and waiting.is_set():
            stops.append(time.perf_counter())
            waiting.clear()
            arrived.set()

    far = Port(link.paths[1], 57600, accepted(F.TO_FISH, on_frame))
    s = session(endpoint)
    resets = declare_publisher(s, KEYS.fish("fish1", "reset"))
    actions = declare_publisher(s, KEYS.fish("fish1", "action"))
    times = []
    try:
        time.sleep(1.0)
        for run in range(1, trials + 1):
            resets.put(encode(Reset("fish1", run, 1.0, 1.0, 0.0)))
            time.sleep(0.3)
            arrived.clear()
            waiting.set()
            t_action = time.perf_counter()
            actions.put(encode(Action("fish1", run, 0, time.time(), 3, 0.0, "bench")))
            if arrived.wait(3.0):
                times.append(stops[-1] - t_action)
            time.sleep(0.1)
    finally:
        far.close()
        s.close()
    return np.array(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--trials", type=int, default=100)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="koi-radio-bench-"))
    port = procs.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = procs.start("router", "koi.services.router", ["--listen", endpoint], tmp)
    procs.wait_port(router, port, 10)
    children = [router]
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    try:
        link = Link(tmp / "tty")
        emu = procs.start("emulator", "koi.services.radio.emulate", ["--port", link.paths[1], "--connect", endpoint], tmp)
        children.append(emu)
        rtt, rate = round_trip(link, a.frames)
        print(f"round trip over a pty, {len(rtt)} of {a.frames} acked: p50 {np.percentile(rtt, 50) * 1e3:.2f} ms, "
              f"p99 {np.percentile(rtt, 99) * 1e3:.2f} ms, max {rtt.max() * 1e3:.2f} ms; back to back "
              f"{rate:.0f} frames/s acknowledged")
        procs.stop_all([emu])
        children.remove(emu)
        link.close()
        link = Link(tmp / "tty2")
        gw = procs.start("radio", "koi.services.radio", ["--port", link.paths[0], "--connect", endpoint], tmp)
        children.append(gw)
        times = failsafe(link, endpoint, a.trials)
        inside = np.mean((times >= 0.9) & (times <= 1.1)) if len(times) else 0.0
        print(f"failsafe over {len(times)} of {a.trials} trials: median {np.median(times):.3f} s, min {times.min():.3f} s, "
              f"max {times.max():.3f} s; {inside:.0%} within 0.9-1.1 s")
        emu = procs.start("emulator", "koi.services.radio.emulate", ["--port", link.paths[1], "--connect", endpoint], tmp)
        children.append(emu)
        s = session(endpoint)
        time.sleep(2.0)
        link.unplug(0)
        time.sleep(1.0)
        before = query_info(s, "koi/svc/emulator/*/info")[0].counters.get("rx.ok", 0)
        t0 = time.perf_counter()
        link.replug(0)
        while time.perf_counter() - t0 < 15:
            if query_info(s, "koi/svc/emulator/*/info", 0.5)[0].counters.get("rx.ok", 0) > before:
                break
            time.sleep(0.02)
        print(f"unplug for 1 s: frames accepted again {time.perf_counter() - t0:.2f} s after the replug "
              f"(the gateway's reopen backoff is 0.1 s doubling to 2 s)")
        s.close()
        link.close()
    finally:
        procs.stop_all(children)
    return 0


if __name__ == "__main__":
    sys.exit(main())
