"""Benchmark of the lockstep loop over Zenoh: steps per second, and the latency from a pose being
published (its `stamp`, set by the sim) to the action for it arriving (at this client).

Starts the processes of `koi up --sim` (the compose file's sim profile, open, without a recorder:
`koi.services.up.main.plan_lab` / `start_lab`) on loopback and drives --episodes seeded episodes
(curve kind --curve), in --rounds rounds. After each round, in the same run, the bare topology
(bench/bare_relay.py: a router and three processes relaying msgpack maps, no work) three times:
runs of the round's episode lengths with a client that hears only the actions; the same with one
that also hears every pose and obs and ends each run on its done obs, as Koi's driver does (the
like-for-like figure: both clients take the same messages, and each run pays one start and one end
as each of Koi's episodes does); and that listening client on runs of 100 steps (the figure before
2026-12-24: a run's start and end then weigh 100 steps, not the ~20-30 of a paper episode). It
prints Koi's rate as a share of each bare rate, and the p99s. Medians and percentiles over all
steps of one run. Last, where the time goes: each process's CPU time per step (the sum of its
threads' run time from /proc, Linux only), Koi's during its episodes beside the like-for-like bare
topology's during its runs.

    python bench/loop_bench.py [--episodes 30] [--rounds 3] [--curve paper] [--policy los|mpc]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.proto import Keys  # noqa: E402
from koi.services.guidance.curves import episode_curve  # noqa: E402
from koi.services.runtime.flags import zenoh_config  # noqa: E402
from koi.services.up import procs  # noqa: E402
from koi.services.up.driver import Driver  # noqa: E402
from koi.services.runtime.bus import AliveWatch  # noqa: E402
from koi.services.up.main import parser as up_parser  # noqa: E402
from koi.services.up.main import plan_lab, start_lab, wait_alive  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bare_relay import add_cpu, cpu_snapshot  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3,
                    help="Koi's episodes are run in this many rounds, each followed by the two bare runs of as many "
                         "steps (the lab stays up, idle, meanwhile); rates and ratios are medians over the rounds")
    ap.add_argument("--curve", default="paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="los", help="policy service's --policy (default los)")
    a = ap.parse_args()
    out = Path(tempfile.mkdtemp(prefix="koi-bench-"))
    logs = out / "logs"
    children = []
    rounds = max(1, min(a.rounds, a.episodes))
    latencies, step_times, n_steps, setups = [], [], 0, []
    BARE = (("actions", False, None, "runs as long as Koi's episodes; the client hears the actions only"),
            ("listen", True, None, "runs as long as Koi's episodes; the client also hears every pose and obs and ends "
                                   "a run on its done obs, as Koi's driver does: like for like"),
            ("listen100", True, 100, "the same client on runs of 100 steps, the figure before 2026-12-24"))
    """The bare loops each round is compared with: (name, the client listens, run length or None for
    the round's episode lengths, what the printout calls it)."""
    koi_rates, bare_rates, bare_lat = [], {b[0]: [] for b in BARE}, {b[0]: [] for b in BARE}
    koi_cpu, bare_cpu, bare_steps = {}, {b[0]: {} for b in BARE}, {b[0]: 0 for b in BARE}
    try:
        s, driver = start_sim_lab(out, children, ["--policy", a.policy])
        pids = {c.name: c.proc.pid for c in children}
        plan = [episode_curve(a.curve, a.seed, i) for i in range(a.episodes)]
        for r in range(rounds):
            round_steps, loop_s, lengths = 0, 0.0, []
            for i in range(r, a.episodes, rounds):
                P, start = plan[i]
                t_path = time.perf_counter()
                driver.send_path(f"b{i}", P)
                t0 = time.perf_counter()
                setups.append(t0 - t_path)
                before = cpu_snapshot(pids)
                log = driver.run_episode(i, start, 15.0)
                loop_s += time.perf_counter() - t0
                add_cpu(koi_cpu, before, cpu_snapshot(pids))
                K = log.done.k
                round_steps += K
                lengths.append(K)
                for k in range(K):
                    latencies.append(log.received["action"][k] - log.poses[k].stamp)
                    step_times.append(log.poses[k + 1].stamp - log.poses[k].stamp)
            n_steps += round_steps
            koi_rates.append(round_steps / loop_s)
            for name, listen, run_steps, _ in BARE:
                runs = lengths if run_steps is None else [run_steps] * max(1, round_steps // run_steps)
                bare = bare_topology(runs, logs, listen)
                bare_rates[name].append(bare["steps"] / bare["seconds"])
                bare_lat[name] += bare["latency_s"]
                add_cpu(bare_cpu[name], {k: 0.0 for k in bare["cpu_s"]}, bare["cpu_s"])
                bare_steps[name] += bare["steps"]
        driver.close()
        s.close()
    finally:
        procs.stop_all(children)
    lat = np.array(latencies) * 1e3
    st = np.array(step_times) * 1e3
    med = statistics.median
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"zenoh {zenoh.__version__ if hasattr(zenoh, '__version__') else '1.x'}")
    print(f"episodes: {a.episodes} ({a.curve}) in {rounds} rounds, steps: {n_steps}")
    print(f"lockstep loop: {med(koi_rates):.0f} steps/s, median of the rounds ({', '.join(f'{r:.0f}' for r in koi_rates)}; "
          "episode time only, path set-up excluded)")
    setup_ms = np.array(setups) * 1e3
    print(f"path set-up per episode (path published, guidance's table built, its info confirms it): p50 "
          f"{np.percentile(setup_ms, 50):.2f} ms, p99 {np.percentile(setup_ms, 99):.2f} ms; with it the session made "
          f"{n_steps / (sum(setups) + n_steps / med(koi_rates)):.0f} steps/s")
    print(f"pose published -> action received: p50 {np.percentile(lat, 50):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms, "
          f"max {lat.max():.2f} ms")
    print(f"pose k -> pose k+1 (one full step round): p50 {np.percentile(st, 50):.2f} ms, p99 {np.percentile(st, 99):.2f} ms")
    for name, _, _, who in BARE:
        rates = bare_rates[name]
        blat = np.array(bare_lat[name]) * 1e3
        ratios = [k / b for k, b in zip(koi_rates, rates)]
        print(f"bare topology (router + 3 relay processes, msgpack maps, no work; {who}): {med(rates):.0f} steps/s "
              f"({', '.join(f'{r:.0f}' for r in rates)}); pose -> action p50 {np.percentile(blat, 50):.2f} ms, "
              f"p99 {np.percentile(blat, 99):.2f} ms")
        print(f"  Koi / bare: rate {med(ratios):.2f} (median of the rounds' ratios: {', '.join(f'{q:.2f}' for q in ratios)}), "
              f"p99 {np.percentile(lat, 99) / np.percentile(blat, 99):.2f} x")
    print_cpu(koi_cpu, n_steps, bare_cpu["listen"], bare_steps["listen"])
    return 0


CPU_ROWS = ("router", "sim", "guidance", "policy", "client")


def print_cpu(koi: dict, koi_steps: int, bare: dict, steps: int) -> None:
    """CPU time per step of each process, Koi's (during its episodes) beside the like-for-like bare
    topology's (during its runs): where the loop's time goes. `client`: this process (Koi's
    driver, the bare driving client)."""
    if not koi or not bare or "sim" not in koi:
        print("CPU per step by process: not measured (needs Linux's /proc)")
        return
    cells = []
    for name in CPU_ROWS:
        k, b = koi.get(name), bare.get(name)
        if k is not None and b is not None:
            cells.append(f"{name} {k / koi_steps * 1e6:.0f} / {b / steps * 1e6:.0f}")
    tk = sum(koi.get(n, 0.0) for n in CPU_ROWS) / koi_steps * 1e6
    tb = sum(bare.get(n, 0.0) for n in CPU_ROWS) / steps * 1e6
    print(f"CPU per step by process, us (Koi / bare like for like; the sum of each process's threads' run time): "
          f"{', '.join(cells)}; all {tk:.0f} / {tb:.0f}")


def start_sim_lab(out: Path, children: list, up_args=()) -> tuple:
    """Start `koi up --sim`'s processes (with the more koi up flags `up_args`; logs in out/logs),
    appended to `children` as they start, and wait until every service is alive. Returns a
    session on the lab's router and a `Driver` of fish1 on it."""
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    args = up_parser().parse_args(["--sim", "--out", str(out), *up_args])
    ns = start_lab(args, plan_lab(args, out), logs, children)
    s = zenoh.open(zenoh_config(ns))
    keys = Keys()
    watch = AliveWatch(s, keys.all_tokens)
    try:
        wait_alive(watch, children, 20)
    finally:
        watch.close()
    return s, Driver(s, keys, "fish1")


def bare_topology(lengths: list[int], logs: Path, listen: bool = False) -> dict:
    """Run bench/bare_relay.py's topology for one run of each length (steps) in `lengths`; its
    drive() figures (listen: the client also hears poses and obs, see bare_relay.drive)."""
    import subprocess

    here = Path(__file__).resolve().parent
    import bare_relay

    port = procs.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = procs.start("bare-router", "koi.services.router", ["--listen", endpoint], logs)
    relays = []
    try:
        procs.wait_port(router, port, 10)
        for role in ("sim", "guidance", "policy"):
            p = subprocess.Popen([sys.executable, str(here / "bare_relay.py"), role, endpoint], stdout=subprocess.PIPE,
                                 stderr=open(logs / f"bare-{role}.log", "w"), text=True)
            relays.append(p)
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError(f"bare {role} relay did not start (see {logs})")
        pids = {"router": router.proc.pid, **{role: p.pid for role, p in zip(("sim", "guidance", "policy"), relays)}}
        return bare_relay.drive(endpoint, lengths, listen, pids)
    finally:
        for p in relays:
            p.kill()
            p.wait()
        procs.stop_all([router])


if __name__ == "__main__":
    sys.exit(main())
