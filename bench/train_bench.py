"""Benchmark of training to the paper's bar: wall time and episodes to a mean reward of 0.94 over
the last 50 episodes, for A2C and PPO with their defaults, over seeds 0..N-1 (median reported),
with the greedy evaluation of each run, beside the paper's 350 episodes and 50 minutes. `--envs`
runs each algorithm with those numbers of fish instead of its default (the paper had one fish:
episodes to the bar at `--envs 1` is the sample efficiency a lab training on the robot sees);
`--minibatches` passes koi train's (gradient steps per update) to every run.

    python bench/train_bench.py [--seeds 5] [--algos a2c ppo] [--envs 1 8] [--minibatches 4]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--algos", nargs="+", default=["a2c", "ppo"])
    ap.add_argument("--envs", type=int, nargs="+", default=[0], help="fish per run (default 0: the algorithm's default)")
    ap.add_argument("--minibatches", type=int, help="koi train --minibatches (default: each algorithm's)")
    ap.add_argument("--max-seconds", type=float, default=300)
    a = ap.parse_args()
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    tmp = Path(tempfile.mkdtemp(prefix="koi-train-bench-"))
    for algo, envs in [(al, n) for al in a.algos for n in a.envs]:
        rows = []
        label = (f"{algo} --envs {envs}" if envs else algo) + (f" --minibatches {a.minibatches}" if a.minibatches else "")
        for seed in range(a.seeds):
            out = tmp / f"{algo}-{envs}-{seed}"
            subprocess.run([sys.executable, "-m", "koi.services.cli", "train", "--algo", algo, "--seed", str(seed),
                            "--max-seconds", str(a.max_seconds), "--no-progress", "--out", str(out),
                            *(["--envs", str(envs)] if envs else []),
                            *(["--minibatches", str(a.minibatches)] if a.minibatches else [])],
                           cwd=ROOT, check=True, capture_output=True)
            t = json.loads((out / "train.json").read_text())["train"]
            rows.append(t)
            print(f"{label} seed {seed}: reached={t['reached']} episodes={t['episodes_to_threshold']} "
                  f"env_steps={t['env_steps']} wall={t['wall_s']:.1f}s greedy={t['greedy_eval']['mean_reward']:.3f}",
                  flush=True)
        done = [r for r in rows if r["reached"]]
        if done:
            print(f"{label}: {len(done)}/{len(rows)} reached; median wall {statistics.median(r['wall_s'] for r in done):.1f} s, "
                  f"median episodes {statistics.median(r['episodes_to_threshold'] for r in done):.0f}, "
                  f"median env steps {statistics.median(r['env_steps'] for r in done):.0f}, "
                  f"median greedy {statistics.median(r['greedy_eval']['mean_reward'] for r in rows):.3f}")
    print("paper: 350 episodes, 50 minutes (3000 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
