"""Benchmark of the lockstep loop over Zenoh: steps per second, and the latency from a pose being
published (its `stamp`, set by the sim) to the action for it arriving (at this client).

Starts a router and the sim, guidance and policy services as processes on loopback, exactly as
`koi up --sim` does, and drives --episodes seeded episodes (curve kind --curve). Prints the
figures; medians and percentiles over all steps of one run.

    python bench/loop_bench.py [--episodes 30] [--curve paper]
"""

from __future__ import annotations

import argparse
import argparse as _ap
import os
import platform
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
from koi.services.up.main import wait_alive  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--curve", default="paper")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    port = procs.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logs = Path(tempfile.mkdtemp(prefix="koi-bench-"))
    children = [procs.start("router", "koi.services.router", ["--listen", endpoint], logs)]
    try:
        procs.wait_port(children[0], port, 10)
        common = ["--connect", endpoint]
        children.append(procs.start("sim", "koi.services.sim", common + ["--lockstep"], logs))
        children.append(procs.start("guidance", "koi.services.guidance", common, logs))
        children.append(procs.start("policy", "koi.services.policy", common, logs))
        s = zenoh.open(zenoh_config(_ap.Namespace(config=None, mode="client", connect=[endpoint], listen=None, cfg=[])))
        keys = Keys()
        watch = AliveWatch(s, keys.all_tokens)
        wait_alive(watch, children, 20)
        watch.close()
        driver = Driver(s, keys, "fish1")
        plan = [episode_curve(a.curve, a.seed, i) for i in range(a.episodes)]
        latencies, step_times, n_steps, loop_s = [], [], 0, 0.0
        for i, (P, start) in enumerate(plan):
            driver.send_path(f"b{i}", P)
            t0 = time.perf_counter()
            log = driver.run_episode(i, start, 15.0)
            loop_s += time.perf_counter() - t0
            K = log.done.k
            n_steps += K
            for k in range(K):
                latencies.append(log.received["action"][k] - log.poses[k].stamp)
                step_times.append(log.poses[k + 1].stamp - log.poses[k].stamp)
        driver.close()
        s.close()
    finally:
        procs.stop_all(children)
    lat = np.array(latencies) * 1e3
    st = np.array(step_times) * 1e3
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"zenoh {zenoh.__version__ if hasattr(zenoh, '__version__') else '1.x'}")
    print(f"episodes: {a.episodes} ({a.curve}), steps: {n_steps}")
    print(f"lockstep loop: {n_steps / loop_s:.0f} steps/s (episode time only, path set-up excluded)")
    print(f"pose published -> action received: p50 {np.percentile(lat, 50):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms, "
          f"max {lat.max():.2f} ms")
    print(f"pose k -> pose k+1 (one full step round): p50 {np.percentile(st, 50):.2f} ms, p99 {np.percentile(st, 99):.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
