"""Benchmark of recording and replay.

1. Throughput: a synthetic publisher sends 50 fish worth of traffic (poses at 25 Hz, observations
   and actions at 2 Hz each: 1450 messages/s offered, paced by sleeps) for --seconds; `koi record`
   runs as its own process. Reports the offered rate, the publisher's rate while busy (its own
   sleeps left out), published vs written, and the recorder's seq-gap count.
2. SIGKILL: the recorder is killed mid-stream --kills times; reports the seconds of data lost
   (kill time minus the last readable message's receive time).
3. Replay timing: the throughput recording replayed at rate 1 and 10 to a subscriber; reports the
   median and 99th percentile of (arrival time at the subscriber - due time), and of the publisher's
   own lateness (put time - due time) beside it.

    python bench/record_bench.py [--seconds 10] [--kills 3]
"""

from __future__ import annotations

import argparse
import argparse as _ap
import os
import platform
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.proto import Action, Keys, Obs, Pose, encode  # noqa: E402
from koi.services.record.mcapfile import Recording, stamp_and_seq  # noqa: E402
from koi.services.record.replay import replay  # noqa: E402
from koi.services.runtime import query_info  # noqa: E402
from koi.services.runtime.flags import zenoh_config  # noqa: E402
from koi.services.up import procs  # noqa: E402

FISH = 50


def client(endpoint):
    return zenoh.open(zenoh_config(_ap.Namespace(config=None, mode="client", connect=[endpoint], listen=None, cfg=[])))


def publish(session, seconds: float, stop: threading.Event | None = None, busy: list | None = None) -> int:
    """50 fish: poses at 25 Hz, obs and actions at 2 Hz; returns the number of messages sent and
    adds the seconds spent outside its pacing sleeps to `busy`."""
    keys = Keys()
    opts = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
    pubs = {(f, t): session.declare_publisher(keys.fish(f"fish{f}", t), **opts) for f in range(FISH) for t in ("pose", "obs", "action")}
    time.sleep(0.5)
    n, frame, t0 = 0, 0, time.perf_counter()
    working = 0.0
    while (stop is None and time.perf_counter() - t0 < seconds) or (stop is not None and not stop.is_set()):
        t_work = time.perf_counter()
        now = time.time()
        for f in range(FISH):
            pubs[(f, "pose")].put(encode(Pose(f"fish{f}", frame + 1, now, 1.0, 1.0, 0.0, "camera-sim")))
            n += 1
            if frame % 12 == 0:
                k = frame // 12
                pubs[(f, "obs")].put(encode(Obs(f"fish{f}", 0, k, now, k % 2, 0.3, 0.01, 0.0, 0.0, 0.98, False, None, "p", seq=k + 1)))
                pubs[(f, "action")].put(encode(Action(f"fish{f}", 0, k, now, 3, 0.0, "los/1", seq=k + 1)))
                n += 2
        frame += 1
        working += time.perf_counter() - t_work
        delay = t0 + frame * 0.04 - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    for p in pubs.values():
        p.undeclare()
    if busy is not None:
        busy.append(working)
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--kills", type=int, default=3)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="koi-record-bench-"))
    port = procs.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = procs.start("router", "koi.services.router", ["--listen", endpoint], tmp)
    procs.wait_port(router, port, 10)
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    try:
        # 1. throughput
        out = tmp / "throughput.mcap"
        rec = procs.start("record", "koi.services.record", ["--connect", endpoint, "--out", str(out)], tmp)
        s = client(endpoint)
        time.sleep(1.5)
        t0 = time.perf_counter()
        busy: list[float] = []
        sent = publish(s, a.seconds, busy=busy)
        wall = time.perf_counter() - t0
        time.sleep(1.0)
        counters = query_info(s, "koi/svc/record/*/info")[0].counters
        rec.proc.send_signal(signal.SIGTERM)
        rec.proc.wait(20)
        written = sum(1 for _ in Recording(out).messages())
        print(f"throughput: sent {sent} in {wall:.1f} s ({sent / wall:.0f} msg/s offered, paced; {sent / busy[0]:.0f} "
              f"msg/s while the publisher was busy, {busy[0]:.2f} s), written {written}, "
              f"drops {sent - written}, seq gaps counted by the recorder {counters.get('lost.seq', 0)}, "
              f"file {out.stat().st_size / 1e6:.2f} MB")
        # 2. SIGKILL
        losses = []
        for i in range(a.kills):
            f = tmp / f"kill{i}.mcap"
            r = procs.start(f"record{i}", "koi.services.record", ["--connect", endpoint, "--out", str(f)], tmp)
            time.sleep(1.5)
            stop = threading.Event()
            th = threading.Thread(target=publish, args=(s, 0, stop))
            th.start()
            time.sleep(3.0)
            t_kill = time.time()
            os.kill(r.proc.pid, signal.SIGKILL)
            time.sleep(0.3)
            stop.set()
            th.join()
            r.proc.wait(5)
            msgs = list(Recording(f).messages())
            losses.append(t_kill - msgs[-1].log_time if msgs else float("nan"))
        print(f"SIGKILL: data lost {', '.join(f'{x:.2f}' for x in losses)} s (median {statistics.median(losses):.2f} s)")
        # 3. replay timing
        recording = Recording(out)
        t_log = {}  # (key, seq) -> log time, to find each arrival's due time
        for m in recording.messages():
            t_log[(m.topic, stamp_and_seq(m.payload)[1])] = m.log_time
        t_log0 = min(t_log.values())
        for rate in (1.0, 10.0):
            arrivals = []
            sub = s.declare_subscriber("koi/**", lambda smp: arrivals.append(
                (time.perf_counter(), str(smp.key_expr), smp.payload.to_bytes())))
            player = client(endpoint)
            time.sleep(0.5)
            res = replay(player, recording, rate=rate)
            time.sleep(0.5)
            sub.undeclare()
            player.close()
            late = np.array([t - (res["first_due"] + (t_log[(key, stamp_and_seq(p)[1])] - t_log0) / rate)
                             for t, key, p in arrivals]) * 1e3
            pub_late = np.array(res["lateness"]) * 1e3
            print(f"replay rate {rate:g}: {res['messages']} messages in {res['wall_s']:.2f} s, received {len(arrivals)}; "
                  f"arrival lateness at the subscriber p50 {np.percentile(late, 50):.2f} ms, p99 "
                  f"{np.percentile(late, 99):.2f} ms (at the publisher p50 {np.percentile(pub_late, 50):.2f} ms, "
                  f"p99 {np.percentile(pub_late, 99):.2f} ms)")
        s.close()
    finally:
        procs.stop_all([router])
    return 0


if __name__ == "__main__":
    sys.exit(main())
