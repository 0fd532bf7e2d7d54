"""The bare lockstep topology of the loop, for bench/loop_bench.py: processes that relay msgpack maps
over Zenoh and do no other work, in Koi's topology (router; sim, guidance and policy as client
processes; pose -> obs -> action -> pose ...), with Koi's publisher settings (reliable, blocking,
express). What the loop would cost if the services were free: the transport's own limit.

    python bench/bare_relay.py ROLE ENDPOINT      # ROLE: sim | guidance | policy
    python bench/bare_relay.py drive ENDPOINT --steps N --runs R [--listen]   # the bench's side, prints JSON

The sim relay answers action k with pose k+1 (and a `go` with pose 0) until the run's K steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import msgpack
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.services.runtime.bus import declare_publisher  # noqa: E402

PREFIX = "bare/fish1"


def session(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)




def relay(role: str, endpoint: str) -> None:
    s = session(endpoint)
    out = "pose" if role == "sim" else ("obs" if role == "guidance" else "action")
    pub = declare_publisher(s, f"{PREFIX}/{out}")

    def on_sample(sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        topic = str(sample.key_expr).rsplit("/", 1)[-1]
        if role == "sim":
            k = -1 if topic == "go" else msg["k"]
            if k + 1 > msg["K"]:
                return
            reply = {"fish": "fish1", "run": msg["run"], "k": k + 1, "K": msg["K"], "stamp": time.time(),
                     "x": 1.0, "y": 1.0, "yaw": 0.0, "source": "sim"}
        elif role == "guidance":
            reply = {"fish": "fish1", "run": msg["run"], "k": msg["k"], "K": msg["K"], "stamp": msg["stamp"],
                     "t_a": msg["k"] % 2, "v": 0.3, "d": 0.01, "alpha": 0.0, "beta": 0.0, "reward": 0.98,
                     "done": msg["k"] >= msg["K"], "path_id": "p"}
        else:
            if msg["done"]:
                return
            reply = {"fish": "fish1", "run": msg["run"], "k": msg["k"], "K": msg["K"], "stamp": msg["stamp"],
                     "m": 3, "u": 0.0, "policy": "bare"}
        pub.put(msgpack.packb(reply))

    inputs = {"sim": ["action", "go"], "guidance": ["pose"], "policy": ["obs"]}[role]
    subs = [s.declare_subscriber(f"{PREFIX}/{t}", on_sample) for t in inputs]
    print("ready", flush=True)
    try:
        threading.Event().wait()
    finally:
        del subs
        s.close()


def cpu_seconds(pid: int) -> float | None:
    """CPU time process `pid` has used so far, s: the sum of its threads' run time in their
    /proc/<pid>/task/*/schedstat (nanoseconds; /proc/<pid>/stat counts 10 ms ticks, too coarse for
    one episode). A thread that ends between two readings takes its time with it; Zenoh's threads
    live as long as the session. None where there is no /proc (not Linux)."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    total = 0
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                total += int(f.read().split()[0])
        except (OSError, ValueError, IndexError):
            continue
    return total / 1e9


def cpu_snapshot(pids: dict[str, int]) -> dict[str, float | None]:
    """cpu_seconds of each named process, and of this one (`client`: time.process_time)."""
    return {**{name: cpu_seconds(pid) for name, pid in pids.items()}, "client": time.process_time()}


def add_cpu(total: dict, before: dict, after: dict) -> None:
    """total[name] += after[name] - before[name] for each name both readings have."""
    for name, b in before.items():
        a = after.get(name)
        if a is not None and b is not None:
            total[name] = total.get(name, 0.0) + a - b


POLL_S = 0.2
"""s: how often the listening client files what came while its run goes on (Koi's `driver.POLL_S`)."""


def drive(endpoint: str, lengths: list[int], listen: bool = False, pids: dict[str, int] | None = None) -> dict:
    """Run one lockstep run of each length (in steps) in `lengths`; step rate and pose stamp ->
    action latency. Each run pays a start (the `go`, pose 0) and an end
    (the client waking for it), as each of Koi's episodes pays its reset and done obs: the same
    lengths as a set of Koi's episodes make the like-for-like figure.

    listen=True: the driving client also hears every pose and obs, as Koi's driver (koi up's, the
    loop benchmark's) does, and ends a run as it does, on the done obs (the obs of pose K): each
    message decoded on Zenoh's thread and left for the main thread, which wakes for the done obs
    or every POLL_S and files them by run and step. Without it the client hears the actions only
    and a run ends on action K-1.

    pids: processes (name -> pid) whose CPU time during the runs (`cpu_seconds`, from just before
    each run's go to its end) the result gives in `cpu_s`, with this process's as `client`."""
    from collections import deque

    s = session(endpoint)
    go = declare_publisher(s, f"{PREFIX}/go")
    lat, done = [], threading.Event()
    state = {"run": -1}
    inbox: deque = deque()
    filed: dict = {}

    def on_action(sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        if msg["run"] != state["run"]:
            return
        lat.append(time.time() - msg["stamp"])
        if msg["k"] + 1 >= msg["K"]:
            done.set()

    def on_heard(topic: str):
        def cb(sample) -> None:
            msg = msgpack.unpackb(sample.payload.to_bytes())
            inbox.append((topic, msg, time.time()))
            if topic == "obs" and msg["done"] and msg["run"] == state["run"]:
                done.set()
        return cb

    def file() -> bool:
        """File what came; whether the current run's done obs was among it."""
        ended = False
        while inbox:
            topic, msg, t_rx = inbox.popleft()
            if topic == "action" and msg["run"] == state["run"]:
                lat.append(t_rx - msg["stamp"])
            filed.setdefault((topic, msg["run"]), {})[msg["k"]] = (msg, t_rx)
            ended = ended or (topic == "obs" and msg["done"] and msg["run"] == state["run"])
        return ended

    if listen:
        subs = [s.declare_subscriber(f"{PREFIX}/{t}", on_heard(t)) for t in ("pose", "obs", "action")]
    else:
        subs = [s.declare_subscriber(f"{PREFIX}/action", on_action)]
    time.sleep(0.5)
    total = 0.0
    cpu: dict = {}
    for r, K in enumerate(lengths):
        state["run"] = r
        done.clear()
        before = cpu_snapshot(pids or {})
        t = time.perf_counter()
        go.put(msgpack.packb({"run": r, "K": K}))
        deadline = time.monotonic() + 30
        if not listen and not done.wait(30):
            raise RuntimeError(f"bare run {r} stalled")
        while listen:
            # cleared before filing: a done obs that comes meanwhile is filed now or wakes the next wait
            done.wait(POLL_S)
            done.clear()
            if file():
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"bare run {r} stalled")
        total += time.perf_counter() - t
        add_cpu(cpu, before, cpu_snapshot(pids or {}))
    del subs
    s.close()
    return {"steps": sum(lengths), "seconds": total, "latency_s": lat, "cpu_s": cpu}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("role", choices=("sim", "guidance", "policy", "drive"))
    ap.add_argument("endpoint")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--listen", action="store_true", help="drive: also hear every pose and obs, as Koi's driver does")
    a = ap.parse_args()
    if a.role == "drive":
        print(json.dumps(drive(a.endpoint, [a.steps] * a.runs, a.listen)))
        return 0
    relay(a.role, a.endpoint)
    return 0


if __name__ == "__main__":
    sys.exit(main())
